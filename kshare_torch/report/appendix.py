"""The report's appendix: the configuration of the cases and the time each part took."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from kshare_torch.report import markdown as md


def configuration_section(runs: Mapping[str, Any], cases: list[str]) -> str:
    """ "### Configuration": one table of every setting of the cases' `config.json`, one row
    per setting and value, with the cases that have it."""
    keys = sorted({k for c in cases for k in runs[c].config})
    rows = []
    for k in keys:
        by_value: dict[str, list[str]] = {}
        for c in cases:
            by_value.setdefault(md.json_value(runs[c].config.get(k)), []).append(c)
        for value, having in by_value.items():
            rows.append([k, value, "every case" if having == cases else ", ".join(having)])
    return "\n".join(
        [
            "### Configuration",
            "",
            "Every setting of the case folders' `config.json`: a setting that differs between "
            "cases has one row per value, with the cases that have it (null: a case without "
            "the setting).",
            "",
            md.table(["setting", "value", "cases"], rows),
        ]
    )


def timing_section(
    runs: Mapping[str, Any], cases: list[str], timings: Mapping[str, float] | None
) -> str:
    """ "### Time per part": each case's training from its `summary.json`, and the other
    parts of the job from `timings.json`."""
    rows = []
    for c in cases:
        s = runs[c].summary or {}
        rows.append(
            [
                c,
                md.num(s.get("wall_seconds", math.nan), 1),
                s.get("real_steps", "n/a"),
                s.get("imaginary_steps", "n/a"),
                s.get("ticks", "n/a"),
                s.get("complete", "n/a"),
            ]
        )
    # Cases trained in one batch share its wall time: count each batch once.
    batches = {
        (s.get("wall_seconds"), s.get("ticks"), s.get("batch_rows"))
        for s in ((runs[c].summary or {}) for c in cases)
    }
    total = sum(float(w or 0.0) for w, _, _ in batches)
    out = [
        "### Time per part",
        "",
        "Training time of each case, from its `summary.json` (cases trained together in one "
        "batch share its wall time and ticks):",
        "",
        md.table(
            ["case", "wall seconds", "real steps", "imaginary steps", "ticks", "complete"], rows
        ),
        "",
        f"Training total: {total:.1f} s over {len(batches)} batches.",
    ]
    if timings:
        out += [
            "",
            "Other parts:",
            "",
            md.table(
                ["part", "seconds"], [[k, md.num(float(v), 1)] for k, v in sorted(timings.items())]
            ),
        ]
    return "\n".join(out)


def appendix(runs: Mapping[str, Any], cases: list[str], timings: Mapping[str, float] | None) -> str:
    """ "## Appendix": the configuration, then the timings."""
    return "\n\n".join(
        ["## Appendix", configuration_section(runs, cases), timing_section(runs, cases, timings)]
    )
