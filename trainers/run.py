"""train(cfg) -> run folder, and the batching of many configs into few tensor programs."""

from __future__ import annotations

import os
import time
from collections import defaultdict
from pathlib import Path

import torch
from tqdm import tqdm

import kshare_torch
from kshare_torch.runs import trials_frame, write_run
from trainers.config import ConfigError, TrainConfig, config_dict
from trainers.tabular import TabularBatch, batch_key


def check_out(out: Path, force: bool) -> None:
    """Refuse a non-empty or unwritable output folder, before any work is done."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder; choose another path")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise ConfigError(f"--out {out}: folder is not empty; choose a new folder or pass "
                          "--force to overwrite it")
    probe = out if out.exists() else next((p for p in out.parents if p.exists()), Path("."))
    if not _writable(probe):
        raise ConfigError(f"--out {out}: {probe} is not writable; choose another folder")


def _writable(folder: Path) -> bool:
    return os.access(folder, os.W_OK | os.X_OK)


def run_config_dict(cfg: TrainConfig, batch: TabularBatch) -> dict:
    """config.json: every config field plus what the analysis needs to read the run."""
    out = config_dict(cfg)
    out.update({
        "agents": [[*s, *g] for s, g in cfg.agent_specs()],
        "groups": cfg.group_index(),
        "width": batch.world.width,
        "height": batch.world.height,
        "versions": {"kshare_torch": kshare_torch.__version__, "torch": torch.__version__},
    })
    return out


class Progress:
    """A tqdm bar over trials, with real and imaginary steps per second."""

    def __init__(self, total: int, desc: str, enabled: bool = True):
        self.bar = tqdm(total=total, desc=desc, unit="trial", disable=not enabled,
                        dynamic_ncols=True, smoothing=0.1, mininterval=1.0)
        self.t0 = time.perf_counter()
        self.base = 0

    def start_batch(self) -> None:
        self.base = self.bar.n
        self.t0 = time.perf_counter()

    def __call__(self, done: int, real: int, imag: int) -> None:
        dt = max(time.perf_counter() - self.t0, 1e-9)
        self.bar.update(self.base + done - self.bar.n)
        self.bar.set_postfix_str(f"real {real / dt:,.0f}/s imag {imag / dt:,.0f}/s")

    def close(self) -> None:
        self.bar.close()


def train_many(cfgs: list[TrainConfig], outs: list[Path], progress: bool = True,
               desc: str = "training") -> dict[Path, float]:
    """Train resolved configs, batching those that can share one tensor program.

    Returns the wall seconds of the batch each folder was trained in.
    """
    if all(torch.device(c.device).type == "cpu" for c in cfgs):
        # A tick is ~100 small ops: intra-op threads add barrier waits, never speed
        # (measured 9x slower with 2 threads on a loaded 2-core machine). See BENCHMARKS.md.
        torch.set_num_threads(1)
    batches: dict[tuple, list[int]] = defaultdict(list)
    for i, cfg in enumerate(cfgs):
        batches[batch_key(cfg)].append(i)
    bar = Progress(sum(c.trials * c.runs * len(c.agent_specs()) for c in cfgs), desc, progress)
    seconds: dict[Path, float] = {}
    try:
        for members in batches.values():
            batch = TabularBatch([cfgs[i] for i in members])
            bar.start_batch()
            t0 = time.perf_counter()
            batch.run(bar)
            wall = time.perf_counter() - t0
            for i, m in zip(members, batch.members, strict=True):
                cols, final = batch.member_results(m)
                summary = {"wall_seconds": wall, "batch_rows": batch.n_rows,
                           "ticks": batch.tick,
                           "real_steps": int(cols["steps"].sum()),
                           "imaginary_steps": int(cols["imaginary_steps"].sum())}
                write_run(outs[i], run_config_dict(cfgs[i], batch), trials_frame(cols), final,
                          summary)
                seconds[outs[i]] = wall
    finally:
        bar.close()
    return seconds


def default_out(cfg: TrainConfig) -> Path:
    """runs/{label}__seed{seed}__{time}, CleanRL style."""
    return Path("runs") / f"{cfg.label()}__seed{cfg.seed}__{time.strftime('%Y%m%d-%H%M%S')}"


def train(cfg: TrainConfig, out: str | Path | None = None, progress: bool = True,
          force: bool = False) -> Path:
    """Train one config and write its run folder; returns the folder.

    Examples:
        >>> from trainers.config import TrainConfig
        >>> path = train(TrainConfig(case=6, runs=2, trials=5), "/tmp/k6", force=True,
        ...              progress=False)  # doctest: +SKIP
    """
    cfg = cfg.resolved()
    out = Path(out) if out is not None else default_out(cfg)
    check_out(out, force)
    train_many([cfg], [out], progress, desc=cfg.label())
    return out
