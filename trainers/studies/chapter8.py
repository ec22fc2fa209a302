"""The chapter 8 study (`kshare chapter8`): Sutton & Barto's (2nd ed.) tabular planning
experiments on their mazes, with this library's learners.

    OUT/fig8_2/n{0,5,50}/                  Dyna-Q on the Dyna maze (Figure 8.2)
    OUT/fig8_4/{dyna,dyna-plus}/           the blocking maze, changed at step 1000 of 3000
    OUT/fig8_5/{dyna,dyna-plus}/           the shortcut maze, changed at step 3000 of 6000
    OUT/ex8_4/x{1,2,3}/{dyna,prioritized}/ updates until optimal (Example 8.4)
    OUT/chapter8.json                      the settings;  OUT/CHAPTER8.md, OUT/*.png

Every run has one agent in a world without slips (`--slip 0`). The world pays 200 at the
goal where the book pays 1, so Q-values are 200 times the book's and the book's kappa is
multiplied by 200 (`KAPPA_SCALE`) for the same bonus relative to the goal; nothing else is
rescaled. The report is `kshare_torch.report.chapter8`.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from envs.world import GOAL_REWARD
from kshare_torch.report import chapter8 as report
from kshare_torch.report.layout import CHAPTER8_JSON
from trainers.config import ResolvedConfig, TrainConfig
from trainers.folders import check_folder_path, make_folder
from trainers.studies.common import train_missing

KAPPA_SCALE = GOAL_REWARD
"""The book's goal pays 1, this world's 200: its kappa times this is the same bonus here."""
NO_CAP = 10**6
"""A step cap that never cuts a trial here (the book has none)."""
MAZE = dict(slip=0.0, gamma=0.95, epsilon=0.1, step_cap=NO_CAP)
"""What every folder shares: the book's discount and exploration, no slips, no cap."""


@dataclass(frozen=True)
class Chapter8Job:
    """What `kshare chapter8` takes (trainers/cli.py); see `chapter8_configs`."""

    runs: int = 20
    seed: int = 0
    episodes: int = 50
    """Episodes of Figure 8.2."""
    example_episodes: int = 150
    """Episodes of Example 8.4's runs (its measure needs a greedy path within 1.2 times the
    shortest: at 3x, a third of the runs still lack one after 50 episodes)."""
    engine: str = "auto"
    device: str = "cpu"
    force: bool = False
    progress: bool = True


def chapter8_configs(job: Chapter8Job) -> dict[str, ResolvedConfig]:
    """Folder (relative to OUT) -> resolved config of every arm of the study."""
    common = dict(MAZE, runs=job.runs, seed=job.seed, engine=job.engine, device=job.device)
    out: dict[str, TrainConfig] = {}
    for n in (0, 5, 50):  # Figure 8.2: Dyna-Q with n planning steps; n = 0 is Q-learning
        out[f"fig8_2/n{n}"] = TrainConfig(
            learner="dyna", map="dyna_maze", agents="dyna_maze", alpha=0.1, planning_steps=n,
            trials=job.episodes, **common,
        )  # fmt: skip
    changes = {  # figure -> (maze, change step, total steps, n, the book's kappa)
        "fig8_4": ("blocking", 1000, 3000, 10, 1e-4),
        "fig8_5": ("shortcut", 3000, 6000, 50, 1e-3),
    }
    for fig, (maze, change, steps, n, kappa) in changes.items():
        for learner in ("dyna", "dyna-plus"):
            out[f"{fig}/{learner}"] = TrainConfig(
                learner=learner, map=f"{maze}_before", agents=maze, alpha=1.0,
                planning_steps=n, real_steps=steps, world_change=(f"{change}:{maze}_after",),
                kappa=kappa * KAPPA_SCALE if learner == "dyna-plus" else None, **common,
            )  # fmt: skip
    snapshots = tuple(range(1, job.example_episodes + 1))
    for factor in (1, 2, 3):  # Example 8.4: the Dyna maze at 1x, 2x, 3x the resolution
        maze = "dyna_maze" if factor == 1 else f"dyna_maze_x{factor}"
        for learner in ("dyna", "prioritized"):
            out[f"ex8_4/x{factor}/{learner}"] = TrainConfig(
                learner=learner, map=maze, agents=maze, alpha=0.5, planning_steps=5,
                trials=job.example_episodes, q_snapshot_trials=snapshots, **common,
            )  # fmt: skip
    return {k: v.resolved() for k, v in out.items()}


def chapter8(job: Chapter8Job, out: Path, workers: int = 0) -> tuple[Path, list[str]]:
    """Train the study's missing folders under `out`, then write its figures and
    CHAPTER8.md. Returns the report's path and its reading (one line per comparison)."""
    out = Path(out)
    check_folder_path(out)
    folders = chapter8_configs(job)
    make_folder(out)
    train_missing(folders, out, job, "chapter 8", workers or min(os.cpu_count() or 1, 4))
    settings = {
        "runs": job.runs,
        "episodes": job.episodes,
        "example_episodes": job.example_episodes,
        "kappa_scale": KAPPA_SCALE,
        "folders": {k: {"learner": c.learner, "map": c.map, "alpha": c.alpha,
                        "planning_steps": c.planning_steps, "kappa": c.kappa,
                        "real_steps": c.real_steps, "world_change": list(c.world_change),
                        "engine": c.engine} for k, c in folders.items()},
    }  # fmt: skip
    (out / CHAPTER8_JSON).write_text(json.dumps(settings, indent=2) + "\n")
    return report.write_chapter8(out)
