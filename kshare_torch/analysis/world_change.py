"""The changing-world study's measures (trainers/studies/world_change.py): where each agent
stood at the change, what it gained before and after, and the real steps it needed to
recover.

Recovery: the real steps from the change until the trailing `stats.PLATEAU_WINDOW`-trial
mean gain of the agent's trials since the change (the one under way at the change
included) first reaches the bar (`recovery_levels`: one per agent, for every arm and case);
an agent that never does is censored and counts every real step it made after the change
(a lower bound).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from kshare_torch.analysis import stats

RECOVERY_FRACTION = 0.9
"""The bar is this share of the reference arm's final gain, after the change."""


def _agent_trials(run, r: int, a: int) -> pd.DataFrame:
    t = run.trials
    return t[(t["run"] == r) & (t["agent"] == a)].sort_values("trial")


def recovery_levels(runs) -> np.ndarray:
    """[A] the bar of each agent: RECOVERY_FRACTION x its final gain (the mean over its last
    `stats.FINAL_FRACTION` of trials, all after the change) in the reference arm's runs
    `runs` (a list: the cases'), the mean over runs and cases. The new world's best routes
    are as long and as dry as the old ones, so the bar is the level recovered."""
    finals = []
    for run in runs:
        R, A = run.final["world_change"]["trials_done"].shape[:2]
        for r in range(R):
            finals.append([_final(_agent_trials(run, r, a)["gain"].to_numpy()) for a in range(A)])
    return RECOVERY_FRACTION * np.nanmean(np.array(finals), axis=0)


def _final(gain: np.ndarray) -> float:
    n = max(1, int(round(stats.FINAL_FRACTION * gain.size)))
    return float(gain[-n:].mean()) if gain.size else np.nan


def change_measures(run, levels: np.ndarray) -> pd.DataFrame:
    """One row per (run, agent): real steps and trials at the change, the mean gain of the
    last PLATEAU_WINDOW trials before it and of all trials after it, and the real steps to
    recover (with `censored`) against `levels` [A]."""
    change = run.final["world_change"]
    done = change["trials_done"][..., 0].numpy()
    at = change["real_steps"][..., 0].numpy()
    rows = []
    R, A = done.shape
    w = stats.PLATEAU_WINDOW
    for r in range(R):
        for a in range(A):
            t = _agent_trials(run, r, a)
            gain, steps = t["gain"].to_numpy(), t["steps"].to_numpy()
            k = int(done[r, a])
            after_gain = gain[k:]
            ends = np.cumsum(steps)[k:] - at[r, a]  # real steps after the change, per trial
            ma = stats.moving_average(after_gain, w, full_only=True)
            hit = np.flatnonzero(ma >= levels[a])
            censored = hit.size == 0
            rows.append(
                {
                    "run": r,
                    "agent": a,
                    "steps_at_change": int(at[r, a]),
                    "trials_before": k,
                    "gain_before": float(gain[:k][-w:].mean()) if k else np.nan,
                    "gain_after": float(after_gain.mean()) if after_gain.size else np.nan,
                    "trials_after": int(after_gain.size),
                    "recovery_steps": float(ends[-1] if censored else ends[hit[0]])
                    if ends.size
                    else np.nan,
                    "censored": bool(censored),
                }
            )
    return pd.DataFrame(rows)
