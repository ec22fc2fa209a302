"""The cost of sharing the model across processes, as ratios measured in one run.

    python benchmarks/dist_bench.py [--rows 64] [--repeat 300]

For 2 and 4 local gloo ranks (127.0.0.1) it times one exchange of `kshare_torch.model.exchange`
(`Collective.observed`: the all_gather of one tick's rows, K = 1; and of K ticks' pending
rows at once, K = 10 and 100) against the single-process model update it feeds
(`SlotModel.observe_pairs` on the same rows, the scatter-add), and prints the bytes each
rank sends per exchange. Then it times ticks per second of the torch engine on one config
in 1 process and in 2 ranks (`kshare run --nprocs 2`'s code path).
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

from kshare_torch.model.counts import SlotModel  # noqa: E402
from kshare_torch.model.exchange import Collective  # noqa: E402
from trainers.config import TrainConfig  # noqa: E402
from trainers.distributed import shard_rows  # noqa: E402
from trainers.engine import Batch  # noqa: E402

COLUMNS = 6  # pair, agent pair, s', valid, one common and one task reward


def _scatter_add_us(n_rows: int, repeat: int) -> float:
    """us per SlotModel.observe_pairs of n_rows rows in one process (the baseline)."""
    S = 625
    group = torch.zeros(n_rows, dtype=torch.long)
    model = SlotModel(group, S, S * 4, 0.9)
    g = torch.Generator().manual_seed(0)
    s = torch.randint(0, S, (n_rows,), generator=g)
    a = torch.randint(0, 4, (n_rows,), generator=g)
    pair, agent_pair = model.pair_index(s, a), model.agent_pair_index(s, a)
    s_next = (s + 1) % S
    r = torch.zeros(n_rows, 1)
    valid = torch.ones(n_rows, dtype=torch.bool)
    model.observe_pairs(pair, agent_pair, s_next, r, r, valid)
    t0 = time.perf_counter()
    for _ in range(repeat):
        model.observe_pairs(pair, agent_pair, s_next, r, r, valid)
    return (time.perf_counter() - t0) / repeat * 1e6


def _rank(rank, world, port, n_rows, repeat, out):
    dist.init_process_group(
        "gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world,
        timeout=datetime.timedelta(seconds=120),
    )  # fmt: skip
    torch.set_num_threads(1)
    home = shard_rows(n_rows, world, rank)
    ex = Collective(n_rows, home)
    res = {}
    for K in (1, 10, 100):
        values = torch.zeros(len(home), K * COLUMNS, dtype=torch.float64)
        ex.observed(home, values)  # warm up
        dist.barrier()
        sent0 = ex.bytes_sent
        reps = max(repeat // K, 20)
        t0 = time.perf_counter()
        for _ in range(reps):
            ex.observed(home, values)
        res[K] = ((time.perf_counter() - t0) / reps * 1e6, (ex.bytes_sent - sent0) // reps)
    if rank == 0:
        out.put(res)
    dist.destroy_process_group()


def _ticks_rank(rank, world, port, ticks, out):
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank,
                            world_size=world)  # fmt: skip
    torch.set_num_threads(1)
    batch = Batch([_config()])
    home = shard_rows(batch.n_rows, world, rank)
    batch.restrict(home, Collective(batch.n_rows, home))
    for _ in range(50):
        batch.step()
    dist.barrier()
    t0 = time.perf_counter()
    for _ in range(ticks):
        batch.step()
    dist.barrier()
    if rank == 0:
        out.put(ticks / (time.perf_counter() - t0))
    dist.destroy_process_group()


def _config():
    return TrainConfig(case=6, runs=4, trials=500, engine="torch").resolved()


def _port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=64, help="agent rows of the batch (N)")
    ap.add_argument("--repeat", type=int, default=300)
    ap.add_argument("--ticks", type=int, default=1000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    ctx = mp.get_context("spawn")
    print(f"uptime: {os.popen('uptime').read().strip()}")
    print(f"N = {args.rows} rows; the single-process model update of those rows: "
          f"{_scatter_add_us(args.rows, args.repeat):.0f} us")  # fmt: skip
    print("| ranks | K | exchange (us) | exchange / model update | bytes sent per rank |")
    print("|---|---|---|---|---|")
    base = _scatter_add_us(args.rows, args.repeat)
    for world in (2, 4):
        q = ctx.Queue()
        port = _port()
        procs = [ctx.Process(target=_rank, args=(r, world, port, args.rows, args.repeat, q))
                 for r in range(world)]  # fmt: skip
        for p in procs:
            p.start()
        res = q.get()
        for p in procs:
            p.join()
        for K, (us, sent) in res.items():
            # K = 1: per tick; K > 1: one exchange per K ticks, against K model updates.
            print(f"| {world} | {K} | {us:.0f} | {us / (base * K):.2f}x | {sent:,} |")
    batch = Batch([_config()])
    for _ in range(50):
        batch.step()
    t0 = time.perf_counter()
    for _ in range(args.ticks):
        batch.step()
    one = args.ticks / (time.perf_counter() - t0)
    q = ctx.Queue()
    port = _port()
    procs = [ctx.Process(target=_ticks_rank, args=(r, 2, port, args.ticks, q)) for r in range(2)]
    for p in procs:
        p.start()
    two = q.get()
    for p in procs:
        p.join()
    print(f"\ncase 6, 4 runs (32 rows), torch engine: 1 process {one:.0f} ticks/s, "
          f"2 ranks {two:.0f} ticks/s ({two / one:.2f}x)")  # fmt: skip


if __name__ == "__main__":
    main()
