"""Markdown pieces of the report: numbers, intervals, verdicts and tables."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from kshare_torch.analysis import stats


def num(x: float | None, digits: int = 3) -> str:
    """A number with `digits` decimals; "n/a" for None, NaN and infinities."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:.{digits}f}"


def ci(est: float, low: float, high: float, digits: int = 3) -> str:
    """ "est [low, high]"."""
    return f"{num(est, digits)} [{num(low, digits)}, {num(high, digits)}]"


def boot(values: np.ndarray, digits: int = 3) -> str:
    """The mean of per-run values [R] with its 95% percentile bootstrap interval over runs."""
    return ci(*stats.bootstrap_ci(values), digits=digits)


def value(v: float) -> str:
    """A swept value, short: 1/11 as 0.09091."""
    return f"{float(v):.4g}"


def table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A Markdown table; a "|" or a line break inside a cell is escaped."""

    def cell(v):
        return str(v).replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def verdict(holds: bool | str | None) -> str:
    """A verdict's words: a claim's (kshare_torch.analysis.claims.VERDICTS) as it is, a
    yes/no test's as holds / does not hold."""
    if isinstance(holds, str):
        return holds
    return {True: "holds", False: "does not hold", None: "not evaluated"}[holds]


POINT_HEADERS = (
    f"early gain (first {stats.EARLY_TRIALS} trials) [95% CI]",
    f"final gain (last {stats.FINAL_FRACTION:.0%})",
    "trials to plateau (sum over agents)",
    "censored agent-runs",
    "real steps to plateau (sum over agents)",
)
"""The columns of `point_cells`."""


def point_cells(runs) -> list:
    """One study arm's `stats.point_measures` over its runs (a frame, a row per run): each
    measure's mean with its interval, and the censored agent-runs (POINT_HEADERS' order)."""
    return [
        boot(runs["early_gain"].to_numpy()),
        boot(runs["final_gain"].to_numpy()),
        boot(runs["trials_to_plateau"].to_numpy(), 1),
        int(runs["plateau_censored"].sum()),
        boot(runs["steps_to_plateau"].to_numpy(), 0),
    ]


def runs_needed(n: float) -> str:
    """A part's runs for 80% power (`Claim.runs_needed`) in words; empty when decided."""
    if n != n:  # NaN: the part is decided (or not evaluated)
        return ""
    if n == float("inf"):
        return "none: the effect points the other way"
    return f"{n:.0f}"


def separated(apart: bool) -> str:
    return "separated" if apart else "not separated"


def json_value(v: Any) -> str:
    """A config value as compact JSON with sorted keys."""
    return json.dumps(v, sort_keys=True, separators=(",", ":"))


def image(alt: str, path: str) -> str:
    return f"![{alt}]({path})"
