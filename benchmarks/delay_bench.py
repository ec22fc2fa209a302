"""The cost of sharing every K ticks in the fused and torch engines, as ratios
measured in one run.

    python benchmarks/delay_bench.py [--runs 16] [--ticks 20000] [--torch-ticks 1500]

Case 6 (8 agents in one group). For K = 1, 10, 100 and 1000 it times the fused engine on
the same ticks of the same batch (ticks per second, one thread) and prints each K's rate
over K = 1's: the price of an agent's own view (the base plus its pending rows, scanned per
imaginary step) and of the exchange. Then it times the torch engine at K = 10 over a few
ticks and prints the fused engine's speed-up on the same work.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from trainers.config import TrainConfig  # noqa: E402
from trainers.engine import Batch  # noqa: E402
from trainers.fused import FusedEngine, warm_up  # noqa: E402

PERIODS = (1, 10, 100, 1000)


def _batch(runs: int, k: int, engine: str) -> Batch:
    cfg = TrainConfig(case=6, runs=runs, trials=10_000, share_every=k, engine=engine, seed=0)
    return Batch([cfg.resolved()])


def fused_rate(runs: int, k: int, ticks: int) -> float:
    """Ticks per second of the fused engine, one thread, after 2000 warm-up ticks."""
    engine = FusedEngine(_batch(runs, k, "fused"), threads=1)
    engine.ticks(2000)
    t0 = time.perf_counter()
    engine.ticks(ticks)
    return ticks / (time.perf_counter() - t0)


def torch_rate(runs: int, k: int, ticks: int) -> float:
    """Ticks per second of the torch engine after 2000 fused warm-up ticks (the same state)."""
    batch = _batch(runs, k, "torch")
    FusedEngine(batch, threads=1).ticks(2000)
    t0 = time.perf_counter()
    for _ in range(ticks):
        batch.step()
    return ticks / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=16)
    ap.add_argument("--ticks", type=int, default=20_000)
    ap.add_argument("--torch-ticks", type=int, default=1500)
    args = ap.parse_args()
    warm_up()
    print(f"load average {os.getloadavg()[0]:.1f}; case 6, {args.runs} runs, {args.runs * 8} rows")
    rates = {k: fused_rate(args.runs, k, args.ticks) for k in PERIODS}
    for k in PERIODS:
        print(
            f"fused K = {k:>4}: {rates[k]:9.0f} ticks/s  ({rates[k] / rates[1]:.2f}x K = 1's rate)"
        )
    t = torch_rate(args.runs, 10, args.torch_ticks)
    print(f"torch K =   10: {t:9.0f} ticks/s  (fused is {rates[10] / t:.0f}x faster)")


if __name__ == "__main__":
    main()
