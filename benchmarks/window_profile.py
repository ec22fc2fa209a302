"""Where the fused engine's time goes on bench.py's window: cost per row and tick, and the
work a row-tick does (updates, real steps), for one case at R = 1 and 64, one thread.

    python benchmarks/window_profile.py [--case 6] [--repeats 40]

ns per update divides the window's time by its updates; ns per row-tick by rows x ticks. A
row-tick is a real step (the world, the model's record, the trial's records) or an
imaginary one (which makes no update when it ends at a pair the model has not seen), so the
two figures together say what an update costs and how much of the time makes none.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

import torch  # noqa: E402
from bench import _world_and_cfg, plan  # noqa: E402

from trainers.engine import Batch  # noqa: E402
from trainers.fused import FusedEngine, warm_up  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--case", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=40, help="fresh batches at R = 1 (R = 64: /10)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    warm_up()
    print(f"load average {os.getloadavg()[0]:.2f}")
    for R in (1, 64):
        spec = next(
            s
            for s in plan(False)["fused"]
            if s["case"] == args.case and s["runs"] == R and s["threads"] == [1]
        )
        world, cfg = _world_and_cfg(spec)
        updates = seconds = real = 0
        repeats = args.repeats if R == 1 else max(1, args.repeats // 10)
        for rep in range(repeats):
            batch = Batch([dataclasses.replace(cfg, seed=cfg.seed + rep)], world=world)
            engine = FusedEngine(batch, threads=1)
            engine.ticks(spec["warmup"])
            n0, r0 = int(batch.n_real + batch.n_imag), int(batch.n_real)
            t0 = time.perf_counter()
            engine.ticks(spec["ticks"])
            seconds += time.perf_counter() - t0
            updates += int(batch.n_real + batch.n_imag) - n0
            real += int(batch.n_real) - r0
        row_ticks = spec["ticks"] * batch.n_rows * repeats
        print(
            f"case {args.case} R = {R}: {seconds / updates * 1e9:.1f} ns/update, "
            f"{seconds / row_ticks * 1e9:.1f} ns/row-tick, {updates / row_ticks:.3f} updates "
            f"and {real / row_ticks:.3f} real steps per row-tick"
        )


if __name__ == "__main__":
    main()
