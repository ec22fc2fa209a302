"""The sensitivity study of p, eta and H: which value of a field does best, against its
default.

The study (`kshare reproduce`, trainers/studies/sensitivity.py) varies one field at a time
and writes `sensitivity.csv` (columns case, field, value, default, run and `kshare sweep`'s
measures, `stats.point_measures`). Every point shares run i's random streams, so each
difference to the default is paired by run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from kshare_torch.analysis import stats

MEASURE_SIGNS = {"early_gain": 1, "final_gain": 1, "trials_to_plateau": -1}
"""The measures a reading compares, in its order, with 1 where higher is better."""


@dataclass(frozen=True)
class MeasureReading:
    """One measure of one case's sweep of one field.

    means: value -> mean over runs; constant: the same at every value (nothing to compare).
    best: the value with the best mean; other: the value set against the default, the best
    when it is not the default, else the next best (None when the field has one value);
    diff: other - default (estimate, low, high), paired by run; separated: the interval
    does not hold 0.
    """

    measure: str
    default: float
    means: dict[float, float]
    constant: bool
    best: float | None = None
    other: float | None = None
    diff: tuple[float, float, float] | None = None
    separated: bool = False


def per_run(part: pd.DataFrame, value: float, measure: str) -> np.ndarray:
    """[R] a measure at one value of a field, runs in order."""
    return part.loc[np.isclose(part["value"], value)].sort_values("run")[measure].to_numpy()


def field_reading(part: pd.DataFrame) -> list[MeasureReading]:
    """Per measure of MEASURE_SIGNS, the best value of one case's sweep of one field and how
    it compares with the default.

    part: the rows of sensitivity.csv of one case and field.
    """
    default = float(part.loc[part["default"].astype(bool), "value"].iloc[0])
    values = sorted(set(part["value"].astype(float)))
    out = []
    for measure, sign in MEASURE_SIGNS.items():
        means = {v: float(per_run(part, v, measure).mean()) for v in values}
        if np.ptp(list(means.values())) <= 1e-12 * max(1.0, abs(means[default])):
            out.append(MeasureReading(measure, default, means, constant=True))
            continue
        best = max(values, key=lambda v: sign * means[v])
        other = (
            best
            if best != default
            else max(
                (v for v in values if v != default), key=lambda v: sign * means[v], default=None
            )
        )
        diff = None
        if other is not None:
            diff = stats.bootstrap_diff_ci(
                per_run(part, other, measure), per_run(part, default, measure)
            )
        out.append(
            MeasureReading(
                measure,
                default,
                means,
                constant=False,
                best=best,
                other=other,
                diff=diff,
                separated=diff is not None and stats.interval_direction(diff) != 0,
            )
        )
    return out
