"""Claim 5 under the open readings of the update: the numbers of the readings study.

The study (`kshare reproduce`, trainers/studies/readings.py) runs cases under several
readings of the step size and the imaginary update, with Q snapshots; `readings.csv` holds
V_pi(start) / V*(start) of each snapshot's greedy policy (`optimality.snapshot_value_ratios`).
Here is what the report reads from it: per reading and case, the last snapshot's ratio, when
claim 5's rule is first met, and how many runs stay at the level.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from kshare_torch.analysis.claims import OPTIMALITY_TOLERANCE
from kshare_torch.analysis.stats import bootstrap_ci


def reading_per_run(table: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """One reading and case of `readings.csv` as (trials [K], ratios [R, K]): V_pi/V* per
    run (mean over agents) at each snapshot trial, runs in order."""
    wide = table.groupby(["run", "trial"])["value_ratio"].mean().unstack("trial").sort_index()
    return wide.columns.to_numpy(dtype=int), wide.to_numpy(dtype=np.float64)


def reading_summary(
    table: pd.DataFrame,
    tolerance: float = OPTIMALITY_TOLERANCE,
    n_boot: int = 2000,
    seed: int = 0,
) -> pd.DataFrame:
    """Claim 5 under each reading, from `readings.csv` (columns reading, case, run,
    agent, trial, value_ratio).

    Per reading and case: the last snapshot's mean V_pi/V* over runs (mean over agents per run)
    and its 95% bootstrap interval; `reached`: the first snapshot trial at which that
    interval's lower bound is at least 1 - tolerance (claim 5's rule, `claims.RULE_OPT`), or
    -1; per run, the first snapshot trial from which the run's ratio stays at least
    1 - tolerance to the last snapshot (runs that never do are censored): `runs_reaching` of
    `runs`, and the mean of their trials with its interval (NaN when none). `holds`: the
    rule at the last snapshot.
    """
    level = 1 - tolerance
    rows = []
    for (reading, case), part in table.groupby(["reading", "case"], sort=False):
        trials, ratios = reading_per_run(part)
        bounds = [bootstrap_ci(ratios[:, k], n_boot=n_boot, seed=seed) for k in range(len(trials))]
        est, low, high = bounds[-1]
        reached = next((int(t) for t, b in zip(trials, bounds, strict=True) if b[1] >= level), -1)
        above = ratios >= level
        # stays[r, k]: run r is at the level at snapshot k and every later one.
        stays = np.flip(np.logical_and.accumulate(np.flip(above, 1), axis=1), 1)
        first = np.where(stays.any(1), trials[np.argmax(stays, axis=1)], -1)
        hit = first[first >= 0]
        t_est, t_low, t_high = bootstrap_ci(hit, n_boot=n_boot, seed=seed)
        rows.append(
            {
                "reading": reading,
                "case": case,
                "runs": ratios.shape[0],
                "last_trial": int(trials[-1]),
                "ratio": est,
                "ratio_low": low,
                "ratio_high": high,
                "holds": bool(low >= level),
                "reached": reached,
                "runs_reaching": int(hit.size),
                "trials_to_level": t_est,
                "trials_to_level_low": t_low,
                "trials_to_level_high": t_high,
            }
        )
    return pd.DataFrame(rows)


def highest_per_case(summary: pd.DataFrame) -> pd.DataFrame:
    """The row of `reading_summary` with the highest last-snapshot ratio, per case."""
    return summary.loc[summary.groupby("case")["ratio"].idxmax()]


def reaching(summary: pd.DataFrame) -> pd.DataFrame:
    """The rows of `reading_summary` whose interval reaches claim 5's level at some snapshot."""
    return summary[summary["reached"] >= 0]
