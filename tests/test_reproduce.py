"""`kshare reproduce` and `kshare report` end to end on a tiny budget, and the notebook."""

from __future__ import annotations

import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

from kshare_torch.report import render_report
from kshare_torch.runs import load_run
from trainers.cli import main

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
    "--no-progress",
]
"""A reproduction small enough for a test: every case, short trials."""


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("results")
    main([*SMALL_REPRODUCE, "--out", str(out)])
    return out


def test_reproduce_writes_every_case_every_figure_and_the_report(results):
    for case in [f"case{c}" for c in range(1, 10)] + ["case3_trial", "case6_trial"]:
        assert load_run(results / case).shape[0] == 2
    for name in FIGURES:
        assert (results / "figures" / f"{name}.png").stat().st_size > 5_000, name
    report = (results / "REPORT.md").read_text()
    for section in ("Claim", "holds", "ptimality"):
        assert section in report


def test_report_on_an_existing_folder_reproduces_the_same_report(results):
    before = (results / "REPORT.md").read_bytes()
    main(["report", str(results)])
    assert (results / "REPORT.md").read_bytes() == before
    assert render_report(results).read_bytes() == before


def test_reproduce_keeps_complete_cases_instead_of_retraining(results, capsys):
    stamp = (results / "case1" / "trials.csv").stat().st_mtime_ns
    main([*SMALL_REPRODUCE, "--out", str(results)])
    assert "already complete" in capsys.readouterr().out
    assert (results / "case1" / "trials.csv").stat().st_mtime_ns == stamp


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
