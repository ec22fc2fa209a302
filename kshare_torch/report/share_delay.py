"""The report's section on the share-delay study (also `kshare share-delay`'s
SHARE_DELAY.md): its table, its figure and the computed verdict lines.

The study's folders and table are written by trainers/studies/share_delay.py; the
comparisons are `kshare_torch.analysis.share_delay`'s.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import pandas as pd

from kshare_torch.analysis import share_delay as numbers
from kshare_torch.analysis import stats
from kshare_torch.analysis.share_delay import NEVER
from kshare_torch.report import layout
from kshare_torch.report import markdown as md

SHARE_DELAY_HEADING = (
    "## Knowledge that arrives late: sharing every K ticks (the share-delay study)"
)
COMPARED_WORDS = {"early_gain": ("early gain", 3), "trials_to_plateau": ("trials to plateau", 1)}
"""Measure -> (its words, digits) in the lines of each K against never."""


def load_share_delay(results_dir: str | Path) -> tuple[pd.DataFrame, dict] | None:
    """The share-delay study of a results folder (`share_delay/share_delay.csv` and
    `share_delay.json`, written by `kshare reproduce` or `kshare share-delay`), or None when
    it has none. The arm column is read as text ("1", ..., "never")."""
    return layout.load_study(
        results_dir,
        layout.SHARE_DELAY_DIR,
        layout.SHARE_DELAY_CSV,
        layout.SHARE_DELAY_JSON,
        dtype={"arm": str},
    )


def save_share_delay_figure(
    table: pd.DataFrame, settings: Mapping, out_dir: Path, dpi: int = 110
) -> dict[str, Path]:
    """The share-delay figure (`figures.share_delay_figure`) into out_dir; stem -> path."""
    from kshare_torch.report import figures  # matplotlib loads only when figures are drawn

    out_dir.mkdir(parents=True, exist_ok=True)
    stem = layout.SHARE_DELAY_FIGURE
    return {stem: figures.save(figures.share_delay_figure(table), out_dir / layout.png(stem), dpi)}


def share_delay_reading(table: pd.DataFrame) -> list[str]:
    """The computed verdict lines of the share-delay study, per case of the tidy table
    (share_delay.csv): each K against never (paired by run) in early gain and summed trials
    to plateau; whether sharing pays at every K tried or from which K on it stops paying
    (`analysis.share_delay.share_delay_stop`); and the cost of delay, the largest K's early
    gain minus K = 1's."""
    lines = []
    for case in dict.fromkeys(table["case"]):
        part = table[table["case"] == case]
        periods = [a for a in numbers.share_delay_arms(part) if a != NEVER]
        compared = numbers.against_never(part)
        for comparisons in compared:
            bits = []
            for c in comparisons:
                words, digits = COMPARED_WORDS[c.measure]
                bits.append(f"{words} {md.ci(*c.diff, digits)} ({md.separated(c.separated)})")
            arm = comparisons[0].arm
            lines.append(f"- {case}, K = {arm} minus {NEVER}: " + "; ".join(bits) + ".")
        if compared:
            stop = numbers.share_delay_stop(part)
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
        cost = numbers.cost_of_delay(part)
        if cost is not None:
            lines.append(
                f"- {case}: cost of delay, early gain at K = {periods[-1]} minus at "
                f"K = {periods[0]}: {md.ci(*cost.diff)} ({md.separated(cost.separated)})."
            )
    return lines


def share_delay_section(
    table: pd.DataFrame, settings: Mapping, figs: Mapping[str, Path], fig_rel: str
) -> str:
    """The report's share-delay section (also `kshare share-delay`'s SHARE_DELAY.md)."""
    cases = list(dict.fromkeys(table["case"]))
    periods = settings.get("periods", [])
    root = layout.SHARE_DELAY_DIR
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
        f"steps: censored, a lower bound). Folders: `{root}/<case>/K<k>` and "
        f"`{root}/<case>/{NEVER}`; the table is `{root}/{layout.SHARE_DELAY_CSV}` (K empty for "
        "never).",
        "",
    ]
    rows = []
    for case in cases:
        part = table[table["case"] == case]
        for arm in numbers.share_delay_arms(part):
            pv = part.loc[part["arm"].astype(str) == arm].sort_values("run")
            rows.append(
                [
                    case,
                    arm if arm == NEVER else f"K = {arm}",
                    pv["run"].nunique(),
                    *md.point_cells(pv),
                ]
            )
    out.append(
        md.table(
            [
                "case",
                "arm",
                "runs",
                *md.POINT_HEADERS,
            ],
            rows,
        )
    )
    if layout.SHARE_DELAY_FIGURE in figs:
        path = f"{fig_rel}/{layout.png(layout.SHARE_DELAY_FIGURE)}"
        out += ["", md.image("sharing every K ticks", path)]
    out += ["", *share_delay_reading(table)]
    return "\n".join(out)
