"""What the studies of `kshare reproduce` share: the base config of a study, training the
missing folders of a study, and matching a finished folder to its config.

A study takes the job's config (`reproduce.ReproduceConfig`, or anything with its fields:
runs, trials, seed, device, step_cap, engine, force, progress) and its own size.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

from kshare_torch.runs import is_complete
from trainers.checkpoint import Checkpointing
from trainers.config import ResolvedConfig, TrainConfig, config_dict
from trainers.folders import make_folder
from trainers.run import Interrupted, train_many

CHECKPOINT_MINUTES = 3.0
"""How often a study's (and the cases') batch checkpoints, so an interrupted job continues."""


def interrupted(kept: str, command: str) -> Interrupted:
    """The error of a command stopped by Ctrl-C: what it keeps and how to continue."""
    return Interrupted(
        f"interrupted; finished {kept} and the last checkpoint are kept: "
        f"run the same kshare {command} command to continue"
    )


def study_base(job, runs: int, trials: int, **fields) -> TrainConfig:
    """The config every folder of a study starts from: `runs` runs of `trials` trials (at
    most the job's), the job's seed, device, step cap and engine, and `fields`."""
    return TrainConfig(
        runs=min(runs, job.runs),
        trials=min(trials, job.trials),
        seed=job.seed,
        device=job.device,
        step_cap=job.step_cap,
        engine=job.engine,
        **fields,
    )


def stored_fields(cfg: ResolvedConfig) -> dict:
    """The config.json fields a run folder of this config holds (JSON-normalised)."""
    out = config_dict(cfg)
    out["agents"] = [[*s, *g] for s, g in cfg.specs]
    out["groups"] = list(cfg.group_ids)
    return json.loads(json.dumps(out))


def matches(folder: Path, cfg: ResolvedConfig) -> bool:
    """Whether the run folder's config.json holds `cfg`'s settings (False when unreadable)."""
    try:
        stored = json.loads((folder / "config.json").read_text())
    except (OSError, ValueError):
        return False
    return all(stored.get(k) == v for k, v in stored_fields(cfg).items())


def train_missing(
    folders: Mapping[str, ResolvedConfig], root: Path, job, desc: str, workers: int
) -> list[str]:
    """Train the study's folders (name -> config, under `root`) that are not complete with
    the same settings (all of them with the job's --force) in one batched call, so they
    batch and share the cores; returns their names."""
    todo = [
        f
        for f, c in folders.items()
        if job.force or not (is_complete(root / f) and matches(root / f, c))
    ]
    if todo:
        make_folder(root)
        train_many(
            [folders[f] for f in todo],
            [root / f for f in todo],
            job.progress,
            desc=desc,
            checkpoints=Checkpointing(root, 0, CHECKPOINT_MINUTES),
            workers=workers,
        )
    return todo
