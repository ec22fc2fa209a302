"""The planners on the fused engine: the cost of a real step, and of an update, for the
proposed method, Dyna-Q, Dyna-Q+ and prioritized sweeping (sampled and expected backups),
as ratios against the proposed method measured in the same process.

Every learner runs case 6's agents (groups all; the Dyna learners keep a model each) on
puddle25 for the same budget of real steps per agent, one thread, after a first run that
compiles or loads its kernel. A real step's cost includes its planning (imaginary steps,
planning updates); an update is a real step or a planning update.

    python benchmarks/planners_bench.py            # 8 runs, 4,000 real steps per agent
    python benchmarks/planners_bench.py --quick    # 2 runs, 500 real steps
"""

from __future__ import annotations

import argparse
import os
import time

from trainers.config import TrainConfig
from trainers.engine import Batch
from trainers.fused import FusedEngine

LEARNERS = {
    "kshare (p = 1/11)": dict(case=6),
    "dyna (n = 10)": dict(case=2),
    "dyna-plus (n = 10)": dict(case=2, learner="dyna-plus"),
    "prioritized, sampled (n = 10)": dict(case=6, learner="prioritized"),
    "prioritized, expected (n = 10)": dict(case=6, learner="prioritized", backup="expected"),
}


def measure(fields: dict, runs: int, steps: int, repeats: int) -> dict:
    """The best of `repeats` timed runs of one config (one thread), after a warm-up run."""
    cfg = TrainConfig(runs=runs, real_steps=steps, **fields).resolved()
    FusedEngine(Batch([TrainConfig(runs=1, real_steps=50, **fields).resolved()]), 1).run()
    best = None
    for _ in range(repeats):
        batch = Batch([cfg])
        engine = FusedEngine(batch, threads=1)
        t0 = time.perf_counter()
        engine.run()
        wall = time.perf_counter() - t0
        real, imag = int(batch.n_real), int(batch.n_imag)
        if best is None or wall < best["wall"]:
            best = {"wall": wall, "real": real, "updates": real + imag}
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    runs, steps = (2, 500) if args.quick else (8, 4000)
    load = os.getloadavg()[0]
    print(f"# planners, fused engine, 1 thread: {runs} runs x 8 agents x {steps} real steps; "
          f"load {load:.1f} at the start")  # fmt: skip
    print("| learner | us per real step | updates per real step | ns per update | "
          "x kshare per real step |")  # fmt: skip
    print("|---|---|---|---|---|")
    base = None
    for name, fields in LEARNERS.items():
        m = measure(fields, runs, steps, args.repeats)
        per_step = m["wall"] / m["real"] * 1e6
        base = base or per_step
        print(
            f"| {name} | {per_step:.2f} | {m['updates'] / m['real']:.1f} | "
            f"{m['wall'] / m['updates'] * 1e9:.0f} | {per_step / base:.2f} |"
        )
    print(f"load {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
