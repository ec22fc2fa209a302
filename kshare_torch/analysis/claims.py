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
    "case3_trial",
    "case6_trial",
)
NONINFERIORITY_MARGIN = 0.05
"""Claim 1c: case 3's final gain may fall below case 1's by at most 5% of case 1's."""
OPTIMALITY_TOLERANCE = 0.05
"""Claim 5: the learned policy counts as optimal when the ratio's lower bound is >= 0.95."""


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
    all its parts hold. estimate, low, high: the statistic and its 95% bootstrap interval
    over runs (NaN when not evaluated). holds: True / False, or None for "not evaluated"
    (a case it needs is missing). rule: the decision rule in words. detail: what was
    compared, or why it was not evaluated. supporting: a part reported as supporting
    evidence only, which does not enter the claim's verdict (`claim_verdicts`): claim 3's
    parts in real steps (3g-3i), beside the trial-based parts the verdict rests on.
    measure, cases: the compared measure (a key of `stats.run_measures`, or a column of the
    optimality table) and the cases it compares, which the report uses to link the figure
    that draws it.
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
    supporting: bool = False
    measure: str = ""
    cases: tuple[str, ...] = ()

    @property
    def label(self) -> str:
        return f"{self.number}{self.part}"


RULE_ABOVE = "A above B: the 95% interval of mean(A) - mean(B) lies above 0"
RULE_BELOW = "A below B: the 95% interval of mean(A) - mean(B) lies below 0"
RULE_NONINF = (
    "A at least as high as B (non-inferiority): the lower bound of the 95% interval "
    "of mean(A) - mean(B) is above -{m:.0%} of mean(B)"
)
RULE_OPT = "near optimal: the lower bound of the 95% interval of the mean ratio is at least {t:.2f}"


def _not_evaluated(
    number: int, part: str, text: str, rule: str, why: str, measure: str, cases: tuple[str, ...]
) -> Claim:
    nan = math.nan
    return Claim(number, text, nan, nan, nan, None, why, part, rule, measure=measure, cases=cases)


def compare_runs(
    a: np.ndarray,
    b: np.ndarray,
    direction: str,
    margin: float = NONINFERIORITY_MARGIN,
    n_boot: int = 2000,
    seed: int = 0,
) -> tuple[float, float, float, bool]:
    """mean(a) - mean(b) over runs (a, b [R] per run), its 95% bootstrap interval
    (`stats.bootstrap_diff_ci`, paired when the run counts match) and whether it holds.

    direction: "above" (the interval lies above 0), "below" (it lies below 0) or "noninf"
    (its lower bound is above -margin x |mean(b)|).
    Returns: (estimate, low, high, holds).
    """
    if direction not in ("above", "below", "noninf"):
        raise ValueError(f"direction {direction!r}: choose above, below or noninf")
    est, low, high = bootstrap_diff_ci(a, b, n_boot=n_boot, seed=seed)
    if direction == "above":
        holds = low > 0
    elif direction == "below":
        holds = high < 0
    else:
        holds = low > -margin * abs(float(np.mean(b)))
    return est, low, high, bool(holds)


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
    est, low, high, holds = compare_runs(va, vb, direction, margin, n_boot, seed)
    pairing = "paired by run" if va.size == vb.size else "independent runs"
    detail = (
        f"{key}: {a} {np.mean(va):.4g} vs {b} {np.mean(vb):.4g}, "
        f"{a} - {b} ({va.size} vs {vb.size} runs, {pairing})"
    )
    return Claim(
        number, text, est, low, high, bool(holds), detail, part, rule, measure=key, cases=(a, b)
    )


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
    steps = [("case4", "case3"), ("case5", "case4"), ("case6", "case5")]
    for i, (a, b) in enumerate(steps):
        cmp(
            3,
            "abc"[i],
            f"sharing speeds learning: summed trials to plateau, {a} below {b}",
            "plateau_sum",
            a,
            b,
            "below",
        )
    for i, (a, b) in enumerate(steps):
        cmp(
            3,
            "def"[i],
            f"sharing speeds learning: early gain, {a} above {b}",
            "early_gain",
            a,
            b,
            "above",
        )
    for i, (a, b) in enumerate(steps):
        cmp(
            3,
            "ghi"[i],
            f"sharing lowers the cost of learning: summed real steps to plateau, {a} below "
            f"{b} (supporting evidence, not part of claim 3's verdict)",
            "steps_plateau_sum",
            a,
            b,
            "below",
        )
        c[-1].supporting = True
    for i, (a, b) in enumerate([("case8", "case7"), ("case9", "case8")]):
        cmp(
            4,
            "ab"[i],
            f"a shared model from more sides is complete sooner: agent 1's early "
            f"coverage, {a} above {b}",
            "early_coverage",
            a,
            b,
            "above",
        )
    for i, (a, b) in enumerate([("case8", "case7"), ("case9", "case8")]):
        cmp(
            4,
            "cd"[i],
            f"so agent 1 learns faster: agent 1's early gain, {a} above {b}",
            "agent1_early_gain",
            a,
            b,
            "above",
        )
    c.extend(_optimality_claims(optimality, n_boot, seed, tolerance))
    return c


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
        holds = bool(low >= 1 - tolerance)
        out.append(
            Claim(
                5,
                text,
                est,
                low,
                high,
                holds,
                f"{col} of {case}, {per_run.size} runs",
                part,
                rule,
                measure=col,
                cases=(case,),
            )
        )
    return out


def claim_verdicts(claims: list[Claim]) -> dict[int, bool | None]:
    """Verdict per SPEC claim: True when all parts hold, False when any part fails, None when
    no part fails but some are not evaluated. Supporting parts (`Claim.supporting`) are left
    out."""
    out: dict[int, bool | None] = {}
    for n in sorted({c.number for c in claims}):
        hs = [c.holds for c in claims if c.number == n and not c.supporting]
        out[n] = False if False in hs else (None if None in hs else True)
    return out
