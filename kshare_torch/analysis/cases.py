"""The numbers behind the paper's figures that are not claims, by case name.

`kshare_torch.analysis.claims` tests the claims; this module computes what the report's
figure sections print beside them: the summed trials and real steps to plateau of Fig. 8,
the imaginary steps of Fig. 6, agent 1's visits of Fig. 7, the visited cells of Fig. 13,
and why trial mode ends where it does against step mode. Every function returns per-run
values (or their bootstrap intervals); the report only formats them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from kshare_torch.analysis import stats
from kshare_torch.analysis.claims import case1_levels

PLATEAU_CASES = ("case1", "case2", "case3", "case4", "case5", "case6")
"""The cases of Fig. 8 (trials and real steps to plateau)."""
TRIAL_MODE_CASES = (3, 6)
"""The cases `kshare reproduce` also runs in trial mode."""
MODE_PAIRS = tuple((f"case{c}", f"case{c}_trial") for c in TRIAL_MODE_CASES)
"""The folders of the cases run in both modes: (step mode, trial mode)."""
FIG6_TRIAL_CASES = tuple(trial for _, trial in MODE_PAIRS)
"""Fig. 6 is drawn from these trial-mode runs, where the imaginary steps are the learner's
choice; in step mode their ratio to real steps is fixed near (1 - p) / p by construction."""
EARLY_SNAPSHOTS = (1, 3, 10)
"""Visit snapshots early enough that Fig. 13 shows the model being built from one, two or
four sides, before the visits saturate: `kshare reproduce` records them on top of the usual
5%, 20% and 100% of the trials, and Fig. 13 shows them when a run recorded all of them."""


def snapshot_indices(
    snapshots: Sequence[int], k: int = 3, prefer: Sequence[int] | None = EARLY_SNAPSHOTS
) -> list[int]:
    """Indices of the snapshot trials Fig. 13 shows.

    The trials of `prefer` (the early ones) when every one of them was recorded; otherwise
    k snapshot trials spread over the list (all of them when there are <= k).
    """
    snaps = [int(t) for t in snapshots]
    if prefer and all(t in snaps for t in prefer):
        return [snaps.index(t) for t in prefer]
    n = len(snaps)
    if n <= k:
        return list(range(n))
    return sorted({int(round(i)) for i in np.linspace(0, n - 1, k)})


def plateau_table(
    runs: Mapping[str, Any], cases: Sequence[str] = PLATEAU_CASES
) -> list[dict] | None:
    """Per case: summed trials to plateau (mean over runs, 95% interval), censored agent-runs,
    and summed real steps until plateau (`stats.steps_to_plateau`; steps_mean, steps_low,
    steps_high).

    None when case 1 (which sets the levels) is missing.
    """
    levels = case1_levels(runs)
    if levels is None:
        return None
    rows = []
    for case in cases:
        if case not in runs:
            continue
        g = stats.gain_matrix(runs[case].trials)
        if g.shape[1] != levels.size:
            continue
        n, cens = stats.trials_to_plateau(g, levels)
        est, low, high = stats.bootstrap_ci(n.sum(axis=1))
        steps = stats.metric_matrix(runs[case].trials, "steps")
        st = stats.steps_to_plateau(g, steps, levels)[0].sum(axis=1)
        s_est, s_low, s_high = stats.bootstrap_ci(st)
        rows.append(
            {
                "case": case,
                "mean": est,
                "low": low,
                "high": high,
                "censored": int(cens.sum()),
                "agent_runs": int(cens.size),
                "trials": g.shape[-1],
                "steps_mean": s_est,
                "steps_low": s_low,
                "steps_high": s_high,
            }
        )
    return rows


def imaginary_per_real_step(run: Any, imaginary_total: np.ndarray) -> np.ndarray:
    """[R] accumulated imaginary steps per agent (`imaginary_total` of `stats.run_measures`)
    over the real steps per agent, both for the whole run."""
    steps = stats.metric_matrix(run.trials, "steps").sum(axis=-1).mean(axis=1)
    return imaginary_total / np.maximum(steps, 1)


def early_imaginary_steps(run: Any) -> np.ndarray:
    """[R] imaginary steps per real trial over the first `stats.EARLY_TRIALS` trials (mean
    over agents): what a trial-mode learner chose to plan."""
    early = stats.metric_matrix(run.trials, "imaginary_steps")
    return stats.early_gain(early).mean(axis=1)


def upper_left_share(run: Any, agent: int = 0) -> np.ndarray:
    """[R] share of an agent's real steps taken from cells above the diagonal y > x."""
    v = run.final["visits"]
    v = (v.numpy() if hasattr(v, "numpy") else np.asarray(v))[:, agent].astype(np.float64)
    w = int(run.config["width"])
    s = np.arange(v.shape[-1])
    above = (s // w) > (s % w)
    return (v * above).sum(axis=1) / np.maximum(v.sum(axis=1), 1)


def visited_shares(run: Any) -> tuple[list[int], np.ndarray]:
    """(snapshot trials [K], [R, K] share of cells visited by any agent by each snapshot)."""
    va = run.final["visits_at"]
    va = (va.numpy() if hasattr(va, "numpy") else np.asarray(va)).sum(axis=1)  # [R, K, S]
    return [int(t) for t in run.final["snapshot_trials"]], (va > 0).mean(axis=-1)


# ----------------------------------------------------------------------------- step vs trial

MODE_MEASURES = ("gain", "steps", "puddles", "imaginary", "coverage")
"""The measures of `mode_measures`, in the order the report gives them."""
COMPLETE_COVERAGE = 0.99
"""A model that covers this share of the state-action pairs counts as complete."""


def _late_per_run(run: Any, column: str) -> np.ndarray:
    """[R, A, T'] of a trials column over the last FINAL_FRACTION of the trials."""
    m = stats.metric_matrix(run.trials, column)
    return m[..., int(round((1 - stats.FINAL_FRACTION) * m.shape[-1])) :]


def mode_measures(run: Any) -> dict[str, np.ndarray]:
    """Per run [R], over the last FINAL_FRACTION of the trials (where final gain is taken):
    gain, real steps per trial and puddle hits per trial (means over agents and trials),
    imaginary steps per real step, and the model's coverage at the last trial."""
    steps = _late_per_run(run, "steps")
    return {
        "gain": _late_per_run(run, "gain").mean(axis=(1, 2)),
        "steps": steps.mean(axis=(1, 2)),
        "puddles": _late_per_run(run, "puddle_hits").mean(axis=(1, 2)),
        "imaginary": _late_per_run(run, "imaginary_steps").sum(axis=(1, 2))
        / np.maximum(steps.sum(axis=(1, 2)), 1),
        "coverage": stats.metric_matrix(run.trials, "coverage")[..., -1].mean(axis=1),
    }


@dataclass(frozen=True)
class ModeComparison:
    """One case run in both modes, over the last FINAL_FRACTION of the trials.

    step_means, trial_means: measure -> mean over runs of `mode_measures` in each mode;
    diffs: measure -> trial - step (estimate, low, high), paired by run; directions:
    measure -> `stats.interval_direction` of the difference; complete: both modes' models
    cover at least COMPLETE_COVERAGE, so coverage cannot explain a difference there.
    """

    step: str
    trial: str
    step_means: dict[str, float]
    trial_means: dict[str, float]
    diffs: dict[str, tuple[float, float, float]]
    directions: dict[str, int]
    complete: bool


def mode_comparisons(runs: Mapping[str, Any]) -> list[ModeComparison]:
    """Step against trial mode for each case of MODE_PAIRS loaded in both modes."""
    out = []
    for step, trial in MODE_PAIRS:
        if step not in runs or trial not in runs:
            continue
        ms, mt = mode_measures(runs[step]), mode_measures(runs[trial])
        diffs = {k: stats.bootstrap_diff_ci(mt[k], ms[k]) for k in MODE_MEASURES}
        out.append(
            ModeComparison(
                step=step,
                trial=trial,
                step_means={k: ms[k].mean() for k in MODE_MEASURES},
                trial_means={k: mt[k].mean() for k in MODE_MEASURES},
                diffs=diffs,
                directions={k: stats.interval_direction(d) for k, d in diffs.items()},
                complete=min(ms["coverage"].mean(), mt["coverage"].mean()) >= COMPLETE_COVERAGE,
            )
        )
    return out
