"""The sensitivity study of `kshare reproduce`: cases 3 and 6 with one of p, eta and H varied
at a time around its default.

    OUT/sensitivity/case{c}/base/            the defaults' folder, shared by the three fields
    OUT/sensitivity/case{c}/{field}={value}/ one run folder per other value
    OUT/sensitivity/sensitivity.csv          one row per point and run: case, field, value,
                                             default, run and `kshare sweep`'s measures
    OUT/sensitivity/sensitivity.json         cases, values, defaults, sizes

Each field's values go through `kshare sweep`'s parser and checks (`sweep.grid`); the report's
section is `kshare_torch.report.sensitivity`.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pandas as pd

from kshare_torch.analysis.stats import point_measures
from kshare_torch.report.layout import SENSITIVITY_CSV, SENSITIVITY_DIR, SENSITIVITY_JSON
from kshare_torch.runs import load_run
from trainers.config import ResolvedConfig, TrainConfig
from trainers.folders import make_folder
from trainers.studies import sweep
from trainers.studies.common import study_base, train_missing

SENSITIVITY_CASES = (3, 6)
SENSITIVITY_VALUES: dict[str, tuple[float, ...]] = {
    "p": (0.05, 1 / 11, 0.2, 0.5),
    "eta": (0.5, 0.7, 0.9, 0.99),
    "horizon": (10, 25, 50, 100),
}
"""The values of each field in the sensitivity study, around the defaults: Table 3's
eta = 0.9, and p = 1/11 and H = 50 (the paper gives neither, SPEC 4). One field varies at a
time, the others keep their defaults."""
DEFAULT_FOLDER = "base"
"""The folder of a case's defaults, shared by the three fields."""


def sensitivity_points(job) -> tuple[dict[str, ResolvedConfig], list[dict]]:
    """The sensitivity study's run folders and its points, sized by the job's
    sensitivity_runs and sensitivity_trials.

    Returns (folder -> resolved config, one folder per distinct config: the defaults are
    one folder, "case6/base", shared by the three fields), and the points in table order:
    {"case", "field", "value", "default", "folder"}, folders relative to OUT/sensitivity.
    """
    base = study_base(job, job.sensitivity_runs, job.sensitivity_trials)
    folders: dict[str, ResolvedConfig] = {}
    points = []
    for case in SENSITIVITY_CASES:
        case_base = dataclasses.replace(base, case=case)
        for field, values in SENSITIVITY_VALUES.items():
            default = getattr(case_base, field)
            texts = ",".join(repr(v) for v in values)
            for (point, resolved), name in zip(
                grid := sweep.grid(case_base, [f"{field}={texts}"]),
                sweep.folder_names(grid),
                strict=True,
            ):
                value = point[field]
                is_default = value == default
                folder = f"case{case}/" + (DEFAULT_FOLDER if is_default else name)
                folders[folder] = resolved
                points.append(
                    {
                        "case": f"case{case}",
                        "field": field,
                        "value": value,
                        "default": is_default,
                        "folder": folder,
                    }
                )
    return folders, points


def run_sensitivity(job, out: Path, workers: int) -> int:
    """Train the sensitivity study's missing folders under out/sensitivity (all in one
    `train_many` call, so points batch and share the cores), then write its table
    (`sensitivity.csv`: one row per point and run, `kshare sweep`'s measures) and
    `sensitivity.json` (sizes, values, defaults). Returns how many folders it trained."""
    root = out / SENSITIVITY_DIR
    folders, points = sensitivity_points(job)
    todo = train_missing(folders, root, job, "sensitivity", workers)
    measures = {f: point_measures(load_run(root / f)) for f in folders}
    rows = [
        measures[pt["folder"]].assign(**{k: pt[k] for k in ("case", "field", "value", "default")})
        for pt in points
    ]
    table = pd.concat(rows, ignore_index=True)
    first = ["case", "field", "value", "default"]
    table = table[first + [c for c in table.columns if c not in first]]
    make_folder(root)
    table.to_csv(root / SENSITIVITY_CSV, index=False)
    any_cfg = next(iter(folders.values()))
    (root / SENSITIVITY_JSON).write_text(
        json.dumps(
            {
                "cases": [f"case{c}" for c in SENSITIVITY_CASES],
                "values": {k: list(v) for k, v in SENSITIVITY_VALUES.items()},
                "defaults": {k: getattr(TrainConfig(), k) for k in SENSITIVITY_VALUES},
                "runs": any_cfg.runs,
                "trials": any_cfg.trials,
                "step_cap": any_cfg.step_cap,
                "folders": len(folders),
            },
            indent=2,
        )
        + "\n"
    )
    return len(todo)
