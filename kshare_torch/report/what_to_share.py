"""The report's section on the what-to-share study (also `kshare what-to-share`'s
WHAT_TO_SHARE.md): its tables, its figure and the computed reading.

The study's folders and table are written by trainers/studies/what_to_share.py; the
comparisons are `kshare_torch.analysis.what_to_share`'s. Every sentence of findings is
computed from the table and its paired 95% bootstrap intervals.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import pandas as pd

from kshare_torch.analysis import stats
from kshare_torch.analysis import what_to_share as numbers
from kshare_torch.analysis.what_to_share import LEVEL_ARM, MEASURES, Contrast, Winner
from kshare_torch.report import layout
from kshare_torch.report import markdown as md

WHAT_TO_SHARE_HEADING = (
    "## What to share: the model, experience or Q-values (the what-to-share study)"
)
MEASURE_WORDS = {
    "early_gain": ("early gain", 3),
    "final_gain": ("final gain", 3),
    "trials_to_plateau": ("trials to plateau", 1),
    "steps_to_plateau": ("real steps to plateau", 0),
}
"""Measure -> (its words, digits)."""
LEARNER_WORDS = {"q": "Q-learning", "kshare": "the proposed method"}
NO_MODEL_LINE = (
    "- Q-learning has no model, so it has no model arm: what the planning on the shared model "
    "adds to the same transitions is the proposed method's model arm against Q-learning's "
    "experience arm."
)
PLANNING_LINE = "it is the planning on the shared model that experience sharing lacks"


def load_what_to_share(results_dir: str | Path) -> tuple[pd.DataFrame, dict] | None:
    """The what-to-share study of a results folder (`what_to_share/what_to_share.csv` and
    `what_to_share.json`), or None when it has none. Partition is read as text ("" for b)."""
    found = layout.load_study(
        results_dir,
        layout.WHAT_TO_SHARE_DIR,
        layout.WHAT_TO_SHARE_CSV,
        layout.WHAT_TO_SHARE_JSON,
        dtype={"setup": str, "partition": str, "arm": str, "mode": str},
    )
    if found is None:
        return None
    table, settings = found
    table["partition"] = table["partition"].fillna("")
    return table, settings


def save_what_to_share_figure(
    table: pd.DataFrame, settings: Mapping, out_dir: Path, dpi: int = 110
) -> dict[str, Path]:
    """The what-to-share figure (`figures.what_to_share_figure`) into out_dir; stem -> path."""
    from kshare_torch.report import figures  # matplotlib loads only when figures are drawn

    out_dir.mkdir(parents=True, exist_ok=True)
    stem = layout.WHAT_TO_SHARE_FIGURE
    fig = figures.what_to_share_figure(table)
    return {stem: figures.save(fig, out_dir / layout.png(stem), dpi)}


def _diff(c: Contrast) -> str:
    words, digits = MEASURE_WORDS[c.measure]
    mark = {1: "better", -1: "worse", 0: "not separated"}[c.better]
    return f"{words} {md.ci(*c.diff, digits)} ({mark})"


def _winner_words(part: pd.DataFrame, w: Winner | None, by_mode: bool) -> str:
    if w is None:
        return "one arm only"
    digits = MEASURE_WORDS[w.measure][1]
    name = numbers.mode_words(part, w.best) if by_mode else w.best
    diff = f"{w.best} minus the runner-up {w.runner_up}: {md.ci(*w.diff, digits)}"
    return f"{name} wins ({diff})" if w.clear else f"no clear winner ({diff}, not separated)"


def _measures(contrasts: Sequence[Contrast], better: int) -> list[str]:
    return [MEASURE_WORDS[c.measure][0] for c in contrasts if c.better == better]


def model_verdict(contrasts: Sequence[Contrast]) -> str:
    """Whether the proposed method's model arm beats Q-learning's experience arm (the same
    transitions sent): `contrasts` are kshare-model minus q-experience, one per measure."""
    ahead, behind = _measures(contrasts, 1), _measures(contrasts, -1)
    if ahead and not behind:
        return f"{PLANNING_LINE}: with the same transitions the model arm is ahead in " + (
            ", ".join(ahead)
        )
    if behind and not ahead:
        return (
            "experience sharing with Q-learning is ahead of the shared model in "
            + ", ".join(behind)
            + ": the planning on the shared model does not pay over the same transitions here"
        )
    if ahead:
        return (
            f"mixed: the model arm is ahead in {', '.join(ahead)} and behind in {', '.join(behind)}"
        )
    return (
        "the shared model and experience sharing are not separated in any measure: the data "
        "shows no advantage of the planning on the shared model over the same transitions"
    )


def _added(contrasts: Sequence[Contrast]) -> str:
    ahead, behind = _measures(contrasts, 1), _measures(contrasts, -1)
    bits = [f"ahead in {', '.join(ahead)}"] if ahead else []
    bits += [f"behind in {', '.join(behind)}"] if behind else []
    return "; ".join(bits) if bits else "not separated in any measure"


def what_to_share_reading(table: pd.DataFrame) -> list[str]:
    """The computed reading of the study's tidy table (what_to_share.csv), per set-up: which
    mode wins each measure with each learner and which arm over all (clear when the best
    minus the runner-up is separated, paired by run); the proposed method's model arm
    against Q-learning's experience arm (the same transitions sent) with the verdict; and
    the proposed method's experience arm against its model arm."""
    lines = [NO_MODEL_LINE]
    for setup, partition in numbers.setups(table):
        part = numbers.part_of(table, setup, partition)
        where = numbers.place(setup, partition)
        for measure in MEASURES:
            bits = [
                f"with {LEARNER_WORDS[lr]} "
                + _winner_words(part, numbers.winner(part, measure, lr), by_mode=True)
                for lr in numbers.LEARNERS
                if numbers.arms_of(part, lr)
            ]
            bits.append(
                "over every arm " + _winner_words(part, numbers.winner(part, measure), False)
            )
            lines.append(f"- {where}, {MEASURE_WORDS[measure][0]}: " + "; ".join(bits) + ".")
        for contrasts in numbers.key_contrasts(part):
            arm, base = contrasts[0].arm, contrasts[0].base
            sent = (
                f" ({md.num(numbers.mean_communication(part, arm), 2)} and "
                f"{md.num(numbers.mean_communication(part, base), 2)} transitions sent per real "
                "step)"
            )
            diffs = "; ".join(_diff(c) for c in contrasts)
            lines.append(f"- {where}, {arm} minus {base}{sent}: {diffs}.")
            if (arm, base) == numbers.KEY_CONTRASTS[0]:
                lines.append(f"- {where}: {model_verdict(contrasts)}.")
            else:
                lines.append(
                    f"- {where}: direct updates from the others' transitions on top of the "
                    f"shared model ({arm} against {base}): {_added(contrasts)}."
                )
    return lines


def _arm_rows(table: pd.DataFrame) -> list[list]:
    rows = []
    for setup, partition in numbers.setups(table):
        part = numbers.part_of(table, setup, partition)
        for arm in numbers.arms_of(part):
            pv = part.loc[part["arm"].astype(str) == arm].sort_values("run")
            rows.append(
                [
                    numbers.place(setup, partition),
                    arm,
                    pv["run"].nunique(),
                    *md.point_cells(pv),
                    md.num(numbers.mean_communication(part, arm), 2),
                ]
            )
    return rows


def _contrast_rows(table: pd.DataFrame) -> list[list]:
    rows = []
    for setup, partition in numbers.setups(table):
        part = numbers.part_of(table, setup, partition)
        for contrasts in [*numbers.against_none(part), *numbers.key_contrasts(part)]:
            cells = []
            for c in contrasts:
                mark = {1: "better", -1: "worse", 0: "n.s."}[c.better]
                cells.append(f"{md.ci(*c.diff, MEASURE_WORDS[c.measure][1])} {mark}")
            where = numbers.place(setup, partition)
            rows.append([where, f"{contrasts[0].arm} minus {contrasts[0].base}", *cells])
    return rows


def what_to_share_section(
    table: pd.DataFrame, settings: Mapping, figs: Mapping[str, Path], fig_rel: str
) -> str:
    """The report's what-to-share section (also `kshare what-to-share`'s WHAT_TO_SHARE.md)."""
    root = layout.WHAT_TO_SHARE_DIR
    partitions = settings.get("partitions", [])
    out = [
        WHAT_TO_SHARE_HEADING,
        "",
        "Does sharing pay because of the shared model and the planning on it, or because more "
        "experience reaches each agent (after Tan, 1993: independent against cooperative "
        "agents)? A group shares its model (`--share model`, the paper's), every member's real "
        "transitions of the tick, which each other member learns from as from its own "
        "(`--share experience`), or the mean of its members' Q-tables every K ticks "
        "(`--share q`, only for members with one goal). Both learners run: Q-learning (q) and "
        "the proposed method (kshare); none is each agent alone. Set-up a: Table 1's eight "
        "agents with different tasks in the partitions of "
        + ", ".join(partitions)
        + " (the arms alone are one folder each, shown with every partition); set-up b: four "
        f"agents with one task (`--agents one_task4 --groups all`). {settings.get('runs', 'n/a')} "
        f"runs of {settings.get('trials', 'n/a')} trials per arm (step cap "
        f"{settings.get('step_cap', 'n/a')}); run i of every arm uses the same random streams, "
        f"so differences are paired by run. Early gain over the first {stats.EARLY_TRIALS} "
        f"trials and final gain over the last {stats.FINAL_FRACTION:.0%} are means over agents; "
        "trials and real steps to plateau are summed over agents (8 in a, 4 in b) against ONE "
        "level per set-up "
        f"(per partition in a) and agent, the proposed method's {LEVEL_ARM} arm's (90% of its "
        "final gain, mean over runs), applied to every arm (an agent that never reaches it "
        "counts all its trials and steps: censored, a lower bound). Communication is what the "
        "agents sent per real step they made: transitions with model and experience (both "
        "send each real transition to every other member), Q-table entries with q (those that "
        f"differ among the members at an average). Folders: `{root}/a/...`, `{root}/b/...`; the "
        f"table is `{root}/{layout.WHAT_TO_SHARE_CSV}`.",
        "",
        md.table(
            [
                "set-up",
                "arm",
                "runs",
                *md.POINT_HEADERS,
                "sent per real step",
            ],
            _arm_rows(table),
        ),
        "",
        "Differences, paired by run, with their 95% bootstrap intervals (better, worse or not "
        "separated, n.s., by the measure's better direction):",
        "",
        md.table(
            ["set-up", "arms", *(MEASURE_WORDS[m][0] for m in MEASURES)], _contrast_rows(table)
        ),
    ]
    if layout.WHAT_TO_SHARE_FIGURE in figs:
        path = f"{fig_rel}/{layout.png(layout.WHAT_TO_SHARE_FIGURE)}"
        out += ["", md.image("what to share", path)]
    out += ["", *what_to_share_reading(table)]
    return "\n".join(out)
