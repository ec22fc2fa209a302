"""Agents in separate processes, sharing their models through torch.distributed.

Each rank runs a shard of the batch's rows (`shard_rows`: round robin over (run, agent) rows,
so the members of one group sit on different ranks), on the fused engine where one process
would run it (`rank_config`), else on the torch engine (`--engine torch`, the dense model,
CUDA). Every rank applies every row, in (tick, agent) order, to its replica of the group
models: the replicas agree bit for bit, and the run folder equals the one-process run's
byte for byte (`trials.csv`, `final.pt`; tests/test_distributed.py).
- Torch ranks exchange the tick's real transitions once per tick
  (`kshare_torch.model.exchange.Collective.observed`: one all_gather), or with
  `--share-every K` (kshare_torch/model/delay.py) the pending rows at each period's end.
- Fused ranks run the kernel one sharing period per call (K = 1 included) with the delayed
  tables, and exchange every rank's pending entries at the period's end
  (kshare_torch/model/ranks.py): the ranks of one machine through shared memory
  (`SharedMemory`), the others through the process group.
N processes compute what one process computes with the same K.

Two ways to start it:
- `kshare run ... --nprocs N`: N local processes, gloo on 127.0.0.1 (`launch`);
- `torchrun --nproc-per-node N [--nnodes M --rdzv-backend c10d --rdzv-endpoint HOST:PORT]
  -m trainers.cli rank --case 6 ... --out DIR` (`kshare rank`, `torchrun_rank`: the ranks
  read torchrun's environment).

Faults: collectives time out (120 s; under torchrun the environment variable
KSHARE_DIST_TIMEOUT sets it); a rank that fails exits
with a one-line message, and `launch` names the rank that died first and stops the others.
Checkpoints are per rank (`checkpoint-rank{r}-of{N}.pt`, written atomically at the same
sync on every rank); `kshare run --resume DIR` relaunches the same N and continues byte for
byte (the folder's distributed.json records N).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import socket
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch.distributed as dist

from kshare_torch.learners import registry
from kshare_torch.model.exchange import Collective, SharedMemory
from kshare_torch.runs import trials_frame, write_run
from trainers import checkpoint
from trainers.config import ConfigError, ResolvedConfig, TrainConfig, run_config_dict
from trainers.engine import Batch
from trainers.folders import check_out, check_world, make_folder
from trainers.processes import worker_context
from trainers.progress import Progress

INFO = "distributed.json"
"""The run folder's record of the process count, for --resume."""


def shard_rows(n_rows: int, world: int, rank: int) -> torch.Tensor:
    """[n] the batch rows of `rank`: round robin, so a group's agents are spread over ranks."""
    return torch.arange(rank, n_rows, world)


def check_distributable(cfg: ResolvedConfig, nprocs: int) -> None:
    """ConfigError unless `cfg` can run in `nprocs` processes (one process runs any)."""
    if nprocs < 1:
        raise ConfigError(f"--nprocs {nprocs}: must be at least 1")
    if nprocs == 1:
        return
    if not registry.info(cfg).distributable:
        runs = [k for k, v in registry.REGISTRY.items() if v.distributable]
        raise ConfigError(
            f"--nprocs {nprocs} --learner {cfg.learner}: processes share through the group "
            f"model; run {' or '.join(runs)} (with the sampled backup) or --nprocs 1"
        )
    if cfg.n_agents * cfg.runs < nprocs:
        raise ConfigError(
            f"--nprocs {nprocs}: more processes than agent rows ({cfg.runs * cfg.n_agents})"
        )


def checkpoint_path(out: Path, rank: int, world: int) -> Path:
    return Path(out) / f"checkpoint-rank{rank}-of{world}.pt"


def recorded_processes(out: Path) -> int:
    """The process count of an interrupted run in `out`: its INFO's, 1 when it has none."""
    info = Path(out) / INFO
    return int(json.loads(info.read_text())["nprocs"]) if info.is_file() else 1


def rank_engine_reason(cfg: ResolvedConfig) -> str | None:
    """Why the ranks of `cfg` cannot run the fused engine (None: they can): where one
    process could not (`registry.fused_reason`), and the dense model, whose rows the fused
    ranks cannot hold back for the exchange (the delayed tables are the slot model's)."""
    why = registry.fused_reason(cfg)
    if why is None and cfg.model == "dense" and registry.info(cfg).imagines:
        why = "the fused engine's ranks share the slot model"
    if why is None and cfg.share != "model":
        why = "the fused engine's ranks exchange the group model only"
    return why


def rank_config(cfg: ResolvedConfig) -> ResolvedConfig:
    """The config the ranks run: the fused engine where the config chose it and the ranks
    can run it (`rank_engine_reason`), else the torch engine."""
    fused = cfg.engine == "fused" and rank_engine_reason(cfg) is None
    return dataclasses.replace(cfg, engine="fused" if fused else "torch")


def backend(cfg: ResolvedConfig) -> str:
    """The process group's backend: nccl for CUDA rows where a GPU is present, else gloo."""
    return "nccl" if str(cfg.device).startswith("cuda") and torch.cuda.is_available() else "gloo"


def _own_rows(batch: Batch, home: torch.Tensor, exchange) -> None:
    """The fused engine's form of `Batch.restrict`: the kernel indexes its state by batch
    row, so the state stays whole and the other ranks' rows are made inactive here (they
    never act; their tables are made whole at the end, `_gather_home_rows`)."""
    batch.exchange = batch.learner.exchange = exchange
    mine = torch.zeros(batch.n_rows, dtype=torch.bool)
    mine[home] = True
    batch.state["active"] &= mine.to(batch.device)


# --- one rank -------------------------------------------------------------------------------


def run_rank(
    cfg: ResolvedConfig,
    out: Path,
    progress: bool = False,
    every_trials: int = 0,
    minutes: float = 5.0,
    rows_file: str | None = None,
    timeout: float = 120.0,
) -> None:
    """Train this rank's shard of `cfg` in an initialised process group; rank 0 writes the
    run folder. Resumes from this rank's checkpoint when all ranks have one. rows_file: the
    fused ranks of one machine exchange their rows through this file in shared memory
    (`SharedMemory`; None: through the process group)."""
    rank, world = dist.get_rank(), dist.get_world_size()
    torch.set_num_threads(1)
    batch = Batch([cfg])
    home = shard_rows(batch.n_rows, world, rank)
    fused = cfg.engine == "fused"
    if fused and rows_file is not None:
        exchange = SharedMemory(batch.n_rows, home, rows_file, timeout)
    else:
        exchange = Collective(batch.n_rows, home, batch.device)
    if fused:
        _own_rows(batch, home, exchange)
    else:
        batch.restrict(home, exchange)
    path = checkpoint_path(out, rank, world)
    elapsed = _resume(batch, path, out)
    if fused:  # a checkpoint holds every row's state (a torch rank's: the others active)
        _own_rows(batch, home, exchange)
    bar = Progress(cfg.runs * cfg.n_agents * cfg.trials, f"{cfg.label()} x{world}", progress)
    t0 = time.perf_counter()

    def extra():
        return {"outs": [str(out)], "world": world, "elapsed": elapsed + time.perf_counter() - t0}

    saver = checkpoint.Checkpointer(batch, path, bar, every_trials, minutes, extra)
    try:
        if fused:
            from trainers.fused import FusedEngine  # numba loads only when the engine is used

            engine = FusedEngine(batch, threads=1)  # one core per rank
            with bar.compiling(engine.kernel_name()):
                engine.compile()
            engine.run(saver)
        else:
            batch.run(saver)
    finally:
        bar.close()
    wall = elapsed + time.perf_counter() - t0
    _gather_home_rows(batch, world)
    batch.learner.gather_replicas(torch.arange(batch.n_rows) % world)  # shard_rows' owners
    if rank == 0:
        cols, final = batch.member_results(batch.members[0])
        summary = {**batch.summary(batch.members[0], cols, wall), "processes": world}
        write_run(out, run_config_dict(cfg, batch.world), trials_frame(cols), final, summary)
    dist.barrier()
    path.unlink(missing_ok=True)


def _resume(batch: Batch, path: Path, out: Path) -> float:
    """Load this rank's checkpoint if every rank has one of the same tick; the elapsed
    seconds it records (0 when starting afresh)."""
    dev = batch.exchange.device
    have = torch.tensor([int(path.is_file())], device=dev)
    dist.all_reduce(have, op=dist.ReduceOp.MIN)
    if not int(have):
        return 0.0
    state = checkpoint.load(path)
    try:
        batch.load_state_dict(state)
    except ConfigError as err:
        raise ConfigError(f"{path}: the checkpoint {err}; delete it to start again") from None
    ticks = torch.tensor([batch.tick, -batch.tick], device=dev)
    dist.all_reduce(ticks, op=dist.ReduceOp.MAX)
    if int(ticks[0]) != -int(ticks[1]):
        raise ConfigError(
            f"{out}: the ranks' checkpoints are of different ticks; delete the "
            "checkpoint-rank*.pt files to start the run again"
        )
    if dist.get_rank() == 0:
        print(f"resumed {out} at tick {batch.tick} on {dist.get_world_size()} processes")
    return float(state.get("extra", {}).get("elapsed", 0.0))


def _gather_home_rows(batch: Batch, world: int) -> None:
    """Make every rank's tables whole: each row's entries from the rank that ran it."""
    owner = torch.arange(batch.n_rows) % world  # shard_rows' round robin
    for table in batch.row_tables().values():
        parts = [torch.empty_like(table) for _ in range(world)]
        dist.all_gather(parts, table.contiguous())
        for r, part in enumerate(parts):
            rows = (owner == r).nonzero()[:, 0]
            table.index_copy_(0, rows, part.index_select(0, rows))


# --- starting the ranks ---------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank_main(
    cfg, out, rank, world, init_method, progress, every_trials, minutes, timeout, rows_file
):
    """A process started by `launch`: one rank."""
    try:
        if backend(cfg) == "nccl":
            torch.cuda.set_device(rank % torch.cuda.device_count())
        dist.init_process_group(
            backend(cfg),
            init_method=init_method,
            rank=rank,
            world_size=world,
            timeout=datetime.timedelta(seconds=timeout),
        )
        run_rank(cfg, out, progress and rank == 0, every_trials, minutes, rows_file, timeout)
        dist.destroy_process_group()
    except ConfigError as err:
        print(f"error: rank {rank}: {err}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        sys.exit(130)
    except Exception as err:  # gloo raises several kinds when a peer is gone
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        print(f"error: rank {rank}: the exchange with the other ranks failed ({first})",
              file=sys.stderr)  # fmt: skip
        sys.exit(3)


class RankFailed(RuntimeError):
    """A rank of a distributed run died; the message names it and says how to resume."""


def launch(
    cfg: ResolvedConfig,
    out: Path,
    nprocs: int,
    progress: bool = True,
    every_trials: int = 0,
    minutes: float = 5.0,
    timeout: float = 120.0,
) -> Path:
    """Run `cfg` in `nprocs` local processes (gloo over 127.0.0.1); returns the run folder.

    The folder (with config.json) must exist. If a rank dies, the others are stopped and
    RankFailed names the first one that died.
    """
    check_distributable(cfg, nprocs)
    cfg = rank_config(cfg)
    out = Path(out)
    port = _free_port()
    init_method = f"tcp://127.0.0.1:{port}"
    # The fused ranks of this machine exchange their rows in shared memory (a gloo round
    # trip between local processes is over a millisecond here; docs/distributed.md).
    rows_file = None
    if cfg.engine == "fused" and backend(cfg) == "gloo" and SharedMemory.usable():
        shm = Path("/dev/shm")
        rows_file = str((shm if shm.is_dir() else Path(tempfile.gettempdir())) / f"kshare-{port}")
    ctx = worker_context()
    args = (init_method, progress, every_trials, minutes, timeout, rows_file)
    procs = [
        ctx.Process(target=_rank_main, args=(cfg, out, r, nprocs, *args)) for r in range(nprocs)
    ]
    for p in procs:
        p.start()
    # The ranks' process ids, for a user (or a test) who needs to find one.
    (out / INFO).write_text(json.dumps({"nprocs": nprocs, "pids": [p.pid for p in procs]}) + "\n")
    try:
        while any(p.exitcode is None for p in procs):
            dead = [r for r, p in enumerate(procs) if p.exitcode not in (None, 0)]
            if dead:
                time.sleep(0.5)  # let the others report what they saw
                break
            time.sleep(0.1)
        dead = [r for r, p in enumerate(procs) if p.exitcode not in (None, 0)]
        if dead:
            first = min(dead, key=lambda r: _death_order(procs[r]))
            code = procs[first].exitcode
            how = f"killed by signal {-code}" if code < 0 else f"exit code {code}"
            raise RankFailed(
                f"rank {first} of {nprocs} died ({how}); the other ranks were stopped. "
                f"Continue from the last checkpoint: kshare run --resume {out}"
            )
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
            p.join()
        if rows_file is not None:  # rank 0 removes it once mapped; not if a rank died first
            Path(rows_file).unlink(missing_ok=True)
    (out / INFO).unlink(missing_ok=True)
    return out


def _death_order(p) -> int:
    # A rank killed by a signal died first; the others then failed in their exchange.
    return 0 if p.exitcode < 0 else 1


def torchrun_rank(
    cfg: TrainConfig,
    out: Path,
    force: bool = False,
    progress: bool = True,
    every_trials: int = 0,
    minutes: float = 5.0,
) -> None:
    """One rank of a run started by torchrun (`kshare rank`): the process group comes from
    torchrun's environment; rank 0 checks and makes the run folder `out` unless the ranks
    resume from their checkpoints there, then every rank trains its shard. A ConfigError
    ends the rank with "error: rank r: ..." and exit status 2."""
    cfg = cfg.resolved()
    timeout = float(os.environ.get("KSHARE_DIST_TIMEOUT", "120"))
    if backend(cfg) == "nccl":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    dist.init_process_group(backend(cfg), timeout=datetime.timedelta(seconds=timeout))
    rank, world = dist.get_rank(), dist.get_world_size()
    try:
        check_distributable(cfg, world)
        cfg = rank_config(cfg)
        out = Path(out)
        if rank == 0 and not any(out.glob("checkpoint-rank*")):
            check_out(out, force)
            check_world(cfg)
            make_folder(out)
        dist.barrier()
        run_rank(cfg, out, progress and rank == 0, every_trials, minutes)
    except ConfigError as err:
        print(f"error: rank {rank}: {err}", file=sys.stderr)
        sys.exit(2)
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    if rank == 0:
        print(f"run folder: {out}")
