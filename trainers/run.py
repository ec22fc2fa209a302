"""train(cfg) -> run folder, and the batching of many configs into few tensor programs.

`train_many` trains any number of resolved configs in this process (or in lanes of
processes for the torch engine); `train` and `resume` train one run folder, in this process
or, with nprocs > 1, in local ranks that share their models (trainers/distributed.py):
`_train_folder` is where that choice is made.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections import defaultdict
from pathlib import Path

import torch

from kshare_torch.learners import registry
from kshare_torch.runs import FILES, is_complete, trials_frame, write_run
from trainers import checkpoint, distributed
from trainers.checkpoint import Checkpointing
from trainers.config import (
    ConfigError,
    ResolvedConfig,
    TrainConfig,
    config_dict,
    config_from_dict,
    run_config_dict,
)
from trainers.engine import Batch, batch_key
from trainers.folders import check_out, check_world, make_folder
from trainers.processes import worker_context
from trainers.progress import Progress


def checkpoint_name(lane: str = "", batch: int = 0) -> str:
    """The checkpoint file of one batch of `train_many` (lane: "" in this process, "2-" in
    lane 2); a one-config run writes checkpoint-0.pt."""
    return f"checkpoint-{lane}{batch}.pt"


def train_many(
    cfgs: list[ResolvedConfig],
    outs: list[Path],
    progress: bool = True,
    desc: str = "training",
    checkpoints: Checkpointing | None = None,
    workers: int = 1,
) -> dict[Path, float]:
    """Train resolved configs, batching those that can share one tensor program.

    workers > 1 splits the configs into that many lanes of about equal estimated cost and
    trains each lane in its own process (one core each); results do not depend on the split,
    since every row's random streams depend on its seed, run and agent only. Each batch
    resumes from its checkpoint in `checkpoints.folder` when one for the same output folders
    is there. Returns the wall seconds of the batch each folder was trained in.
    """
    checkpoints = checkpoints or Checkpointing()
    total = sum(progress_units(c) for c in cfgs)
    fused = all(c.engine == "fused" for c in cfgs)
    # The time left is estimated from the work done, each trial (or real step) weighed by
    # its learner's cost (lanes of the torch engine report trials alone).
    work = sum(estimated_cost(c) for c in cfgs) if fused else None
    budgets = {c.real_steps is not None for c in cfgs}
    unit = (
        {True: "real step", False: "trial"}[budgets.pop()]
        if len(budgets) == 1
        else ("trial or real step")
    )
    bar = Progress(total, desc, progress, work=work, unit=unit)
    try:
        if fused:
            # The fused engine spreads the runs of one batch over `workers` threads, which
            # balances better than lanes (each lane waits for its own slowest agent).
            return _train_lane(cfgs, outs, bar, checkpoints, "", threads=workers)
        if workers <= 1 or len(cfgs) == 1:
            return _train_lane(cfgs, outs, bar, checkpoints, "")
        return _train_lanes(cfgs, outs, bar, checkpoints, workers)
    finally:
        bar.close()


def _train_lane(
    cfgs: list[ResolvedConfig],
    outs: list[Path],
    bar,
    checkpoints: Checkpointing,
    tag: str,
    threads: int = 1,
) -> dict[Path, float]:
    """Train configs one batch after another in this process (`threads`: the fused
    engine's)."""
    if all(torch.device(c.device).type == "cpu" for c in cfgs):
        # A tick is ~100 small ops: intra-op threads add barrier waits, never speed
        # (measured 9x slower with 2 threads on a loaded 2-core machine). See BENCHMARKS.md.
        torch.set_num_threads(1)
    batches: dict[tuple, list[int]] = defaultdict(list)
    for i, cfg in enumerate(cfgs):
        batches[batch_key(cfg)].append(i)
    seconds: dict[Path, float] = {}
    for n, members in enumerate(batches.values()):
        batch = Batch([cfgs[i] for i in members])
        names = [str(outs[i]) for i in members]
        path = None
        elapsed = 0.0
        if checkpoints.folder is not None:
            path = Path(checkpoints.folder) / checkpoint_name(tag, n)
            if path.is_file():
                state = checkpoint.load(path)
                if state.get("extra", {}).get("outs") == names:
                    try:
                        batch.load_state_dict(state)
                    except ConfigError as err:
                        raise ConfigError(
                            f"{path}: the checkpoint {err}; delete it to start the run again"
                        ) from None
                    elapsed = state["extra"].get("elapsed", 0.0)
                    bar.write(f"resumed {', '.join(names)} at tick {batch.tick}")
        engine = None
        if batch.cfg.engine == "fused":
            from trainers.fused import FusedEngine  # numba loads only when the engine is used

            engine = FusedEngine(batch, threads=max(threads, 1))
            with bar.compiling(engine.kernel_name()):
                engine.compile()
        members_cfgs = [cfgs[i] for i in members]
        units = sum(progress_units(c) for c in members_cfgs)
        bar.start_batch(
            sum(estimated_cost(c) for c in members_cfgs) / max(units, 1),
            counts_real=batch.cfg.real_steps is not None,
        )
        t0 = time.perf_counter()

        def extra(names=names, elapsed=elapsed, t0=t0):
            return {"outs": names, "elapsed": elapsed + time.perf_counter() - t0}

        saver = checkpoint.Checkpointer(
            batch, path, bar, checkpoints.every_trials, checkpoints.minutes, extra
        )
        if engine is not None:
            engine.run(saver)
        else:
            batch.run(saver)
        wall = elapsed + time.perf_counter() - t0
        for i, m in zip(members, batch.members, strict=True):
            cols, final = batch.member_results(m)
            summary = batch.summary(m, cols, wall)
            write_run(
                outs[i], run_config_dict(cfgs[i], batch.world), trials_frame(cols), final, summary
            )
            seconds[outs[i]] = wall
        if path is not None:
            path.unlink(missing_ok=True)
    return seconds


STEPS_PER_TRIAL = 100
"""A planning guess of a trial's real steps, to weigh a real-step budget against trials."""


def progress_units(cfg: ResolvedConfig) -> int:
    """What the progress bar counts of a config: its agents' trials, or their real steps
    under a real-step budget (where `trials` is only a bound)."""
    per_row = cfg.trials if cfg.real_steps is None else cfg.real_steps
    return cfg.runs * cfg.n_agents * per_row


def estimated_cost(cfg: ResolvedConfig) -> float:
    """Relative cost of a config: rows x trials x ticks per real step (a planning guess;
    a real-step budget counts as budget / STEPS_PER_TRIAL trials)."""
    per_step = registry.info(cfg).cost_per_step(cfg)
    trials = cfg.trials if cfg.real_steps is None else cfg.real_steps / STEPS_PER_TRIAL
    return cfg.runs * cfg.n_agents * trials * per_step


def split_lanes(cfgs: list[ResolvedConfig], lanes: int) -> list[list[int]]:
    """Config indices per lane, greedily balancing `estimated_cost` (largest first)."""
    load = [0.0] * lanes
    out: list[list[int]] = [[] for _ in range(lanes)]
    for i in sorted(range(len(cfgs)), key=lambda i: -estimated_cost(cfgs[i])):
        lane = load.index(min(load))
        out[lane].append(i)
        load[lane] += estimated_cost(cfgs[i])
    return [sorted(lane) for lane in out if lane]


class _QueueProgress:
    """Progress calls of a worker, sent to the parent as its lane's running totals."""

    def __init__(self, queue, lane: int):
        self.queue, self.lane, self.base, self.done = queue, lane, 0, 0
        self.counts_real = False

    def start_batch(self, weight: float = 1.0, counts_real: bool = False) -> None:
        self.base, self.counts_real = self.done, counts_real

    def compiling(self, what: str):
        return contextlib.nullcontext()

    def __call__(self, done: int, real: int, imag: int) -> None:
        self.done = self.base + (real if self.counts_real else done)
        self.queue.put(("progress", self.lane, self.done, real, imag))

    def write(self, text: str) -> None:
        self.queue.put(("write", self.lane, text))


def _lane_worker(cfgs, outs, checkpoints, lane, queue) -> None:
    try:
        seconds = _train_lane(cfgs, outs, _QueueProgress(queue, lane), checkpoints, f"{lane}-")
        queue.put(("done", lane, {str(k): v for k, v in seconds.items()}))
    except BaseException as err:  # report everything, Ctrl-C included, to the parent
        queue.put(("error", lane, f"{type(err).__name__}: {err}"))


def _train_lanes(
    cfgs, outs, bar: Progress, checkpoints: Checkpointing, workers: int
) -> dict[Path, float]:
    lanes = split_lanes(cfgs, workers)
    ctx = worker_context()
    queue = ctx.Queue()
    procs = [
        ctx.Process(
            target=_lane_worker,
            daemon=True,
            args=([cfgs[i] for i in lane], [outs[i] for i in lane], checkpoints, n, queue),
        )
        for n, lane in enumerate(lanes)
    ]
    for p in procs:
        p.start()
    done = [0] * len(lanes)
    rates = [(0, 0)] * len(lanes)
    seconds: dict[Path, float] = {}
    finished = 0
    try:
        while finished < len(lanes):
            kind, lane, *rest = queue.get()
            if kind == "progress":
                done[lane], rates[lane] = rest[0], (rest[1], rest[2])
                bar(sum(done), sum(r for r, _ in rates), sum(i for _, i in rates))
            elif kind == "write":
                bar.write(rest[0])
            elif kind == "done":
                seconds.update({Path(k): v for k, v in rest[0].items()})
                finished += 1
            else:
                raise RuntimeError(f"training lane {lane} failed: {rest[0]}")
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
            p.join()
    return seconds


def default_out(cfg: ResolvedConfig) -> Path:
    """runs/{label}__seed{seed}__{time}, CleanRL style."""
    return Path("runs") / f"{cfg.label()}__seed{cfg.seed}__{time.strftime('%Y%m%d-%H%M%S')}"


def train(
    cfg: TrainConfig,
    out: str | Path | None = None,
    progress: bool = True,
    force: bool = False,
    every_trials: int = 0,
    minutes: float = 5.0,
    nprocs: int = 1,
) -> Path:
    """Train one config and write its run folder; returns the folder.

    nprocs > 1: the agents run in that many local processes that share their models through
    torch.distributed (trainers/distributed.py); the folder is the same byte for byte.

    The folder gets config.json at once and `checkpoint.pt` while training, so an
    interrupted run continues with `resume(folder)`.

    Examples:
        >>> from trainers.config import TrainConfig
        >>> path = train(TrainConfig(case=6, runs=2, trials=5), "/tmp/k6", force=True,
        ...              progress=False)  # doctest: +SKIP
    """
    cfg = cfg.resolved()
    out = Path(out) if out is not None else default_out(cfg)
    distributed.check_distributable(cfg, nprocs)
    check_out(out, force)
    check_world(cfg)  # before anything is written: no half-made folder for a bad map
    if force and out.is_dir():
        for name in (*FILES, checkpoint_name()):
            (out / name).unlink(missing_ok=True)
    make_folder(out)
    (out / "config.json").write_text(json.dumps(config_dict(cfg), indent=2, sort_keys=True))
    return _train_folder(cfg, out, progress, every_trials, minutes, nprocs)


def resume(
    out: str | Path, progress: bool = True, every_trials: int = 0, minutes: float = 5.0
) -> Path:
    """Continue an interrupted `train` in its folder; the result equals an uninterrupted run."""
    out = Path(out)
    if is_complete(out):
        raise ConfigError(f"--resume {out}: that run is already complete")
    try:
        cfg = config_from_dict(json.loads((out / "config.json").read_text())).resolved()
    except (OSError, ValueError, TypeError) as err:
        raise ConfigError(
            f"--resume {out}: no readable config.json there ({err}); give the "
            "folder of an interrupted kshare run"
        ) from None
    nprocs = distributed.recorded_processes(out)  # a distributed run: the same count again
    if not _first_checkpoint(out, nprocs).is_file():
        print(f"{out}: no checkpoint yet; starting the run from the beginning")
    return _train_folder(cfg, out, progress, every_trials, minutes, nprocs)


def _first_checkpoint(out: Path, nprocs: int) -> Path:
    """The checkpoint a run folder trained in `nprocs` processes resumes from (rank 0's)."""
    if nprocs == 1:
        return out / checkpoint_name()
    return distributed.checkpoint_path(out, 0, nprocs)


def _train_folder(
    cfg: ResolvedConfig,
    out: Path,
    progress: bool,
    every_trials: int,
    minutes: float,
    nprocs: int = 1,
) -> Path:
    """Train `cfg` into its folder `out` (config.json written): in this process through
    `train_many`, or in `nprocs` local ranks through `distributed.launch`."""
    if nprocs != 1:
        return distributed.launch(cfg, out, nprocs, progress, every_trials, minutes)
    try:
        # One config: the fused engine spreads its groups over every core (no result
        # depends on it); the torch engine runs one batch in this process either way.
        train_many(
            [cfg],
            [out],
            progress,
            desc=cfg.label(),
            checkpoints=Checkpointing(out, every_trials, minutes),
            workers=min(os.cpu_count() or 1, 4),
        )
    except KeyboardInterrupt:
        kept = _first_checkpoint(out, 1).is_file()
        state = "the last checkpoint is kept" if kept else "no checkpoint was written yet"
        raise Interrupted(
            f"interrupted; {state}: continue with kshare run --resume {out}"
        ) from None
    return out


class Interrupted(RuntimeError):
    """Ctrl-C during training; the message says how to resume."""


def train_dqn(
    cfg: ResolvedConfig,
    out: str | Path,
    progress: bool = False,
    checkpoints: Checkpointing | None = None,
) -> Path:
    """Train one DQN config and write its run folder (docs/run_folder.md); returns the folder.

    The one driver (`trainers.run.train_many`) with the DQN learner: a checkpoint in
    `checkpoints.folder` is written while training and resumed when it is there.

    Examples:
        >>> train_dqn(dqn_config(map="maze9", agents="0,0:8,8", runs=1, trials=2),
        ...           "/tmp/dqn")  # doctest: +SKIP
    """
    out = Path(out)
    make_folder(out)
    train_many([cfg], [out], progress, desc=cfg.label(), checkpoints=checkpoints)
    return out
