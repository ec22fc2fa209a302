"""REPORT.md of a `kshare reproduce` results folder: configuration, timings, the numbers
behind every figure, the sensitivity study of p, eta and H (when the folder has one), the
verdict on each claim of SPEC section 6 with the figure that shows it, the optimality
check, claim 5 under the open readings and the share-delay study (when the folder has them).

`render_report(results_dir)` (what `kshare report DIR` calls) loads every case folder,
rewrites the figures and the report. The same folder gives a byte-identical REPORT.md: no
clock is read, every bootstrap has a fixed seed and every table has a fixed order.

Examples:
    >>> from tests.fixtures import make_synthetic_run
    >>> runs = {"case1": make_synthetic_run(), "case3": make_synthetic_run(seed=3)}
    >>> path = write_report("/tmp/kshare_example", runs, timings=None, optimality=None)
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from kshare_torch.analysis import claims as paper
from kshare_torch.analysis import stats
from kshare_torch.analysis.claims import CASE_ORDER, ordered_cases  # noqa: F401 (re-exported)
from kshare_torch.analysis.optimality import MC_EPISODES, optimality_table  # noqa: F401 (re-exported)
from kshare_torch.report.figures import default_world_loader

log = logging.getLogger(__name__)

FIGURE_DIR = "figures"
OPTIMALITY_CSV = "optimality.csv"
TIMINGS_JSON = "timings.json"
SENSITIVITY_DIR = "sensitivity"
SENSITIVITY_CSV = "sensitivity.csv"
SENSITIVITY_JSON = "sensitivity.json"
READINGS_DIR = "readings"
READINGS_CSV = "readings.csv"
READINGS_JSON = "readings.json"
SHARE_DELAY_DIR = "share_delay"
SHARE_DELAY_CSV = "share_delay.csv"
SHARE_DELAY_JSON = "share_delay.json"
SHARE_DELAY_MD = "SHARE_DELAY.md"
FIGURE_TITLES = {
    "fig4_gain_cases_1_3": "Fig. 4",
    "fig5_gain_cases_3_6": "Fig. 5",
    "fig8_trials_to_plateau": "Fig. 8",
    "fig12_cases_7_9": "Fig. 12",
}
"""Short names of the figures the claims table links (`claims.claim_figure`)."""
# ----------------------------------------------------------------------------- formatting


def _f(x: float, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return f"{x:.{digits}f}"


def _ci(est: float, low: float, high: float, digits: int = 3) -> str:
    return f"{_f(est, digits)} [{_f(low, digits)}, {_f(high, digits)}]"


def _boot(values: np.ndarray, digits: int = 3) -> str:
    return _ci(*stats.bootstrap_ci(values), digits=digits)


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    def cell(v):
        return str(v).replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def _verdict(h: bool | None) -> str:
    return {True: "holds", False: "does not hold", None: "not evaluated"}[h]


def _json(v: Any) -> str:
    return json.dumps(v, sort_keys=True, separators=(",", ":"))


# ----------------------------------------------------------------------------- sections


def _configuration(runs: Mapping[str, Any], cases: list[str]) -> str:
    keys = sorted({k for c in cases for k in runs[c].config})
    shared, varying = [], []
    for k in keys:
        vals = {_json(runs[c].config.get(k)) for c in cases}
        (shared if len(vals) == 1 and all(k in runs[c].config for c in cases) else varying).append(
            k
        )
    out = [
        "## Configuration",
        "",
        "Settings shared by every case (each case folder's `config.json` has the rest):",
        "",
        _table(["setting", "value"], [[k, _json(runs[cases[0]].config[k])] for k in shared]),
        "",
        "Settings that differ between cases:",
        "",
    ]
    if varying:
        out.append(
            _table(
                ["case"] + varying,
                [[c] + [_json(runs[c].config.get(k)) for k in varying] for c in cases],
            )
        )
    else:
        out.append("(none)")
    return "\n".join(out)


def _timing(runs: Mapping[str, Any], cases: list[str], timings: Mapping[str, float] | None) -> str:
    rows = []
    for c in cases:
        s = runs[c].summary or {}
        rows.append(
            [
                c,
                _f(s.get("wall_seconds", math.nan), 1),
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
        "## Time per part",
        "",
        "Training time of each case, from its `summary.json` (cases trained together in one "
        "batch share its wall time and ticks):",
        "",
        _table(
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
            _table(["part", "seconds"], [[k, _f(float(v), 1)] for k, v in sorted(timings.items())]),
        ]
    return "\n".join(out)


def _gain_rows(runs, cases, measures):
    return [
        [
            c,
            runs[c].config.get("runs", len(measures[c]["final_gain"])),
            _boot(measures[c]["early_gain"]),
            _boot(measures[c]["final_gain"]),
        ]
        for c in cases
        if c in runs
    ]


GAIN_HEADER = [
    "case",
    "runs",
    f"early gain (first {stats.EARLY_TRIALS} trials)",
    f"final gain (last {stats.FINAL_FRACTION:.0%} of trials)",
]


def upper_left_share(run: Any, agent: int = 0) -> np.ndarray:
    """[R] share of an agent's real steps taken from cells above the diagonal y > x."""
    v = run.final["visits"]
    v = (v.numpy() if hasattr(v, "numpy") else np.asarray(v))[:, agent].astype(np.float64)
    w = int(run.config["width"])
    s = np.arange(v.shape[-1])
    above = (s // w) > (s % w)
    return (v * above).sum(axis=1) / np.maximum(v.sum(axis=1), 1)


FIG6_TRIAL_CASES = ("case3_trial", "case6_trial")
CLAIM3_MEASURES = (
    "Which measure supports which part of claim 3: summed trials to plateau (Fig. 8, left) "
    "decides 3a-3c, early gain (Fig. 5) decides 3d-3f, and summed real steps to plateau "
    "(Fig. 8, right) gives 3g-3i, supporting evidence in real experience that does not enter "
    "claim 3's verdict."
)


def _imaginary_rows(
    runs: Mapping[str, Any], measures: Mapping[str, dict], cases: Sequence[str]
) -> list[list]:
    rows = []
    for c in cases:
        if c not in runs:
            continue
        steps = stats.metric_matrix(runs[c].trials, "steps").sum(axis=-1).mean(axis=1)
        im = measures[c]["imaginary_total"]
        row = [c, _boot(im, 0), _boot(im / np.maximum(steps, 1), 2)]
        if c in FIG6_TRIAL_CASES:
            early = stats.metric_matrix(runs[c].trials, "imaginary_steps")
            row.append(_boot(stats.early_gain(early).mean(axis=1), 0))
        rows.append(row)
    return rows


def _fig6_note(runs: Mapping[str, Any]) -> str:
    trial = [c for c in FIG6_TRIAL_CASES if c in runs]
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
            "(case3_trial, case6_trial) is loaded. " + fixed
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
        for c in ("case7", "case8", "case9")
        if c in runs
        for i, (sx, sy, gx, gy) in enumerate(runs[c].config["agents"])
    ]
    return _table(["case", "agent", "start (x, y)", "goal (x, y)"], rows)


def _early_coverage(runs: Mapping[str, Any], measures: Mapping[str, dict]) -> str:
    """Claim 4's early measures: agent 1's coverage at trials 1, 2, 3, 5, 10, and its trials
    and real steps until 90% and 99% coverage."""
    cases = [c for c in ("case7", "case8", "case9") if c in runs]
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
        _table(
            ["case"] + [f"trial {t}" for t in at],
            [
                [c] + [_boot(measures[c].get(f"agent1_coverage_at{t}", np.array([]))) for t in at]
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
        key = stats._level_key(share)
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
                _boot(m[f"agent1_trials_to_cov{key}"], 1),
                _boot(m[f"agent1_steps_to_cov{key}"], 0),
                f"{int(cens.sum())} of {cens.size}",
            ]
    out.append(_table(header, rows))
    return "\n".join(out)


def _figure_sections(
    runs: Mapping[str, Any], figs: Mapping[str, Path], fig_rel: str, measures: Mapping[str, dict]
) -> str:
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

    def link(name, title):
        out.extend(["", f"### {title}", ""])
        if name in figs:
            out.append(f"![{title}]({fig_rel}/{name}.png)")
        else:
            out.append("(figure not drawn: its cases, or the map tools, are missing)")
        out.append("")

    link("fig2_map", "Fig. 2: the map")
    for name, title, cases in [
        ("fig4_gain_cases_1_3", "Fig. 4: gain, cases 1-3", ["case1", "case2", "case3"]),
        ("fig5_gain_cases_3_6", "Fig. 5: gain, cases 3-6", ["case3", "case4", "case5", "case6"]),
    ]:
        link(name, title)
        out.append(_table(GAIN_HEADER, _gain_rows(runs, cases, measures)))

    link("fig6_imaginary_steps", "Fig. 6: accumulated imaginary steps")
    out += [_fig6_note(runs), ""]
    rows = []
    for c in ["case3", "case4", "case5", "case6"]:
        if c not in runs:
            continue
        steps = stats.metric_matrix(runs[c].trials, "steps").sum(axis=-1).mean(axis=1)
        im = measures[c]["imaginary_total"]
        rows.append([c, _boot(im, 0), _boot(im / np.maximum(steps, 1), 2)])
    out.append(
        _table(["case", "imaginary steps per agent, whole run", "imaginary per real step"], rows)
    )
    trial_rows = _imaginary_rows(runs, measures, FIG6_TRIAL_CASES)
    if trial_rows:
        out += [
            "",
            "Trial mode (what Fig. 6 draws):",
            "",
            _table(
                [
                    "case",
                    "imaginary steps per agent, whole run",
                    "imaginary per real step",
                    f"imaginary steps per real trial, first {stats.EARLY_TRIALS} trials",
                ],
                trial_rows,
            ),
        ]

    link("fig7_visits_agent1_case3", "Fig. 7: agent 1's visits, case 3")
    if "case3" in runs:
        out.append(
            _table(
                [
                    "case",
                    "share of agent 1's steps from cells with y > x "
                    "(upper left of the start-goal diagonal)",
                ],
                [["case3", _boot(upper_left_share(runs["case3"]))]],
            )
        )

    from kshare_torch.report.figures import EARLY_SNAPSHOTS, plateau_table, snapshot_indices

    link("fig8_trials_to_plateau", "Fig. 8: summed trials to plateau")
    levels = paper.case1_levels(runs)
    rows = plateau_table(runs)
    if rows:
        out.append(
            _table(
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
                        _ci(r["mean"], r["low"], r["high"], 1),
                        f"{r['censored']} of {r['agent_runs']}",
                        r["trials"],
                        _ci(r["steps_mean"], r["steps_low"], r["steps_high"], 0),
                    ]
                    for r in rows
                ],
            )
        )
        out += [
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
    else:
        out.append("(not computed: case 1, which sets the plateau levels, is missing)")

    link("fig9_11_starts_goals", "Figs. 9-11: starts and goals of cases 7-9")
    out.append(_starts_goals_table(runs))

    link("fig12_cases_7_9", "Fig. 12: cases 7-9")
    rows = [
        [
            c,
            _boot(measures[c]["agent1_early_gain"]),
            _boot(measures[c]["agent1_final_gain"]),
            _boot(measures[c].get("early_coverage", np.array([]))),
            _boot(measures[c].get("final_coverage", np.array([]))),
        ]
        for c in ["case7", "case8", "case9"]
        if c in runs
    ]
    out.append(
        _table(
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

    link("fig13_visits_cases_7_9", "Fig. 13: visits, cases 7-9")
    rows = []
    shown: set[int] = set()
    for c in ["case7", "case8", "case9"]:
        if c not in runs:
            continue
        fin = runs[c].final
        va = fin["visits_at"]
        va = (va.numpy() if hasattr(va, "numpy") else np.asarray(va)).sum(axis=1)  # [R, K, S]
        snaps = [int(t) for t in fin["snapshot_trials"]]
        shown.update(snaps[k] for k in snapshot_indices(snaps))
        for k in range(len(snaps)):
            rows.append([c, snaps[k], _boot((va[:, k] > 0).mean(axis=-1))])
    if shown:
        early = all(t in shown for t in EARLY_SNAPSHOTS)
        out += [
            "The figure shows the visits after the first "
            + ", ".join(str(t) for t in sorted(shown))
            + " trials"
            + (
                " (the early ones, while the model is being built)"
                if early
                else " (the runs recorded no snapshots at trials "
                + ", ".join(str(t) for t in EARLY_SNAPSHOTS)
                + ", so three spread over the recorded ones)"
            )
            + "; the table lists every recorded snapshot.",
            "",
        ]
    out.append(_table(["case", "after trials", "share of cells visited by any agent"], rows))

    link("fig_step_vs_trial", "Step mode vs trial mode")
    rows = []
    for a, b in [("case3", "case3_trial"), ("case6", "case6_trial")]:
        if a in runs and b in runs:
            for key in ("early_gain", "final_gain"):
                rows.append(
                    [
                        f"{a} - {b}",
                        key,
                        _ci(*stats.bootstrap_diff_ci(measures[a][key], measures[b][key])),
                    ]
                )
    out.append(
        _table(
            GAIN_HEADER,
            _gain_rows(runs, ["case3", "case3_trial", "case6", "case6_trial"], measures),
        )
    )
    if rows:
        out += ["", _table(["difference", "measure", "step - trial [95% CI, paired by run]"], rows)]
    reading = mode_reading(runs)
    if reading:
        out += ["", reading]
    return "\n".join(out)


def _claim_figure(claim: paper.Claim, figs: Mapping[str, Path], fig_rel: str) -> str:
    """The claims table's figure cell: a link to the figure that shows the claim's measure,
    with its panel."""
    if not claim.figure:
        return "optimality table" if claim.number == 5 else ""
    name = FIGURE_TITLES.get(claim.figure, claim.figure)
    panel = f", {claim.panel}" if claim.panel else ""
    if claim.figure not in figs:
        return f"{name}{panel} (not drawn)"
    return f"[{name}]({fig_rel}/{claim.figure}.png){panel}"


MODE_PAIRS = (("case3", "case3_trial"), ("case6", "case6_trial"))


def _late_per_run(run: Any, column: str) -> np.ndarray:
    """[R, A, T'] of a trials column over the last FINAL_FRACTION of the trials."""
    m = stats.metric_matrix(run.trials, column)
    return m[..., int(round((1 - stats.FINAL_FRACTION) * m.shape[-1])) :]


def mode_measures(run: Any) -> dict[str, np.ndarray]:
    """Per run [R], over the last FINAL_FRACTION of the trials (where final gain is taken):
    gain, real steps per trial and puddle hits per trial (means over agents and trials),
    imaginary steps per real step, and the model's coverage at the last trial."""
    steps = _late_per_run(run, "steps")
    return {
        "gain": _late_per_run(run, "gain").mean(axis=(1, 2)),
        "steps": steps.mean(axis=(1, 2)),
        "puddles": _late_per_run(run, "puddle_hits").mean(axis=(1, 2)),
        "imaginary": _late_per_run(run, "imaginary_steps").sum(axis=(1, 2))
        / np.maximum(steps.sum(axis=(1, 2)), 1),
        "coverage": stats.metric_matrix(run.trials, "coverage")[..., -1].mean(axis=1),
    }


def mode_reading(runs: Mapping[str, Any]) -> str:
    """One computed line on why trial mode ends with a higher gain than step mode: the
    differences (trial - step, paired by run) over the last FINAL_FRACTION of the trials in
    gain, real steps per trial, puddle hits per trial, imaginary steps per real step
    and coverage, for each case run in both modes; "" when no case was."""
    pairs = [(a, b) for a, b in MODE_PAIRS if a in runs and b in runs]
    if not pairs:
        return ""
    words = {
        "gain": ("gain", 3),
        "steps": ("real steps per trial", 2),
        "puddles": ("puddle hits per trial", 3),
        "imaginary": ("imaginary steps per real step", 2),
        "coverage": ("coverage at the last trial", 4),
    }
    bits, shorter, fewer, plans, wider, complete, gains = [], [], [], [], [], [], []
    for step, trial in pairs:
        ms, mt = mode_measures(runs[step]), mode_measures(runs[trial])
        diffs = {k: stats.bootstrap_diff_ci(mt[k], ms[k]) for k in words}
        bits.append(
            f"{step}: "
            + ", ".join(
                f"{words[k][0]} {_f(ms[k].mean(), words[k][1])} vs "
                f"{_f(mt[k].mean(), words[k][1])} ({_ci(*diffs[k], words[k][1])})"
                for k in words
            )
        )
        shorter.append(diffs["steps"][2] < 0)
        gains.append(_direction(diffs["gain"]))
        fewer.append(_direction(diffs["puddles"]))
        plans.append(_direction(diffs["imaginary"]))
        wider.append(_direction(diffs["coverage"]))
        if min(ms["coverage"].mean(), mt["coverage"].mean()) >= 0.99:
            complete.append(step)

    def both(signs, less, same, more):
        w = [{-1: less, 0: same, 1: more}[x] for x in signs]
        if len(set(w)) == 1:
            return w[0] + (" in both cases" if len(w) > 1 else "")
        return " and ".join(f"{x} ({t})" for x, (_, t) in zip(w, pairs, strict=True))

    better = all(g == 1 for g in gains)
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
            if all(shorter)
            else "not shorter in every case"
        )
        + " and "
        + both(fewer, "hit fewer puddles", "hit about as many puddles", "hit more puddles")
        + ", its model "
        + both(
            wider,
            "covers fewer state-action pairs",
            "covers about as many state-action pairs",
            "covers more state-action pairs",
        )
        + (
            " (though both modes cover at least 99% in "
            + ", ".join(complete)
            + ", so there coverage cannot explain the difference)"
            if complete
            else ""
        )
        + ", and it plans "
        + both(plans, "less per real step", "about as much per real step", "more per real step")
        + (
            ", so its better routes are not bought with more planning; what differs is where "
            "planning starts: a whole imaginary trial from the start state (trial mode) "
            "against rollouts of at most H steps from wherever the agent is (step mode)."
            if better and 1 not in plans
            else "."
        )
    )


def _direction(ci: tuple[float, float, float]) -> int:
    """-1, 0 or 1: the 95% interval lies below 0, holds 0, or lies above 0."""
    return -1 if ci[2] < 0 else 1 if ci[1] > 0 else 0


def _claims(
    claims: list[paper.Claim], figs: Mapping[str, Path] | None = None, fig_rel: str = FIGURE_DIR
) -> str:
    figs = figs or {}
    rules = sorted({c.rule for c in claims})
    verdicts = paper.claim_verdicts(claims)
    out = [
        "## Claims of the paper (SPEC section 6)",
        "",
        "Each verdict is computed from the runs by the rule in its row. Differences are "
        "mean(A) - mean(B) of per-run values, bootstrapped over runs, paired by run index "
        "when both cases have the same runs (run i of every case uses the same seed and "
        "run index: common random numbers). Rules used:",
        "",
    ]
    out += [f"- {r}" for r in rules]
    out += [
        "",
        "A claim holds when all its parts hold; a part whose case is missing is not "
        "evaluated. With few runs the percentile bootstrap is too narrow; trust the "
        "verdicts more the more runs there are. The figure column links the figure (and "
        "panel) that draws each part's measure.",
        "",
        _table(
            ["claim", "statement", "estimate [95% CI]", "verdict", "figure", "rule", "compared"],
            [
                [
                    c.label,
                    c.text,
                    _ci(c.estimate, c.low, c.high),
                    _verdict(c.holds) + (" (supporting)" if c.supporting else ""),
                    _claim_figure(c, figs, fig_rel),
                    c.rule,
                    c.detail,
                ]
                for c in claims
            ],
        ),
        "",
        _table(["claim", "verdict"], [[n, _verdict(v)] for n, v in verdicts.items()]),
    ]
    if any(c.supporting for c in claims):
        out += [
            "",
            "Parts marked (supporting) are reported as evidence but do not enter their "
            "claim's verdict. " + CLAIM3_MEASURES,
        ]
    return "\n".join(out)


def _optimality(optimality: pd.DataFrame | None) -> str:
    out = ["## Optimality of the learned policies", ""]
    if optimality is None or optimality.empty:
        out.append(
            "Not computed (no optimality table: the true-MDP tools or the maps were not "
            "available, or it was not asked for)."
        )
        return "\n".join(out)
    out += [
        "Per case and agent: V_pi(start) / V*(start), the exact discounted value of the "
        "final greedy policy (ties split evenly) on the true MDP over the optimum from value "
        "iteration; and the mean gain of the final epsilon-greedy policy against the "
        "optimal epsilon-greedy one (Monte Carlo). Intervals are over runs.",
        "",
    ]
    rows = []
    order = {c: i for i, c in enumerate(ordered_cases(list(optimality["case"].unique())))}
    df = optimality.assign(_o=optimality["case"].map(order)).sort_values(["_o", "agent", "run"])
    for (_case, agent), grp in df.groupby(["_o", "agent"], sort=True):
        g = grp.sort_values("run")
        rows.append(
            [
                g["case"].iloc[0],
                agent + 1,
                len(g),
                _boot(g["value_ratio"].to_numpy()),
                _f(g["v_star"].iloc[0]),
                _boot(g["gain_pi"].to_numpy()),
                _f(g["gain_opt"].iloc[0]),
                _boot(g["gain_ratio"].to_numpy()),
            ]
        )
    out.append(
        _table(
            [
                "case",
                "agent",
                "runs",
                "V_pi/V* [95% CI]",
                "V*(start)",
                "eps-greedy gain of learned q",
                "optimal eps-greedy gain",
                "gain ratio",
            ],
            rows,
        )
    )
    return "\n".join(out)


SENSITIVITY_MEASURES = (
    ("early_gain", "early gain", "highest", 1),
    ("final_gain", "final gain", "highest", 1),
    ("trials_to_plateau", "trials to plateau", "fewest", -1),
)
"""(column, words, best, sign): sign 1 when higher is better."""


def _value(v: float) -> str:
    return f"{float(v):.4g}"


def _sensitivity_figures(
    table: pd.DataFrame, settings: Mapping, out_dir: Path, dpi: int = 110
) -> dict[str, Path]:
    import matplotlib.pyplot as plt

    from kshare_torch.report.figures import sensitivity_figure

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    for field in dict.fromkeys(table["field"]):
        fig = sensitivity_figure(table, field, settings.get("defaults", {}).get(field))
        path = out_dir / f"sensitivity_{field}.png"
        fig.savefig(path, dpi=dpi, metadata={"Software": None})
        plt.close(fig)
        paths[f"sensitivity_{field}"] = path
    return paths


def _per_run(part: pd.DataFrame, value: float, measure: str) -> np.ndarray:
    return part.loc[np.isclose(part["value"], value)].sort_values("run")[measure].to_numpy()


def sensitivity_reading(part: pd.DataFrame, field: str) -> str:
    """One computed line on one case's sweep of one field: per measure, the best value and
    how it compares with the default (paired by run: every point shares the runs' streams).

    part: the rows of sensitivity.csv of one case and field.
    """
    case = part["case"].iloc[0]
    default = float(part.loc[part["default"].astype(bool), "value"].iloc[0])
    values = sorted(set(part["value"].astype(float)))
    bits = []
    for measure, words, best_word, sign in SENSITIVITY_MEASURES:
        means = {v: float(_per_run(part, v, measure).mean()) for v in values}
        if np.ptp(list(means.values())) <= 1e-12 * max(1.0, abs(means[default])):
            bits.append(f"{words} the same at every value ({_f(means[default], 3)})")
            continue
        best = max(values, key=lambda v: sign * means[v])
        other = (
            best
            if best != default
            else max(
                (v for v in values if v != default), key=lambda v: sign * means[v], default=None
            )
        )
        text = f"{words} {best_word} at {field}={_value(best)}" + (
            " (the default)" if best == default else ""
        )
        if other is not None:
            a, b = _per_run(part, other, measure), _per_run(part, default, measure)
            est, low, high = stats.bootstrap_diff_ci(a, b)
            apart = low > 0 or high < 0
            digits = 1 if measure == "trials_to_plateau" else 3
            diff = _ci(est, low, high, digits)
            if best == default:
                text += (
                    f", ahead of the next best {field}={_value(other)} "
                    + ("(separated" if apart else "(not separated")
                    + f": {field}={_value(other)} - default {diff})"
                )
            else:
                text += (
                    ", separated from" if apart else ", not separated from"
                ) + f" the default {field}={_value(default)} (difference {diff})"
        bits.append(text)
    return f"{case}, {field}: " + "; ".join(bits) + "."


def _sensitivity(
    table: pd.DataFrame, settings: Mapping, figs: Mapping[str, Path], fig_rel: str
) -> str:
    defaults = settings.get("defaults", {})
    fields = list(dict.fromkeys(table["field"]))
    cases = list(dict.fromkeys(table["case"]))
    out = [
        "## Sensitivity to p, eta and H (" + ", ".join(cases) + ")",
        "",
        "Each field varies alone, the others at their defaults ("
        + ", ".join(f"{f} = {_value(defaults[f])}" for f in fields if f in defaults)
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
        "Folders: `sensitivity/<case>/<field>=<value>`, the defaults in "
        "`sensitivity/<case>/base`; the table is `sensitivity/sensitivity.csv`.",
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
                        _value(v) + (" (default)" if bool(pv["default"].iloc[0]) else ""),
                        pv["run"].nunique(),
                        _boot(pv.sort_values("run")["early_gain"].to_numpy()),
                        _boot(pv.sort_values("run")["final_gain"].to_numpy()),
                        _boot(pv.sort_values("run")["trials_to_plateau"].to_numpy(), 1),
                        int(pv["plateau_censored"].sum()),
                    ]
                )
    out.append(
        _table(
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
        name = f"sensitivity_{field}"
        out += ["", f"### Sensitivity to {field}", ""]
        if name in figs:
            out += [f"![sensitivity to {field}]({fig_rel}/{name}.png)", ""]
        out += [
            "- "
            + sensitivity_reading(table[(table["case"] == c) & (table["field"] == field)], field)
            for c in cases
            if ((table["case"] == c) & (table["field"] == field)).any()
        ]
    return "\n".join(out)


def _trial(t: float) -> str:
    return "none" if t < 0 else str(int(t))


def readings_reading(summary: pd.DataFrame, settings: Mapping, claim5: bool | None) -> list[str]:
    """The computed sentences of the readings section: which readings reach 0.95 of the
    optimum (claim 5's rule) and after how many trials, and what that means for claim 5."""
    level = 1 - paper.OPTIMALITY_TOLERANCE
    trials = settings.get("trials", "n/a")
    lines = []
    reach = summary[summary["reached"] >= 0]
    for reading in dict.fromkeys(summary["reading"]):
        part = summary[summary["reading"] == reading]
        bits = []
        for _, r in part.iterrows():
            when = (
                f"reaches {level:.2f} (lower 95% bound) at trial {r['reached']}"
                if r["reached"] >= 0
                else f"below {level:.2f} at every snapshot"
            )
            runs = f"{r['runs_reaching']}/{r['runs']} runs stay at or above it" + (
                " from trial "
                + _ci(r["trials_to_level"], r["trials_to_level_low"], r["trials_to_level_high"], 0)
                + " on (mean over those runs)"
                if r["runs_reaching"]
                else ""
            )
            bits.append(
                f"{r['case']} {_ci(r['ratio'], r['ratio_low'], r['ratio_high'])} at trial "
                f"{r['last_trial']}, {when} ({runs})"
            )
        lines.append(f"- `{reading}`: " + "; ".join(bits) + ".")
    best = summary.loc[summary.groupby("case")["ratio"].idxmax()]
    lines.append(
        "- Highest at the last snapshot: "
        + "; ".join(
            f"{r['case']}: `{r['reading']}` ({_ci(r['ratio'], r['ratio_low'], r['ratio_high'])})"
            for _, r in best.iterrows()
        )
        + "."
    )
    paper_verdict = {True: "holds", False: "does not hold", None: "is not evaluated"}[claim5]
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


def _readings(
    table: pd.DataFrame,
    settings: Mapping,
    figs: Mapping[str, Path],
    fig_rel: str,
    claim5: bool | None,
) -> str:
    words = settings.get("readings", {})
    level = 1 - paper.OPTIMALITY_TOLERANCE
    summary = paper.reading_summary(table)
    engines = set(settings.get("engines", {}).values())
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
        "`readings/<reading>/<case>`; the table is `readings/readings.csv`.",
        "",
    ]
    if "readings_value_ratio" in figs:
        out += [f"![claim 5 under the readings]({fig_rel}/readings_value_ratio.png)", ""]
    out += readings_reading(summary, settings, claim5)
    rows = [
        [
            f"`{r['reading']}`",
            r["case"],
            r["runs"],
            _ci(r["ratio"], r["ratio_low"], r["ratio_high"]),
            _verdict(r["holds"]),
            _trial(r["reached"]),
            f"{r['runs_reaching']}/{r['runs']}",
            _ci(r["trials_to_level"], r["trials_to_level_low"], r["trials_to_level_high"], 0)
            if r["runs_reaching"]
            else "n/a",
        ]
        for _, r in summary.iterrows()
    ]
    out += [
        "",
        _table(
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


SHARE_DELAY_HEADING = "## Knowledge that arrives late: sharing every K ticks (issue 14)"


def _share_delay_arms(part: pd.DataFrame) -> list[str]:
    """The arms of a share-delay table in order: the periods ascending, then never."""
    arms = set(part["arm"].astype(str))
    periods = sorted((a for a in arms if a != "never"), key=float)
    return periods + (["never"] if "never" in arms else [])


def _arm_runs(part: pd.DataFrame, arm: str, measure: str) -> np.ndarray:
    rows = part.loc[part["arm"].astype(str) == arm].sort_values("run")
    return rows[measure].to_numpy(dtype=np.float64)


def share_delay_stop(part: pd.DataFrame) -> int | None:
    """The smallest K of one case's rows of share_delay.csv whose early gain is not
    separated above never's (the lower end of the paired 95% bootstrap interval of
    K - never is <= 0), or None when every K tried is separated above never."""
    never = _arm_runs(part, "never", "early_gain")
    for arm in _share_delay_arms(part):
        if arm == "never":
            continue
        low = stats.bootstrap_diff_ci(_arm_runs(part, arm, "early_gain"), never)[1]
        if not low > 0:
            return int(float(arm))
    return None


def share_delay_reading(table: pd.DataFrame) -> list[str]:
    """The computed verdict lines of the share-delay study, per case of the tidy table
    (share_delay.csv): each K against never (paired by run) in early gain and summed trials
    to plateau; whether sharing pays at every K tried or from which K on it stops paying
    (`share_delay_stop`); and the cost of delay, the largest K's early gain minus K = 1's."""
    lines = []
    for case in dict.fromkeys(table["case"]):
        part = table[table["case"] == case]
        arms = _share_delay_arms(part)
        periods = [a for a in arms if a != "never"]
        if "never" in arms:
            for arm in periods:
                bits = []
                for measure, words, digits in (
                    ("early_gain", "early gain", 3),
                    ("trials_to_plateau", "trials to plateau", 1),
                ):
                    est, low, high = stats.bootstrap_diff_ci(
                        _arm_runs(part, arm, measure), _arm_runs(part, "never", measure)
                    )
                    apart = "separated" if low > 0 or high < 0 else "not separated"
                    bits.append(f"{words} {_ci(est, low, high, digits)} ({apart})")
                lines.append(f"- {case}, K = {arm} minus never: " + "; ".join(bits) + ".")
            stop = share_delay_stop(part)
            if stop is None:
                verdict = f"sharing pays at every K tried (up to {periods[-1]})"
            elif str(stop) == periods[0]:
                verdict = (
                    f"sharing does not pay at any K tried: already at K = {stop} the early "
                    "gain is not separated above never's"
                )
            else:
                verdict = (
                    f"sharing stops paying at K = {stop} (the smallest K whose early gain is "
                    "not separated above never's)"
                )
            lines.append(f"- {case}: {verdict}.")
        if len(periods) > 1:
            first, last = periods[0], periods[-1]
            est, low, high = stats.bootstrap_diff_ci(
                _arm_runs(part, last, "early_gain"), _arm_runs(part, first, "early_gain")
            )
            apart = "separated" if low > 0 or high < 0 else "not separated"
            lines.append(
                f"- {case}: cost of delay, early gain at K = {last} minus at K = {first}: "
                f"{_ci(est, low, high)} ({apart})."
            )
    return lines


def share_delay_section(
    table: pd.DataFrame, settings: Mapping, figs: Mapping[str, Path], fig_rel: str
) -> str:
    """The report's share-delay section (also `kshare share-delay`'s SHARE_DELAY.md)."""
    cases = list(dict.fromkeys(table["case"]))
    periods = settings.get("periods", [])
    out = [
        SHARE_DELAY_HEADING,
        "",
        "The proposed method's group model is exchanged every K ticks (`--share-every K`): an "
        "agent's own real observations enter its own view at once, the other members' arrive "
        "at the next exchange, every K ticks; K = 1 is the paper's reading. The arm never is "
        "the same case with no exchange at all (`--groups none`: each agent alone, its own "
        "rows only). "
        + ("Cases " if len(cases) > 1 else "Case ")
        + " and ".join(c.removeprefix("case") for c in cases)
        + " at K = "
        + ", ".join(str(k) for k in periods)
        + f" and never, {settings.get('runs', 'n/a')} runs of {settings.get('trials', 'n/a')} "
        f"trials per arm (step cap {settings.get('step_cap', 'n/a')}). Run i of every arm "
        "uses the same random streams, so differences are paired by run. Early gain over the "
        f"first {stats.EARLY_TRIALS} trials and final gain over the last "
        f"{stats.FINAL_FRACTION:.0%} are means over agents; trials and real steps to plateau "
        "are summed over agents against ONE level per case and agent, the K = 1 arm's (90% "
        "of its final gain, mean over runs), applied to every arm, so the arms are measured "
        "against the same bar (an agent that never reaches it counts all its trials and "
        "steps: censored, a lower bound). Folders: `share_delay/<case>/K<k>` and "
        "`share_delay/<case>/never`; the table is `share_delay/share_delay.csv` (K empty for "
        "never).",
        "",
    ]
    rows = []
    for case in cases:
        part = table[table["case"] == case]
        for arm in _share_delay_arms(part):
            pv = part.loc[part["arm"].astype(str) == arm].sort_values("run")
            rows.append(
                [
                    case,
                    arm if arm == "never" else f"K = {arm}",
                    pv["run"].nunique(),
                    _boot(pv["early_gain"].to_numpy()),
                    _boot(pv["final_gain"].to_numpy()),
                    _boot(pv["trials_to_plateau"].to_numpy(), 1),
                    int(pv["plateau_censored"].sum()),
                    _boot(pv["steps_to_plateau"].to_numpy(), 0),
                ]
            )
    out.append(
        _table(
            [
                "case",
                "arm",
                "runs",
                f"early gain (first {stats.EARLY_TRIALS} trials) [95% CI]",
                f"final gain (last {stats.FINAL_FRACTION:.0%})",
                "trials to plateau (sum over agents)",
                "censored agent-runs",
                "real steps to plateau (sum over agents)",
            ],
            rows,
        )
    )
    if "share_delay" in figs:
        out += ["", f"![sharing every K ticks]({fig_rel}/share_delay.png)"]
    out += ["", *share_delay_reading(table)]
    return "\n".join(out)


def _share_delay_figures(
    table: pd.DataFrame, settings: Mapping, out_dir: Path, dpi: int = 110
) -> dict[str, Path]:
    import matplotlib.pyplot as plt

    from kshare_torch.report.figures import share_delay_figure

    out_dir.mkdir(parents=True, exist_ok=True)
    fig = share_delay_figure(table)
    path = out_dir / "share_delay.png"
    fig.savefig(path, dpi=dpi, metadata={"Software": None})
    plt.close(fig)
    return {"share_delay": path}


def load_share_delay(results_dir: str | Path) -> tuple[pd.DataFrame, dict] | None:
    """The share-delay study of a results folder (`share_delay/share_delay.csv` and
    `share_delay.json`, written by `kshare reproduce` or `kshare share-delay`), or None when
    it has none. The arm column is read as text ("1", ..., "never")."""
    root = Path(results_dir) / SHARE_DELAY_DIR
    if not (root / SHARE_DELAY_CSV).is_file() or not (root / SHARE_DELAY_JSON).is_file():
        return None
    table = pd.read_csv(root / SHARE_DELAY_CSV, dtype={"arm": str})
    return table, json.loads((root / SHARE_DELAY_JSON).read_text())


def write_report(
    results_dir: str | Path,
    runs: Mapping[str, Any],
    timings: Mapping[str, float] | None = None,
    optimality: pd.DataFrame | None = None,
    draw_figures: bool = True,
    sensitivity: tuple[pd.DataFrame, Mapping] | None = None,
    readings: tuple[pd.DataFrame, Mapping] | None = None,
    share_delay: tuple[pd.DataFrame, Mapping] | None = None,
) -> Path:
    """Write `<results_dir>/REPORT.md` (and the figures under `figures/`) and return its path.

    Args:
        runs: case name -> loaded Run.
        timings: seconds of parts other than training (e.g. {"optimality": 12.3}), or None.
        optimality: `optimality_table`'s DataFrame, or None (claim 5 not evaluated).
        sensitivity: the sensitivity study's table (`sensitivity.csv`: case, field, value,
            default, run and `kshare sweep`'s measures) and its settings (`sensitivity.json`),
            or None (no section).
        readings: claim 5's readings study: its table (`readings.csv`: reading, case, run,
            agent, trial, value_ratio) and settings (`readings.json`), or None (no section).
        share_delay: the share-delay study (issue 14): its table (`share_delay.csv`: case,
            arm, K, run and the measures) and settings (`share_delay.json`), or None (no
            section).
    """
    from kshare_torch.report import figures

    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    cases = ordered_cases(list(runs))
    figs = figures.save_all(runs, results_dir / FIGURE_DIR) if draw_figures else {}
    if sensitivity is not None and draw_figures:
        figs.update(_sensitivity_figures(*sensitivity, results_dir / FIGURE_DIR))
    if readings is not None and draw_figures:
        figs.update(_readings_figures(*readings, results_dir / FIGURE_DIR))
    if share_delay is not None and draw_figures:
        figs.update(_share_delay_figures(*share_delay, results_dir / FIGURE_DIR))
    levels = paper.case1_levels(runs)
    measures = {c: stats.run_measures(runs[c], levels) for c in cases}
    claims = paper.evaluate_claims(runs, optimality)
    parts = [
        "# Reproduction report: knowledge sharing in multi-agent Q-learning (Ito et al., 2003)",
        "",
        f"Cases loaded: {', '.join(cases) if cases else '(none)'}.",
        "",
        "Agent numbers follow the paper (agent 1 is agent index 0 in the run folders).",
    ]
    if cases:
        parts += [
            "",
            _configuration(runs, cases),
            "",
            _timing(runs, cases, timings),
            "",
            _figure_sections(runs, figs, FIGURE_DIR, measures),
        ]
    if sensitivity is not None:
        parts += ["", _sensitivity(*sensitivity, figs, FIGURE_DIR)]
    parts += ["", _claims(claims, figs, FIGURE_DIR), "", _optimality(optimality), ""]
    if readings is not None:
        claim5 = paper.claim_verdicts(claims).get(5)
        parts += [_readings(*readings, figs, FIGURE_DIR, claim5), ""]
    if share_delay is not None:
        parts += [share_delay_section(*share_delay, figs, FIGURE_DIR), ""]
    path = results_dir / "REPORT.md"
    path.write_text("\n".join(parts), encoding="utf-8")
    return path


def load_results(results_dir: str | Path) -> dict[str, Any]:
    """Every case folder (a sub-folder with config.json) of a results folder, by name."""
    from kshare_torch.runs import load_run

    results_dir = Path(results_dir)
    names = [p.name for p in results_dir.iterdir() if (p / "config.json").is_file()]
    return {n: load_run(results_dir / n) for n in ordered_cases(names)}


def render_report(
    results_dir: str | Path,
    optimality: bool = True,
    episodes: int = MC_EPISODES,
    world_loader: Callable[[Mapping], Any] = default_world_loader,
) -> Path:
    """Load all case folders of `results_dir` and rewrite its figures and REPORT.md.

    The optimality table is read from `optimality.csv` when present, else computed (when
    `optimality`) and written there, so re-rendering is fast and gives the same report.
    `timings.json` (part -> seconds), when present, fills the timing section.
    """
    results_dir = Path(results_dir)
    runs = load_results(results_dir)
    timings = None
    if (results_dir / TIMINGS_JSON).is_file():
        timings = json.loads((results_dir / TIMINGS_JSON).read_text())
    table = None
    csv = results_dir / OPTIMALITY_CSV
    if csv.is_file():
        table = pd.read_csv(csv)
    elif optimality and runs:
        try:
            table = optimality_table(runs, world_loader, episodes=episodes)
        except (ImportError, ValueError, OSError) as e:
            # No true-MDP tools yet, or the runs' map cannot be loaded (MapError).
            log.info("optimality table not computed: %s", e)
            table = None
        if table is not None:
            table.to_csv(csv, index=False)
            # Re-read so a fresh table and a cached one format the same floats.
            table = pd.read_csv(csv)
    return write_report(
        results_dir,
        runs,
        timings,
        table,
        sensitivity=load_sensitivity(results_dir),
        readings=load_readings(results_dir),
        share_delay=load_share_delay(results_dir),
    )


def load_sensitivity(results_dir: str | Path) -> tuple[pd.DataFrame, dict] | None:
    """The sensitivity study of a results folder (`sensitivity/sensitivity.csv` and
    `sensitivity.json`, written by `kshare reproduce`), or None when it has none."""
    root = Path(results_dir) / SENSITIVITY_DIR
    if not (root / SENSITIVITY_CSV).is_file() or not (root / SENSITIVITY_JSON).is_file():
        return None
    return pd.read_csv(root / SENSITIVITY_CSV), json.loads((root / SENSITIVITY_JSON).read_text())


def load_readings(results_dir: str | Path) -> tuple[pd.DataFrame, dict] | None:
    """Claim 5's readings study of a results folder (`readings/readings.csv` and
    `readings.json`, written by `kshare reproduce`), or None when it has none."""
    root = Path(results_dir) / READINGS_DIR
    if not (root / READINGS_CSV).is_file() or not (root / READINGS_JSON).is_file():
        return None
    return pd.read_csv(root / READINGS_CSV), json.loads((root / READINGS_JSON).read_text())


def _readings_figures(
    table: pd.DataFrame, settings: Mapping, out_dir: Path, dpi: int = 110
) -> dict[str, Path]:
    import matplotlib.pyplot as plt

    from kshare_torch.report.figures import readings_figure

    out_dir.mkdir(parents=True, exist_ok=True)
    fig = readings_figure(table, settings.get("readings", {}))
    if fig is None:
        return {}
    path = out_dir / "readings_value_ratio.png"
    fig.savefig(path, dpi=dpi, metadata={"Software": None})
    plt.close(fig)
    return {"readings_value_ratio": path}
