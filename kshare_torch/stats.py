"""Measures of SPEC section 5 and the claim checks of section 6, as pure functions.

Everything here works on `trials.csv` DataFrames (see docs/run_folder.md) or on the dense
arrays built from them: `g[runs, agents, T]`, T real trials per agent. Intervals are
percentile bootstraps over runs, the unit of replication (runs are independent seeds; the
agents of one run interact through sharing and are not independent).

Examples:
    >>> run = make_synthetic_run(n_runs=3, n_agents=2, n_trials=40)
    >>> g = gain_matrix(run.trials)
    >>> g.shape
    (3, 2, 40)
    >>> final_gain(g).shape
    (3, 2)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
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
NONINFERIORITY_MARGIN = 0.05
"""Claim 1c: case 3's final gain may fall below case 1's by at most 5% of case 1's."""
OPTIMALITY_TOLERANCE = 0.05
"""Claim 5: the learned policy counts as optimal when the ratio's lower bound is >= 0.95."""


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
    df = trials if _is_sorted(trials) else trials.sort_values(["run", "agent", "trial"],
                                                              kind="stable")
    n_runs = df["run"].nunique()
    n_agents = df["agent"].nunique()
    n = len(df)
    if n_runs * n_agents == 0 or n % (n_runs * n_agents):
        raise ValueError(
            f"trials table is not rectangular: {n} rows for {n_runs} runs x {n_agents} agents")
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


def trials_to_plateau(g: np.ndarray, level: np.ndarray, window: int = PLATEAU_WINDOW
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


# ----------------------------------------------------------------------------- bootstrap


def _boot_indices(n: int, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    return rng.integers(0, n, size=(n_boot, n))


def _apply_stat(stat: Callable, x: np.ndarray) -> np.ndarray:
    """stat over the last axis of x [n_boot, n] -> [n_boot]; vectorised when stat takes axis."""
    try:
        return np.asarray(stat(x, axis=-1), dtype=np.float64)
    except TypeError:
        return np.array([stat(row) for row in x], dtype=np.float64)


def bootstrap_ci(values: np.ndarray, stat: Callable = np.mean, n_boot: int = 2000,
                 level: float = 0.95, seed: int = 0) -> tuple[float, float, float]:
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


def bootstrap_diff_ci(a: np.ndarray, b: np.ndarray, paired: bool | None = None,
                      n_boot: int = 2000, level: float = 0.95, seed: int = 0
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
        boots = (a[_boot_indices(a.size, n_boot, rng)].mean(axis=-1)
                 - b[_boot_indices(b.size, n_boot, rng)].mean(axis=-1))
    q = (1 - level) / 2
    low, high = np.quantile(boots, [q, 1 - q])
    return float(a.mean() - b.mean()), float(low), float(high)


def bootstrap_band(curves: np.ndarray, n_boot: int = 1000, level: float = 0.95, seed: int = 0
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
    `levels` [A] is given, plateau_sum (trials to plateau summed over agents) and
    plateau_censored (censored agents per run).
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
    if "imaginary_steps" in run.trials:
        im = metric_matrix(run.trials, "imaginary_steps")
        out["imaginary_total"] = im.sum(axis=-1).mean(axis=1)
    if levels is not None and len(levels) == g.shape[1]:
        n, cens = trials_to_plateau(g, levels)
        out["plateau_sum"] = n.sum(axis=1).astype(np.float64)
        out["plateau_censored"] = cens.sum(axis=1)
    return out


def case1_levels(runs: Mapping[str, Any]) -> np.ndarray | None:
    """Plateau levels [A] from case 1, or None when case 1 is missing."""
    if "case1" not in runs:
        return None
    return plateau_levels(gain_matrix(runs["case1"].trials))


# ----------------------------------------------------------------------------- claims


@dataclass
class Claim:
    """One tested statement of SPEC section 6.

    number: the SPEC claim (1-5); part: its sub-statement ("a", "b", ...); a claim holds when
    all its parts hold. estimate, low, high: the statistic and its 95% bootstrap interval
    over runs (NaN when not evaluated). holds: True / False, or None for "not evaluated"
    (a case it needs is missing). rule: the decision rule in words. detail: what was
    compared, or why it was not evaluated.
    """

    number: int
    text: str
    estimate: float
    low: float
    high: float
    holds: bool | None
    detail: str
    part: str = ""
    rule: str = ""

    @property
    def label(self) -> str:
        return f"{self.number}{self.part}"


RULE_ABOVE = "A above B: the 95% interval of mean(A) - mean(B) lies above 0"
RULE_BELOW = "A below B: the 95% interval of mean(A) - mean(B) lies below 0"
RULE_NONINF = ("A at least as high as B (non-inferiority): the lower bound of the 95% interval "
               "of mean(A) - mean(B) is above -{m:.0%} of mean(B)")
RULE_OPT = ("near optimal: the lower bound of the 95% interval of the mean ratio is at least "
            "{t:.2f}")


def _not_evaluated(number: int, part: str, text: str, rule: str, why: str) -> Claim:
    return Claim(number, text, math.nan, math.nan, math.nan, None, why, part, rule)


def _compare(number: int, part: str, text: str, measures: Mapping[str, dict], key: str,
             a: str, b: str, direction: str, n_boot: int, seed: int,
             margin: float = NONINFERIORITY_MARGIN) -> Claim:
    """A claim about mean(measure of case a) - mean(measure of case b), over runs."""
    rule = {"above": RULE_ABOVE, "below": RULE_BELOW,
            "noninf": RULE_NONINF.format(m=margin)}[direction]
    missing = [c for c in (a, b) if c not in measures or key not in measures[c]]
    if missing:
        return _not_evaluated(number, part, text, rule,
                              f"not evaluated: {', '.join(missing)} missing {key}")
    va, vb = measures[a][key], measures[b][key]
    est, low, high = bootstrap_diff_ci(va, vb, n_boot=n_boot, seed=seed)
    if direction == "above":
        holds = low > 0
    elif direction == "below":
        holds = high < 0
    else:
        holds = low > -margin * abs(float(np.mean(vb)))
    pairing = "paired by run" if va.size == vb.size else "independent runs"
    detail = (f"{key}: {a} {np.mean(va):.4g} vs {b} {np.mean(vb):.4g}, "
              f"{a} - {b} ({va.size} vs {vb.size} runs, {pairing})")
    return Claim(number, text, est, low, high, bool(holds), detail, part, rule)


def evaluate_claims(runs: Mapping[str, Any], optimality: pd.DataFrame | None = None,
                    n_boot: int = 2000, seed: int = 0,
                    margin: float = NONINFERIORITY_MARGIN,
                    tolerance: float = OPTIMALITY_TOLERANCE) -> list[Claim]:
    """Test SPEC section 6's claims 1-5 on loaded runs; every verdict is computed from data.

    Args:
        runs: case name ("case1" .. "case9") -> Run (fields config, trials, final, summary).
        optimality: the table of `kshare_torch.report.optimality_table` (columns case, run,
            agent, value_ratio, gain_ratio), or None: claim 5 is then not evaluated.
    Returns:
        one Claim per sub-statement, in SPEC order. A missing case makes the parts that
        need it "not evaluated" (holds None); nothing raises.
    """
    levels = case1_levels(runs)
    measures = {name: run_measures(run, levels) for name, run in runs.items()}
    c = []

    def cmp(number, part, text, key, a, b, direction):
        c.append(_compare(number, part, text, measures, key, a, b, direction, n_boot, seed,
                          margin))

    t1 = "the proposed method (case 3) needs fewer real trials than Q-learning (case 1)"
    cmp(1, "a", t1 + ": smaller summed trials to plateau", "plateau_sum", "case3", "case1",
        "below")
    cmp(1, "b", t1 + ": higher early gain", "early_gain", "case3", "case1", "above")
    cmp(1, "c", "case 3's final gain is at least as high as case 1's", "final_gain", "case3",
        "case1", "noninf")
    cmp(2, "a", "Dyna-Q (case 2) rises fast: early gain above case 1", "early_gain", "case2",
        "case1", "above")
    cmp(2, "b", "Dyna-Q settles lower: final gain below case 1", "final_gain", "case2",
        "case1", "below")
    cmp(2, "c", "Dyna-Q settles lower: final gain below case 3", "final_gain", "case2",
        "case3", "below")
    steps = [("case4", "case3"), ("case5", "case4"), ("case6", "case5")]
    for i, (a, b) in enumerate(steps):
        cmp(3, "abc"[i], f"sharing speeds learning: summed trials to plateau, {a} below {b}",
            "plateau_sum", a, b, "below")
    for i, (a, b) in enumerate(steps):
        cmp(3, "def"[i], f"sharing speeds learning: early gain, {a} above {b}", "early_gain",
            a, b, "above")
    for i, (a, b) in enumerate([("case8", "case7"), ("case9", "case8")]):
        cmp(4, "ab"[i], f"a shared model from more sides is complete sooner: agent 1's early "
            f"coverage, {a} above {b}", "early_coverage", a, b, "above")
    for i, (a, b) in enumerate([("case8", "case7"), ("case9", "case8")]):
        cmp(4, "cd"[i], f"so agent 1 learns faster: agent 1's early gain, {a} above {b}",
            "agent1_early_gain", a, b, "above")
    c.extend(_optimality_claims(optimality, n_boot, seed, tolerance))
    return c


def _optimality_claims(optimality: pd.DataFrame | None, n_boot: int, seed: int,
                       tolerance: float, case: str = "case3") -> list[Claim]:
    rule = RULE_OPT.format(t=1 - tolerance)
    parts = [("a", "value_ratio", "case 3's learned greedy policy is optimal: V_pi(start) / "
              "V*(start), mean over agents"),
             ("b", "gain_ratio", "case 3's learned policy is optimal: expected gain of its "
              "epsilon-greedy policy / that of the optimal epsilon-greedy policy")]
    out = []
    for part, col, text in parts:
        if optimality is None or col not in optimality or not (optimality["case"] == case).any():
            out.append(_not_evaluated(5, part, text, rule,
                                      f"not evaluated: no optimality table for {case}"))
            continue
        per_run = (optimality[optimality["case"] == case].groupby("run")[col].mean()
                   .sort_index().to_numpy())
        est, low, high = bootstrap_ci(per_run, n_boot=n_boot, seed=seed)
        holds = bool(low >= 1 - tolerance)
        out.append(Claim(5, text, est, low, high, holds,
                         f"{col} of {case}, {per_run.size} runs", part, rule))
    return out


def claim_verdicts(claims: list[Claim]) -> dict[int, bool | None]:
    """Verdict per SPEC claim: True when all parts hold, False when any part fails, None when
    no part fails but some are not evaluated."""
    out: dict[int, bool | None] = {}
    for n in sorted({c.number for c in claims}):
        hs = [c.holds for c in claims if c.number == n]
        out[n] = False if False in hs else (None if None in hs else True)
    return out


# ----------------------------------------------------------------------------- synthetic runs


@dataclass
class SyntheticRun:
    """A stand-in with the fields of `kshare_torch.runs.Run`, for tests and examples."""

    path: Path
    config: dict
    trials: pd.DataFrame
    final: dict
    summary: dict = field(default_factory=dict)


def make_synthetic_run(n_runs: int = 4, n_agents: int = 8, n_trials: int = 100,
                       final: float = 4.0, start: float = -2.0, tau: float = 20.0,
                       noise: float = 0.3, coverage_tau: float = 10.0,
                       imaginary_per_trial: int = 100, width: int = 6, height: int = 5,
                       learner: str = "proposed", groups: list[int] | None = None,
                       seed: int = 0, name: str = "synthetic") -> SyntheticRun:
    """A run whose gain curve is start + (final - start)(1 - exp(-t / tau)) plus noise.

    `final`, `start`, `tau` may also be per-agent sequences. The final state holds random
    small Q-tables and visit counts of the documented shapes; `snapshot_trials` are three
    trials spread over the run.
    """
    import torch

    rng = np.random.default_rng(seed)
    t = np.arange(n_trials)

    def per_agent(x):
        return np.broadcast_to(np.asarray(x, dtype=np.float64), (n_agents,))[None, :, None]

    f, s0, ta = per_agent(final), per_agent(start), per_agent(tau)
    g = s0 + (f - s0) * (1 - np.exp(-t / ta)) + noise * rng.standard_normal(
        (n_runs, n_agents, n_trials))
    steps = np.maximum(1, (200.0 / np.maximum(g + 3.0, 0.5))).astype(np.int64)
    cov = np.broadcast_to(1 - np.exp(-(t + 1) / coverage_tau), g.shape)
    r, a, tt = np.meshgrid(np.arange(n_runs), np.arange(n_agents), t, indexing="ij")
    trials = pd.DataFrame({
        "run": r.ravel(), "agent": a.ravel(), "trial": tt.ravel(),
        "steps": steps.ravel(), "return": (g * steps).ravel(), "gain": g.ravel(),
        "puddle_hits": np.zeros(g.size, dtype=np.int64),
        "reached_goal": np.ones(g.size, dtype=np.int64),
        "imaginary_steps": np.full(g.size, imaginary_per_trial, dtype=np.int64),
        "coverage": cov.ravel(),
    })
    n_states = width * height
    snaps = sorted({max(1, n_trials // 10), max(1, n_trials // 2), n_trials})
    gen = torch.Generator().manual_seed(seed)
    final_state = {
        "q": torch.rand(n_runs, n_agents, n_states, 4, generator=gen),
        "visits": torch.randint(0, 50, (n_runs, n_agents, n_states), generator=gen),
        "visits_at": torch.cumsum(
            torch.randint(0, 10, (n_runs, n_agents, len(snaps), n_states), generator=gen),
            dim=2),
        "snapshot_trials": snaps,
        "model": {},
    }
    agents = [[0, 0, width - 1, height - 1] for _ in range(n_agents)]
    config = {
        "learner": learner, "runs": n_runs, "trials": n_trials, "seed": seed,
        "agents": agents, "groups": list(groups if groups is not None else range(n_agents)),
        "width": width, "height": height, "snapshot_trials": snaps,
        "gamma": 0.95, "epsilon": 0.1, "map": "synthetic", "slip": 0.2,
        "versions": {"kshare_torch": "0.1.0", "torch": "synthetic"},
    }
    summary = {"wall_seconds": 1.5, "ticks": int(steps.sum()), "real_steps": int(steps.sum()),
               "imaginary_steps": int(imaginary_per_trial * g.size), "complete": True}
    return SyntheticRun(Path(name), config, trials, final_state, summary)
