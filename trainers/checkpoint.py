"""Checkpoints of a whole batch: every tensor of the trainer and its models, plus the tick.

The random streams are counter based, so the tick is their whole state: a batch restored
from a checkpoint continues exactly as if it had never stopped (a test kills a run with
SIGKILL, resumes it and compares the files byte for byte).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from trainers.config import ConfigError
from trainers.tabular import TabularBatch


@dataclass(frozen=True)
class Checkpointing:
    """Where and how often a batch checkpoints; a matching checkpoint there is resumed."""

    folder: Path | None = None
    """Folder of the checkpoint files (none: no checkpoints)."""
    every_trials: int = 0
    """Checkpoint every this many real trials per agent (0: off)."""
    minutes: float = 5.0
    """Checkpoint at least this often (0: off)."""


OWNERS = ("batch", "model", "dyna_model", "streams")
FORMAT = 1


def _owners(batch: TabularBatch) -> dict[str, object]:
    found = {
        "batch": batch,
        "model": batch.model,
        "dyna_model": batch.dyna_model,
        "streams": batch.streams,
    }
    return {k: v for k, v in found.items() if v is not None}


def batch_state(batch: TabularBatch) -> dict:
    """Every tensor attribute of the batch and its models, and the tick.

    A compacted batch is expanded first, so a checkpoint always holds every row and fits a
    batch freshly built from the same configs.
    """
    batch.expand()
    state: dict = {"format": FORMAT, "tick": batch.tick}
    for name, owner in _owners(batch).items():
        for key, value in vars(owner).items():
            if isinstance(value, torch.Tensor):
                state[f"{name}.{key}"] = value.cpu()
    return state


def restore(batch: TabularBatch, state: dict) -> None:
    """Load `batch_state` output into a batch built from the same configs."""
    if state.get("format") != FORMAT:
        raise ConfigError("written by another version of kshare_torch")
    owners = _owners(batch)
    for key, value in state.items():
        if "." not in key:
            continue
        name, attr = key.split(".", 1)
        current = getattr(owners.get(name), attr, None)
        if not isinstance(current, torch.Tensor) or current.shape != value.shape:
            found = "missing" if current is None else tuple(getattr(current, "shape", ()))
            raise ConfigError(
                f"does not fit this config ({key}: {tuple(value.shape)} against {found})"
            )
        current.copy_(value)  # in place, so views between attributes stay views
    batch.tick = state["tick"]


def save(batch: TabularBatch, path: Path, extra: dict | None = None, state_of=None) -> None:
    """Write atomically: a temporary file, then a rename, so no crash leaves a torn file.

    state_of: the function that gives the batch's state (default `batch_state`; the DQN
    trainer passes its own)."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save({**(state_of or batch_state)(batch), "extra": extra or {}}, tmp)
    os.replace(tmp, path)


def load(path: Path) -> dict:
    """The checkpoint's state; a ConfigError (one line, exit 2) if it cannot be read."""
    try:
        return torch.load(path, weights_only=True)
    except Exception as err:  # torch raises several kinds for a torn or foreign file
        raise ConfigError(
            f"{path}: unreadable checkpoint ({type(err).__name__}); delete it "
            "to start the run again"
        ) from None


class Checkpointer:
    """A progress callback that also checkpoints every `every_trials` trials per agent (on
    average) or every `minutes`, whichever comes first; 0 turns a rule off. Checkpoints
    fall on the batch's sync points, so a resumed batch meets the same ticks.

    `batch` needs n_rows, n_trials and active; `save_to(batch, path, extra)` writes the file
    (default `save`)."""

    def __init__(
        self,
        batch: TabularBatch,
        path: Path | None,
        progress,
        every_trials: int = 0,
        minutes: float = 5.0,
        extra=dict,
        save_to=None,
    ):
        self.batch, self.path, self.progress = batch, path, progress
        self.save_to = save_to or save
        self.every = every_trials * batch.n_rows
        self.seconds = minutes * 60
        self.extra = extra  # called at each save: what else the checkpoint records
        self.last_done = int(batch.n_trials)
        self.last_time = time.monotonic()

    def __call__(self, done: int, real: int, imag: int) -> None:
        if self.progress is not None:
            self.progress(done, real, imag)
        if self.path is None or not bool(self.batch.active.any()):
            return
        due_trials = self.every and done - self.last_done >= self.every
        due_time = self.seconds and time.monotonic() - self.last_time >= self.seconds
        if due_trials or due_time:
            self.save_to(self.batch, self.path, self.extra())
            self.last_done, self.last_time = done, time.monotonic()
