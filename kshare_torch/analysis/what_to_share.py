"""The what-to-share study: the model, experience or Q-values, compared on one table.

The study (`kshare what-to-share` or `kshare reproduce`, trainers/studies/what_to_share.py)
writes `what_to_share.csv`: one row per set-up ("a", "b"), partition ("case4", ...; empty for
b), arm and run, with `kshare sweep`'s measures against one plateau level per set-up and
agent and the communication per real step. An arm is a learner ("q" Q-learning, "kshare"
the proposed method) and a mode ("none", "experience", "model", "q" with its period K),
named like "q-experience", "kshare-model", "q-q-K100". Run i of every arm shares its random
streams, so differences are paired by run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from kshare_torch.analysis import stats

LEVEL_ARM = "model"
"""The proposed method's mode whose final gain sets the plateau level of every arm."""
MEASURES = {"early_gain": 1, "final_gain": 1, "trials_to_plateau": -1, "steps_to_plateau": -1}
"""The compared measures -> their better direction (1: higher is better, -1: lower)."""
LEARNERS = ("q", "kshare")
MODES = ("none", "experience", "model", "q")
"""The modes in the order the section and the figure show them."""
KEY_CONTRASTS = (("kshare-model", "q-experience"), ("kshare-experience", "kshare-model"))
"""(arm, base): what the planning on the shared model adds to the same transitions, and
what direct updates from the others' transitions add to the shared model."""


def arm_name(learner: str, mode: str, K: float = math.nan) -> str:
    """The arm's name, like q-experience, kshare-model, q-q-K100 (K only for mode q)."""
    return f"{learner}-{mode}" + (f"-K{int(K)}" if mode == "q" else "")


def none_arm(learner: str) -> str:
    """The arm of a learner whose agents share nothing (each alone)."""
    return arm_name(learner, "none")


def setups(table: pd.DataFrame) -> list[tuple[str, str]]:
    """The (setup, partition) pairs of the table, in its order (partition "" for b)."""
    keys = zip(table["setup"].astype(str), _partition(table), strict=True)
    return list(dict.fromkeys(keys))


def _partition(table: pd.DataFrame) -> pd.Series:
    return table["partition"].fillna("").astype(str)  # empty cells read back as NaN


def part_of(table: pd.DataFrame, setup: str, partition: str) -> pd.DataFrame:
    """One set-up's (and partition's) rows."""
    keep = (table["setup"].astype(str) == setup) & (_partition(table) == partition)
    return table[keep]


def place(setup: str, partition: str) -> str:
    """How the reading names a set-up: "a, case4", "b"."""
    return f"{setup}, {partition}" if partition else setup


def arms_of(part: pd.DataFrame, learner: str | None = None) -> list[str]:
    """The arms of one set-up's rows in table order (only `learner`'s when given)."""
    rows = part if learner is None else part[part["learner"] == learner]
    return list(dict.fromkeys(rows["arm"].astype(str)))


def arm_runs(part: pd.DataFrame, arm: str, measure: str) -> np.ndarray:
    """[R] a measure of one arm of one set-up's rows, runs in order."""
    rows = part.loc[part["arm"].astype(str) == arm].sort_values("run")
    return rows[measure].to_numpy(dtype=np.float64)


def mode_words(part: pd.DataFrame, arm: str) -> str:
    """An arm's mode in words: "experience", "q (K = 100)"."""
    row = part.loc[part["arm"].astype(str) == arm].iloc[0]
    return f"q (K = {int(row['K'])})" if row["mode"] == "q" else str(row["mode"])


def better(measure: str, diff: tuple[float, float, float]) -> int:
    """1 when the interval of A - B, diff = (estimate, low, high), excludes 0 on the side
    where `measure` is better (MEASURES), -1 on the other side, 0 when it holds 0."""
    return stats.interval_direction(diff) * MEASURES[measure]


@dataclass(frozen=True)
class Contrast:
    """Arm minus base in one measure, paired by run: diff = (estimate, low, high)."""

    arm: str
    base: str
    measure: str
    diff: tuple[float, float, float]

    @property
    def better(self) -> int:
        """1: the arm is better than the base, -1: worse, 0: not separated (`better`)."""
        return better(self.measure, self.diff)


def contrast(part: pd.DataFrame, arm: str, base: str, measure: str) -> Contrast:
    diff = stats.bootstrap_diff_ci(arm_runs(part, arm, measure), arm_runs(part, base, measure))
    return Contrast(arm, base, measure, diff)


def against_none(part: pd.DataFrame) -> list[list[Contrast]]:
    """Per arm that shares (table order), arm minus its learner's none arm in each of
    MEASURES; arms whose learner has no none arm in the rows are left out."""
    arms = arms_of(part)
    out = []
    for arm in arms:
        learner = part.loc[part["arm"].astype(str) == arm, "learner"].iloc[0]
        base = none_arm(learner)
        if arm != base and base in arms:
            out.append([contrast(part, arm, base, m) for m in MEASURES])
    return out


def key_contrasts(part: pd.DataFrame) -> list[list[Contrast]]:
    """KEY_CONTRASTS present in the rows, each in every measure of MEASURES."""
    arms = arms_of(part)
    return [
        [contrast(part, arm, base, m) for m in MEASURES]
        for arm, base in KEY_CONTRASTS
        if arm in arms and base in arms
    ]


@dataclass(frozen=True)
class Winner:
    """The best arm in one measure among some arms (one learner's, or all) by its mean over
    runs, against the runner-up: clear when best minus runner-up (paired by run) is
    separated on the better side."""

    measure: str
    best: str
    runner_up: str
    diff: tuple[float, float, float]

    @property
    def clear(self) -> bool:
        return better(self.measure, self.diff) == 1


def winner(part: pd.DataFrame, measure: str, learner: str | None = None) -> Winner | None:
    """The best of `learner`'s arms (all arms when None) in `measure`, or None with fewer than
    two arms."""
    arms = arms_of(part, learner)
    if len(arms) < 2:
        return None
    sign = MEASURES[measure]
    ranked = sorted(arms, key=lambda a: -sign * float(arm_runs(part, a, measure).mean()))
    best, runner_up = ranked[:2]
    return Winner(measure, best, runner_up, contrast(part, best, runner_up, measure).diff)


def mean_communication(part: pd.DataFrame, arm: str) -> float:
    """An arm's communication per real step, mean over runs."""
    return float(arm_runs(part, arm, "communication_per_real_step").mean())
