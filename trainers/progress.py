"""The progress bar of a training job (tqdm over real trials), with an estimate of the time
left from the work done, and the kernel's compile on a line of its own."""

from __future__ import annotations

import time
from collections import deque

from tqdm import tqdm

STABLE_SHARE = 0.02
"""The share of the job's work done before the bar shows an estimate of the time left (the
first calls' rate is not yet the job's)."""
RATE_WINDOW = 30.0
"""Seconds of training the rate of work is measured over: trials get shorter as agents
learn, so the recent rate predicts the rest better than the mean since the start."""


def _clock(seconds: float) -> str:
    m, s = divmod(int(seconds + 0.5), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Progress:
    """A tqdm bar over trials, with real and imaginary steps per second and the time left.

    The time left is the work left over the rate of work of the last RATE_WINDOW seconds of
    training (compiles excluded), where a trial's work is its batch's cost per trial
    (`start_batch`'s weight: a proposed-method trial costs several Q-learning trials). Until
    STABLE_SHARE of the work is done the bar says so rather than guess.

    Args: total trials (or real steps: `unit`), the bar's label, enabled; work: the job's
    total work (default: the total, each of weight 1).
    """

    def __init__(
        self,
        total: int,
        desc: str,
        enabled: bool = True,
        work: float | None = None,
        unit: str = "trial",
    ):
        self.bar = tqdm(
            total=total,
            desc=desc,
            unit=unit,
            disable=not enabled,
            dynamic_ncols=True,
            mininterval=1.0,
            bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]",
        )
        self.work = float(work if work is not None else total)
        self.n = 0  # trials (or real steps) done (a disabled tqdm bar counts nothing)
        self.base, self.base_work, self.weight = 0, 0.0, 1.0
        self.counts_real = False
        self.t0 = self.trained_from = time.perf_counter()
        self.excluded = 0.0  # seconds of compiling, not training
        self.samples: deque[tuple[float, float]] = deque()  # (training seconds, work done)

    def start_batch(self, weight: float = 1.0, counts_real: bool = False) -> None:
        """A new batch starts; each of its trials (its real steps, when `counts_real`: a
        batch with a real-step budget) is `weight` of the job's work."""
        self.base_work += (self.n - self.base) * self.weight
        self.base, self.weight, self.counts_real = self.n, weight, counts_real
        self.t0 = time.perf_counter()

    def compiling(self, what: str):
        """A context: the kernel's compile (or load from numba's cache) for `what`, timed
        apart from training and reported on its own line when it took a while."""
        return _Compiling(self, what)

    def left(self) -> str:
        """The estimate of the time left, or why there is none yet."""
        done = self.base_work + (self.n - self.base) * self.weight
        trained = time.perf_counter() - self.trained_from - self.excluded
        samples = self.samples
        samples.append((trained, done))
        while len(samples) > 2 and samples[1][0] <= trained - RATE_WINDOW:
            samples.popleft()
        t_old, w_old = samples[0]
        if self.work <= 0 or done < STABLE_SHARE * self.work or done <= w_old:
            return "left: measuring"
        rate = (done - w_old) / max(trained - t_old, 1e-9)
        return f"left ~{_clock(max(self.work - done, 0.0) / rate)}"

    def __call__(self, done: int, real: int, imag: int) -> None:
        done = real if self.counts_real else done
        dt = max(time.perf_counter() - self.t0, 1e-9)
        self.bar.update(self.base + done - self.n)
        self.n = self.base + done
        self.bar.set_postfix_str(f"{self.left()}, real {real / dt:,.0f}/s imag {imag / dt:,.0f}/s")

    def write(self, text: str) -> None:
        self.bar.write(text)

    def close(self) -> None:
        self.bar.close()


class _Compiling:
    NOTE_SECONDS = 2.0
    """A compile shorter than this (a load from numba's cache) is not reported."""

    def __init__(self, progress: Progress, what: str):
        self.progress, self.what = progress, what

    def __enter__(self):
        self.t0 = time.perf_counter()
        self.progress.bar.set_postfix_str(f"compiling the fused kernel for {self.what}")
        return self

    def __exit__(self, *exc):
        seconds = time.perf_counter() - self.t0
        self.progress.excluded += seconds
        self.progress.t0 += seconds  # the rates count training time only
        if seconds >= self.NOTE_SECONDS and exc[0] is None:
            self.progress.write(
                f"compiled the fused kernel for {self.what} in {seconds:.0f} s "
                "(numba caches it: later runs load it in a second)"
            )
        return False
