"""The progress bar of a training job (tqdm over real trials)."""

from __future__ import annotations

import time

from tqdm import tqdm


class Progress:
    """A tqdm bar over trials, with real and imaginary steps per second."""

    def __init__(self, total: int, desc: str, enabled: bool = True):
        self.bar = tqdm(
            total=total,
            desc=desc,
            unit="trial",
            disable=not enabled,
            dynamic_ncols=True,
            smoothing=0.1,
            mininterval=1.0,
        )
        self.t0 = time.perf_counter()
        self.base = 0

    def start_batch(self) -> None:
        self.base = self.bar.n
        self.t0 = time.perf_counter()

    def __call__(self, done: int, real: int, imag: int) -> None:
        dt = max(time.perf_counter() - self.t0, 1e-9)
        self.bar.update(self.base + done - self.bar.n)
        self.bar.set_postfix_str(f"real {real / dt:,.0f}/s imag {imag / dt:,.0f}/s")

    def write(self, text: str) -> None:
        self.bar.write(text)

    def close(self) -> None:
        self.bar.close()
