"""The report's section on the sensitivity study of p, eta and H: its table, one figure
and one computed line per field and case.

The study's folders and table are written by `kshare reproduce`
(trainers/studies/sensitivity.py); the comparisons are `kshare_torch.analysis.sensitivity`'s.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from kshare_torch.analysis import stats
from kshare_torch.analysis.sensitivity import field_reading
from kshare_torch.report import layout
from kshare_torch.report import markdown as md

MEASURE_WORDS = {
    "early_gain": ("early gain", "highest"),
    "final_gain": ("final gain", "highest"),
    "trials_to_plateau": ("trials to plateau", "fewest"),
}
"""Measure -> (its words, the word for its best value)."""


def load_sensitivity(results_dir: str | Path) -> tuple[pd.DataFrame, dict] | None:
    """The sensitivity study of a results folder (`sensitivity/sensitivity.csv` and
    `sensitivity.json`, written by `kshare reproduce`), or None when it has none."""
    return layout.load_study(
        results_dir, layout.SENSITIVITY_DIR, layout.SENSITIVITY_CSV, layout.SENSITIVITY_JSON
    )


def save_sensitivity_figures(
    table: pd.DataFrame, settings: Mapping, out_dir: Path, dpi: int = 110
) -> dict[str, Path]:
    """One figure per field (`figures.sensitivity_figure`) into out_dir; stem -> path."""
    from kshare_torch.report import figures  # matplotlib loads only when figures are drawn

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    for field in dict.fromkeys(table["field"]):
        stem = layout.sensitivity_figure(field)
        fig = figures.sensitivity_figure(table, field, settings.get("defaults", {}).get(field))
        paths[stem] = figures.save(fig, out_dir / layout.png(stem), dpi)
    return paths


def sensitivity_reading(part: pd.DataFrame, field: str) -> str:
    """One computed line on one case's sweep of one field: per measure, the best value and
    how it compares with the default (paired by run: every point shares the runs' streams;
    `analysis.sensitivity.field_reading`).

    part: the rows of sensitivity.csv of one case and field.
    """
    bits = []
    for r in field_reading(part):
        words, best_word = MEASURE_WORDS[r.measure]
        if r.constant:
            bits.append(f"{words} the same at every value ({md.num(r.means[r.default], 3)})")
            continue
        text = f"{words} {best_word} at {field}={md.value(r.best)}" + (
            " (the default)" if r.best == r.default else ""
        )
        if r.other is not None:
            diff = md.ci(*r.diff, 1 if r.measure == "trials_to_plateau" else 3)
            other, default = md.value(r.other), md.value(r.default)
            if r.best == r.default:
                text += (
                    f", ahead of the next best {field}={other} "
                    + ("(separated" if r.separated else "(not separated")
                    + f": {field}={other} - default {diff})"
                )
            else:
                text += (
                    ", separated from" if r.separated else ", not separated from"
                ) + f" the default {field}={default} (difference {diff})"
        bits.append(text)
    return f"{part['case'].iloc[0]}, {field}: " + "; ".join(bits) + "."


def sensitivity_section(
    table: pd.DataFrame, settings: Mapping, figs: Mapping[str, Path], fig_rel: str
) -> str:
    """ "## Sensitivity to p, eta and H": the table of every point, then per field its
    figure and one reading per case."""
    defaults = settings.get("defaults", {})
    fields = list(dict.fromkeys(table["field"]))
    cases = list(dict.fromkeys(table["case"]))
    root = layout.SENSITIVITY_DIR
    out = [
        "## Sensitivity to p, eta and H (" + ", ".join(cases) + ")",
        "",
        "Each field varies alone, the others at their defaults ("
        + ", ".join(f"{f} = {md.value(defaults[f])}" for f in fields if f in defaults)
        + "; eta is Table 3's, p and H the project's, as the paper gives neither), with "
        f"{settings.get('runs', 'n/a')} runs of {settings.get('trials', 'n/a')} trials per "
        f"point (step cap {settings.get('step_cap', 'n/a')}), smaller than the main "
        "experiment so `kshare reproduce` stays within minutes. Run i of every point uses "
        "the same random streams, so each point's difference to the default is paired by "
        "run. The measures are `kshare sweep`'s: early gain over the first "
        f"{stats.EARLY_TRIALS} trials and final gain over the last "
        f"{stats.FINAL_FRACTION:.0%} (means over agents), and trials to plateau summed over "
        "agents, where each point's plateau level is its own (90% of its final gain, so it "
        "says how soon a point settles, not how high: read it with the final gain). "
        f"Folders: `{root}/<case>/<field>=<value>`, the defaults in "
        f"`{root}/<case>/base`; the table is `{root}/{layout.SENSITIVITY_CSV}`.",
        "",
    ]
    rows = []
    for case in cases:
        for field in fields:
            part = table[(table["case"] == case) & (table["field"] == field)]
            for v in sorted(set(part["value"].astype(float))):
                pv = part.loc[np.isclose(part["value"], v)]
                rows.append(
                    [
                        case,
                        field,
                        md.value(v) + (" (default)" if bool(pv["default"].iloc[0]) else ""),
                        pv["run"].nunique(),
                        md.boot(pv.sort_values("run")["early_gain"].to_numpy()),
                        md.boot(pv.sort_values("run")["final_gain"].to_numpy()),
                        md.boot(pv.sort_values("run")["trials_to_plateau"].to_numpy(), 1),
                        int(pv["plateau_censored"].sum()),
                    ]
                )
    out.append(
        md.table(
            [
                "case",
                "field",
                "value",
                "runs",
                f"early gain (first {stats.EARLY_TRIALS} trials)",
                f"final gain (last {stats.FINAL_FRACTION:.0%})",
                "trials to plateau (sum over agents)",
                "censored agent-runs",
            ],
            rows,
        )
    )
    for field in fields:
        stem = layout.sensitivity_figure(field)
        out += ["", f"### Sensitivity to {field}", ""]
        if stem in figs:
            out += [md.image(f"sensitivity to {field}", f"{fig_rel}/{layout.png(stem)}"), ""]
        out += [
            "- "
            + sensitivity_reading(table[(table["case"] == c) & (table["field"] == field)], field)
            for c in cases
            if ((table["case"] == c) & (table["field"] == field)).any()
        ]
    return "\n".join(out)
