"""The paper's figures from loaded runs, one function per figure.

Every function takes the dict of loaded runs (case name -> Run, as `kshare_torch.runs.load_run`
gives) and returns a matplotlib Figure, or None when a case it needs is missing (logged).
Curves are the mean over agents, then over runs; bands are pointwise 95% percentile
bootstraps over runs (`stats.bootstrap_band`), computed on the plotted curves, so the band is
that of the plotted line.

Learning curves (Figs. 4, 5, 12 and step against trial mode) have two views side by side
(`curve_views`): every trial on a log x axis, unsmoothed, so the first 50 trials (the early
gain's window, where the claims live) take most of the width; and the trials after them,
smoothed, with the y axis fitted to that part. On one linear axis the bands cannot be seen:
the first trials' gain (about -10) sets the y range while the band at the plateau is about
0.1 gain wide with 64 runs, under 1% of the axis. Bands have edge lines, so a narrow one
still shows.

Examples:
    >>> from tests.fixtures import make_synthetic_run
    >>> runs = {"case1": make_synthetic_run(), "case2": make_synthetic_run(seed=1),
    ...         "case3": make_synthetic_run(seed=2)}
    >>> fig = fig4_gain_cases_1_3(runs)
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from envs.mdp import optimal_routes  # noqa: E402
from kshare_torch.analysis import stats  # noqa: E402
from kshare_torch.analysis.cases import (  # noqa: E402
    FIG6_TRIAL_CASES,
    MODE_PAIRS,
    plateau_table,
    snapshot_indices,
)
from kshare_torch.analysis.optimality import default_world_loader  # noqa: E402
from kshare_torch.analysis.readings import reading_per_run  # noqa: E402
from kshare_torch.analysis.share_delay import NEVER  # noqa: E402
from kshare_torch.report import layout  # noqa: E402
from kshare_torch.report.plots import plot_map  # noqa: E402

log = logging.getLogger(__name__)

SMOOTH = 10
"""Trailing window of the plotted gain curves after the early window (readability only;
measures use raw gains)."""
N_BOOT = 1000
EARLY_VIEW = stats.EARLY_TRIALS
"""The late view of a learning curve starts after this many trials (the early gain's window)."""
BAND_ALPHA = 0.3

LABELS = {
    "case1": "case 1 (Q-learning)",
    "case2": "case 2 (Dyna-Q)",
    "case3": "case 3 (no sharing)",
    "case4": "case 4 (pairs)",
    "case5": "case 5 (quads)",
    "case6": "case 6 (all 8)",
    "case7": "case 7 (same side)",
    "case8": "case 8 (opposite)",
    "case9": "case 9 (four corners)",
    "case10": "case 10 (four from one side)",
    "case3_trial": "case 3, trial mode",
    "case6_trial": "case 6, trial mode",
}


def _label(case: str) -> str:
    return LABELS.get(case, case)


def _need(
    runs: Mapping[str, Any], cases: Sequence[str], what: str, at_least: int = 1
) -> list[str] | None:
    """The present cases among `cases`, or None (logged) when fewer than `at_least`."""
    present = [c for c in cases if c in runs]
    missing = [c for c in cases if c not in runs]
    if len(present) < at_least:
        log.info("skipping %s: cases %s missing", what, ", ".join(missing))
        return None
    if missing:
        log.info("%s: cases %s missing, plotted without them", what, ", ".join(missing))
    return present


def _band(
    ax,
    x: np.ndarray,
    curves: np.ndarray,
    label: str,
    seed: int = 0,
    n_boot: int = N_BOOT,
    **line_kw: Any,
) -> str:
    """Mean of curves [R, T] with its bootstrap band (filled, with thin edge lines so a
    narrow band still shows); `line_kw` go to the mean's line. Returns the line's colour."""
    mean, low, high = stats.bootstrap_band(curves, n_boot=n_boot, seed=seed)
    (line,) = ax.plot(x, mean, label=label, lw=1.3, **line_kw)
    colour = line.get_color()
    ax.fill_between(x, low, high, color=colour, alpha=BAND_ALPHA, lw=0)
    for edge in (low, high):
        ax.plot(x, edge, color=colour, lw=0.5, alpha=0.8)
    return colour


def late_start(trials: int) -> int:
    """Index of the first trial of the late view: after the early window, or after half the
    trials when a run is shorter than two early windows (a --quick run)."""
    return EARLY_VIEW if trials > 2 * EARLY_VIEW else trials // 2


def curve_views(
    axes: Sequence[Any],
    curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
    ylabel: str,
    smooth: int = SMOOTH,
    n_boot: int = N_BOOT,
) -> None:
    """Draw label -> (raw [R, T], late [R, T]) curves in two views: axes[0] every trial on a
    log x axis from the raw curves, axes[1] the trials after the early window from the late
    curves (already smoothed by the caller), y fitted to them; mean and 95% band over runs
    in both. A dotted line marks the end of the early window."""
    ax_all, ax_late = axes
    for label, (raw, late) in curves.items():
        x = np.arange(1, raw.shape[1] + 1)
        _band(ax_all, x, raw, label, n_boot=n_boot)
        k = late_start(raw.shape[1])
        _band(ax_late, x[k:], late[:, k:], label, n_boot=n_boot)
    t = max(raw.shape[1] for raw, _ in curves.values())
    ax_all.set_xscale("log")
    ax_all.axvline(min(EARLY_VIEW, t), color="k", ls=":", lw=1)
    ax_all.set_xlabel(
        f"real trial (log scale; dotted: end of the first {min(EARLY_VIEW, t)} trials)"
    )
    ax_all.set_ylabel(ylabel + ", every trial")
    ax_all.set_title("every trial, unsmoothed", fontsize=10)
    ax_late.set_xlabel("real trial")
    ax_late.set_ylabel(ylabel + (f", trailing mean of {smooth}" if smooth > 1 else ""))
    ax_late.set_title(f"after trial {late_start(t)}, y zoomed", fontsize=10)
    for ax in axes:
        ax.grid(alpha=0.3, which="both" if ax is ax_all else "major")
        ax.legend(fontsize=8)


def _gain_curves(run: Any, agent: int | None = None, smooth: int = SMOOTH) -> np.ndarray:
    """[R, T] smoothed gain per run: mean over agents, or one agent's."""
    g = stats.gain_matrix(run.trials)
    g = g.mean(axis=1) if agent is None else g[:, agent]
    return stats.moving_average(g, smooth)


def gain_figure(
    runs: Mapping[str, Any],
    cases: Sequence[str],
    title: str,
    smooth: int = SMOOTH,
    n_boot: int = N_BOOT,
) -> Figure | None:
    """Gain against real trial for `cases` (mean over agents), mean and 95% band over runs,
    in the two views of `curve_views` (every trial, log x; after the early window, trailing
    mean of `smooth`); None (logged) when every case is missing. Figs. 4 and 5, and the DQN
    experiment's figure, are this one."""
    present = _need(runs, cases, title)
    if present is None:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    curves = {
        _label(c): (_gain_curves(runs[c], smooth=1), _gain_curves(runs[c], smooth=smooth))
        for c in present
    }
    curve_views(axes, curves, "gain (mean over agents)", smooth, n_boot)
    fig.suptitle(title + ": mean over runs, 95% bootstrap band")
    fig.tight_layout()
    return fig


def fig4_gain_cases_1_3(runs: Mapping[str, Any], smooth: int = SMOOTH) -> Figure | None:
    """Fig. 4: gain against real trial, cases 1-3, mean and 95% band over runs."""
    return gain_figure(runs, ["case1", "case2", "case3"], "Fig. 4: cases 1-3", smooth)


def fig5_gain_cases_3_6(runs: Mapping[str, Any], smooth: int = SMOOTH) -> Figure | None:
    """Fig. 5: gain against real trial, cases 3-6, mean and 95% band over runs."""
    return gain_figure(runs, ["case3", "case4", "case5", "case6"], "Fig. 5: cases 3-6", smooth)


def fig6_imaginary_steps(runs: Mapping[str, Any], smooth: int = SMOOTH) -> Figure | None:
    """Fig. 6: imaginary steps in the trial-mode runs (case3_trial, case6_trial).

    Left: accumulated imaginary steps per agent against real trials; right: imaginary steps
    per real step of each trial (trailing mean of `smooth`), with step mode's fixed
    (1 - p) / p as a dotted line. Without trial-mode runs, the step-mode figure of cases 3-6
    (accumulated imaginary steps) is drawn instead.
    """
    trial = [c for c in FIG6_TRIAL_CASES if c in runs]
    if not trial:
        return _fig6_step_mode(runs)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    for case in trial:
        im = stats.metric_matrix(runs[case].trials, "imaginary_steps")  # [R, A, T]
        real = stats.metric_matrix(runs[case].trials, "steps")
        x = np.arange(1, im.shape[-1] + 1)
        _band(ax1, x, np.cumsum(im, axis=-1).mean(axis=1), _label(case))
        ratio = stats.moving_average(im.sum(axis=1), smooth) / np.maximum(
            stats.moving_average(real.sum(axis=1), smooth), 1
        )
        _band(ax2, x, ratio, _label(case))
    p = runs[trial[0]].config.get("p")
    if p:
        ax2.axhline((1 - p) / p, color="k", ls=":", lw=1, label="step mode, (1 - p) / p")
    ax1.set_ylabel("accumulated imaginary steps (mean per agent)")
    ax2.set_ylabel(f"imaginary per real step (trailing mean of {smooth} trials)")
    for ax in (ax1, ax2):
        ax.set_xlabel("real trial")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle("Fig. 6: imaginary steps chosen by the learner (trial mode)")
    fig.tight_layout()
    return fig


def _fig6_step_mode(runs: Mapping[str, Any]) -> Figure | None:
    """Accumulated imaginary steps per agent against real trials, cases 3-6 (step mode)."""
    present = _need(runs, ["case3", "case4", "case5", "case6"], "Fig. 6")
    if present is None:
        return None
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for case in present:
        im = stats.metric_matrix(runs[case].trials, "imaginary_steps")  # [R, A, T]
        c = np.cumsum(im, axis=-1).mean(axis=1)  # [R, T]
        _band(ax, np.arange(1, c.shape[1] + 1), c, _label(case))
    ax.set_xlabel("real trial")
    ax.set_ylabel("accumulated imaginary steps (mean per agent)")
    ax.set_title("Fig. 6: accumulated imaginary steps")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def _grid(run: Any, flat: np.ndarray) -> np.ndarray:
    """[S] -> [height, width], row index y (plot with origin='lower')."""
    return np.asarray(flat).reshape(run.config["height"], run.config["width"])


def _np(x: Any) -> np.ndarray:
    return x.numpy() if hasattr(x, "numpy") else np.asarray(x)


def fig7_visits_agent1_case3(runs: Mapping[str, Any]) -> Figure | None:
    """Fig. 7: agent 1's real steps from each cell in case 3, summed over runs."""
    if _need(runs, ["case3"], "Fig. 7") is None:
        return None
    run = runs["case3"]
    v = _grid(run, _np(run.final["visits"])[:, 0].sum(axis=0))
    fig, ax = plt.subplots(figsize=(5.5, 5))
    im = ax.imshow(v, origin="lower", cmap="viridis")
    fig.colorbar(im, ax=ax, label="visits (summed over runs)")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title("Fig. 7: agent 1's visits, case 3")
    fig.tight_layout()
    return fig


def fig8_trials_to_plateau(runs: Mapping[str, Any]) -> Figure | None:
    """Fig. 8: summed (over agents) real trials (left) and real steps (right) to plateau,
    mean and 95% interval over runs.

    Hatched bars have censored agents (counted at T, so the bar is a lower bound); the label
    above says how many agent-runs.
    """
    rows = plateau_table(runs)
    if not rows:
        log.info("skipping Fig. 8: case 1 (the plateau levels) missing")
        return None
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    x = np.arange(len(rows))
    for ax, key, colour, ylabel in (
        (axes[0], "", "tab:blue", "real trials to plateau, summed over agents"),
        (axes[1], "steps_", "tab:orange", "real steps to plateau, summed over agents"),
    ):
        mean = np.array([r[key + "mean"] for r in rows])
        err = np.array(
            [
                [r[key + "mean"] - r[key + "low"] for r in rows],
                [r[key + "high"] - r[key + "mean"] for r in rows],
            ]
        )
        bars = ax.bar(x, mean, yerr=err, capsize=4, color=colour, alpha=0.8)
        for bar, r in zip(bars, rows, strict=True):
            if r["censored"]:
                bar.set_hatch("//")
                ax.annotate(
                    f"{r['censored']}/{r['agent_runs']} censored",
                    (bar.get_x() + bar.get_width() / 2, r[key + "high"]),
                    ha="center",
                    va="bottom",
                    fontsize=8,
                )
        ax.set_xticks(x, [_label(r["case"]) for r in rows], rotation=20, ha="right")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3, axis="y")
    axes[0].set_title("in real trials")
    axes[1].set_title("in real steps (the trials counted on the left)")
    fig.suptitle("Fig. 8: trials and real steps to plateau (90% of case 1's final gain)")
    fig.tight_layout()
    return fig


def fig12_cases_7_9(runs: Mapping[str, Any], smooth: int = SMOOTH) -> Figure | None:
    """Fig. 12: agent 1's gain (top) and its model's coverage (bottom), cases 7-9, in the two
    views of `curve_views` (coverage is not smoothed)."""
    present = _need(runs, ["case7", "case8", "case9"], "Fig. 12")
    if present is None:
        return None
    fig, axes = plt.subplots(2, 2, figsize=(12, 8.5))
    gain = {
        _label(c): (
            _gain_curves(runs[c], agent=0, smooth=1),
            _gain_curves(runs[c], agent=0, smooth=smooth),
        )
        for c in present
    }
    curve_views(axes[0], gain, "agent 1's gain", smooth)
    cov = {}
    for c in present:
        cv = stats.metric_matrix(runs[c].trials, "coverage")[:, 0]
        cov[_label(c)] = (cv, cv)
    curve_views(axes[1], cov, "agent 1's model coverage", smooth=1)
    fig.suptitle(
        "Fig. 12: cases 7-9, agent 1's gain and coverage (share of (s, a) observed): "
        "mean over runs, 95% band"
    )
    fig.tight_layout()
    return fig


def fig13_visits_cases_7_9(runs: Mapping[str, Any]) -> Figure | None:
    """Fig. 13: cells visited by any agent before three snapshot trials, cases 7-9.

    The snapshots are the early trials `analysis.cases.EARLY_SNAPSHOTS` when the runs
    recorded them (config snapshot_trials), else three spread over the recorded ones
    (`analysis.cases.snapshot_indices`).

    Rows are cases, columns snapshot trials; counts are summed over agents and runs, on a
    log colour scale shared by a row; unvisited cells are white.
    """
    present = _need(runs, ["case7", "case8", "case9"], "Fig. 13")
    if present is None:
        return None
    ncol = max(len(snapshot_indices(runs[c].final["snapshot_trials"])) for c in present)
    fig, axes = plt.subplots(
        len(present),
        ncol,
        figsize=(3.9 * ncol, 3.3 * len(present)),
        squeeze=False,
        layout="constrained",
    )
    for i, case in enumerate(present):
        run = runs[case]
        snaps = list(run.final["snapshot_trials"])
        va = _np(run.final["visits_at"]).sum(axis=(0, 1))  # [K, S]
        # One log colour scale per case, so its panels compare over time while the few
        # visits of early snapshots stay visible; unvisited cells are white.
        norm = LogNorm(vmin=1, vmax=max(2, int(va.max())))
        cmap = plt.get_cmap("viridis").with_extremes(bad="white")
        for j, k in enumerate(snapshot_indices(snaps)):
            ax = axes[i, j]
            grid = np.ma.masked_less(_grid(run, va[k]).astype(float), 1)
            im = ax.imshow(grid, origin="lower", cmap=cmap, norm=norm)
            ax.set_title(f"{_label(case)}, after {snaps[k]} trials", fontsize=9)
            ax.set_xticks([])
            ax.set_yticks([])
        fig.colorbar(im, ax=list(axes[i]), shrink=0.8, label="visits (log; white: none)")
        for j in range(len(snapshot_indices(snaps)), ncol):
            axes[i, j].axis("off")
    fig.suptitle("Fig. 13: visits of all agents (summed over runs)")
    return fig


def fig_step_vs_trial(runs: Mapping[str, Any], smooth: int = SMOOTH) -> Figure | None:
    """Step mode against trial mode (SPEC 4): gain of case 3 (top) and case 6 (bottom) in
    each mode, in the two views of `curve_views`."""
    pairs = [(a, b) for a, b in MODE_PAIRS if a in runs and b in runs]
    if not pairs:
        log.info("skipping the step-vs-trial figure: no case with both modes")
        return None
    fig, axes = plt.subplots(len(pairs), 2, figsize=(12, 4.3 * len(pairs)), squeeze=False)
    for row, pair in zip(axes, pairs, strict=True):
        curves = {
            _label(c) + ("" if c.endswith("_trial") else ", step mode"): (
                _gain_curves(runs[c], smooth=1),
                _gain_curves(runs[c], smooth=smooth),
            )
            for c in pair
        }
        curve_views(row, curves, "gain (mean over agents)", smooth)
    fig.suptitle("Step mode vs trial mode: mean over runs, 95% bootstrap band")
    fig.tight_layout()
    return fig


def fig2_map(
    runs: Mapping[str, Any], world_loader: Callable[[dict], Any] | None = None
) -> Figure | None:
    """Fig. 2: the map with the Table 1 agents, drawn by `kshare_torch.report.plots.plot_map`.

    None when the run's map cannot be loaded or no case 1-6 is loaded.
    """
    case = next(
        (c for c in ("case1", "case3", "case6", "case2", "case4", "case5") if c in runs), None
    )
    if case is None:
        log.info("skipping Fig. 2: no case with the Table 1 agents")
        return None
    try:
        world = (world_loader or default_world_loader)(runs[case].config)
    except (ValueError, OSError) as e:  # the run's map is not a shipped map or file (MapError)
        log.info("skipping Fig. 2: %s", e)
        return None
    agents = [((sx, sy), (gx, gy)) for sx, sy, gx, gy in runs[case].config["agents"]]
    fig, ax = plt.subplots(figsize=(6, 6))
    routes = [route for route, _ in optimal_routes(world, agents)]
    plot_map(world, agents, routes=routes, ax=ax)
    ax.set_title("Fig. 2: puddle world, the agents of Table 1, optimal routes")
    fig.tight_layout()
    return fig


STARTS_GOALS_CASES = ("case7", "case8", "case9")


def fig9_11_starts_goals(
    runs: Mapping[str, Any], world_loader: Callable[[dict], Any] | None = None
) -> Figure | None:
    """Figs. 9-11: the starts (circles) and goals (stars) of cases 7, 8 and 9 on the map,
    one panel per case, from each run folder's config.json `agents`.

    None when no case 7-9 is loaded, or the run's map cannot be loaded.
    """
    present = _need(runs, list(STARTS_GOALS_CASES), "Figs. 9-11")
    if present is None:
        return None
    try:
        worlds = [(world_loader or default_world_loader)(runs[c].config) for c in present]
    except (ValueError, OSError) as e:  # the run's map is not a shipped map or file (MapError)
        log.info("skipping Figs. 9-11: %s", e)
        return None
    fig, axes = plt.subplots(1, len(present), figsize=(5 * len(present), 5), squeeze=False)
    number = {"case7": 9, "case8": 10, "case9": 11}
    for ax, case, world in zip(axes[0], present, worlds, strict=True):
        agents = [((sx, sy), (gx, gy)) for sx, sy, gx, gy in runs[case].config["agents"]]
        plot_map(world, agents, ax=ax)
        ax.set_title(f"Fig. {number[case]}: {_label(case)}, {len(agents)} agents", fontsize=10)
    fig.suptitle("Figs. 9-11: starts (circles) and goals (stars) of cases 7-9")
    fig.tight_layout()
    return fig


SWEEP_MEASURES = ("early_gain", "final_gain", "trials_to_plateau")
"""The measures a sweep figure shows, in its panels' order."""
SWEEP_LABELS = {
    "early_gain": f"early gain (first {stats.EARLY_TRIALS} trials)",
    "final_gain": f"final gain (last {stats.FINAL_FRACTION:.0%})",
    "trials_to_plateau": "trials to plateau (sum over agents)",
}


def sweep_figure(
    table: Any,
    field: str,
    swept: Sequence[str],
    mark: float | None = None,
    title: str | None = None,
    name: Callable[[tuple], str] | None = None,
) -> Figure:
    """The three SWEEP_MEASURES against `field`'s value: mean over runs with a 95% bootstrap
    band, one line per combination of the other `swept` columns of the tidy `table` (one
    row per point and run, as `kshare sweep`'s sweep.csv); a dotted line at `mark` (the
    default value). `name` turns a combination of the other columns' values into its legend
    label (default: `field=value, ...`)."""
    others = [f for f in swept if f != field]
    values = list(dict.fromkeys(table[field]))
    numeric = all(isinstance(v, int | float | np.number) for v in values)
    if numeric:
        values = sorted(values)
    x = {v: (v if numeric else i) for i, v in enumerate(values)}
    fig, axes = plt.subplots(1, len(SWEEP_MEASURES), figsize=(4.2 * len(SWEEP_MEASURES), 3.6))
    groups = table.groupby(others, sort=False) if others else [((), table)]
    for key, part in groups:
        key = key if isinstance(key, tuple) else (key,)
        label = (
            name(key)
            if name is not None
            else ", ".join(f"{f}={v}" for f, v in zip(others, key, strict=True)) or None
        )
        for ax, measure in zip(axes, SWEEP_MEASURES, strict=True):
            rows = [
                (x[v], *stats.bootstrap_ci(part.loc[part[field] == v, measure].to_numpy()))
                for v in values
                if (part[field] == v).any()
            ]
            xs, mean, low, high = (np.array(c, dtype=np.float64) for c in zip(*rows, strict=True))
            (line,) = ax.plot(xs, mean, marker="o", label=label)
            ax.fill_between(xs, low, high, color=line.get_color(), alpha=BAND_ALPHA, linewidth=0)
    for ax, measure in zip(axes, SWEEP_MEASURES, strict=True):
        ax.set(xlabel=field, ylabel=SWEEP_LABELS[measure])
        if not numeric:
            ax.set_xticks(range(len(values)), [str(v) for v in values])
        if mark is not None and numeric:
            ax.axvline(mark, color="k", ls=":", lw=1)
        ax.grid(alpha=0.3)
    if others:
        axes[0].legend(fontsize=8)
    fig.suptitle(title or f"sweep over {field}: mean over runs, 95% bootstrap band")
    fig.tight_layout()
    return fig


def sensitivity_figure(table: Any, field: str, default: float | None = None) -> Figure:
    """The sensitivity study's figure of one field (`kshare reproduce`): early gain, final
    gain and trials to plateau against the field's value, one line per case, from the tidy
    table of `sensitivity.csv` (columns case, field, value, run and the measures)."""
    part = table[table["field"] == field].rename(columns={"value": field})
    return sweep_figure(
        part,
        field,
        ["case", field],
        mark=default,
        name=lambda key: _label(key[0]),
        title=f"sensitivity to {field} (dotted: the default): mean over runs, 95% band",
    )


SHARE_DELAY_MEASURES = ("early_gain", "trials_to_plateau", "steps_to_plateau")
"""The share-delay figure's panels, in order."""
SHARE_DELAY_LABELS = {
    **SWEEP_LABELS,
    "steps_to_plateau": "real steps to plateau (sum over agents)",
}
NEVER_FACTOR = 10
"""The share-delay figure draws the "never" arm at this many times the largest K."""


def _period_label(k: int) -> str:
    """A tick label for period k: 1000 as written, 10000 as 1e4 (so long labels do not meet)."""
    if k < 10_000:
        return str(k)
    exponent = round(np.log10(k))
    return f"1e{exponent}" if 10**exponent == k else f"{k:.0e}"


def share_delay_figure(table: Any) -> Figure:
    """The share-delay study: early gain, summed trials to plateau and summed real
    steps to plateau against the sharing period K on a log x axis, one line per case with a
    95% bootstrap band over runs (runs resampled jointly: every arm shares run i's streams);
    the "never" arm (no exchange: each agent alone) is the open marker with its 95% interval
    at NEVER_FACTOR x the largest K, labelled "never". `table`: the tidy share_delay.csv
    (columns case, arm, K, run and the measures; K empty for never)."""
    arm = table["arm"].astype(str)
    periods = sorted({int(k) for k in table.loc[arm != NEVER, "K"]})
    never_x = NEVER_FACTOR * max(periods, default=1)
    fig, axes = plt.subplots(
        1, len(SHARE_DELAY_MEASURES), figsize=(4.2 * len(SHARE_DELAY_MEASURES), 3.6)
    )
    for case, part in table.groupby("case", sort=False):
        part_arm = part["arm"].astype(str)
        delayed = part[part_arm != NEVER]
        never = part[part_arm == NEVER]
        for ax, measure in zip(axes, SHARE_DELAY_MEASURES, strict=True):
            colour = None
            if len(delayed):
                wide = delayed.pivot(index="run", columns="K", values=measure).sort_index(axis=1)
                colour = _band(
                    ax,
                    wide.columns.to_numpy(dtype=np.float64),
                    wide.to_numpy(dtype=np.float64),
                    _label(str(case)),
                    marker="o",
                    ms=4,
                )
            if len(never):
                est, low, high = stats.bootstrap_ci(never[measure].to_numpy())
                ax.errorbar(
                    [never_x],
                    [est],
                    yerr=[[est - low], [high - est]],
                    color=colour,
                    marker="o",
                    mfc="white",
                    capsize=3,
                    label=None if colour else _label(str(case)),
                )
    ticks = [*periods, never_x]
    for ax, measure in zip(axes, SHARE_DELAY_MEASURES, strict=True):
        ax.set_xscale("log")
        ax.set_xticks(ticks, [*(_period_label(k) for k in periods), NEVER])
        ax.minorticks_off()
        ax.set(xlabel="sharing period K (ticks)", ylabel=SHARE_DELAY_LABELS[measure])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("sharing every K ticks: mean over runs, 95% bootstrap band (open: never)")
    fig.tight_layout()
    return fig


WHAT_TO_SHARE_LABELS = {
    **SHARE_DELAY_LABELS,
    "final_gain": f"final gain (last {stats.FINAL_FRACTION:.0%})",
}
COMMUNICATION_FLOOR = 0.1
"""The what-to-share figure draws mode none (nothing sent) at this fraction of the smallest
communication per real step of the arms that share, on the log axis, labelled."""


def what_to_share_figure(table: Any) -> Figure:
    """The what-to-share study: early gain, final gain, summed trials and real steps to
    plateau per mode (one column per mode, q per period K), one series per set-up
    (partition) and learner, each point the mean over runs with its 95% bootstrap interval;
    and early gain against the communication per real step (log x axis: transitions, or
    Q-table entries with q), mode none at a floor, labelled. `table`: the tidy
    what_to_share.csv (columns setup, partition, arm, learner, mode, K, run, the measures,
    communication_per_real_step)."""
    from kshare_torch.analysis import what_to_share as wts

    def column(mode: str, k: float) -> tuple[int, int]:
        return wts.MODES.index(mode), 0 if np.isnan(k) else int(k)  # none's K is NaN

    places = wts.setups(table)
    columns = sorted(
        {column(str(m), float(k)) for m, k in zip(table["mode"], table["K"], strict=True)}
    )
    labels = [
        wts.MODES[m] if wts.MODES[m] != "q" else f"q, K = {_period_label(k)}" for m, k in columns
    ]
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    markers = {"q": "o", "kshare": "s"}
    series = [(p, lr) for p in places for lr in wts.LEARNERS]
    fig, axes = plt.subplots(2, 3, figsize=(14.5, 7.8))
    panels = axes.ravel()
    measures = tuple(wts.MEASURES)
    shared = table.loc[table["mode"] != "none", "communication_per_real_step"]
    positive = shared[shared > 0]
    floor = COMMUNICATION_FLOOR * (float(positive.min()) if len(positive) else 1.0)
    for i, (where, learner) in enumerate(series):
        part = wts.part_of(table, *where)
        arms = wts.arms_of(part, learner)
        if not arms:
            continue
        colour = colours[places.index(where) % len(colours)]
        name = f"{wts.place(*where)}: {'Q-learning' if learner == 'q' else 'proposed method'}"
        offset = (i / max(len(series) - 1, 1) - 0.5) * 0.5
        for ax, measure in zip(panels, (*measures, "early_gain"), strict=False):
            xs, ys, lows, highs = [], [], [], []
            for arm in arms:
                row = part.loc[part["arm"].astype(str) == arm].iloc[0]
                est, low, high = stats.bootstrap_ci(wts.arm_runs(part, arm, measure))
                if ax is panels[len(measures)]:
                    comm = wts.mean_communication(part, arm)
                    xs.append(comm if row["mode"] != "none" else floor)
                else:
                    xs.append(columns.index(column(str(row["mode"]), float(row["K"]))) + offset)
                ys.append(est)
                lows.append(est - low)
                highs.append(high - est)
            ax.errorbar(
                xs,
                ys,
                yerr=[lows, highs],
                color=colour,
                marker=markers[learner],
                mfc="white" if learner == "q" else colour,
                ls="none",
                capsize=2,
                ms=5,
                label=name,
            )
    for ax, measure in zip(panels, measures, strict=False):
        ax.set_xticks(range(len(columns)), labels, rotation=30, ha="right", fontsize=8)
        ax.set(ylabel=WHAT_TO_SHARE_LABELS[measure], xlim=(-0.6, len(columns) - 0.4))
        ax.grid(alpha=0.3)
    comm_ax = panels[len(measures)]
    comm_ax.set_xscale("log")
    comm_ax.axvline(floor, color="grey", ls=":", lw=1)
    comm_ax.text(
        floor,
        0.02,
        " none (0 sent)",
        rotation=90,
        va="bottom",
        fontsize=8,
        transform=comm_ax.get_xaxis_transform(),
    )
    comm_ax.set(
        xlabel="sent per real step (transitions; q: table entries)",
        ylabel=WHAT_TO_SHARE_LABELS["early_gain"],
    )
    comm_ax.grid(alpha=0.3)
    legend_ax = panels[-1]
    legend_ax.axis("off")
    handles, names = panels[0].get_legend_handles_labels()
    legend_ax.legend(handles, names, loc="center", fontsize=9, title="set-up: learner")
    fig.suptitle(
        "what to share: mean over runs, 95% bootstrap interval (open: Q-learning, filled: "
        "the proposed method)"
    )
    fig.tight_layout()
    return fig


READINGS_YMIN = -0.5
"""Lower end of the readings figure's y axis: the first trials' ratios (down to about -2.6:
the greedy policy of a nearly empty table walks into the puddle) would squeeze the part near
the optimum; the table gives every value."""


def readings_figure(
    table: Any, words: Mapping[str, str] | None = None, level: float = 0.95
) -> Figure | None:
    """Claim 5 under the open readings: V_pi(start) / V*(start) of the greedy
    policy of each Q snapshot against the trial, one panel per case, one line per reading
    (mean over agents, then over runs, with its 95% bootstrap band), from the tidy table of
    `readings.csv` (columns reading, case, run, agent, trial, value_ratio). The dotted line
    is `level` (claim 5's 0.95 of the optimum)."""
    if table is None or len(table) == 0:
        return None
    words = words or {}
    cases = list(dict.fromkeys(table["case"]))
    readings = list(dict.fromkeys(table["reading"]))
    fig, axes = plt.subplots(1, len(cases), figsize=(4.6 * len(cases), 4.0), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, case in zip(axes[0], cases, strict=True):
        for i, reading in enumerate(readings):
            part = table[(table["case"] == case) & (table["reading"] == reading)]
            if part.empty:
                continue
            trials, ratios = reading_per_run(part)
            ax.set_prop_cycle(color=[colours[i % len(colours)]])
            _band(ax, trials, ratios, words.get(reading, reading))
        ax.axhline(level, color="k", ls=":", lw=1)
        ax.set_xscale("log")
        low = float(table["value_ratio"].min())
        ax.set_ylim(max(READINGS_YMIN, low - 0.02), 1.02)
        ax.set_xlabel("trial (log scale)")
        ax.set_ylabel("V_pi(start) / V*(start)")
        ax.set_title(_label(case), fontsize=10)
        ax.grid(alpha=0.3)
    handles, labels = axes[0][-1].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=8)
    fig.suptitle(
        "claim 5 under the open readings: greedy policy of each Q snapshot, exact value "
        "over the optimum (dotted: 0.95)",
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0.05 + 0.045 * ((len(labels) + 1) // 2), 1, 1))
    return fig


FIGURES: dict[str, Callable[[Mapping[str, Any]], Figure | None]] = {
    layout.FIG2_MAP: fig2_map,
    layout.FIG4_GAIN: fig4_gain_cases_1_3,
    layout.FIG5_GAIN: fig5_gain_cases_3_6,
    layout.FIG6_IMAGINARY: fig6_imaginary_steps,
    layout.FIG7_VISITS: fig7_visits_agent1_case3,
    layout.FIG8_PLATEAU: fig8_trials_to_plateau,
    layout.FIG9_11_STARTS_GOALS: fig9_11_starts_goals,
    layout.FIG12_CASES_7_9: fig12_cases_7_9,
    layout.FIG13_VISITS: fig13_visits_cases_7_9,
    layout.FIG_STEP_VS_TRIAL: fig_step_vs_trial,
}
"""File stem -> figure function, in report order."""


def save(fig: Figure, path: Path, dpi: int) -> Path:
    """Write a figure as PNG and close it; returns the path. No metadata is written, so the
    same runs give the same bytes."""
    fig.savefig(path, dpi=dpi, metadata={"Software": None})
    plt.close(fig)
    return path


def save_all(runs: Mapping[str, Any], out_dir: str | Path, dpi: int = 120) -> dict[str, Path]:
    """Draw every figure whose cases are present and write `<out_dir>/<name>.png`.

    Returns name -> path of the figures written (skipped figures are absent).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for name, fn in FIGURES.items():
        fig = fn(runs)
        if fig is not None:
            paths[name] = save(fig, out / layout.png(name), dpi)
    return paths
