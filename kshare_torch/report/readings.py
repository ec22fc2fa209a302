"""The report's section on claim 5 under the open readings of the update: the readings
study's table, its figure and the computed lines on where "optimal" holds.

The study's folders and table are written by `kshare reproduce`
(trainers/studies/readings.py); the numbers are `kshare_torch.analysis.readings`'.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import pandas as pd

from kshare_torch.analysis import readings as numbers
from kshare_torch.analysis.claims import OPTIMALITY_TOLERANCE
from kshare_torch.report import layout
from kshare_torch.report import markdown as md


def load_readings(results_dir: str | Path) -> tuple[pd.DataFrame, dict] | None:
    """Claim 5's readings study of a results folder (`readings/readings.csv` and
    `readings.json`, written by `kshare reproduce`), or None when it has none."""
    return layout.load_study(
        results_dir, layout.READINGS_DIR, layout.READINGS_CSV, layout.READINGS_JSON
    )


def save_readings_figure(
    table: pd.DataFrame, settings: Mapping, out_dir: Path, dpi: int = 110
) -> dict[str, Path]:
    """The readings figure (`figures.readings_figure`) into out_dir; stem -> path."""
    from kshare_torch.report import figures  # matplotlib loads only when figures are drawn

    out_dir.mkdir(parents=True, exist_ok=True)
    fig = figures.readings_figure(table, settings.get("readings", {}))
    if fig is None:
        return {}
    stem = layout.READINGS_FIGURE
    return {stem: figures.save(fig, out_dir / layout.png(stem), dpi)}


def _trial(t: float) -> str:
    return "none" if t < 0 else str(int(t))


def readings_reading(summary: pd.DataFrame, settings: Mapping, claim5: str | None) -> list[str]:
    """The computed sentences of the readings section: which readings reach 0.95 of the
    optimum (claim 5's rule) and after how many trials, and what that means for claim 5."""
    level = 1 - OPTIMALITY_TOLERANCE
    trials = settings.get("trials", "n/a")
    lines = []
    for reading in dict.fromkeys(summary["reading"]):
        part = summary[summary["reading"] == reading]
        bits = []
        for _, r in part.iterrows():
            when = (
                f"reaches {level:.2f} (lower 95% bound) at trial {r['reached']}"
                if r["reached"] >= 0
                else f"below {level:.2f} at every snapshot"
            )
            trials_to_level = md.ci(
                r["trials_to_level"], r["trials_to_level_low"], r["trials_to_level_high"], 0
            )
            runs = f"{r['runs_reaching']}/{r['runs']} runs stay at or above it" + (
                f" from trial {trials_to_level} on (mean over those runs)"
                if r["runs_reaching"]
                else ""
            )
            bits.append(
                f"{r['case']} {md.ci(r['ratio'], r['ratio_low'], r['ratio_high'])} at trial "
                f"{r['last_trial']}, {when} ({runs})"
            )
        lines.append(f"- `{reading}`: " + "; ".join(bits) + ".")
    lines.append(
        "- Highest at the last snapshot: "
        + "; ".join(
            f"{r['case']}: `{r['reading']}` ({md.ci(r['ratio'], r['ratio_low'], r['ratio_high'])})"
            for _, r in numbers.highest_per_case(summary).iterrows()
        )
        + "."
    )
    paper_verdict = {"holds": "holds", "not evaluated": "is not evaluated"}.get(
        claim5, f"is {claim5}"
    )
    reach = numbers.reaching(summary)
    if reach.empty:
        verdict = (
            f"No reading reaches {level:.2f} of the optimum within {trials} trials at this size, "
            'so "optimal" (claim 5) holds under none of them here'
        )
    else:
        names = ", ".join(
            f"`{r['reading']}` ({r['case']}, from trial {r['reached']})"
            for _, r in reach.iterrows()
        )
        verdict = (
            f'"Optimal" (claim 5: at least {level:.2f} of the optimum) holds only under the '
            f"readings that reach it: {names}; under the others it does not"
        )
    lines.append(
        f"- {verdict}. Claim 5's verdict above is the paper's own setting (Table 3's alpha = "
        f"0.5, sampled backup, the main experiment's runs) and stays as it is: it "
        f"{paper_verdict}."
    )
    return lines


def readings_section(
    table: pd.DataFrame,
    settings: Mapping,
    figs: Mapping[str, Path],
    fig_rel: str,
    claim5: str | None,
) -> str:
    """ "## Claim 5 under the open readings of the update": the study, its figure, the
    computed lines and the table per reading and case. claim5: the paper's own verdict."""
    words = settings.get("readings", {})
    level = 1 - OPTIMALITY_TOLERANCE
    summary = numbers.reading_summary(table)
    engines = set(settings.get("engines", {}).values())
    root = layout.READINGS_DIR
    out = [
        "## Claim 5 under the open readings of the update",
        "",
        "SPEC 3 leaves the step size and the form of the imaginary update (eq. 16) open, and "
        "with a constant alpha (Table 3: 0.5) a sampled update in this stochastic world leaves "
        "noise in Q, so whether the learned policy is optimal may depend on the reading. Cases "
        + ", ".join(c.removeprefix("case") for c in settings.get("cases", []))
        + " are run under each reading with "
        f"{settings.get('runs', 'n/a')} runs of {settings.get('trials', 'n/a')} trials (step "
        f"cap {settings.get('step_cap', 'n/a')}; engine {', '.join(sorted(engines)) or 'n/a'}), "
        "smaller than the main experiment so `kshare reproduce` stays within minutes. Each "
        "agent's Q-table is snapshot right after trials "
        + ", ".join(str(t) for t in settings.get("snapshot_trials", []))
        + " (final.pt's q_at), and the greedy policy of each snapshot (ties split evenly) is "
        "evaluated exactly on the true MDP from the agent's start, V_pi(start) / V*(start). "
        "Curves and intervals: the mean over agents per run, then the mean over runs with its "
        "95% bootstrap interval. The readings:",
        "",
    ]
    out += [f"- `{k}`: {v}" for k, v in words.items()]
    out += [
        "",
        "The expected backup leaves case 1 out: Q-learning makes no imaginary update, so its "
        "run would be the alpha = 0.5 one exactly. The visits step size counts every update of "
        "an agent's Q(s, a), real and imaginary (`--alpha-schedule visits`, "
        "`--alpha-power`); the expected backup is `--backup expected`. Folders: "
        f"`{root}/<reading>/<case>`; the table is `{root}/{layout.READINGS_CSV}`.",
        "",
    ]
    if layout.READINGS_FIGURE in figs:
        path = f"{fig_rel}/{layout.png(layout.READINGS_FIGURE)}"
        out += [md.image("claim 5 under the readings", path), ""]
    out += readings_reading(summary, settings, claim5)
    rows = [
        [
            f"`{r['reading']}`",
            r["case"],
            r["runs"],
            md.ci(r["ratio"], r["ratio_low"], r["ratio_high"]),
            md.verdict(r["holds"]),
            _trial(r["reached"]),
            f"{r['runs_reaching']}/{r['runs']}",
            md.ci(r["trials_to_level"], r["trials_to_level_low"], r["trials_to_level_high"], 0)
            if r["runs_reaching"]
            else "n/a",
        ]
        for _, r in summary.iterrows()
    ]
    out += [
        "",
        md.table(
            [
                "reading",
                "case",
                "runs",
                f"V_pi/V* at the last snapshot (trial {settings.get('trials', 'n/a')}) [95% CI]",
                f"optimal (lower bound >= {level:.2f})",
                f"first snapshot trial with lower bound >= {level:.2f}",
                f"runs that stay >= {level:.2f}",
                "their first trial, mean [95% CI]",
            ],
            rows,
        ),
    ]
    return "\n".join(out)
