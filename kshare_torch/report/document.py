"""REPORT.md of a `kshare reproduce` results folder, assembled from its sections.

The order: the claims of SPEC section 6 with their verdicts and the figures that show
them; every figure of the cases with the numbers behind it; the optimality check; the
studies the folder holds (sensitivity of p, eta and H; claim 5 under the open readings;
the share-delay study; the changing world; what to share); and an appendix with the
configuration and the timings.

`render_report(results_dir)` (what `kshare report DIR` calls) loads every case folder and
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
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import pandas as pd

from kshare_torch.analysis import claims as paper
from kshare_torch.analysis import stats
from kshare_torch.analysis.claims import ordered_cases
from kshare_torch.analysis.optimality import (
    MC_EPISODES,
    certainty_equivalence_table,
    default_world_loader,
    optimality_table,
)
from kshare_torch.report import layout
from kshare_torch.report.appendix import appendix
from kshare_torch.report.cases import cases_section
from kshare_torch.report.claims import claims_section
from kshare_torch.report.optimality import optimality_section
from kshare_torch.report.readings import load_readings, readings_section, save_readings_figure
from kshare_torch.report.sensitivity import (
    load_sensitivity,
    save_sensitivity_figures,
    sensitivity_section,
)
from kshare_torch.report.share_delay import (
    load_share_delay,
    save_share_delay_figure,
    share_delay_section,
)
from kshare_torch.report.what_to_share import (
    load_what_to_share,
    save_what_to_share_figure,
    what_to_share_section,
)
from kshare_torch.report.world_change import (
    load_world_change,
    save_world_change_figure,
    world_change_section,
)
from kshare_torch.runs import load_run

log = logging.getLogger(__name__)

Study = tuple[pd.DataFrame, Mapping]
"""A study's tidy table and its settings (its CSV and JSON)."""


def write_report(
    results_dir: str | Path,
    runs: Mapping[str, Any],
    timings: Mapping[str, float] | None = None,
    optimality: pd.DataFrame | None = None,
    draw_figures: bool = True,
    sensitivity: Study | None = None,
    readings: Study | None = None,
    share_delay: Study | None = None,
    world_change: Study | None = None,
    what_to_share: Study | None = None,
    certainty: pd.DataFrame | None = None,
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
        share_delay: the share-delay study: its table (`share_delay.csv`: case, arm, K, run
            and the measures) and settings (`share_delay.json`), or None (no section).
        world_change: the changing-world study: its table (`world_change.csv`: arm, case,
            run, agent and the measures) and settings (`world_change.json`), or None.
        what_to_share: the what-to-share study: its table (`what_to_share.csv`: setup,
            partition, arm, learner, mode, K, run, the measures and the communication per
            real step) and settings (`what_to_share.json`), or None.
        certainty: claim 5's certainty-equivalence control (`certainty_equivalence_table`
            of case 3), or None.
    """
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    cases = ordered_cases(list(runs))
    figs: dict[str, Path] = {}
    if draw_figures:
        from kshare_torch.report import figures  # matplotlib loads only when figures are drawn

        fig_dir = results_dir / layout.FIGURE_DIR
        figs = figures.save_all(runs, fig_dir)
        for save, study in (
            (save_sensitivity_figures, sensitivity),
            (save_readings_figure, readings),
            (save_share_delay_figure, share_delay),
            (save_world_change_figure, world_change),
            (save_what_to_share_figure, what_to_share),
        ):
            if study is not None:
                figs.update(save(*study, fig_dir))
    levels = paper.case1_levels(runs)
    measures = {c: stats.run_measures(runs[c], levels) for c in cases}
    claims = paper.evaluate_claims(runs, optimality)
    fig_rel = layout.FIGURE_DIR
    parts = [
        "# Reproduction report: knowledge sharing in multi-agent Q-learning (Ito et al., 2003)",
        "",
        f"Cases loaded: {', '.join(cases) if cases else '(none)'}.",
        "",
        "Agent numbers follow the paper (agent 1 is agent index 0 in the run folders).",
        "",
        claims_section(claims, figs, fig_rel),
    ]
    if cases:
        parts += ["", cases_section(runs, figs, fig_rel, measures)]
    parts += ["", optimality_section(optimality, certainty)]
    if sensitivity is not None:
        parts += ["", sensitivity_section(*sensitivity, figs, fig_rel)]
    if readings is not None:
        claim5 = paper.claim_verdicts(claims).get(5)
        parts += ["", readings_section(*readings, figs, fig_rel, claim5)]
    if share_delay is not None:
        parts += ["", share_delay_section(*share_delay, figs, fig_rel)]
    if world_change is not None:
        parts += ["", world_change_section(*world_change, figs, fig_rel)]
    if what_to_share is not None:
        parts += ["", what_to_share_section(*what_to_share, figs, fig_rel)]
    if cases:
        parts += ["", appendix(runs, cases, timings)]
    path = results_dir / layout.REPORT_MD
    path.write_text("\n".join(parts) + "\n", encoding="utf-8")
    return path


def load_results(results_dir: str | Path) -> dict[str, Any]:
    """Every case folder (a sub-folder with config.json) of a results folder, by name."""
    results_dir = Path(results_dir)
    names = [p.name for p in results_dir.iterdir() if (p / "config.json").is_file()]
    return {n: load_run(results_dir / n) for n in ordered_cases(names)}


def load_optimality(
    results_dir: Path,
    runs: Mapping[str, Any],
    compute: bool,
    episodes: int,
    world_loader: Callable[[Mapping], Any],
) -> pd.DataFrame | None:
    """The optimality table of a results folder: `optimality.csv` when present, else
    computed (when `compute`) and written there; None when neither."""
    csv = results_dir / layout.OPTIMALITY_CSV
    if csv.is_file():
        return pd.read_csv(csv)
    if not compute or not runs:
        return None
    try:
        table = optimality_table(runs, world_loader, episodes=episodes)
    except (ImportError, ValueError, OSError) as e:
        # No true-MDP tools yet, or the runs' map cannot be loaded (MapError).
        log.info("optimality table not computed: %s", e)
        return None
    table.to_csv(csv, index=False)
    # Re-read so a fresh table and a cached one format the same floats.
    return pd.read_csv(csv)


CONTROL_CASE = "case3"
"""The case whose learned models claim 5's certainty-equivalence control plans on."""


def load_certainty(
    results_dir: Path,
    runs: Mapping[str, Any],
    compute: bool,
    world_loader: Callable[[Mapping], Any],
) -> pd.DataFrame | None:
    """Claim 5's certainty-equivalence control: `certainty_equivalence.csv` when present,
    else computed on case 3 (when `compute` and the case has its models) and written there."""
    csv = results_dir / layout.CERTAINTY_CSV
    if csv.is_file():
        return pd.read_csv(csv)
    if not compute or CONTROL_CASE not in runs:
        return None
    try:
        table = certainty_equivalence_table(runs[CONTROL_CASE], CONTROL_CASE, world_loader)
    except (ImportError, ValueError, OSError) as e:
        log.info("certainty-equivalence control not computed: %s", e)
        return None
    table.to_csv(csv, index=False)
    return pd.read_csv(csv)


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
    timings_path = results_dir / layout.TIMINGS_JSON
    timings = json.loads(timings_path.read_text()) if timings_path.is_file() else None
    return write_report(
        results_dir,
        runs,
        timings,
        load_optimality(results_dir, runs, optimality, episodes, world_loader),
        sensitivity=load_sensitivity(results_dir),
        readings=load_readings(results_dir),
        share_delay=load_share_delay(results_dir),
        world_change=load_world_change(results_dir),
        what_to_share=load_what_to_share(results_dir),
        certainty=load_certainty(results_dir, runs, optimality, world_loader),
    )
