"""The share-delay study: knowledge that arrives late.

The proposed method's group model is exchanged every K ticks (`share_every`,
kshare_torch/model/delay.py): an agent's own real observations enter its own view at once, the
other members' arrive at the next exchange. The study runs case 6 (all 8 agents in one
group) and, for contrast, case 5 (two groups of 4) at K = 1 (the paper's reading), 10, 100,
1000, 10^4 and 10^5, and the arm "never": the same case with `groups="none"`, each agent
alone, which is what an agent sees if no exchange ever comes (its own rows only).

    kshare share-delay --runs 16 --trials 300 --out results     # or part of kshare reproduce

OUT/share_delay gets:
    case{c}/K{k}/, case{c}/never/   one run folder per case and arm
    share_delay.csv                 one row per case, arm and run: case, arm ("1", "10",
                                    "100", "1000", "never"), K (the period; empty, NaN when
                                    read, for never), run, early_gain, final_gain,
                                    trials_to_plateau, plateau_censored, steps_to_plateau
    share_delay.json                cases, periods, runs, trials, step cap, plateau rule
    share_delay.png, SHARE_DELAY.md (`kshare share-delay` only; the report draws
                                    figures/share_delay.png and the same section,
                                    `kshare_torch.report.share_delay`)

Measures (`kshare_torch.analysis.stats.point_measures`): early and final gain are means over
agents per run; trials and real steps to plateau are summed over agents, censored agents
counting all their trials. Unlike a sweep, every arm of a case is measured against ONE
plateau level per agent, the K = 1 arm's (`stats.plateau_levels` of its gains: 90% of its
final gain, mean over runs), so the arms are compared against the same bar. Run i of every
arm uses the same random streams, so differences are paired by run.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from kshare_torch.analysis import stats
from kshare_torch.analysis.share_delay import NEVER
from kshare_torch.report.layout import (
    SHARE_DELAY_CSV,
    SHARE_DELAY_DIR,
    SHARE_DELAY_JSON,
    SHARE_DELAY_MD,
)
from kshare_torch.report.share_delay import (
    load_share_delay,
    save_share_delay_figure,
    share_delay_reading,
    share_delay_section,
)
from kshare_torch.runs import load_run
from trainers.config import ConfigError, ResolvedConfig
from trainers.folders import check_folder_path, make_folder
from trainers.studies.common import interrupted, study_base, train_missing

SHARE_DELAY_CASES = (6, 5)
"""Case 6 (all 8 agents in one group) and, for contrast, case 5 (two groups of 4)."""
SHARE_DELAY_PERIODS = (1, 10, 100, 1000, 10_000, 100_000)
"""The sharing periods K (ticks between exchanges); 1 is the paper's reading. Each case also
gets the arm "never" (groups none). K up to 1000 alone would stop short: the first 50 trials
of case 6 span about 276,000 ticks (mean over agents, 16 runs x 300 trials), so K = 10^4 and
10^5 are where a delay could start to matter. A view costs the same at every K
(kshare_torch/model/delay.py); K = 10^5 reserves 293 MiB of pending entries for 128 agents,
of which it fills the real steps' (about a tenth at p = 0.1)."""
PLATEAU_RULE = (
    f"per case and agent, {stats.PLATEAU_FRACTION:.0%} of the K = 1 arm's final gain (mean over "
    f"runs), the same level for every arm of the case; first trial whose trailing "
    f"{stats.PLATEAU_WINDOW}-trial mean reaches it"
)


def _cases(cases: Sequence[int] | None) -> tuple[int, ...]:
    out = tuple(dict.fromkeys(SHARE_DELAY_CASES if cases is None else cases))
    if not out:
        raise ConfigError("--cases: give at least one case, like --cases 6 5")
    return out


def _periods(periods: Sequence[int] | None) -> tuple[int, ...]:
    out = tuple(sorted(set(SHARE_DELAY_PERIODS if periods is None else periods)))
    if 1 not in out or any(k < 1 for k in out):
        raise ConfigError(
            f"--periods {','.join(map(str, out))}: give periods >= 1 including 1 (the K = 1 "
            "arm sets the plateau level of every arm)"
        )
    return out


def share_delay_configs(
    job, cases: Sequence[int] | None = None, periods: Sequence[int] | None = None
) -> dict[str, ResolvedConfig]:
    """Folder (relative to OUT/share_delay) -> resolved config: `case{c}/K{k}` with
    share_every k and `case{c}/never` with groups none, sized by the job's share_delay_runs
    and share_delay_trials (at most its runs and trials). `job`: a ReproduceConfig (or
    anything with its fields). Default cases and periods: SHARE_DELAY_CASES,
    SHARE_DELAY_PERIODS."""
    base = study_base(job, job.share_delay_runs, job.share_delay_trials)
    out = {}
    for case in _cases(cases):
        for k in _periods(periods):
            cfg = dataclasses.replace(base, case=case, share_every=k)
            out[f"case{case}/K{k}"] = cfg.resolved()
        cfg = dataclasses.replace(base, case=case, groups="none")
        out[f"case{case}/{NEVER}"] = cfg.resolved()
    return out


def share_delay_table(
    root: Path, cases: Sequence[int] | None = None, periods: Sequence[int] | None = None
) -> pd.DataFrame:
    """The tidy table of share_delay.csv from the run folders under `root` (module doc)."""
    parts = []
    for case in _cases(cases):
        levels = stats.plateau_levels(stats.gain_matrix(load_run(root / f"case{case}/K1").trials))
        arms = [(str(k), float(k), f"K{k}") for k in _periods(periods)]
        for arm, k, folder in [*arms, (NEVER, math.nan, NEVER)]:
            m = stats.point_measures(load_run(root / f"case{case}" / folder), levels)
            m.insert(0, "K", k)
            m.insert(0, "arm", arm)
            m.insert(0, "case", f"case{case}")
            parts.append(m)
    return pd.concat(parts, ignore_index=True)


def run_share_delay(
    job,
    out: Path,
    workers: int,
    cases: Sequence[int] | None = None,
    periods: Sequence[int] | None = None,
) -> int:
    """Train the share-delay study's missing folders under out/share_delay (one `train_many`
    call), then write `share_delay.csv` and `share_delay.json`. Returns how many folders it
    trained."""
    root = Path(out) / SHARE_DELAY_DIR
    folders = share_delay_configs(job, cases, periods)
    todo = train_missing(folders, root, job, "share-delay", workers)
    make_folder(root)
    share_delay_table(root, cases, periods).to_csv(root / SHARE_DELAY_CSV, index=False)
    any_cfg = next(iter(folders.values()))
    (root / SHARE_DELAY_JSON).write_text(
        json.dumps(
            {
                "cases": [f"case{c}" for c in _cases(cases)],
                "periods": list(_periods(periods)),
                "never": "groups none: each agent alone (K empty in the table)",
                "runs": any_cfg.runs,
                "trials": any_cfg.trials,
                "step_cap": any_cfg.step_cap,
                "plateau": PLATEAU_RULE,
                "engines": {f: c.engine for f, c in folders.items()},
            },
            indent=2,
        )
        + "\n"
    )
    return len(todo)


def share_delay(
    job,
    out: Path,
    workers: int = 0,
    cases: Sequence[int] | None = None,
    periods: Sequence[int] | None = None,
) -> tuple[Path, list[str]]:
    """`kshare share-delay`: train the study into out/share_delay, write its table, its
    figure (share_delay.png) and SHARE_DELAY.md (the report's section). Returns the path of
    SHARE_DELAY.md and the verdict lines."""
    out = Path(out)
    check_folder_path(out)
    try:
        run_share_delay(job, out, workers or min(os.cpu_count() or 1, 4), cases, periods)
    except KeyboardInterrupt:
        raise interrupted("share-delay folders", "share-delay") from None
    table, settings = load_share_delay(out)
    root = out / SHARE_DELAY_DIR
    figs = save_share_delay_figure(table, settings, root)
    path = root / SHARE_DELAY_MD
    path.write_text(share_delay_section(table, settings, figs, ".") + "\n", encoding="utf-8")
    return path, share_delay_reading(table)
