"""Checkpoints of a whole batch: its `state_dict` (every row, the tables, the learner's
state and the tick), written atomically.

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
from trainers.engine import Batch


@dataclass(frozen=True)
class Checkpointing:
    """Where and how often a batch checkpoints; a matching checkpoint there is resumed."""

    folder: Path | None = None
    """Folder of the checkpoint files (none: no checkpoints)."""
    every_trials: int = 0
    """Checkpoint every this many real trials per agent (0: off)."""
    minutes: float = 5.0
    """Checkpoint at least this often (0: off)."""


def save(batch: Batch, path: Path, extra: dict | None = None) -> None:
    """Write atomically: a temporary file, then a rename, so no crash leaves a torn file."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save({**batch.state_dict(), "extra": extra or {}}, tmp)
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

    `batch` needs n_rows, n_trials, any_active and state_dict."""

    def __init__(
        self,
        batch: Batch,
        path: Path | None,
        progress,
        every_trials: int = 0,
        minutes: float = 5.0,
        extra=dict,
    ):
        self.batch, self.path, self.progress = batch, path, progress
        self.every = every_trials * batch.n_rows
        self.seconds = minutes * 60
        self.extra = extra  # called at each save: what else the checkpoint records
        self.last_done = int(batch.n_trials)
        self.last_time = time.monotonic()

    def trials_due(self, done: int) -> bool:
        """A checkpoint by trials is due after `done` trials (a distributed fused run asks
        at every sync, so that its checkpoints fall where the trials say, whatever the
        clocks)."""
        return bool(self.path is not None and self.every and done - self.last_done >= self.every)

    def __call__(self, done: int, real: int, imag: int) -> None:
        if self.progress is not None:
            self.progress(done, real, imag)
        if self.path is None or not self.batch.any_active:
            return
        due_trials = self.trials_due(done)
        due_time = self.seconds and time.monotonic() - self.last_time >= self.seconds
        if self.batch.exchange.agree(bool(due_trials or due_time)):  # every process, or none
            save(self.batch, self.path, self.extra())
            self.last_done, self.last_time = done, time.monotonic()
