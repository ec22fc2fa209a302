"""Ticks per second of 2 fused ranks against one fused process, and the collective's latency.

    python benchmarks/dist_bench.py [--runs 4] [--ticks 2560] [--repeat 2000]

Case 6 (8 agents in one group per run) with `--runs` runs on the fused engine, one numba
thread per process, sharing every K = 1, 10, 100 and 1000 ticks. One process runs the batch
(`FusedEngine.ticks`); 2 local gloo ranks (127.0.0.1) run the same batch as
`kshare run --nprocs 2` does (each its shard of rows, an exchange per period). Start-up is
left out: each process builds its batch and runs a warm-up of 256 ticks (the kernel compiles
or loads from numba's cache) before the timed window, which the ranks start and end at a
barrier. The trials are long enough that no agent finishes in the window.

The latency: the round trip of an all_gather of 8 bytes per rank (the smallest exchange)
and of one K = 1 exchange's size, between the same 2 gloo ranks, repeated.
"""

from __future__ import annotations

import argparse
import datetime
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import torch  # noqa: E402
import torch.distributed as dist  # noqa: E402
import torch.multiprocessing as mp  # noqa: E402

from kshare_torch.model.exchange import Collective, SharedMemory  # noqa: E402
from trainers.config import TrainConfig  # noqa: E402
from trainers.distributed import _own_rows, shard_rows  # noqa: E402
from trainers.engine import Batch  # noqa: E402
from trainers.fused import FusedEngine  # noqa: E402

PERIODS = (1, 10, 100, 1000)
WARM = 256


def _config(runs: int, K: int):
    # Trials long enough that nobody finishes in the window (a finished row ticks for free).
    return TrainConfig(case=6, runs=runs, trials=1000, step_cap=400, share_every=K).resolved()


def _window(K: int, ticks: int) -> int:
    """Ticks to time: whole periods, at least `ticks`."""
    return max(ticks, K) // K * K if K > 1 else ticks


def _one_process(runs: int, K: int, ticks: int) -> float:
    batch = Batch([_config(runs, K)])
    engine = FusedEngine(batch, threads=1)
    engine.ticks(WARM)
    n = _window(K, ticks * (1 if K == 1 else 10))
    t0 = time.perf_counter()
    engine.ticks(n)
    return n / (time.perf_counter() - t0)


def _round_trip_us(exchange, args: tuple, repeat: int) -> float:
    """us per call of `exchange(*args)` (a collective between the ranks), after 100 untimed
    calls and a barrier."""
    for _ in range(100):
        exchange(*args)
    dist.barrier()
    t0 = time.perf_counter()
    for _ in range(repeat):
        exchange(*args)
    return (time.perf_counter() - t0) / repeat * 1e6


def _rank(rank, world, port, runs, ticks, repeat, out):
    dist.init_process_group(
        "gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world,
        timeout=datetime.timedelta(seconds=300),
    )  # fmt: skip
    torch.set_num_threads(1)
    res = {}
    for size in (1, 8 * 6):  # float64 per rank: the smallest, a K = 1 exchange of 8 rows
        send = torch.zeros(size, dtype=torch.float64)
        recv = torch.zeros(world * size, dtype=torch.float64)
        res[("gloo", size * 8)] = _round_trip_us(dist.all_gather_single, (recv, send), repeat)
        shm = SharedMemory(world * 8, shard_rows(world * 8, world, rank), _file(port, size))
        send = torch.zeros(8, size // 8 or 1, dtype=torch.float64)
        recv = torch.zeros(world * 8, size // 8 or 1, dtype=torch.float64)
        res[("shared memory", 8 * (size // 8 or 1) * 8)] = _round_trip_us(
            shm.gather_into, (send, recv), repeat
        )
    for transport in ("shared memory", "gloo"):
        for K in PERIODS:
            batch = Batch([_config(runs, K)])
            home = shard_rows(batch.n_rows, world, rank)
            if transport == "gloo":
                ex = Collective(batch.n_rows, home)
            else:
                ex = SharedMemory(batch.n_rows, home, _file(port, K))
            _own_rows(batch, home, ex)
            engine = FusedEngine(batch, threads=1)
            engine.ticks(WARM)
            n = _window(K, ticks * (1 if K == 1 else 10))
            dist.barrier()
            sent0 = ex.bytes_sent
            t0, c0 = time.perf_counter(), time.process_time()
            engine.ticks(n)
            cpu = time.process_time() - c0
            dist.barrier()
            wall = time.perf_counter() - t0
            res[(transport, K)] = (n / wall, (ex.bytes_sent - sent0) / max(n // K, 1), cpu / wall)
    if rank == 0:
        out.put(res)
    dist.destroy_process_group()


def _file(port: int, tag: int) -> str:
    return f"/dev/shm/kshare-bench-{port}-{tag}"


def _port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--ticks", type=int, default=2560, help="timed ticks at K = 1 (10x at K > 1)")
    ap.add_argument("--repeat", type=int, default=2000, help="all_gathers of the latency")
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"uptime before: {os.popen('uptime').read().strip()}")
    one = {K: _one_process(args.runs, K, args.ticks) for K in PERIODS}
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    port = _port()
    procs = [ctx.Process(target=_rank, args=(r, 2, port, args.runs, args.ticks, args.repeat, q))
             for r in range(2)]  # fmt: skip
    for p in procs:
        p.start()
    res = q.get()
    for p in procs:
        p.join()
    print(f"uptime after: {os.popen('uptime').read().strip()}")
    for key in [k for k in res if not isinstance(k[1], int) or k[1] not in PERIODS]:
        print(f"all_gather round trip, 2 ranks, {key[0]}, {key[1]} bytes each: {res[key]:.0f} us")
    print(f"\ncase 6, {args.runs} runs ({args.runs * 8} rows), fused engine, one thread each")
    print("| K | exchange | 1 process ticks/s | 2 ranks ticks/s | 2 ranks / 1 process | us per "
          "tick (2 ranks) | rank 0 CPU / wall | bytes sent per rank per exchange |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for transport in ("shared memory", "gloo"):
        for K in PERIODS:
            two, sent, busy = res[(transport, K)]
            print(f"| {K} | {transport} | {one[K]:,.0f} | {two:,.0f} | {two / one[K]:.2f}x | "
                  f"{1e6 / two:.1f} | {busy:.2f} | {sent:,.0f} |")  # fmt: skip


if __name__ == "__main__":
    main()
