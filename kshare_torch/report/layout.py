"""The names of the folders and files of a results folder, each written once.

A results folder (`kshare reproduce --out DIR`) holds one run folder per case (case1, ...,
case6_trial; `kshare_torch.runs`), and:

    REPORT.md                      the report (`render_report`)
    figures/                       its figures, <stem>.png
    optimality.csv                 claim 5's table, cached (`analysis.optimality`)
    timings.json                   part -> wall seconds of the job
    sensitivity/                   the sensitivity study: run folders, sensitivity.csv, .json
    readings/                      claim 5's readings study: run folders, readings.csv, .json
    share_delay/                   the share-delay study: run folders, share_delay.csv, .json
                                   (and SHARE_DELAY.md, share_delay.png from kshare share-delay)
    world_change/                  the changing-world study: run folders, world_change.csv, .json
    what_to_share/                 the what-to-share study: run folders, what_to_share.csv, .json
                                   (and WHAT_TO_SHARE.md, what_to_share.png from
                                   kshare what-to-share)

The DQN experiment (`kshare dqn-experiment --out DIR`) writes DQN.md, dqn_gain.png,
dqn_experiment.json and, for its small world, small11.txt beside its three run folders.
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd

REPORT_MD = "REPORT.md"
FIGURE_DIR = "figures"
OPTIMALITY_CSV = "optimality.csv"
CERTAINTY_CSV = "certainty_equivalence.csv"
"""Claim 5's certainty-equivalence control of case 3 (`certainty_equivalence_table`)."""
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
WORLD_CHANGE_DIR = "world_change"
WORLD_CHANGE_CSV = "world_change.csv"
WORLD_CHANGE_JSON = "world_change.json"
WHAT_TO_SHARE_DIR = "what_to_share"
WHAT_TO_SHARE_CSV = "what_to_share.csv"
WHAT_TO_SHARE_JSON = "what_to_share.json"
WHAT_TO_SHARE_MD = "WHAT_TO_SHARE.md"

DQN_MD = "DQN.md"
DQN_FIGURE = "dqn_gain.png"
DQN_JSON = "dqn_experiment.json"
SMALL_MAP_FILE = "small11.txt"
"""The file under which the DQN experiment writes its small world into its folder."""

CHAPTER8_MD = "CHAPTER8.md"
CHAPTER8_JSON = "chapter8.json"
"""`kshare chapter8 --out DIR` writes these beside its run folders, and its figures:"""
CHAPTER8_FIGURES = {
    "fig8_2": "fig8_2_steps_per_episode",
    "fig8_4": "fig8_4_blocking_maze",
    "fig8_5": "fig8_5_shortcut_maze",
    "ex8_4": "ex8_4_updates_until_optimal",
}

# The figures' file stems (the files are <stem>.png, under FIGURE_DIR in a results folder).
FIG2_MAP = "fig2_map"
FIG4_GAIN = "fig4_gain_cases_1_3"
FIG5_GAIN = "fig5_gain_cases_3_6"
FIG6_IMAGINARY = "fig6_imaginary_steps"
FIG7_VISITS = "fig7_visits_agent1_case3"
FIG8_PLATEAU = "fig8_trials_to_plateau"
FIG9_11_STARTS_GOALS = "fig9_11_starts_goals"
FIG12_CASES_7_9 = "fig12_cases_7_9"
FIG13_VISITS = "fig13_visits_cases_7_9"
FIG_STEP_VS_TRIAL = "fig_step_vs_trial"
READINGS_FIGURE = "readings_value_ratio"
SHARE_DELAY_FIGURE = "share_delay"
WORLD_CHANGE_FIGURE = "world_change_agent1"
WHAT_TO_SHARE_FIGURE = "what_to_share"


def sensitivity_figure(field: str) -> str:
    """The stem of the sensitivity study's figure of one field."""
    return f"sensitivity_{field}"


def png(stem: str) -> str:
    """The file name of a figure stem."""
    return f"{stem}.png"


def load_study(
    results_dir: str | Path, folder: str, csv_name: str, json_name: str, dtype=None
) -> tuple[pd.DataFrame, dict] | None:
    """A study's table and settings in a results folder (folder/csv_name and
    folder/json_name, written by `kshare reproduce`), or None when it has none."""
    root = Path(results_dir) / folder
    csv, settings = root / csv_name, root / json_name
    if not csv.is_file() or not settings.is_file():
        return None
    return pd.read_csv(csv, dtype=dtype), json.loads(settings.read_text())
