"""The paper's claims (SPEC section 6) tested on loaded runs, and its cases.

Unlike `kshare_torch.analysis.stats` (generic measures of any trials table), everything here knows
the paper's cases by name: their order (`CASE_ORDER`), case 1 as the plateau reference
(`case1_levels`), and which cases each claim compares (`evaluate_claims`). Every verdict is
computed from the data by a stated rule (`compare_runs`); nothing is typed in.

Examples:
    >>> from tests.fixtures import make_synthetic_run
    >>> runs = {"case1": make_synthetic_run(), "case3": make_synthetic_run(seed=3, tau=10.0)}
    >>> verdicts = claim_verdicts(evaluate_claims(runs))
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from kshare_torch.analysis.stats import (
    bootstrap_ci,
    bootstrap_diff_ci,
    gain_matrix,
    plateau_levels,
    run_measures,
)

CASE_ORDER = (
    "case1",
    "case2",
    "case3",
    "case4",
    "case5",
    "case6",
    "case7",
    "case8",
    "case9",
    "case10",
    "case3_trial",
    "case6_trial",
)
NONINFERIORITY_MARGIN = 0.05
"""Claim 1c: case 3's final gain may fall below case 1's by at most 5% of case 1's."""
OPTIMALITY_TOLERANCE = 0.05
"""Claim 5: the learned policy counts as optimal when the ratio's lower bound is >= 0.95."""
VERDICTS = ("holds", "not shown", "contradicted", "not evaluated")
"""A part's (and a claim's) verdict: its one-sided 95% bound lies on the claimed side
(holds), the bound on the other side lies beyond the claim's bar (contradicted), neither
(not shown: more runs could decide it), or a case it needs is missing."""
ONE_SIDED = 0.95
"""The one-sided level of the bounds that decide a directional part: the 5th and 95th
percentiles of the bootstrap (the ends of its 90% two-sided interval)."""
POWER = 0.80
Z_ONE_SIDED, Z_POWER = 1.6448536269514722, 0.8416212335729143
"""Normal quantiles at ONE_SIDED and POWER: a one-sided paired test of an effect d with
per-run spread sd has that power at n = ((Z_ONE_SIDED + Z_POWER) sd / d)^2 runs."""


def ordered_cases(names: Sequence[str]) -> list[str]:
    """The paper's case order first, then any other names sorted."""
    known = [c for c in CASE_ORDER if c in names]
    return known + sorted(n for n in names if n not in CASE_ORDER)


def case1_levels(runs: Mapping[str, Any]) -> np.ndarray | None:
    """Plateau levels [A] from case 1, or None when case 1 is missing."""
    if "case1" not in runs:
        return None
    return plateau_levels(gain_matrix(runs["case1"].trials))


@dataclass
class Claim:
    """One tested statement of SPEC section 6.

    number: the SPEC claim (1-5); part: its sub-statement ("a", "b", ...); a claim holds when
    all its primary parts hold (`claim_verdicts`). estimate, low, high: the statistic and
    its two-sided 95% bootstrap interval over runs (NaN when not evaluated). verdict: one
    of VERDICTS, decided by the one-sided 95% bounds (`decide`). runs_needed: for a part
    not shown, the paired runs that would give 80% power at the observed effect (inf when
    the effect points away from the claim). rule: the decision rule in words. detail: what was
    compared, or why it was not evaluated. supporting: a part reported as supporting
    evidence only, which does not enter the claim's verdict (`claim_verdicts`): claim 3's
    adjacent steps and its parts in real steps, and claim 4's steps from case 7 to 8 to 9
    (which add agents as well as sides).
    measure, cases: the compared measure (a key of `stats.run_measures`, or a column of the
    optimality table) and the cases it compares, which the report uses to link the figure
    that draws it.
    """

    number: int
    text: str
    estimate: float
    low: float
    high: float
    verdict: str
    detail: str
    part: str = ""
    rule: str = ""
    supporting: bool = False
    measure: str = ""
    cases: tuple[str, ...] = ()
    runs_needed: float = math.nan

    @property
    def label(self) -> str:
        return f"{self.number}{self.part}"

    @property
    def holds(self) -> bool | None:
        """True when it holds, None when not evaluated, False otherwise (not shown or
        contradicted)."""
        return None if self.verdict == "not evaluated" else self.verdict == "holds"


RULE_ABOVE = (
    "A above B: holds when the one-sided 95% lower bound of mean(A) - mean(B) is above 0, "
    "contradicted when the one-sided 95% upper bound is below 0"
)
RULE_BELOW = (
    "A below B: holds when the one-sided 95% upper bound of mean(A) - mean(B) is below 0, "
    "contradicted when the one-sided 95% lower bound is above 0"
)
RULE_NONINF = (
    "A at least as high as B (non-inferiority): holds when the one-sided 95% lower bound of "
    "mean(A) - mean(B) is above -{m:.0%} of mean(B), contradicted when the one-sided 95% "
    "upper bound is below it"
)
RULE_OPT = (
    "near optimal: holds when the one-sided 95% lower bound of the mean ratio is at least "
    "{t:.2f}, contradicted when the one-sided 95% upper bound is below {t:.2f}"
)
RULE_TREND_BELOW = (
    "falls with the group size: holds when the one-sided 95% upper bound of the mean per-run "
    "slope against log2(group size) is below 0, contradicted when its lower bound is above 0"
)
RULE_TREND_ABOVE = (
    "rises with the group size: holds when the one-sided 95% lower bound of the mean per-run "
    "slope against log2(group size) is above 0, contradicted when its upper bound is below 0"
)


def decide(
    effect: float, lower: float, upper: float, side: int, spread: float
) -> tuple[str, float]:
    """The three-valued verdict of a directional part, and the runs for 80% power.

    effect: the estimate minus the claim's bar (0 for a difference, the margin or the
    tolerance otherwise); lower, upper: the one-sided 95% bounds minus the bar; side: +1
    (the claim says above the bar) or -1 (below); spread: the per-run standard deviation of
    the paired differences (or of the values, for a one-sample part).
    Returns (verdict, runs_needed): runs_needed only for "not shown" (NaN otherwise), inf
    when the observed effect lies on the far side of the bar.
    """
    if any(map(math.isnan, (effect, lower, upper))):
        return "not evaluated", math.nan
    if (lower > 0) if side > 0 else (upper < 0):
        return "holds", math.nan
    if (upper < 0) if side > 0 else (lower > 0):
        return "contradicted", math.nan
    if effect * side <= 0 or not spread > 0:
        return "not shown", math.inf
    return "not shown", float(math.ceil(((Z_ONE_SIDED + Z_POWER) * spread / effect) ** 2))


def _not_evaluated(
    number: int, part: str, text: str, rule: str, why: str, measure: str, cases: tuple[str, ...]
) -> Claim:
    nan = math.nan
    return Claim(
        number, text, nan, nan, nan, "not evaluated", why, part, rule, measure=measure, cases=cases
    )


def compare_runs(
    a: np.ndarray,
    b: np.ndarray,
    direction: str,
    margin: float = NONINFERIORITY_MARGIN,
    n_boot: int = 2000,
    seed: int = 0,
) -> tuple[float, float, float, str, float]:
    """mean(a) - mean(b) over runs (a, b [R] per run), its two-sided 95% bootstrap interval
    (`stats.bootstrap_diff_ci`, paired when the run counts match) and its verdict by the
    one-sided 95% bounds (`decide`).

    direction: "above" (the claim: above 0), "below" (below 0) or "noninf" (above
    -margin x |mean(b)|).
    Returns: (estimate, low, high, verdict, runs_needed).
    """
    if direction not in ("above", "below", "noninf"):
        raise ValueError(f"direction {direction!r}: choose above, below or noninf")
    est, low, high = bootstrap_diff_ci(a, b, n_boot=n_boot, seed=seed)
    level = 2 * ONE_SIDED - 1
    _, lower, upper = bootstrap_diff_ci(a, b, n_boot=n_boot, level=level, seed=seed)
    a, b = np.asarray(a, np.float64).reshape(-1), np.asarray(b, np.float64).reshape(-1)
    bar = -margin * abs(float(np.mean(b))) if direction == "noninf" and b.size else 0.0
    if a.size == b.size and a.size > 1:
        spread = float(np.std(a - b, ddof=1))
    else:
        spread = (
            float(np.sqrt(np.var(a, ddof=1) + np.var(b, ddof=1)))
            if min(a.size, b.size) > 1
            else 0.0
        )
    side = -1 if direction == "below" else 1
    verdict, runs = decide(est - bar, lower - bar, upper - bar, side, spread)
    return est, low, high, verdict, runs


def compare_claim(
    number: int,
    part: str,
    text: str,
    measures: Mapping[str, dict],
    key: str,
    a: str,
    b: str,
    direction: str,
    n_boot: int,
    seed: int,
    margin: float = NONINFERIORITY_MARGIN,
) -> Claim:
    """A claim about mean(measure `key` of case a) - mean(of case b), over runs, by the rule
    of `direction` (`compare_runs`); not evaluated when either case lacks the measure."""
    rule = {"above": RULE_ABOVE, "below": RULE_BELOW, "noninf": RULE_NONINF.format(m=margin)}[
        direction
    ]
    missing = [c for c in (a, b) if c not in measures or key not in measures[c]]
    if missing:
        why = f"not evaluated: {', '.join(missing)} missing {key}"
        return _not_evaluated(number, part, text, rule, why, key, (a, b))
    va, vb = measures[a][key], measures[b][key]
    est, low, high, verdict, runs = compare_runs(va, vb, direction, margin, n_boot, seed)
    pairing = "paired by run" if va.size == vb.size else "independent runs"
    detail = (
        f"{key}: {a} {np.mean(va):.4g} vs {b} {np.mean(vb):.4g}, "
        f"{a} - {b} ({va.size} vs {vb.size} runs, {pairing})"
    )
    return Claim(number, text, est, low, high, verdict, detail, part, rule, measure=key,
                 cases=(a, b), runs_needed=runs)  # fmt: skip


def evaluate_claims(
    runs: Mapping[str, Any],
    optimality: pd.DataFrame | None = None,
    n_boot: int = 2000,
    seed: int = 0,
    margin: float = NONINFERIORITY_MARGIN,
    tolerance: float = OPTIMALITY_TOLERANCE,
) -> list[Claim]:
    """Test SPEC section 6's claims 1-5 on loaded runs; every verdict is computed from data.

    Args:
        runs: case name ("case1" .. "case9") -> Run (fields config, trials, final, summary).
        optimality: the table of `kshare_torch.analysis.optimality.optimality_table`
            (columns case, run, agent, value_ratio, gain_ratio), or None: claim 5 is then not
            evaluated.
    Returns:
        one Claim per sub-statement, in SPEC order. A missing case makes the parts that
        need it "not evaluated" (holds None); nothing raises.
    """
    levels = case1_levels(runs)
    measures = {name: run_measures(run, levels) for name, run in runs.items()}
    c = []

    def cmp(number, part, text, key, a, b, direction):
        c.append(
            compare_claim(number, part, text, measures, key, a, b, direction, n_boot, seed, margin)
        )

    t1 = "the proposed method (case 3) needs fewer real trials than Q-learning (case 1)"
    cmp(1, "a", t1 + ": smaller summed trials to plateau", "plateau_sum", "case3", "case1", "below")
    cmp(1, "b", t1 + ": higher early gain", "early_gain", "case3", "case1", "above")
    cmp(
        1,
        "c",
        "case 3's final gain is at least as high as case 1's",
        "final_gain",
        "case3",
        "case1",
        "noninf",
    )
    cmp(
        2,
        "a",
        "Dyna-Q (case 2) rises fast: early gain above case 1",
        "early_gain",
        "case2",
        "case1",
        "above",
    )
    cmp(
        2,
        "b",
        "Dyna-Q settles lower: final gain below case 1",
        "final_gain",
        "case2",
        "case1",
        "below",
    )
    cmp(
        2,
        "c",
        "Dyna-Q settles lower: final gain below case 3",
        "final_gain",
        "case2",
        "case3",
        "below",
    )
    # Claim 3: the primary parts are case 6 against case 3 and the trend over cases 3-6;
    # the adjacent steps are supporting evidence.
    cmp(3, "a", "sharing speeds learning: summed trials to plateau, case6 below case3",
        "plateau_sum", "case6", "case3", "below")  # fmt: skip
    cmp(3, "b", "sharing speeds learning: early gain, case6 above case3", "early_gain",
        "case6", "case3", "above")  # fmt: skip
    group_cases = ("case3", "case4", "case5", "case6")
    c.append(trend_claim(3, "c", "the more agents share, the fewer trials to plateau: the "
                         "trend of summed trials to plateau over cases 3-6", runs, measures,
                         "plateau_sum", group_cases, "below", n_boot, seed))  # fmt: skip
    c.append(trend_claim(3, "d", "the more agents share, the higher the early gain: the "
                         "trend of early gain over cases 3-6", runs, measures, "early_gain",
                         group_cases, "above", n_boot, seed))  # fmt: skip
    steps = [("case4", "case3"), ("case5", "case4"), ("case6", "case5")]
    supporting = [
        ("efg", "sharing speeds learning: summed trials to plateau, {a} below {b}",
         "plateau_sum", "below"),
        ("hij", "sharing speeds learning: early gain, {a} above {b}", "early_gain", "above"),
        ("klm", "sharing lowers the cost of learning: summed real steps to plateau, {a} below "
         "{b}", "steps_plateau_sum", "below"),
    ]  # fmt: skip
    for labels, text, key, direction in supporting:
        for i, (a, b) in enumerate(steps):
            cmp(3, labels[i], text.format(a=a, b=b) + " (supporting evidence)", key, a, b,
                direction)  # fmt: skip
            c[-1].supporting = True
    # Claim 4: four agents from four sides (case 9) against four from one side (case 10),
    # by SPEC 7's coverage measures and agent 1's early gain; the steps 7 -> 8 -> 9, which
    # add agents as well as sides, are supporting evidence.
    primary4 = [
        ("a", "agent1_trials_to_cov90", "agent 1's real trials to 90% coverage", "below"),
        ("b", "agent1_trials_to_cov99", "agent 1's real trials to 99% coverage", "below"),
        ("c", "agent1_steps_to_cov90", "agent 1's real steps to 90% coverage", "below"),
        ("d", "agent1_steps_to_cov99", "agent 1's real steps to 99% coverage", "below"),
    ]
    for part, key, what, direction in primary4:
        cmp(4, part, f"a shared model from more sides is complete sooner, with as many "
            f"agents: {what}, case9 below case10", key, "case9", "case10", direction)  # fmt: skip
    cmp(4, "e", "so agent 1 learns faster, with as many agents: agent 1's early gain, case9 "
        "above case10", "agent1_early_gain", "case9", "case10", "above")  # fmt: skip
    adjacent = [("case8", "case7"), ("case9", "case8")]
    for labels, text, key in [
        ("fg", "a shared model from more sides is complete sooner: agent 1's early coverage",
         "early_coverage"),
        ("hi", "so agent 1 learns faster: agent 1's early gain", "agent1_early_gain"),
    ]:  # fmt: skip
        for i, (a, b) in enumerate(adjacent):
            cmp(4, labels[i], f"{text}, {a} above {b} (supporting evidence: more agents as "
                "well as more sides)", key, a, b, "above")  # fmt: skip
            c[-1].supporting = True
    c.extend(_optimality_claims(optimality, n_boot, seed, tolerance))
    return c


def group_size(groups: Sequence[int]) -> float:
    """The mean size of an agent's sharing group, from config.json's "groups" (each agent's
    group index)."""
    counts = Counter(groups)
    return float(sum(counts[g] for g in groups) / len(groups))


def trend_claim(
    number: int,
    part: str,
    text: str,
    runs: Mapping[str, Any],
    measures: Mapping[str, dict],
    key: str,
    cases: Sequence[str],
    direction: str,
    n_boot: int,
    seed: int,
) -> Claim:
    """A claim that `key` falls ("below") or rises ("above") with the group size: per run
    (paired: run i of every case), the least-squares slope of the measure against log2 of
    the group size over `cases`; the mean slope's bootstrap bounds over runs decide it."""
    rule = RULE_TREND_BELOW if direction == "below" else RULE_TREND_ABOVE
    missing = [k for k in cases if k not in measures or key not in measures[k]]
    sizes = {len(np.asarray(measures[k][key]).reshape(-1)) for k in cases if k not in missing}
    if missing or len(sizes) != 1:
        why = f"not evaluated: {', '.join(missing)} missing {key}" if missing else (
            "not evaluated: the cases have different numbers of runs")  # fmt: skip
        return _not_evaluated(number, part, text, rule, why, key, tuple(cases))
    x = np.log2([group_size(runs[k].config["groups"]) for k in cases])
    if np.ptp(x) == 0:
        return _not_evaluated(number, part, text, rule, "not evaluated: the cases' groups "
                              "are of one size", key, tuple(cases))  # fmt: skip
    y = np.stack([np.asarray(measures[k][key], np.float64).reshape(-1) for k in cases])  # [C, R]
    dx = x - x.mean()
    slopes = (dx[:, None] * (y - y.mean(0))).sum(0) / (dx**2).sum()  # [R]
    est, low, high = bootstrap_ci(slopes, n_boot=n_boot, seed=seed)
    _, lower, upper = bootstrap_ci(slopes, n_boot=n_boot, level=2 * ONE_SIDED - 1, seed=seed)
    spread = float(np.std(slopes, ddof=1)) if slopes.size > 1 else 0.0
    verdict, need = decide(est, lower, upper, -1 if direction == "below" else 1, spread)
    sizes_text = ", ".join(f"{k} {2**v:.0f}" for k, v in zip(cases, x, strict=True))
    detail = (
        f"{key}: per-run slope against log2(group size) ({sizes_text}), {slopes.size} runs paired"
    )
    return Claim(number, text, est, low, high, verdict, detail, part, rule, measure=key,
                 cases=tuple(cases), runs_needed=need)  # fmt: skip


def _optimality_claims(
    optimality: pd.DataFrame | None, n_boot: int, seed: int, tolerance: float, case: str = "case3"
) -> list[Claim]:
    rule = RULE_OPT.format(t=1 - tolerance)
    parts = [
        (
            "a",
            "value_ratio",
            "case 3's learned greedy policy is optimal: V_pi(start) / V*(start), mean over agents",
        ),
        (
            "b",
            "gain_ratio",
            "case 3's learned policy is optimal: expected gain of its "
            "epsilon-greedy policy / that of the optimal epsilon-greedy policy",
        ),
    ]
    out = []
    for part, col, text in parts:
        if optimality is None or col not in optimality or not (optimality["case"] == case).any():
            why = f"not evaluated: no optimality table for {case}"
            out.append(_not_evaluated(5, part, text, rule, why, col, (case,)))
            continue
        per_run = (
            optimality[optimality["case"] == case]
            .groupby("run")[col]
            .mean()
            .sort_index()
            .to_numpy()
        )
        est, low, high = bootstrap_ci(per_run, n_boot=n_boot, seed=seed)
        level = 2 * ONE_SIDED - 1
        _, lower, upper = bootstrap_ci(per_run, n_boot=n_boot, level=level, seed=seed)
        bar = 1 - tolerance
        spread = float(np.std(per_run, ddof=1)) if per_run.size > 1 else 0.0
        verdict, need = decide(est - bar, lower - bar, upper - bar, 1, spread)
        out.append(Claim(5, text, est, low, high, verdict, f"{col} of {case}, {per_run.size} runs",
                         part, rule, measure=col, cases=(case,), runs_needed=need))  # fmt: skip
    return out


def claim_verdicts(claims: list[Claim]) -> dict[int, str]:
    """Verdict per SPEC claim (one of VERDICTS): contradicted when any primary part is, holds
    when every primary part does, not evaluated when a primary part is not evaluated, else
    not shown. Supporting parts (`Claim.supporting`) are left out."""
    out: dict[int, str] = {}
    for n in sorted({c.number for c in claims}):
        vs = [c.verdict for c in claims if c.number == n and not c.supporting]
        if "contradicted" in vs:
            out[n] = "contradicted"
        elif all(v == "holds" for v in vs):
            out[n] = "holds"
        elif "not evaluated" in vs:
            out[n] = "not evaluated"
        else:
            out[n] = "not shown"
    return out
