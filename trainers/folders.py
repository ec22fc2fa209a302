"""Run folders before training: checking where a run may write, and making the folder."""

from __future__ import annotations

import os
from pathlib import Path

from envs.maps import load_map, validate_agents
from trainers.config import ConfigError, ResolvedConfig


def check_folder_path(out: Path) -> None:
    """Refuse an --out path that exists and is not a folder."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder; choose another path")


def check_out(out: Path, force: bool) -> None:
    """Refuse a non-empty or unwritable output folder, before any work is done."""
    check_folder_path(out)
    if out.is_dir() and any(out.iterdir()) and not force:
        raise ConfigError(
            f"--out {out}: folder is not empty; choose a new folder or pass --force to overwrite it"
        )
    probe = out if out.exists() else next((p for p in out.parents if p.exists()), Path("."))
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ConfigError(f"--out {out}: {probe} is not writable; choose another folder")


def make_folder(out: Path) -> None:
    """mkdir -p, with a ConfigError that names the folder when it cannot be made."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(
            f"--out {out}: cannot create it ({err.strerror}); choose another folder"
        ) from None


def check_world(cfg: ResolvedConfig) -> None:
    """Load the config's map and check its agents on it (raises MapError with the reason)."""
    validate_agents(load_map(cfg.map, slip=cfg.slip), cfg.specs)
