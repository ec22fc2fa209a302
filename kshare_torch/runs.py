"""Run folders: writing them atomically and loading them back (docs/run_folder.md).

Examples:
    >>> run = load_run("results/case6")          # doctest: +SKIP
    >>> run.trials.groupby("trial").gain.mean()   # the learning curve  # doctest: +SKIP
    >>> run.final["q"].shape                      # [runs, agents, S, 4]  # doctest: +SKIP
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import torch

TRIAL_COLUMNS = (
    "run",
    "agent",
    "trial",
    "steps",
    "return",
    "gain",
    "puddle_hits",
    "reached_goal",
    "imaginary_steps",
    "coverage",
)
INT_COLUMNS = ("run", "agent", "trial", "steps", "puddle_hits", "reached_goal", "imaginary_steps")
FINAL_KEYS = ("q", "visits", "visits_at", "snapshot_trials", "model")
FILES = ("config.json", "trials.csv", "final.pt", "summary.json")


class RunFolderError(ValueError):
    """A folder that is not a complete, readable run folder."""


@dataclass
class Run:
    """A loaded run folder.

    Attributes:
        path: the folder.  config: config.json.  summary: summary.json.
        trials: one row per (run, agent, real trial), columns TRIAL_COLUMNS.
        final: final.pt, with q [R, A, S, 4], visits [R, A, S], visits_at [R, A, K, S], ...
    """

    path: Path
    config: dict
    trials: pd.DataFrame
    final: dict
    summary: dict

    @property
    def shape(self) -> tuple[int, int, int]:
        """(runs, agents, trials)."""
        return self.config["runs"], len(self.config["agents"]), self.config["trials"]


def _atomic_write(path: Path, write) -> None:
    """Write via a temporary file and a rename, so a crash never leaves a torn file."""
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def trials_frame(columns: dict[str, torch.Tensor]) -> pd.DataFrame:
    """The trials table from [R*A, T] tensors per column (gain derived here, once)."""
    data = {k: columns[k].reshape(-1).numpy() for k in TRIAL_COLUMNS if k != "gain"}
    frame = pd.DataFrame(data)
    for k in INT_COLUMNS:
        frame[k] = frame[k].astype("int64")
    frame.insert(5, "gain", frame["return"] / frame["steps"])
    return frame.sort_values(["run", "agent", "trial"], kind="stable").reset_index(drop=True)


def write_run(
    out: str | Path, config: dict, trials: pd.DataFrame, final: dict, summary: dict
) -> Path:
    """Write a run folder; summary.json goes last and marks the folder complete."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _atomic_write(
        out / "config.json",
        lambda p: p.write_text(json.dumps(config, indent=2, sort_keys=True) + "\n"),
    )
    _atomic_write(out / "trials.csv", lambda p: trials.to_csv(p, index=False))
    _atomic_write(out / "final.pt", lambda p: torch.save(final, p))
    _atomic_write(
        out / "summary.json",
        lambda p: p.write_text(
            json.dumps({**summary, "complete": True}, indent=2, sort_keys=True) + "\n"
        ),
    )
    return out


def is_complete(path: str | Path) -> bool:
    """True if the folder holds a finished run (its summary says complete)."""
    try:
        return bool(json.loads((Path(path) / "summary.json").read_text()).get("complete"))
    except (OSError, ValueError):
        return False


def load_run(path: str | Path) -> Run:
    """Load a run folder written by `kshare run` or `kshare reproduce`.

    Raises RunFolderError, naming the file and the problem, for a missing, truncated,
    corrupted or foreign folder.
    """
    path = Path(path)
    if not path.is_dir():
        raise RunFolderError(f"{path}: not a folder; give a run folder written by kshare run")
    missing = [f for f in FILES if not (path / f).is_file()]
    if missing:
        raise RunFolderError(
            f"{path}: missing {', '.join(missing)}; not a complete run folder "
            "(an interrupted run can be continued with kshare run --resume)"
        )
    try:
        config = json.loads((path / "config.json").read_text())
        summary = json.loads((path / "summary.json").read_text())
    except ValueError as err:
        raise RunFolderError(
            f"{path}: config.json or summary.json is not valid JSON ({err})"
        ) from None
    for key in ("runs", "trials", "agents", "width", "height"):
        if key not in config:
            raise RunFolderError(f"{path / 'config.json'}: no '{key}'; not a kshare run folder")
    try:
        trials = pd.read_csv(path / "trials.csv")
    except (ValueError, pd.errors.ParserError) as err:
        raise RunFolderError(f"{path / 'trials.csv'}: unreadable ({err})") from None
    absent = [c for c in TRIAL_COLUMNS if c not in trials.columns]
    if absent:
        raise RunFolderError(f"{path / 'trials.csv'}: missing columns {absent}")
    expected = config["runs"] * len(config["agents"]) * config["trials"]
    # With a budget of real steps, agents make different numbers of trials (at most trials).
    ragged = config.get("real_steps") is not None
    if len(trials) > expected if ragged else len(trials) != expected:
        raise RunFolderError(
            f"{path / 'trials.csv'}: {len(trials)} rows, expected {expected} "
            "(runs x agents x trials); the file is truncated"
        )
    try:
        # Memory-mapped: tensors are read when first touched, so the report, which never
        # touches the sharing model (most of the file, ~130 MB a case at 32 runs), skips it.
        final = torch.load(path / "final.pt", weights_only=True, mmap=True)
    except Exception as err:  # torch raises many types for a corrupt pickle/zip
        raise RunFolderError(
            f"{path / 'final.pt'}: unreadable ({type(err).__name__}: {err})"
        ) from None
    absent = [k for k in FINAL_KEYS if k not in final]
    if absent:
        raise RunFolderError(f"{path / 'final.pt'}: missing keys {absent}")
    return Run(path, config, trials, final, summary)
