"""The changing-world study of `kshare reproduce`: does a shared model spread the news of a
change, or stale knowledge?

Halfway through each run the puddle world changes (`puddle25` -> `puddle25_changed`): a
band of puddle closes agent 1's best route, up the left side, and the barrier that closed
its mirror image, along the bottom and up the right side, dries up. The new best route is
as long as the old one and as dry, so an agent that has recovered gains what it gained
before. No model is told. Cases 3 (each agent alone) and 6 (one group) run with the
proposed method, the proposed method with Dyna-Q+'s bonus on its planning reward
(`--kappa`), and prioritized sweeping on the same model, with expected backups: with
sampled ones its queue fills with the noise of the slips and puddle draws and it learns
little here (docs/studies.md).

    OUT/world_change/{arm}/case{c}/   one run folder per arm and case
    OUT/world_change/world_change.csv one row per arm, case, run and agent: the measures
    OUT/world_change/world_change.json the settings

Each arm has the same budget of real steps per agent and the change after the same number
of real steps: at its tick for the learners that make one real step a tick, and at
world_change_steps / p ticks for the proposed method (its real steps are a binomial count of its
ticks, 1 in 11 on average: the table gives the real steps each agent had made). The report's
section is `kshare_torch.report.world_change`.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pandas as pd

from kshare_torch.analysis.world_change import change_measures, recovery_levels
from kshare_torch.learners import registry
from kshare_torch.report.layout import WORLD_CHANGE_CSV, WORLD_CHANGE_DIR, WORLD_CHANGE_JSON
from kshare_torch.runs import load_run
from trainers.config import ResolvedConfig
from trainers.folders import make_folder
from trainers.studies.common import study_base, train_missing

CHANGED_MAP = "puddle25_changed"
BUDGET_FACTOR = 2
"""Real steps per agent in all, as a multiple of the real steps before the change (the
job's world_change_steps: 40,000 by default, about 140 trials of agent 1 in case 3)."""
BONUS_KAPPA = 0.02
"""The bonus arm's kappa: the book's 1e-4 of the blocking maze, times the 200 this world's
goal pays (one setting, not tuned)."""
ARMS: dict[str, tuple[str, dict]] = {
    "kshare": ("the proposed method", {}),
    "kshare_bonus": (
        f"the proposed method with a bonus (kappa {BONUS_KAPPA})",
        {"kappa": BONUS_KAPPA},
    ),
    "prioritized": (
        "prioritized sweeping (expected backups)",
        {"learner": "prioritized", "backup": "expected"},
    ),
}
"""Arm folder -> (its words, the config fields it sets)."""
REFERENCE_ARM = "kshare"
"""The arm whose final gain (after the change) sets the recovery bar, in both cases."""
WORLD_CHANGE_CASES = (3, 6)


def world_change_configs(job) -> dict[str, ResolvedConfig]:
    """Folder (relative to OUT/world_change) -> resolved config, sized by the job's
    world_change_runs (at most its runs)."""
    base = study_base(job, job.world_change_runs, job.trials)
    change = job.world_change_steps
    out = {}
    for arm, (_, fields) in ARMS.items():
        for case in WORLD_CHANGE_CASES:
            budget = round(BUDGET_FACTOR * change)
            cfg = dataclasses.replace(base, case=case, real_steps=budget, **fields)
            resolved = cfg.resolved()
            p = resolved.p if registry.info(resolved).imagines else 1.0
            tick = round(change / p)
            out[f"{arm}/case{case}"] = dataclasses.replace(
                cfg, world_change=(f"{tick}:{CHANGED_MAP}",)
            ).resolved()
    return out


def run_world_change(job, out: Path, workers: int) -> int:
    """Train the study's missing folders under out/world_change (one `train_many` call),
    then write `world_change.csv` and `world_change.json`. Returns how many it trained."""
    root = Path(out) / WORLD_CHANGE_DIR
    folders = world_change_configs(job)
    todo = train_missing(folders, root, job, "world change", workers)
    make_folder(root)
    runs = {name: load_run(root / name) for name in folders}
    # One bar per agent, for every arm and case: the proposed method's level after the change.
    levels = recovery_levels([runs[f"{REFERENCE_ARM}/case{c}"] for c in WORLD_CHANGE_CASES])
    parts = []
    for name, run in runs.items():
        arm, case = name.split("/")
        parts.append(change_measures(run, levels).assign(arm=arm, case=case))
    table = pd.concat(parts, ignore_index=True)
    first = ["arm", "case"]
    table[first + [c for c in table.columns if c not in first]].to_csv(
        root / WORLD_CHANGE_CSV, index=False
    )
    any_cfg = next(iter(folders.values()))
    (root / WORLD_CHANGE_JSON).write_text(
        json.dumps(
            {
                "arms": {k: v[0] for k, v in ARMS.items()},
                "cases": [f"case{c}" for c in WORLD_CHANGE_CASES],
                "runs": any_cfg.runs,
                "real_steps": any_cfg.real_steps,
                "change_steps": job.world_change_steps,
                "map": any_cfg.map,
                "changed_map": CHANGED_MAP,
                "step_cap": any_cfg.step_cap,
                "change_ticks": {f: c.world_changes[0][0] for f, c in folders.items()},
                "engines": {f: c.engine for f, c in folders.items()},
            },
            indent=2,
        )
        + "\n"
    )
    return len(todo)
