"""The report's opening section: the claims of the paper, their verdicts and the figures
that show them.

Every verdict is `kshare_torch.analysis.claims`'; this module words them, links each part
to the figure (and panel) that draws its measure, and shows those figures.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

from kshare_torch.analysis import claims as paper
from kshare_torch.report import layout
from kshare_torch.report import markdown as md
from kshare_torch.report.cases import CASE_FIGURES, figure_link

CLAIM_FIGURES = {
    "plateau_sum": (layout.FIG8_PLATEAU, "left"),
    "steps_plateau_sum": (layout.FIG8_PLATEAU, "right"),
    "early_coverage": (layout.FIG12_CASES_7_9, "bottom left, trials 1-50"),
    "agent1_early_gain": (layout.FIG12_CASES_7_9, "top left, trials 1-50"),
}
"""Measure -> (figure file stem, panel) of the figure that draws it; the gains of cases 1-6
are in Fig. 4 (cases 1-3) or Fig. 5 (cases 3-6)."""
CLAIM3_MEASURES = (
    "Which measure supports which part of claim 3: case 6 against case 3 in summed trials to "
    "plateau (Fig. 8, left; 3a) and early gain (Fig. 5; 3b), and the per-run trend of each "
    "against log2 of the group size over cases 3-6 (3c, 3d), decide it; the adjacent steps "
    "(3e-3j) and summed real steps to plateau (Fig. 8, right; 3k-3m) are supporting "
    "evidence that does not enter claim 3's verdict."
)


def claim_figure(measure: str, cases: Sequence[str]) -> tuple[str, str]:
    """(figure file stem, panel or "") of the figure showing `measure` of `cases`; ("", "")
    when no figure does (claim 5: the optimality table)."""
    if measure in CLAIM_FIGURES:
        return CLAIM_FIGURES[measure]
    if measure in ("early_gain", "final_gain"):
        early = "left, trials 1-50" if measure == "early_gain" else "right, last 20% of trials"
        if set(cases) <= {"case1", "case2", "case3"}:
            return layout.FIG4_GAIN, early
        return layout.FIG5_GAIN, early
    return "", ""


def _figure_cell(claim: paper.Claim, figs: Mapping[str, Path], fig_rel: str) -> str:
    """The claims table's figure cell: a link to the figure that shows the claim's measure,
    with its panel."""
    stem, panel = claim_figure(claim.measure, claim.cases)
    if not stem:
        return "optimality table" if claim.number == 5 else ""
    name = CASE_FIGURES[stem].split(":")[0]
    panel = f", {panel}" if panel else ""
    if stem not in figs:
        return f"{name}{panel} (not drawn)"
    return f"[{name}]({fig_rel}/{layout.png(stem)}){panel}"


def _figures(claims: list[paper.Claim], figs: Mapping[str, Path], fig_rel: str) -> list[str]:
    """The figures the claims table links, in the paper's order, each with its parts."""
    parts: dict[str, list[str]] = {}
    for c in claims:
        stem = claim_figure(c.measure, c.cases)[0]
        if stem:
            parts.setdefault(stem, []).append(c.label)
    out = ["### The figures behind the verdicts", ""]
    out += [
        "Each figure with the parts whose measure it draws; the figure sections below give "
        "the numbers behind it.",
    ]
    for stem in (s for s in CASE_FIGURES if s in parts):
        out += [
            "",
            f"{CASE_FIGURES[stem]} (parts {', '.join(parts[stem])}):",
            "",
            figure_link(stem, figs, fig_rel),
        ]
    return out


def claims_section(
    claims: list[paper.Claim],
    figs: Mapping[str, Path] | None = None,
    fig_rel: str = layout.FIGURE_DIR,
) -> str:
    """ "## Claims of the paper": the verdict per claim, how each is computed, every part
    with its estimate, rule and figure, then the figures themselves."""
    figs = figs or {}
    rules = sorted({c.rule for c in claims})
    verdicts = paper.claim_verdicts(claims)
    out = [
        "## Claims of the paper (SPEC section 6)",
        "",
        md.table(["claim", "verdict"], [[n, md.verdict(v)] for n, v in verdicts.items()]),
        "",
        "Each verdict is computed from the runs by the rule in its row. Differences are "
        "mean(A) - mean(B) of per-run values, bootstrapped over runs, paired by run index "
        "when both cases have the same runs (run i of every case uses the same seed and "
        "run index: common random numbers). A part has one of three verdicts: it holds when "
        "its one-sided 95% bound (the 5th or 95th percentile of the bootstrap) lies on the "
        "claimed side, it is contradicted when the bound on the other side lies beyond the "
        "claim's bar, and it is not shown otherwise; for a part not shown the table gives "
        "the paired runs that would give 80% power at the observed effect. The intervals "
        "shown are two-sided 95%. Rules used:",
        "",
    ]
    out += [f"- {r}" for r in rules]
    out += [
        "",
        "A claim holds when all its primary parts hold, is contradicted when any primary "
        "part is, and is not shown otherwise; a part whose case is missing is not "
        "evaluated. With few runs the percentile bootstrap is too narrow; trust the "
        "verdicts more the more runs there are. The figure column links the figure (and "
        "panel) that draws each part's measure.",
        "",
        md.table(
            [
                "claim",
                "statement",
                "estimate [95% CI]",
                "verdict",
                "runs for 80% power",
                "figure",
                "rule",
                "compared",
            ],  # fmt: skip
            [
                [
                    c.label,
                    c.text,
                    md.ci(c.estimate, c.low, c.high),
                    md.verdict(c.verdict) + (" (supporting)" if c.supporting else ""),
                    md.runs_needed(c.runs_needed),
                    _figure_cell(c, figs, fig_rel),
                    c.rule,
                    c.detail,
                ]
                for c in claims
            ],
        ),
    ]
    if any(c.supporting for c in claims):
        out += [
            "",
            "Parts marked (supporting) are reported as evidence but do not enter their "
            "claim's verdict. " + CLAIM3_MEASURES,
        ]
    if figs:
        out += ["", *_figures(claims, figs, fig_rel)]
    return "\n".join(out)
