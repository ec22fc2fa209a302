"""The cost of sharing every K ticks in the fused and torch engines, as ratios
measured in one run.

    python benchmarks/delay_bench.py [--runs 16] [--ticks 200000] [--torch-ticks 1500]

Case 6 (8 agents in one group). For K = 1, 10, ..., 10^5 it times the fused engine on the
same ticks of the same batch (ticks per second, one thread; --ticks covers two periods of
K = 10^5, exchanges included) and prints each K's rate over K = 1's: the price of an agent's
own view (the base plus its pending rows) and of the exchange, and the bytes the pending
store holds (its entries, [K, N], and the views, which do not depend on K). Then it times
the torch engine at K = 10 and 10^5 over a few ticks and prints the fused engine's speed-up
on the same work.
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

PERIODS = (1, 10, 100, 1000, 10_000, 100_000)


def _batch(runs: int, k: int, engine: str) -> Batch:
    cfg = TrainConfig(case=6, runs=runs, trials=10_000, share_every=k, engine=engine, seed=0)
    return Batch([cfg.resolved()])


def store_bytes(batch: Batch) -> tuple[int, int]:
    """Bytes of the pending store: its entries and its views (0, 0 for K = 1)."""
    pend = batch.learner.pending
    if pend is None:
        return 0, 0
    size = lambda names: sum(getattr(pend, k).nbytes for k in names)  # noqa: E731
    views = ("own", "own_avg", "own_new")
    return size(pend.TABLES), size(views)


def fused_rate(runs: int, k: int, ticks: int) -> tuple[float, tuple[int, int]]:
    """Ticks per second of the fused engine, one thread, after 2000 warm-up ticks, and the
    pending store's bytes."""
    batch = _batch(runs, k, "fused")
    engine = FusedEngine(batch, threads=1)
    engine.ticks(2000)
    t0 = time.perf_counter()
    engine.ticks(ticks)
    return ticks / (time.perf_counter() - t0), store_bytes(batch)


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
    ap.add_argument("--ticks", type=int, default=200_000)
    ap.add_argument("--torch-ticks", type=int, default=1500)
    args = ap.parse_args()
    warm_up()
    print(f"load average {os.getloadavg()[0]:.1f}; case 6, {args.runs} runs, {args.runs * 8} rows")
    rates, store = {}, {}
    for k in PERIODS:
        rates[k], store[k] = fused_rate(args.runs, k, args.ticks)
        entries, views = (b / 2**20 for b in store[k])
        print(
            f"fused K = {k:>6}: {rates[k]:9.0f} ticks/s  ({rates[k] / rates[1]:.2f}x K = 1's "
            f"rate); pending entries {entries:7.1f} MiB, views {views:5.1f} MiB",
            flush=True,
        )
    for k in (10, 100_000):
        t = torch_rate(args.runs, k, args.torch_ticks)
        print(f"torch K = {k:>6}: {t:9.0f} ticks/s  (fused is {rates[k] / t:.0f}x faster)")


if __name__ == "__main__":
    main()
