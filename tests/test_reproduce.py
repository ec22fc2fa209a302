"""`kshare reproduce` and `kshare report` end to end on a tiny budget, and the notebook."""

from __future__ import annotations

import os
from pathlib import Path

import nbformat
import pandas as pd
import pytest
from nbclient import NotebookClient

import trainers.studies.readings
import trainers.studies.sensitivity
import trainers.studies.share_delay
import trainers.studies.what_to_share
import trainers.studies.world_change
from kshare_torch.report import render_report
from kshare_torch.runs import load_run
from trainers.cli import main

# The tests of this module share a module fixture that trains or draws for seconds: one
# worker runs them all (`pytest -n 2 --dist loadgroup`), so it is built once.
pytestmark = pytest.mark.xdist_group("test_reproduce")

NOTEBOOK = Path(__file__).parents[1] / "notebooks" / "learning_curves.ipynb"
FIGURES = (
    "fig2_map",
    "fig4_gain_cases_1_3",
    "fig5_gain_cases_3_6",
    "fig6_imaginary_steps",
    "fig7_visits_agent1_case3",
    "fig8_trials_to_plateau",
    "fig12_cases_7_9",
    "fig13_visits_cases_7_9",
    "fig_step_vs_trial",
)


SMALL_REPRODUCE = [
    "reproduce",
    "--runs",
    "2",
    "--trials",
    "6",
    "--step-cap",
    "40",
    "--optimality-episodes",
    "4",
    "--world-change-steps",
    "300",
    "--no-progress",
]
"""A reproduction small enough for a test: every case, short trials."""


TINY_SENSITIVITY = {"p": (1 / 11, 0.5), "eta": (0.5, 0.9), "horizon": (10, 50)}
"""Two values per field (the default and one other): 4 run folders per case."""
TINY_SHARE_DELAY = {"SHARE_DELAY_CASES": (6,), "SHARE_DELAY_PERIODS": (1, 10)}
"""The share-delay study at case 6, K = 1 and 10 (and never): 3 run folders."""


def _tiny_studies(mp) -> None:
    mp.setattr(trainers.studies.sensitivity, "SENSITIVITY_VALUES", TINY_SENSITIVITY)
    for name, value in TINY_SHARE_DELAY.items():
        mp.setattr(trainers.studies.share_delay, name, value)


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("results")
    with pytest.MonkeyPatch.context() as mp:
        _tiny_studies(mp)
        main([*SMALL_REPRODUCE, "--out", str(out)])
    return out


def test_reproduce_writes_every_case_every_figure_and_the_report(results):
    for case in [f"case{c}" for c in range(1, 11)] + ["case3_trial", "case6_trial"]:
        assert load_run(results / case).shape[0] == 2
    for name in FIGURES:
        assert (results / "figures" / f"{name}.png").stat().st_size > 5_000, name
    report = (results / "REPORT.md").read_text()
    for section in ("Claim", "holds", "ptimality", "a certainty-equivalence control"):
        assert section in report
    control = pd.read_csv(results / "certainty_equivalence.csv")
    assert len(control) == 2 * 8 and control["ratio_model_corrected"].notna().all()


def test_reproduce_runs_the_sensitivity_study_once_per_distinct_config(results):
    root = results / "sensitivity"
    folders = sorted(p.relative_to(root).as_posix() for p in root.glob("case*/*"))
    assert folders == [
        f"case{c}/{name}" for c in (3, 6) for name in ("base", "eta=0.5", "horizon=10", "p=0.5")
    ]
    assert load_run(root / "case6" / "p=0.5").config["p"] == 0.5
    assert load_run(root / "case3" / "base").config["case"] == 3
    table = pd.read_csv(root / "sensitivity.csv")
    # 2 cases x 3 fields x 2 values x 2 runs, the defaults' rows from the shared base folder.
    assert len(table) == 2 * 3 * 2 * 2
    assert table.groupby(["case", "field"])["default"].sum().eq(2).all()
    report = (results / "REPORT.md").read_text()
    assert "## Sensitivity to p, eta and H (case3, case6)" in report
    for field in ("p", "eta", "horizon"):
        assert (results / "figures" / f"sensitivity_{field}.png").stat().st_size > 5_000
        assert f"- case6, {field}: early gain " in report  # "highest at ..." or "the same ..."


def test_reproduce_runs_claim_5_under_each_reading_with_q_snapshots(results):
    root = results / "readings"
    folders = sorted(p.relative_to(root).as_posix() for p in root.glob("*/case*"))
    readings = trainers.studies.readings.READINGS
    assert folders == sorted(
        f"{r}/case{c}" for r in readings for c in (1, 3, 6) if (r, c) != ("expected", 1)
    )
    run = load_run(root / "visits0.7" / "case6")
    assert run.config["alpha_schedule"] == "visits" and run.config["alpha_power"] == 0.7
    assert run.final["q_at"].shape == (2, 8, 4, 625, 4)  # snapshots after trials 1, 2, 5, 6
    assert run.final["q_snapshot_trials"] == [1, 2, 5, 6]
    assert load_run(root / "expected" / "case3").config["backup"] == "expected"
    table = pd.read_csv(root / "readings.csv")
    assert len(table) == len(folders) * 2 * 8 * 4
    assert set(table["reading"]) == set(readings)
    report = (results / "REPORT.md").read_text()
    assert "## Claim 5 under the open readings of the update" in report
    assert "![claim 5 under the readings](figures/readings_value_ratio.png)" in report
    assert "Claim 5's verdict above is the paper's own setting" in report
    assert (results / "figures" / "readings_value_ratio.png").stat().st_size > 5_000


def test_reproduce_runs_the_share_delay_study_and_reports_it(results):
    root = results / "share_delay"
    folders = sorted(p.relative_to(root).as_posix() for p in root.glob("case*/*"))
    assert folders == ["case6/K1", "case6/K10", "case6/never"]
    assert load_run(root / "case6" / "K10").config["share_every"] == 10
    table = pd.read_csv(root / "share_delay.csv", dtype={"arm": str})
    assert sorted(set(table["arm"])) == ["1", "10", "never"]
    assert len(table) == 3 * 2  # 3 arms x 2 runs
    report = (results / "REPORT.md").read_text()
    assert "## Knowledge that arrives late: sharing every K ticks (the share-delay study)" in report
    assert "![sharing every K ticks](figures/share_delay.png)" in report
    assert "- case6: cost of delay, early gain at K = 10 minus at K = 1: " in report
    assert (results / "figures" / "share_delay.png").stat().st_size > 5_000


def test_reproduce_runs_the_changing_world_study_and_reports_it(results):
    root = results / "world_change"
    arms = trainers.studies.world_change.ARMS
    for arm in arms:
        for case in ("case3", "case6"):
            run = load_run(root / arm / case)
            assert run.config["world_change"] == [
                f"{300 if arm == 'prioritized' else 3300}:puddle25_changed"
            ]
            assert (run.trials.groupby(["run", "agent"]).steps.sum() == 600).all()
    table = pd.read_csv(root / "world_change.csv")
    assert set(table["arm"]) == set(arms) and len(table) == len(arms) * 2 * 2 * 8
    assert (table["recovery_steps"] >= 0).all()
    report = (results / "REPORT.md").read_text()
    assert "## A world that changes" in report
    assert "![agent 1's gain around the change](figures/world_change_agent1.png)" in report


def test_reproduce_runs_the_what_to_share_study_and_reports_it(results):
    root = results / "what_to_share"
    arms = trainers.studies.what_to_share.what_to_share_arms()
    for arm in arms:
        run = load_run(root / arm.folder)
        assert run.shape[:2] == (2, 8 if arm.setup == "a" else 4)
        assert run.summary["communication"]["mode"] == ("model" if arm.mode == "none" else arm.mode)
    table = pd.read_csv(root / "what_to_share.csv")
    assert len(table) == 2 * (3 * 5 + 9)  # 3 partitions x 5 arms, 9 arms of b, 2 runs each
    report = (results / "REPORT.md").read_text()
    assert "## What to share: the model, experience or Q-values" in report
    assert "![what to share](figures/what_to_share.png)" in report
    assert "- b, kshare-model minus q-experience (" in report
    assert (results / "figures" / "what_to_share.png").stat().st_size > 5_000


def test_report_on_an_existing_folder_reproduces_the_same_report(results):
    before = (results / "REPORT.md").read_bytes()
    main(["report", str(results)])
    assert (results / "REPORT.md").read_bytes() == before
    assert render_report(results).read_bytes() == before


def test_reproduce_keeps_complete_cases_instead_of_retraining(results, capsys, monkeypatch):
    _tiny_studies(monkeypatch)
    kept = [
        results / "case1",
        results / "sensitivity" / "case6" / "base",
        results / "readings" / "expected" / "case6",
        results / "share_delay" / "case6" / "K10",
        results / "world_change" / "kshare_bonus" / "case3",
        results / "what_to_share" / "b" / "q-q-K100",
    ]
    stamps = [(p / "trials.csv").stat().st_mtime_ns for p in kept]
    main([*SMALL_REPRODUCE, "--out", str(results)])
    assert "already complete" in capsys.readouterr().out
    assert [(p / "trials.csv").stat().st_mtime_ns for p in kept] == stamps


def test_the_notebook_runs_on_a_tiny_results_folder(results):
    nb = nbformat.read(NOTEBOOK, as_version=4)
    assert not any(c.get("outputs") for c in nb.cells if c.cell_type == "code"), (
        "commit the notebook without outputs"
    )
    os.environ["KSHARE_RESULTS"] = str(results)
    try:
        NotebookClient(
            nb,
            timeout=300,
            kernel_name="python3",
            resources={"metadata": {"path": str(NOTEBOOK.parent)}},
        ).execute()
    finally:
        del os.environ["KSHARE_RESULTS"]
    assert any(
        "sharing helps long routes" in "".join(o.get("text", "") for o in c.outputs)
        for c in nb.cells
        if c.cell_type == "code"
    )
