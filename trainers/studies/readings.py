"""Claim 5's readings study of `kshare reproduce`: cases 1, 3 and 6 under the open readings
of the update (Table 3's alpha = 0.5, alpha = 0.1, the visits step size 1/n and n^-0.7, and
the expected backup), with Q snapshots scored by exact policy evaluation.

    OUT/readings/{reading}/case{c}/   one run folder per reading and case
    OUT/readings/readings.csv         V_pi/V* per reading, case, run, agent and snapshot
                                      trial (`analysis.optimality.snapshot_value_ratios`)
    OUT/readings/readings.json        the readings' words, cases, sizes, snapshot trials

The report's section is `kshare_torch.report.readings`.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pandas as pd

from kshare_torch.analysis.optimality import snapshot_value_ratios
from kshare_torch.report.layout import READINGS_CSV, READINGS_DIR, READINGS_JSON
from kshare_torch.runs import load_run
from trainers.config import ResolvedConfig
from trainers.studies.common import study_base, train_missing

READINGS: dict[str, tuple[str, dict]] = {
    "alpha0.5": ("Table 3: alpha = 0.5, sampled backup (the paper's setting)", {}),
    "alpha0.1": ("alpha = 0.1, sampled backup", {"alpha": 0.1}),
    "visits": ("alpha_n = min(0.5, 1/n(s,a)), sampled backup", {"alpha_schedule": "visits"}),
    "visits0.7": (
        "alpha_n = min(0.5, n(s,a)^-0.7), sampled backup",
        {"alpha_schedule": "visits", "alpha_power": 0.7},
    ),
    "expected": ("alpha = 0.5, expected backup of eq. 16", {"backup": "expected"}),
}
"""Claim 5's readings: folder name -> (words, the config fields it sets)."""
READING_CASES = (1, 3, 6)
READING_SNAPSHOTS = (1, 2, 5, 10, 20, 50, 100, 200, 300, 500)
"""Trials at which the readings study snapshots Q (those within its budget, and its last)."""


def reading_snapshots(trials: int) -> tuple[int, ...]:
    return tuple(sorted({t for t in READING_SNAPSHOTS if t <= trials} | {trials}))


def reading_configs(job) -> dict[str, ResolvedConfig]:
    """Folder (relative to OUT/readings) -> resolved config of the readings study, sized by
    the job's readings_runs and readings_trials. The expected backup leaves case 1 out:
    Q-learning has no imaginary update, so there it is the sampled reading's run
    (alpha0.5/case1) exactly."""
    trials = min(job.readings_trials, job.trials)
    base = study_base(job, job.readings_runs, trials, q_snapshot_trials=reading_snapshots(trials))
    out = {}
    for name, (_, fields) in READINGS.items():
        for case in READING_CASES:
            if fields.get("backup") == "expected" and case == 1:
                continue
            out[f"{name}/case{case}"] = dataclasses.replace(base, case=case, **fields).resolved()
    return out


def run_readings(job, out: Path, workers: int) -> int:
    """Train the readings study's missing folders under out/readings (one `train_many`
    call), then write its table (`readings.csv`, when a folder was trained or it is missing)
    and `readings.json`. Returns how many folders it trained."""
    root = out / READINGS_DIR
    folders = reading_configs(job)
    todo = train_missing(folders, root, job, "readings", workers)
    if todo or not (root / READINGS_CSV).is_file():
        parts = []
        for f in folders:
            reading, case = f.split("/")
            parts.append(
                snapshot_value_ratios(load_run(root / f)).assign(reading=reading, case=case)
            )
        table = pd.concat(parts, ignore_index=True)
        first = ["reading", "case"]
        table = table[first + [c for c in table.columns if c not in first]]
        table.to_csv(root / READINGS_CSV, index=False)
    any_cfg = next(iter(folders.values()))
    (root / READINGS_JSON).write_text(
        json.dumps(
            {
                "readings": {k: v[0] for k, v in READINGS.items()},
                "cases": [f"case{c}" for c in READING_CASES],
                "runs": any_cfg.runs,
                "trials": any_cfg.trials,
                "step_cap": any_cfg.step_cap,
                "snapshot_trials": list(any_cfg.q_snapshot_trials),
                "engines": {f: c.engine for f, c in folders.items()},
            },
            indent=2,
        )
        + "\n"
    )
    return len(todo)
