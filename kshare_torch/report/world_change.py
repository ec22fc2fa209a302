"""The report's section on the changing-world study (trainers/studies/world_change.py): its
table, its figure and the computed reading lines.

Does a shared model spread the news of a change, or stale knowledge? Each line compares
case 6 (one group) with case 3 (each agent alone), or an arm with the proposed method, in
the real steps agent 1 needs to recover and in its gain after the change, paired by run.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from kshare_torch.analysis import stats
from kshare_torch.analysis.world_change import RECOVERY_FRACTION
from kshare_torch.report import layout
from kshare_torch.report import markdown as md

WORLD_CHANGE_HEADING = (
    "## A world that changes: does a shared model spread news or stale knowledge?"
)
BEFORE, AFTER = 10, 100
"""The figure's trials before and after the change."""


def load_world_change(results_dir: str | Path) -> tuple[pd.DataFrame, dict] | None:
    """The study's table and settings of a results folder, or None when it has none."""
    return layout.load_study(
        results_dir, layout.WORLD_CHANGE_DIR, layout.WORLD_CHANGE_CSV, layout.WORLD_CHANGE_JSON
    )


def agent1_curves(folder: Path, smooth: int = 10) -> np.ndarray:
    """[R, BEFORE + AFTER] agent 1's trailing `smooth`-trial mean gain over the BEFORE trials
    before the one under way at the change and the AFTER trials from it on (NaN where a run
    has fewer)."""
    from kshare_torch.runs import load_run

    run = load_run(folder)
    done = run.final["world_change"]["trials_done"][:, 0, 0].numpy()
    t = run.trials[run.trials["agent"] == 0]
    out = np.full((len(done), BEFORE + AFTER), np.nan)
    for r, k in enumerate(done.astype(int)):
        g = t.loc[t["run"] == r].sort_values("trial")["gain"].to_numpy()
        ma = stats.moving_average(g, smooth)
        lo, hi = max(0, k - BEFORE), min(g.size, k + AFTER)
        out[r, BEFORE - (k - lo) : BEFORE + (hi - k)] = ma[lo:hi]
    return out


def save_world_change_figure(
    table: pd.DataFrame, settings: Mapping, out_dir: Path, dpi: int = 110
) -> dict[str, Path]:
    """Agent 1's gain around the change, one panel per case, one line per arm (its run
    folders sit under the table's folder: out_dir/../world_change)."""
    from kshare_torch.report import figures  # matplotlib loads only when figures are drawn

    root = out_dir.parent / layout.WORLD_CHANGE_DIR
    cases = settings["cases"]
    fig, axes = figures.plt.subplots(1, len(cases), figsize=(5 * len(cases), 3.4), sharey=True)
    x = np.arange(-BEFORE, AFTER)
    for ax, case in zip(np.atleast_1d(axes), cases, strict=True):
        for arm, words in settings["arms"].items():
            curves = agent1_curves(root / arm / case)
            keep = ~np.isnan(curves).any(axis=1)  # runs with the whole window
            if keep.sum() >= 2:
                figures._band(ax, x, curves[keep], f"{words} ({keep.sum()} runs)")
        ax.axvline(0, color="grey", lw=0.8, ls="--")
        ax.set(title=f"{case}: agent 1", xlabel="trials since the change")
    np.atleast_1d(axes)[0].set_ylabel("gain (10-trial mean)")
    np.atleast_1d(axes)[0].legend(fontsize=8)
    fig.tight_layout()
    stem = layout.WORLD_CHANGE_FIGURE
    out_dir.mkdir(parents=True, exist_ok=True)
    return {stem: figures.save(fig, out_dir / layout.png(stem), dpi)}


def _agent1(table: pd.DataFrame, arm: str, case: str) -> pd.DataFrame:
    part = table[(table["arm"] == arm) & (table["case"] == case) & (table["agent"] == 0)]
    return part.sort_values("run")


def _per_run(table: pd.DataFrame, arm: str, case: str) -> np.ndarray:
    """[R] each run's real steps to recover, the mean over its agents."""
    part = table[(table["arm"] == arm) & (table["case"] == case)]
    return part.groupby("run")["recovery_steps"].mean().sort_index().to_numpy()


def world_change_reading(table: pd.DataFrame, settings: Mapping) -> list[str]:
    """The computed lines: case 6 against case 3 per arm, and each arm against the proposed
    method per case, in agent 1's real steps to recover and its gain after the change."""
    lines = []
    arms, cases = list(settings["arms"]), settings["cases"]
    words = {-1: "faster", 1: "slower", 0: "not separated"}
    spread = []
    for arm in arms:
        a, b = _agent1(table, arm, cases[-1]), _agent1(table, arm, cases[0])
        d = stats.bootstrap_diff_ci(a["recovery_steps"].to_numpy(), b["recovery_steps"].to_numpy())
        g = stats.bootstrap_diff_ci(a["gain_after"].to_numpy(), b["gain_after"].to_numpy())
        every = stats.bootstrap_diff_ci(
            _per_run(table, arm, cases[-1]), _per_run(table, arm, cases[0])
        )
        spread.append(stats.interval_direction(every))
        lines.append(
            f"- {settings['arms'][arm]}, {cases[-1]} minus {cases[0]}: agent 1 recovers in "
            f"{md.ci(*d, digits=0)} real steps ({words[stats.interval_direction(d)]}), its "
            f"gain after the change {md.ci(*g, digits=3)}; the mean over all agents recovers "
            f"in {md.ci(*every, digits=0)} ({words[stats.interval_direction(every)]})."
        )
    answer = (
        "the shared model spreads the news: with every arm the group's agents recover sooner"
        if all(x < 0 for x in spread)
        else "the shared model spreads stale knowledge: with every arm the group's agents "
        "recover later"
        if all(x > 0 for x in spread)
        else "no single answer: the group's agents recover sooner with "
        + (" and ".join(settings["arms"][a] for a, x in zip(arms, spread, strict=True) if x < 0)
           or "no arm")
        + "; with the others the two cases are not separated, or the group is slower"
    )  # fmt: skip
    lines.insert(0, f"- The answer, over all agents: {answer}.")
    for arm in arms[1:]:
        for case in cases:
            a, b = _agent1(table, arm, case), _agent1(table, arms[0], case)
            d = stats.bootstrap_diff_ci(
                a["recovery_steps"].to_numpy(), b["recovery_steps"].to_numpy()
            )
            lines.append(
                f"- {case}: {settings['arms'][arm]} minus {settings['arms'][arms[0]]}, agent 1's "
                f"real steps to recover {md.ci(*d, digits=0)}."
            )
    return lines


def world_change_section(
    table: pd.DataFrame, settings: Mapping, figs: Mapping[str, Path], fig_rel: str
) -> str:
    """The report's changing-world section."""
    root = layout.WORLD_CHANGE_DIR
    out = [
        WORLD_CHANGE_HEADING,
        "",
        f"After {settings['change_steps']:,} real steps per agent, every run's world becomes "
        f"`{settings['changed_map']}`: a band of puddle, x 0-3 at y 13-15, closes the left "
        "edge, across agent 1's best route up the left side. The lane at x 4-6 stays dry (agents "
        "2, 7 and 8 walk it already), so the new best route is as long and as dry as the old "
        "one. No model is told. Each agent makes "
        f"{settings['real_steps']:,} real steps; {settings['runs']} runs per arm and case, run "
        "i of every arm on the same random streams (paired differences). Real steps to "
        "recover: from the change until the trailing "
        f"{stats.PLATEAU_WINDOW}-trial mean gain of the trials since the change reaches "
        f"{RECOVERY_FRACTION:.0%} of the proposed method's final gain (one bar per agent, the "
        "mean over its runs in both cases); censored agents never do and count every real "
        f"step after the change. Folders: `{root}/<arm>/<case>`; the table is "
        f"`{root}/{layout.WORLD_CHANGE_CSV}`.",
        "",
    ]
    rows = []
    for arm, words in settings["arms"].items():
        for case in settings["cases"]:
            a1 = _agent1(table, arm, case)
            every = table[(table["arm"] == arm) & (table["case"] == case)]
            rows.append(
                [
                    case,
                    words,
                    md.boot(a1["steps_at_change"].to_numpy(), 0),
                    md.boot(a1["trials_before"].to_numpy(), 0),
                    md.boot(a1["gain_before"].to_numpy()),
                    md.boot(a1["gain_after"].to_numpy()),
                    md.boot(a1["recovery_steps"].to_numpy(), 0),
                    int(a1["censored"].sum()),
                    md.boot(every.groupby("run")["recovery_steps"].mean().to_numpy(), 0),
                ]
            )
    out.append(
        md.table(
            [
                "case",
                "arm",
                "agent 1: real steps at the change",
                "trials before",
                f"gain, last {stats.PLATEAU_WINDOW} trials before [95% CI]",
                "gain after",
                "real steps to recover",
                "censored runs",
                "all agents: real steps to recover (mean)",
            ],
            rows,
        )
    )
    if layout.WORLD_CHANGE_FIGURE in figs:
        path = f"{fig_rel}/{layout.png(layout.WORLD_CHANGE_FIGURE)}"
        out += ["", md.image("agent 1's gain around the change", path)]
    out += ["", *world_change_reading(table, settings)]
    return "\n".join(out)
