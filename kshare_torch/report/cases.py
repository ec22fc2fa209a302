"""The report's section on the paper's cases: each figure with the numbers behind it.

The numbers come from `kshare_torch.analysis` (`stats.run_measures` per case, and
`analysis.cases` for what the claims do not test); this module only words and tabulates
them. The figures themselves are drawn by `kshare_torch.report.figures`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from kshare_torch.analysis import cases as numbers
from kshare_torch.analysis import stats
from kshare_torch.analysis.claims import case1_levels
from kshare_torch.report import layout
from kshare_torch.report import markdown as md

CASE_FIGURES = {
    layout.FIG2_MAP: "Fig. 2: the map",
    layout.FIG4_GAIN: "Fig. 4: gain, cases 1-3",
    layout.FIG5_GAIN: "Fig. 5: gain, cases 3-6",
    layout.FIG6_IMAGINARY: "Fig. 6: accumulated imaginary steps",
    layout.FIG7_VISITS: "Fig. 7: agent 1's visits, case 3",
    layout.FIG8_PLATEAU: "Fig. 8: summed trials to plateau",
    layout.FIG9_11_STARTS_GOALS: "Figs. 9-11: starts and goals of cases 7-9",
    layout.FIG12_CASES_7_9: "Fig. 12: cases 7-9",
    layout.FIG13_VISITS: "Fig. 13: visits, cases 7-9",
    layout.FIG_STEP_VS_TRIAL: "Step mode vs trial mode",
}
"""File stem -> title of each figure of the cases, in report order."""
CASES_7_9 = ("case7", "case8", "case9")

GAIN_HEADER = [
    "case",
    "runs",
    f"early gain (first {stats.EARLY_TRIALS} trials)",
    f"final gain (last {stats.FINAL_FRACTION:.0%} of trials)",
]


def figure_link(stem: str, figs: Mapping[str, Path], fig_rel: str) -> str:
    """The figure's image, or why it is not there."""
    if stem in figs:
        title = CASE_FIGURES[stem]
        return md.image(title, f"{fig_rel}/{layout.png(stem)}")
    return "(figure not drawn: its cases, or the map tools, are missing)"


def _gain_rows(runs, cases, measures):
    return [
        [
            c,
            runs[c].config.get("runs", len(measures[c]["final_gain"])),
            md.boot(measures[c]["early_gain"]),
            md.boot(measures[c]["final_gain"]),
        ]
        for c in cases
        if c in runs
    ]


def _imaginary_rows(
    runs: Mapping[str, Any], measures: Mapping[str, dict], cases: Sequence[str]
) -> list[list]:
    rows = []
    for c in cases:
        if c not in runs:
            continue
        im = measures[c]["imaginary_total"]
        row = [c, md.boot(im, 0), md.boot(numbers.imaginary_per_real_step(runs[c], im), 2)]
        if c in numbers.FIG6_TRIAL_CASES:
            row.append(md.boot(numbers.early_imaginary_steps(runs[c]), 0))
        rows.append(row)
    return rows


def _fig6_note(runs: Mapping[str, Any]) -> str:
    trial = [c for c in numbers.FIG6_TRIAL_CASES if c in runs]
    p = next((runs[c].config.get("p") for c in trial + ["case3"] if c in runs), None)
    ratio = f" ~{(1 - p) / p:.0f}" if p else ""
    fixed = (
        "In step mode each step is imaginary with probability 1 - p, so the ratio of "
        f"imaginary to real steps is fixed by construction ({ratio.strip() or 'about 10'} "
        "imaginary per real step, the first table) and carries no information."
    )
    if not trial:
        return (
            "The figure is drawn from the step-mode runs (cases 3-6), as no trial-mode run "
            f"({', '.join(numbers.FIG6_TRIAL_CASES)}) is loaded. " + fixed
        )
    return (
        f"The figure is drawn from the trial-mode runs ({', '.join(trial)}): there each trial "
        "is real with probability p, else an imaginary trial in the model that runs until the "
        "learner reaches its goal there or the step cap, so the number of imaginary trials and "
        "steps is what the learner chose (the second table). " + fixed
    )


def _starts_goals_table(runs: Mapping[str, Any]) -> str:
    rows = [
        [c, i + 1, f"({sx}, {sy})", f"({gx}, {gy})"]
        for c in CASES_7_9
        if c in runs
        for i, (sx, sy, gx, gy) in enumerate(runs[c].config["agents"])
    ]
    return md.table(["case", "agent", "start (x, y)", "goal (x, y)"], rows)


def _early_coverage(runs: Mapping[str, Any], measures: Mapping[str, dict]) -> str:
    """Claim 4's early measures: agent 1's coverage at trials 1, 2, 3, 5, 10, and its trials
    and real steps until 90% and 99% coverage."""
    cases = [c for c in CASES_7_9 if c in runs]
    if not cases:
        return ""
    at = [
        t
        for t in stats.COVERAGE_TRIALS
        if any(f"agent1_coverage_at{t}" in measures[c] for c in cases)
    ]
    out = [
        "Early coverage (how soon agent 1's model is complete, claim 4): agent 1's coverage "
        "at the end of real trials " + ", ".join(str(t) for t in at) + ":",
        "",
        md.table(
            ["case"] + [f"trial {t}" for t in at],
            [
                [c] + [md.boot(measures[c].get(f"agent1_coverage_at{t}", np.array([]))) for t in at]
                for c in cases
            ],
        ),
        "",
        "Agent 1's real trials and real steps until its coverage first reaches each share "
        "(the trial that reaches it included); an agent that never reaches it counts all its "
        "trials and steps (censored, a lower bound):",
        "",
    ]
    header, rows = ["case"], [[c] for c in cases]
    for share in stats.COVERAGE_LEVELS:
        key = stats.level_key(share)
        header += [
            f"trials to {share:.0%}",
            f"real steps to {share:.0%}",
            f"censored runs ({share:.0%})",
        ]
        for row, c in zip(rows, cases, strict=True):
            m = measures[c]
            if f"agent1_trials_to_cov{key}" not in m:
                row += ["n/a", "n/a", "n/a"]
                continue
            cens = m[f"agent1_cov{key}_censored"]
            row += [
                md.boot(m[f"agent1_trials_to_cov{key}"], 1),
                md.boot(m[f"agent1_steps_to_cov{key}"], 0),
                f"{int(cens.sum())} of {cens.size}",
            ]
    out.append(md.table(header, rows))
    return "\n".join(out)


def _plateau_part(runs: Mapping[str, Any]) -> list[str]:
    rows = numbers.plateau_table(runs)
    if not rows:
        return ["(not computed: case 1, which sets the plateau levels, is missing)"]
    levels = case1_levels(runs)
    return [
        md.table(
            [
                "case",
                "summed trials to plateau",
                "censored agent-runs",
                "trials per agent (censoring value)",
                "summed real steps to plateau",
            ],
            [
                [
                    r["case"],
                    md.ci(r["mean"], r["low"], r["high"], 1),
                    f"{r['censored']} of {r['agent_runs']}",
                    r["trials"],
                    md.ci(r["steps_mean"], r["steps_low"], r["steps_high"], 0),
                ]
                for r in rows
            ],
        ),
        "",
        "Plateau level per agent (90% of case 1's final gain, mean over runs): "
        + ", ".join(f"agent {i + 1}: {lv:.3f}" for i, lv in enumerate(levels))
        + ". "
        "A censored agent counts T trials, so a case with censored agents has a "
        "summed value that is a lower bound.",
        "",
        "Real steps to plateau are the cost of learning in real experience: each agent's "
        "real steps summed over the trials its trials to plateau counts (the trial that "
        "reaches the level included; all its trials when censored, again a lower bound), "
        "then summed over agents; claim 3's supporting parts 3g-3i compare it.",
    ]


def _visits_part(runs: Mapping[str, Any]) -> list[str]:
    rows = []
    shown: set[int] = set()
    for c in CASES_7_9:
        if c not in runs:
            continue
        snaps, shares = numbers.visited_shares(runs[c])
        shown.update(snaps[k] for k in numbers.snapshot_indices(snaps))
        for k in range(len(snaps)):
            rows.append([c, snaps[k], md.boot(shares[:, k])])
    out = []
    if shown:
        early = all(t in shown for t in numbers.EARLY_SNAPSHOTS)
        out += [
            "The figure shows the visits after the first "
            + ", ".join(str(t) for t in sorted(shown))
            + " trials"
            + (
                " (the early ones, while the model is being built)"
                if early
                else " (the runs recorded no snapshots at trials "
                + ", ".join(str(t) for t in numbers.EARLY_SNAPSHOTS)
                + ", so three spread over the recorded ones)"
            )
            + "; the table lists every recorded snapshot.",
            "",
        ]
    out.append(md.table(["case", "after trials", "share of cells visited by any agent"], rows))
    return out


def _modes_part(runs: Mapping[str, Any], measures: Mapping[str, dict]) -> list[str]:
    rows = []
    for a, b in numbers.MODE_PAIRS:
        if a in runs and b in runs:
            for key in ("early_gain", "final_gain"):
                rows.append(
                    [
                        f"{a} - {b}",
                        key,
                        md.ci(*stats.bootstrap_diff_ci(measures[a][key], measures[b][key])),
                    ]
                )
    both = [c for pair in numbers.MODE_PAIRS for c in pair]
    out = [md.table(GAIN_HEADER, _gain_rows(runs, both, measures))]
    if rows:
        out += [
            "",
            md.table(["difference", "measure", "step - trial [95% CI, paired by run]"], rows),
        ]
    reading = mode_reading(runs)
    if reading:
        out += ["", reading]
    return out


def cases_section(
    runs: Mapping[str, Any], figs: Mapping[str, Path], fig_rel: str, measures: Mapping[str, dict]
) -> str:
    """ "## Figures and the numbers behind them": every figure of the cases, in the paper's
    order, each with its table. measures: case -> `stats.run_measures` (case 1's levels)."""
    out = [
        "## Figures and the numbers behind them",
        "",
        "Every number is the mean over runs of a per-run value (mean or sum over agents), "
        "with a 95% percentile bootstrap interval over runs in brackets "
        "(2000 resamples, seed 0). Learning-curve figures (Figs. 4, 5, 12 and step vs trial "
        "mode) draw the mean over runs with its pointwise 95% bootstrap band in two views: "
        "left every trial, unsmoothed, on a log x axis, so the first 50 trials (the early "
        "gain's window, where the claims live; dotted line) take most of the width; right "
        "the trials after them, smoothed with a trailing mean of 10 trials, with the y axis "
        "fitted to that part so the narrow bands of the plateau can be seen. The numbers "
        "use raw gains.",
    ]

    def link(stem):
        out.extend(["", f"### {CASE_FIGURES[stem]}", "", figure_link(stem, figs, fig_rel), ""])

    link(layout.FIG2_MAP)
    for stem, cases in [
        (layout.FIG4_GAIN, ["case1", "case2", "case3"]),
        (layout.FIG5_GAIN, ["case3", "case4", "case5", "case6"]),
    ]:
        link(stem)
        out.append(md.table(GAIN_HEADER, _gain_rows(runs, cases, measures)))

    link(layout.FIG6_IMAGINARY)
    out += [_fig6_note(runs), ""]
    rows = _imaginary_rows(runs, measures, ["case3", "case4", "case5", "case6"])
    out.append(
        md.table(["case", "imaginary steps per agent, whole run", "imaginary per real step"], rows)
    )
    trial_rows = _imaginary_rows(runs, measures, numbers.FIG6_TRIAL_CASES)
    if trial_rows:
        out += [
            "",
            "Trial mode (what Fig. 6 draws):",
            "",
            md.table(
                [
                    "case",
                    "imaginary steps per agent, whole run",
                    "imaginary per real step",
                    f"imaginary steps per real trial, first {stats.EARLY_TRIALS} trials",
                ],
                trial_rows,
            ),
        ]

    link(layout.FIG7_VISITS)
    if "case3" in runs:
        out.append(
            md.table(
                [
                    "case",
                    "share of agent 1's steps from cells with y > x "
                    "(upper left of the start-goal diagonal)",
                ],
                [["case3", md.boot(numbers.upper_left_share(runs["case3"]))]],
            )
        )

    link(layout.FIG8_PLATEAU)
    out += _plateau_part(runs)

    link(layout.FIG9_11_STARTS_GOALS)
    out.append(_starts_goals_table(runs))

    link(layout.FIG12_CASES_7_9)
    rows = [
        [
            c,
            md.boot(measures[c]["agent1_early_gain"]),
            md.boot(measures[c]["agent1_final_gain"]),
            md.boot(measures[c].get("early_coverage", np.array([]))),
            md.boot(measures[c].get("final_coverage", np.array([]))),
        ]
        for c in CASES_7_9
        if c in runs
    ]
    out.append(
        md.table(
            [
                "case",
                "agent 1 early gain",
                "agent 1 final gain",
                f"agent 1 coverage, mean over first {stats.EARLY_TRIALS} trials",
                "agent 1 coverage, last trial",
            ],
            rows,
        )
    )
    out += ["", _early_coverage(runs, measures)]

    link(layout.FIG13_VISITS)
    out += _visits_part(runs)

    link(layout.FIG_STEP_VS_TRIAL)
    out += _modes_part(runs, measures)
    return "\n".join(out)


# ----------------------------------------------------------------------------- step vs trial

MODE_WORDS = {
    "gain": ("gain", 3),
    "steps": ("real steps per trial", 2),
    "puddles": ("puddle hits per trial", 3),
    "imaginary": ("imaginary steps per real step", 2),
    "coverage": ("coverage at the last trial", 4),
}
"""Measure of `analysis.cases.mode_measures` -> (words, digits)."""


def mode_reading(runs: Mapping[str, Any]) -> str:
    """One computed line on why trial mode ends with a higher gain than step mode: the
    differences (trial - step, paired by run) over the last FINAL_FRACTION of the trials in
    gain, real steps per trial, puddle hits per trial, imaginary steps per real step
    and coverage, for each case run in both modes (`analysis.cases.mode_comparisons`); ""
    when no case was."""
    pairs = numbers.mode_comparisons(runs)
    if not pairs:
        return ""
    bits = [
        f"{p.step}: "
        + ", ".join(
            f"{words} {md.num(p.step_means[k], digits)} vs "
            f"{md.num(p.trial_means[k], digits)} ({md.ci(*p.diffs[k], digits)})"
            for k, (words, digits) in MODE_WORDS.items()
        )
        for p in pairs
    ]

    def both(measure, less, same, more):
        w = [{-1: less, 0: same, 1: more}[p.directions[measure]] for p in pairs]
        if len(set(w)) == 1:
            return w[0] + (" in both cases" if len(w) > 1 else "")
        return " and ".join(f"{x} ({p.trial})" for x, p in zip(w, pairs, strict=True))

    better = all(p.directions["gain"] == 1 for p in pairs)
    more_planning = any(p.directions["imaginary"] == 1 for p in pairs)
    complete = [p.step for p in pairs if p.complete]
    head = {
        True: "Why trial mode learns slightly better here",
        False: "Step against trial mode (trial mode does not end higher in every case here)",
    }[better]
    return (
        head + ", measured over the last "
        f"{stats.FINAL_FRACTION:.0%} of the trials (step vs trial mode, then trial - step "
        "[95% CI, paired by run]): "
        + "; ".join(bits)
        + ". In trial mode the real trials are "
        + (
            "shorter (fewer real steps to the goal)"
            if all(p.directions["steps"] == -1 for p in pairs)
            else "not shorter in every case"
        )
        + " and "
        + both("puddles", "hit fewer puddles", "hit about as many puddles", "hit more puddles")
        + ", its model "
        + both(
            "coverage",
            "covers fewer state-action pairs",
            "covers about as many state-action pairs",
            "covers more state-action pairs",
        )
        + (
            f" (though both modes cover at least {numbers.COMPLETE_COVERAGE:.0%} in "
            + ", ".join(complete)
            + ", so there coverage cannot explain the difference)"
            if complete
            else ""
        )
        + ", and it plans "
        + both(
            "imaginary", "less per real step", "about as much per real step", "more per real step"
        )
        + (
            ", so its better routes are not bought with more planning; what differs is where "
            "planning starts: a whole imaginary trial from the start state (trial mode) "
            "against rollouts of at most H steps from wherever the agent is (step mode)."
            if better and not more_planning
            else "."
        )
    )
