"""The share-delay study: does sharing still pay when the group's model is exchanged only
every K ticks?

The study (`kshare share-delay` or `kshare reproduce`, trainers/studies/share_delay.py)
writes `share_delay.csv`: one row per case, arm and run, the arm a period K ("1", "10", ...)
or NEVER (no exchange: each agent alone), with `kshare sweep`'s measures against one plateau
level per case. Run i of every arm shares its random streams, so differences are paired by
run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from kshare_torch.analysis import stats

NEVER = "never"
"""The arm with no exchange at all (groups none): its folder name and its label."""
COMPARED = ("early_gain", "trials_to_plateau")
"""The measures each K is compared on against never."""


def share_delay_arms(part: pd.DataFrame) -> list[str]:
    """The arms of a share-delay table in order: the periods ascending, then never."""
    arms = set(part["arm"].astype(str))
    periods = sorted((a for a in arms if a != NEVER), key=float)
    return periods + ([NEVER] if NEVER in arms else [])


def arm_runs(part: pd.DataFrame, arm: str, measure: str) -> np.ndarray:
    """[R] a measure of one arm of one case's rows, runs in order."""
    rows = part.loc[part["arm"].astype(str) == arm].sort_values("run")
    return rows[measure].to_numpy(dtype=np.float64)


def share_delay_stop(part: pd.DataFrame) -> int | None:
    """The smallest K of one case's rows of share_delay.csv whose early gain is not
    separated above never's (the lower end of the paired 95% bootstrap interval of
    K - never is <= 0), or None when every K tried is separated above never."""
    never = arm_runs(part, NEVER, "early_gain")
    for arm in share_delay_arms(part):
        if arm == NEVER:
            continue
        low = stats.bootstrap_diff_ci(arm_runs(part, arm, "early_gain"), never)[1]
        if not low > 0:
            return int(float(arm))
    return None


@dataclass(frozen=True)
class ArmComparison:
    """Arm minus another arm of one case in one measure: (estimate, low, high), paired by run,
    and whether the interval holds 0 (not separated)."""

    arm: str
    measure: str
    diff: tuple[float, float, float]

    @property
    def separated(self) -> bool:
        return stats.interval_direction(self.diff) != 0


def _compare(part: pd.DataFrame, arm: str, base: str, measure: str) -> ArmComparison:
    diff = stats.bootstrap_diff_ci(arm_runs(part, arm, measure), arm_runs(part, base, measure))
    return ArmComparison(arm, measure, diff)


def against_never(part: pd.DataFrame) -> list[list[ArmComparison]]:
    """Per period of one case (ascending), K - never in each of COMPARED; [] without never."""
    arms = share_delay_arms(part)
    if NEVER not in arms:
        return []
    return [[_compare(part, arm, NEVER, m) for m in COMPARED] for arm in arms if arm != NEVER]


def cost_of_delay(part: pd.DataFrame) -> ArmComparison | None:
    """The largest K's early gain minus the smallest K's, of one case (None with one K)."""
    periods = [a for a in share_delay_arms(part) if a != NEVER]
    if len(periods) < 2:
        return None
    return _compare(part, periods[-1], periods[0], "early_gain")
