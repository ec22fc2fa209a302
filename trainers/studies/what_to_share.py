"""The what-to-share study: does sharing pay because of the shared model and the planning on
it, or simply because more experience reaches each agent? (after M. Tan, ICML 1993:
independent agents against cooperative ones that share episodes or policies).

What a group shares is `--share` (kshare_torch/learners/teams.py): the group model (`model`,
the paper's), every member's real transitions of the tick (`experience`), or the mean of
the members' Q-tables every K ticks (`q`). Two set-ups, each arm one run folder:

    a/q-none, a/kshare-none           Table 1's eight agents with different tasks, each
                                      alone (Q-learning = case 1, the proposed method =
                                      case 3): one folder each, the same for every partition
    a/case{c}/{arm}                   the partition of case c (4, 5, 6) with the arms
                                      q-experience, kshare-experience, kshare-model (case c)
    b/{arm}                           four agents with one task (agents one_task4, groups
                                      all): q-none, q-experience, q-q-K1, q-q-K100,
                                      q-q-K10000, kshare-none, kshare-model,
                                      kshare-experience, kshare-q-K1

Q-learning has no model, so it has no `model` arm; averaging Q-tables is refused for agents
with different goals, so set-up a has no `q` arm.

    kshare what-to-share --runs 16 --trials 300 --out results     # or part of kshare reproduce

OUT/what_to_share gets the run folders and:
    what_to_share.csv   one row per set-up, partition, arm and run: setup ("a", "b"),
                        partition ("case4", "case5", "case6"; empty for b), arm, learner,
                        mode ("none", "experience", "model", "q"), K (the ticks between
                        shares: 1 for experience and model, the period for q, empty for
                        none), run, early_gain, final_gain, trials_to_plateau,
                        plateau_censored, steps_to_plateau, communication_per_real_step
    what_to_share.json  the arms, runs, trials, step cap, plateau rule, communication units
    what_to_share.png, WHAT_TO_SHARE.md (`kshare what-to-share` only; the report draws
                        figures/what_to_share.png and the same section,
                        `kshare_torch.report.what_to_share`)

Measures (`stats.point_measures`) as in the share-delay study: early and final gain are
means over agents per run; trials and real steps to plateau are sums over agents, against
ONE plateau level per set-up (partition) and agent, that of the proposed method's `model`
arm. Communication per real step: what the run's agents sent (summary.json's
`communication`: transitions, or Q-table entries with `q`) over the real steps they made.
Run i of every arm uses the same random streams, so differences are paired by run.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from kshare_torch.analysis import stats
from kshare_torch.analysis.what_to_share import LEVEL_ARM, arm_name
from kshare_torch.report.layout import (
    WHAT_TO_SHARE_CSV,
    WHAT_TO_SHARE_DIR,
    WHAT_TO_SHARE_JSON,
    WHAT_TO_SHARE_MD,
)
from kshare_torch.report.what_to_share import (
    load_what_to_share,
    save_what_to_share_figure,
    what_to_share_reading,
    what_to_share_section,
)
from kshare_torch.runs import load_run
from trainers.config import ResolvedConfig
from trainers.folders import check_folder_path, make_folder
from trainers.studies.common import interrupted, study_base, train_missing

PARTITIONS = (4, 5, 6)
"""Set-up a: the partitions of cases 4 (pairs), 5 (two groups of 4) and 6 (one group)."""
ONE_TASK_AGENTS = "one_task4"
"""Set-up b: four agents, all from (2, 2) to (22, 22), in one group."""
Q_PERIODS = (1, 100, 10_000)
"""Set-up b: the periods K of Q-learning's Q-table averages."""
KSHARE_Q_PERIODS = (1,)
"""Set-up b: the periods K of the proposed method's Q-table averages."""
PLATEAU_RULE = (
    f"per set-up (set-up a: per partition) and agent, {stats.PLATEAU_FRACTION:.0%} of the "
    f"proposed method's {LEVEL_ARM} arm's final gain (mean over runs), the same level for every "
    f"arm of the set-up; first trial whose trailing {stats.PLATEAU_WINDOW}-trial mean reaches it"
)
UNITS = {
    "none": "nothing is sent",
    "model": "transitions: each member's real transitions enter the group model",
    "experience": "transitions: each member's real transitions, learned from by the others",
    "q": "table entries: the Q entries that differ among the members at each average",
}


@dataclass(frozen=True)
class Arm:
    """One arm of the study: its folder (under OUT/what_to_share), its set-up ("a", "b"), its
    partition ("case4", ...; "" for b and for the arms alone), its learner ("q", "kshare"),
    mode ("none", "experience", "model", "q") and K (NaN for none)."""

    folder: str
    setup: str
    partition: str
    learner: str
    mode: str
    K: float

    @property
    def name(self) -> str:
        return arm_name(self.learner, self.mode, self.K)


def _period(mode: str, k: int = 1) -> float:
    return math.nan if mode == "none" else float(k)


def what_to_share_arms() -> list[Arm]:
    """Every arm of the study, in the table's order (set-up a: the arms alone, then each
    partition's; set-up b)."""
    out = [Arm(f"a/{lr}-none", "a", "", lr, "none", math.nan) for lr in ("q", "kshare")]
    for c in PARTITIONS:
        for lr, mode in (("q", "experience"), ("kshare", "experience"), ("kshare", "model")):
            name = arm_name(lr, mode, 1.0)
            out.append(Arm(f"a/case{c}/{name}", "a", f"case{c}", lr, mode, 1.0))
    b = [("q", "none", 1), ("q", "experience", 1), *(("q", "q", k) for k in Q_PERIODS)]
    b += [("kshare", "none", 1), ("kshare", "model", 1), ("kshare", "experience", 1)]
    b += [("kshare", "q", k) for k in KSHARE_Q_PERIODS]
    for lr, mode, k in b:
        period = _period(mode, k)
        out.append(Arm(f"b/{arm_name(lr, mode, period)}", "b", "", lr, mode, period))
    return out


def _fields(arm: Arm) -> dict:
    """The config fields of an arm."""
    if arm.setup == "a":
        if arm.mode == "none":  # each agent alone: cases 1 (Q-learning) and 3 (the method)
            return {"case": 1 if arm.learner == "q" else 3}
        case = int(arm.partition.removeprefix("case"))
        return {"case": case, "learner": arm.learner, "share": arm.mode}
    fields = {"agents": ONE_TASK_AGENTS, "learner": arm.learner}
    if arm.mode == "none":
        return {**fields, "groups": "none"}
    fields = {**fields, "groups": "all", "share": arm.mode}
    return {**fields, "share_every": int(arm.K)} if arm.mode == "q" else fields


def what_to_share_configs(job) -> dict[str, ResolvedConfig]:
    """Folder (relative to OUT/what_to_share) -> resolved config of every arm, sized by the
    job's what_to_share_runs and what_to_share_trials (at most its runs and trials). `job`: a
    ReproduceConfig (or anything with its fields)."""
    base = study_base(job, job.what_to_share_runs, job.what_to_share_trials)
    return {
        arm.folder: dataclasses.replace(base, **_fields(arm)).resolved()
        for arm in what_to_share_arms()
    }


def communication_per_run(run) -> np.ndarray:
    """[R] what a run's agents sent per real step they made: the sum over agents of
    summary.json's communication `sent` [R][A] over the sum of their real steps."""
    sent = np.asarray(run.summary["communication"]["sent"], dtype=np.float64).sum(axis=1)
    steps = run.trials.groupby("run")["steps"].sum().sort_index().to_numpy(dtype=np.float64)
    return sent / np.maximum(steps, 1.0)


def what_to_share_table(root: Path) -> pd.DataFrame:
    """The tidy table of what_to_share.csv from the run folders under `root` (module doc):
    the arms alone of set-up a appear once per partition, measured against its level."""
    arms = what_to_share_arms()
    runs = {arm.folder: load_run(root / arm.folder) for arm in arms}
    groups = [("a", f"case{c}") for c in PARTITIONS] + [("b", "")]
    parts = []
    for setup, partition in groups:
        members = [a for a in arms if a.setup == setup and a.partition in ("", partition)]
        level_arm = next(a for a in members if a.learner == "kshare" and a.mode == LEVEL_ARM)
        levels = stats.plateau_levels(stats.gain_matrix(runs[level_arm.folder].trials))
        for arm in members:
            run = runs[arm.folder]
            m = stats.point_measures(run, levels)
            m["communication_per_real_step"] = communication_per_run(run)
            first = {"setup": setup, "partition": partition, "arm": arm.name}
            first |= {"learner": arm.learner, "mode": arm.mode, "K": arm.K}
            for i, (key, value) in enumerate(first.items()):
                m.insert(i, key, value)
            parts.append(m)
    return pd.concat(parts, ignore_index=True)


def run_what_to_share(job, out: Path, workers: int) -> int:
    """Train the study's missing folders under out/what_to_share (one `train_many` call),
    then write `what_to_share.csv` and `what_to_share.json`. Returns how many folders it
    trained."""
    root = Path(out) / WHAT_TO_SHARE_DIR
    folders = what_to_share_configs(job)
    todo = train_missing(folders, root, job, "what-to-share", workers)
    make_folder(root)
    what_to_share_table(root).to_csv(root / WHAT_TO_SHARE_CSV, index=False)
    any_cfg = next(iter(folders.values()))
    (root / WHAT_TO_SHARE_JSON).write_text(
        json.dumps(
            {
                "setups": {
                    "a": "Table 1's eight agents with different tasks, in the partitions of "
                    + ", ".join(f"case {c}" for c in PARTITIONS),
                    "b": f"four agents with one task ({ONE_TASK_AGENTS}), one group",
                },
                "partitions": [f"case{c}" for c in PARTITIONS],
                "arms": {
                    a.folder: {
                        "learner": a.learner,
                        "mode": a.mode,
                        "K": None if math.isnan(a.K) else int(a.K),
                    }
                    for a in what_to_share_arms()
                },
                "runs": any_cfg.runs,
                "trials": any_cfg.trials,
                "step_cap": any_cfg.step_cap,
                "plateau": PLATEAU_RULE,
                "level_arm": f"kshare-{LEVEL_ARM}",
                "communication": UNITS,
                "engines": {f: c.engine for f, c in folders.items()},
            },
            indent=2,
        )
        + "\n"
    )
    return len(todo)


def what_to_share(job, out: Path, workers: int = 0) -> tuple[Path, list[str]]:
    """`kshare what-to-share`: train the study into out/what_to_share, write its table, its
    figure (what_to_share.png) and WHAT_TO_SHARE.md (the report's section). Returns the path
    of WHAT_TO_SHARE.md and the reading's lines."""
    out = Path(out)
    check_folder_path(out)
    try:
        run_what_to_share(job, out, workers or min(os.cpu_count() or 1, 4))
    except KeyboardInterrupt:
        raise interrupted("what-to-share folders", "what-to-share") from None
    table, settings = load_what_to_share(out)
    root = out / WHAT_TO_SHARE_DIR
    figs = save_what_to_share_figure(table, settings, root)
    path = root / WHAT_TO_SHARE_MD
    path.write_text(what_to_share_section(table, settings, figs, ".") + "\n", encoding="utf-8")
    return path, what_to_share_reading(table)
