"""The generic measures of SPEC section 5 and their bootstrap intervals, as pure functions.

Everything here works on `trials.csv` DataFrames (see docs/run_folder.md) or on the dense
arrays built from them: `g[runs, agents, T]`, T real trials per agent. Intervals are
percentile bootstraps over runs, the unit of replication (runs are independent seeds; the
agents of one run interact through sharing and are not independent). The paper's claims
(SPEC section 6), which name its cases, are in `kshare_torch.analysis.claims`.

Examples:
    >>> from tests.fixtures import make_synthetic_run
    >>> run = make_synthetic_run(n_runs=3, n_agents=2, n_trials=40)
    >>> g = gain_matrix(run.trials)
    >>> g.shape
    (3, 2, 40)
    >>> final_gain(g).shape
    (3, 2)
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd

FINAL_FRACTION = 0.2
"""Final gain: the mean over the last 20% of real trials (SPEC 5)."""
EARLY_TRIALS = 50
"""Early gain: the mean over the first 50 real trials (SPEC 5)."""
PLATEAU_WINDOW = 20
"""Trials to plateau: the trailing moving-average window (SPEC 5)."""
PLATEAU_FRACTION = 0.9
"""Trials to plateau: the level is 90% of case 1's final gain (SPEC 5)."""
COVERAGE_TRIALS = (1, 2, 3, 5, 10)
"""Early coverage: agent 1's model coverage at the end of these (1-based) real trials."""
COVERAGE_LEVELS = (0.9, 0.99)
"""Trials (and real steps) until the model's coverage first reaches these shares."""


# ----------------------------------------------------------------------------- matrices


def metric_matrix(trials: pd.DataFrame, column: str = "gain") -> np.ndarray:
    """One column of a trials table as a dense float array.

    Args:
        trials: long table with columns `run, agent, trial, <column>`; every (run, agent)
            has the same number of trials.
    Returns:
        [runs, agents, T] float64, runs and agents in sorted order, trial t at index t.
    """
    # Run folders are written in this order already; skip the sort (the costly part when
    # the report asks for a column dozens of times) when a check finds it so.
    df = (
        trials
        if _is_sorted(trials)
        else trials.sort_values(["run", "agent", "trial"], kind="stable")
    )
    n_runs = df["run"].nunique()
    n_agents = df["agent"].nunique()
    n = len(df)
    if n_runs * n_agents == 0 or n % (n_runs * n_agents):
        raise ValueError(
            f"trials table is not rectangular: {n} rows for {n_runs} runs x {n_agents} agents"
        )
    return df[column].to_numpy(dtype=np.float64).reshape(n_runs, n_agents, -1)


def _is_sorted(trials: pd.DataFrame) -> bool:
    """Whether the rows are in (run, agent, trial) order (then a stable sort keeps them)."""
    r, a, t = (np.diff(trials[c].to_numpy()) for c in ("run", "agent", "trial"))
    return bool(np.all((r > 0) | ((r == 0) & ((a > 0) | ((a == 0) & (t >= 0))))))


def gain_matrix(trials: pd.DataFrame) -> np.ndarray:
    """Gain per trial, [runs, agents, T] (see `metric_matrix`)."""
    return metric_matrix(trials, "gain")


def final_gain(g: np.ndarray, fraction: float = FINAL_FRACTION) -> np.ndarray:
    """Mean of the last `fraction` of trials: g [R, A, T] -> [R, A] (at least one trial)."""
    k = max(1, math.ceil(fraction * g.shape[-1]))
    return g[..., -k:].mean(axis=-1)


def early_gain(g: np.ndarray, n: int = EARLY_TRIALS) -> np.ndarray:
    """Mean of the first n trials (all of them when T < n): g [R, A, T] -> [R, A]."""
    return g[..., :n].mean(axis=-1)


def moving_average(g: np.ndarray, window: int = 20, full_only: bool = False) -> np.ndarray:
    """Trailing moving average along the last axis, same shape as g.

    Entry t averages trials max(0, t - window + 1) .. t. Before a full window the average
    is over the trials so far, or NaN when `full_only` (trials to plateau uses full windows,
    so one lucky early trial cannot count as a plateau).
    """
    c = np.cumsum(g, axis=-1, dtype=np.float64)
    out = c.copy()
    out[..., window:] = c[..., window:] - c[..., :-window]
    t = np.arange(g.shape[-1])
    out = out / np.minimum(t + 1, window)
    if full_only:
        out[..., : window - 1] = np.nan
    return out


def plateau_levels(g_case1: np.ndarray, fraction: float = PLATEAU_FRACTION) -> np.ndarray:
    """The plateau level per agent: fraction x case 1's final gain, mean over runs.

    g_case1 [R, A, T] -> [A]. This assumes a positive final gain (reaching the goal is worth
    far more than the puddles cost on a good route), as in the paper's figures.
    """
    return fraction * final_gain(g_case1).mean(axis=0)


def trials_to_plateau(
    g: np.ndarray, level: np.ndarray, window: int = PLATEAU_WINDOW
) -> tuple[np.ndarray, np.ndarray]:
    """First real trial at which the trailing `window`-trial average of gain reaches `level`.

    Args:
        g: [R, A, T] gains.
        level: [A] the level of each agent (`plateau_levels`).
    Returns:
        (n [R, A] int, censored [R, A] bool): n is a 1-based count of trials (so at least
        `window`); an agent that never reaches its level is censored and gets n = T.
    """
    ma = moving_average(g, window, full_only=True)
    reached = ma >= np.asarray(level, dtype=np.float64)[None, :, None]  # NaN compares False
    censored = ~reached.any(axis=-1)
    n = np.where(censored, g.shape[-1], reached.argmax(axis=-1) + 1)
    return n.astype(np.int64), censored


def steps_to_plateau(
    g: np.ndarray, steps: np.ndarray, level: np.ndarray, window: int = PLATEAU_WINDOW
) -> tuple[np.ndarray, np.ndarray]:
    """Real steps until plateau: the real steps of the trials that `trials_to_plateau` counts.

    Args:
        g, steps: [R, A, T] gains and real steps per trial.
        level: [A] the level of each agent (`plateau_levels`).
    Returns:
        (n [R, A] float, censored [R, A] bool): n sums `steps` over trials 1 .. N, N the
        agent's trials to plateau (the trial at which the trailing average first reaches the
        level included); a censored agent gets all its real steps (a lower bound).
    """
    n_trials, censored = trials_to_plateau(g, level, window)
    return _sum_first(steps, n_trials), censored


def _sum_first(x: np.ndarray, n: np.ndarray) -> np.ndarray:
    """x [R, A, T], n [R, A] 1-based counts -> [R, A] sum of x over the first n trials."""
    c = np.cumsum(np.asarray(x, dtype=np.float64), axis=-1)
    return np.take_along_axis(c, (np.asarray(n, dtype=np.int64) - 1)[..., None], axis=-1)[..., 0]


def coverage_at(
    cov: np.ndarray, trials: tuple[int, ...] = COVERAGE_TRIALS
) -> dict[int, np.ndarray]:
    """Coverage at the end of given 1-based real trials: cov [R, A, T] -> {t: [R, A]}.

    Trials beyond T are left out.
    """
    return {t: cov[..., t - 1] for t in trials if 1 <= t <= cov.shape[-1]}


def trials_to_coverage(cov: np.ndarray, share: float) -> tuple[np.ndarray, np.ndarray]:
    """First 1-based real trial at whose end the coverage reaches `share`.

    cov [R, A, T] -> (n [R, A] int, censored [R, A] bool); never reached: censored, n = T.
    """
    reached = np.asarray(cov) >= share
    censored = ~reached.any(axis=-1)
    n = np.where(censored, cov.shape[-1], reached.argmax(axis=-1) + 1)
    return n.astype(np.int64), censored


def steps_to_coverage(
    cov: np.ndarray, steps: np.ndarray, share: float
) -> tuple[np.ndarray, np.ndarray]:
    """Real steps until the coverage reaches `share`: steps summed over trials 1 .. N,
    N = `trials_to_coverage` (included). Censored agents get all their steps (a lower bound).

    cov, steps [R, A, T] -> (n [R, A] float, censored [R, A] bool).
    """
    n, censored = trials_to_coverage(cov, share)
    return _sum_first(steps, n), censored


def level_key(share: float) -> str:
    """0.9 -> "90", 0.99 -> "99" (the keys of `run_measures`)."""
    return f"{share * 100:.10g}".replace(".", "_")


# ----------------------------------------------------------------------------- bootstrap


def _boot_indices(n: int, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    return rng.integers(0, n, size=(n_boot, n))


def _apply_stat(stat: Callable, x: np.ndarray) -> np.ndarray:
    """stat over the last axis of x [n_boot, n] -> [n_boot]; vectorised when stat takes axis."""
    try:
        return np.asarray(stat(x, axis=-1), dtype=np.float64)
    except TypeError:
        return np.array([stat(row) for row in x], dtype=np.float64)


def bootstrap_ci(
    values: np.ndarray,
    stat: Callable = np.mean,
    n_boot: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """Percentile bootstrap interval of `stat` over runs.

    Args:
        values: [R] one number per run.
    Returns:
        (estimate, low, high): stat(values) and the (1-level)/2, (1+level)/2 percentiles of
        stat over `n_boot` resamples of the runs with replacement.
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.size == 0:
        return (math.nan, math.nan, math.nan)
    rng = np.random.default_rng(seed)
    boots = _apply_stat(stat, v[_boot_indices(v.size, n_boot, rng)])
    q = (1 - level) / 2
    low, high = np.quantile(boots, [q, 1 - q])
    return float(stat(v)), float(low), float(high)


def bootstrap_diff_ci(
    a: np.ndarray,
    b: np.ndarray,
    paired: bool | None = None,
    n_boot: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """Percentile bootstrap interval of mean(a) - mean(b), a [Ra] and b [Rb] per run.

    paired=None (default) pairs the runs whenever Ra == Rb: run i of every case draws its
    random streams from the same seed and run index (common random numbers), so run i of
    case A and run i of case B are matched; resampling the run indices jointly keeps that
    pairing and gives the interval of the paired design (never wider than it should be when
    the pairs correlate, about the same when they do not). paired=False resamples the runs
    of each case independently, the right choice for cases run with different seeds.
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    b = np.asarray(b, dtype=np.float64).reshape(-1)
    if a.size == 0 or b.size == 0:
        return (math.nan, math.nan, math.nan)
    if paired is None:
        paired = a.size == b.size
    if paired and a.size != b.size:
        raise ValueError(f"paired bootstrap needs equal run counts, got {a.size} and {b.size}")
    rng = np.random.default_rng(seed)
    if paired:
        d = a - b
        boots = d[_boot_indices(d.size, n_boot, rng)].mean(axis=-1)
    else:
        boots = a[_boot_indices(a.size, n_boot, rng)].mean(axis=-1) - b[
            _boot_indices(b.size, n_boot, rng)
        ].mean(axis=-1)
    q = (1 - level) / 2
    low, high = np.quantile(boots, [q, 1 - q])
    return float(a.mean() - b.mean()), float(low), float(high)


def interval_direction(ci: tuple[float, float, float]) -> int:
    """-1, 0 or 1: the interval (estimate, low, high) lies below 0, holds 0 (or is NaN), or
    lies above 0. An interval that does not hold 0 separates the two means."""
    return -1 if ci[2] < 0 else 1 if ci[1] > 0 else 0


def bootstrap_band(
    curves: np.ndarray, n_boot: int = 1000, level: float = 0.95, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pointwise percentile bootstrap band of the mean curve over runs.

    curves [R, T] -> (mean [T], low [T], high [T]). Vectorised: a resample is a vector of
    multinomial counts over the runs, so all resampled means are one [n_boot, R] @ [R, T]
    product, without materialising [n_boot, R, T].
    """
    c = np.asarray(curves, dtype=np.float64)
    n = c.shape[0]
    rng = np.random.default_rng(seed)
    w = rng.multinomial(n, np.full(n, 1.0 / n), size=n_boot) / n  # [n_boot, R]
    boots = w @ c  # [n_boot, T]
    q = (1 - level) / 2
    low, high = np.quantile(boots, [q, 1 - q], axis=0)
    return c.mean(axis=0), low, high


# ----------------------------------------------------------------------------- per-run measures


def run_measures(run: Any, levels: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The per-run numbers behind the figures and claims of one case.

    Returns a dict of [R] arrays (mean or sum over agents within a run):
    final_gain, early_gain, agent1_early_gain, agent1_final_gain, early_coverage (agent 1's
    mean coverage over the first EARLY_TRIALS trials), final_coverage (agent 1's at the last
    trial), imaginary_total (accumulated imaginary steps per agent at the end); and, when
    `levels` [A] is given, plateau_sum (trials to plateau summed over agents),
    plateau_censored (censored agents per run) and steps_plateau_sum (real steps until
    plateau, `steps_to_plateau`, summed over agents).

    Early coverage: agent1_coverage_at{t} (agent 1's coverage at the end of real
    trial t, t in COVERAGE_TRIALS, t <= T), and for each share in COVERAGE_LEVELS (key
    "90", "99"): agent1_trials_to_cov{key}, agent1_steps_to_cov{key} (agent 1's real trials
    and real steps until that coverage) and agent1_cov{key}_censored (1 when never reached:
    the trials and steps are then lower bounds).
    """
    g = gain_matrix(run.trials)
    out = {
        "final_gain": final_gain(g).mean(axis=1),
        "early_gain": early_gain(g).mean(axis=1),
        "agent1_final_gain": final_gain(g)[:, 0],
        "agent1_early_gain": early_gain(g)[:, 0],
    }
    if "coverage" in run.trials:
        cov = metric_matrix(run.trials, "coverage")
        out["early_coverage"] = cov[:, 0, :EARLY_TRIALS].mean(axis=-1)
        out["final_coverage"] = cov[:, 0, -1]
        for t, c in coverage_at(cov).items():
            out[f"agent1_coverage_at{t}"] = c[:, 0]
        if "steps" in run.trials:
            steps = metric_matrix(run.trials, "steps")
            for share in COVERAGE_LEVELS:
                key = level_key(share)
                n, cens = trials_to_coverage(cov, share)
                out[f"agent1_trials_to_cov{key}"] = n[:, 0].astype(np.float64)
                out[f"agent1_steps_to_cov{key}"] = steps_to_coverage(cov, steps, share)[0][:, 0]
                out[f"agent1_cov{key}_censored"] = cens[:, 0].astype(np.int64)
    if "imaginary_steps" in run.trials:
        im = metric_matrix(run.trials, "imaginary_steps")
        out["imaginary_total"] = im.sum(axis=-1).mean(axis=1)
    if levels is not None and len(levels) == g.shape[1]:
        n, cens = trials_to_plateau(g, levels)
        out["plateau_sum"] = n.sum(axis=1).astype(np.float64)
        out["plateau_censored"] = cens.sum(axis=1)
        if "steps" in run.trials:
            st = steps_to_plateau(g, metric_matrix(run.trials, "steps"), levels)[0]
            out["steps_plateau_sum"] = st.sum(axis=1)
    return out


def point_measures(run: Any, levels: np.ndarray | None = None) -> pd.DataFrame:
    """The per-run measures of one run folder, as `kshare sweep` and the studies tabulate
    them: one row per run with run, early_gain, final_gain (means over agents),
    trials_to_plateau, plateau_censored and steps_to_plateau (sums over agents; censored
    agents count all their trials and steps). The plateau levels [A] are the folder's own
    (`plateau_levels` of its gains) unless `levels` is given."""
    g = gain_matrix(run.trials)
    levels = plateau_levels(g) if levels is None else levels
    n, censored = trials_to_plateau(g, levels)
    steps = steps_to_plateau(g, metric_matrix(run.trials, "steps"), levels)[0]
    return pd.DataFrame(
        {
            "run": np.sort(run.trials["run"].unique()),
            "early_gain": early_gain(g).mean(axis=1),
            "final_gain": final_gain(g).mean(axis=1),
            "trials_to_plateau": n.sum(axis=1),
            "plateau_censored": censored.sum(axis=1),
            "steps_to_plateau": steps.sum(axis=1),
        }
    )
