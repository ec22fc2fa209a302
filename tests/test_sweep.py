"""`kshare sweep` on a tiny grid: folders, sweep.csv, figures, resume and bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import trainers.studies.sweep
from kshare_torch import load_run
from kshare_torch.analysis import stats
from trainers.cli import main

# The tests of this module share a module fixture that trains or draws for seconds: one
# worker runs them all (`pytest -n 2 --dist loadgroup`), so it is built once.
pytestmark = pytest.mark.xdist_group("test_sweep")

TINY = [
    "--map",
    "maze9",
    "--agents",
    "0,0:8,8;8,8:0,0",
    "--runs",
    "2",
    "--trials",
    "4",
    "--step-cap",
    "200",
    "--no-progress",
]
GRID = ["--set", "p=0.2,0.5", "--set", "eta=0.5,0.9"]
POINTS = ["p=0.2,eta=0.5", "p=0.2,eta=0.9", "p=0.5,eta=0.5", "p=0.5,eta=0.9"]


@pytest.fixture(scope="module")
def swept(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sweep") / "grid"
    main(["sweep", *TINY, *GRID, "--out", str(out)])
    return out


def test_sweep_writes_a_folder_per_point_and_a_row_per_point_and_run(swept):
    for name in POINTS:
        run = load_run(swept / name)
        assert run.shape == (2, 2, 4)
        assert run.config["map"] == "maze9"
    assert load_run(swept / "p=0.5,eta=0.9").config["p"] == 0.5
    assert load_run(swept / "p=0.2,eta=0.5").config["eta"] == 0.5
    table = pd.read_csv(swept / "sweep.csv")
    assert list(table.columns) == [
        "p",
        "eta",
        "run",
        "early_gain",
        "final_gain",
        "trials_to_plateau",
        "plateau_censored",
        "steps_to_plateau",
        "folder",
    ]
    assert len(table) == 4 * 2
    assert sorted(set(zip(table.p, table.eta, strict=True))) == [
        (0.2, 0.5),
        (0.2, 0.9),
        (0.5, 0.5),
        (0.5, 0.9),
    ]
    assert sorted(table.folder.unique()) == POINTS


def test_sweep_csv_holds_the_measures_of_each_folder(swept):
    table = pd.read_csv(swept / "sweep.csv")
    for name, rows in table.groupby("folder"):
        trials = pd.read_csv(swept / name / "trials.csv")
        g = stats.gain_matrix(trials)
        levels = stats.plateau_levels(g)  # the point's own final gains (no case 1 here)
        n, censored = stats.trials_to_plateau(g, levels)
        rows = rows.sort_values("run")
        assert rows.run.tolist() == sorted(trials.run.unique())
        np.testing.assert_allclose(rows.early_gain, stats.early_gain(g).mean(axis=1))
        np.testing.assert_allclose(rows.final_gain, stats.final_gain(g).mean(axis=1))
        np.testing.assert_array_equal(rows.trials_to_plateau, n.sum(axis=1))
        np.testing.assert_array_equal(rows.plateau_censored, censored.sum(axis=1))


def test_sweep_draws_a_figure_per_swept_field(swept):
    for field in ("p", "eta"):
        assert (swept / f"sweep_{field}.png").stat().st_size > 5_000


def test_a_second_call_keeps_finished_points_and_trains_the_rest(swept, monkeypatch):
    calls = []
    real = trainers.studies.sweep.train_many

    def spy(cfgs, outs, *args, **kwargs):
        calls.append([Path(o).name for o in outs])
        return real(cfgs, outs, *args, **kwargs)

    monkeypatch.setattr(trainers.studies.sweep, "train_many", spy)
    mtimes = {n: (swept / n / "trials.csv").stat().st_mtime_ns for n in POINTS}
    main(["sweep", *TINY, *GRID, "--out", str(swept)])
    assert calls == []
    (swept / POINTS[1] / "summary.json").unlink()  # a cut sweep: this point is unfinished
    main(["sweep", *TINY, *GRID, "--out", str(swept)])
    assert calls == [[POINTS[1]]]
    for name in POINTS:
        kept = (swept / name / "trials.csv").stat().st_mtime_ns == mtimes[name]
        assert kept == (name != POINTS[1]), name
    assert len(pd.read_csv(swept / "sweep.csv")) == 8


@pytest.mark.parametrize(
    ("sets", "words"),
    [
        (["--set", "p=2,0.5", "--set", "eta=0.5,0.9"], "--set p=2"),
        (["--set", "nonsense=1,2"], "--set nonsense: not a config field"),
        (["--set", "mode=step,sideways"], "--set mode=sideways"),
    ],
)
def test_bad_values_exit_2_with_one_line_and_write_nothing(tmp_path, capsys, sets, words):
    out = tmp_path / "bad"
    with pytest.raises(SystemExit) as exit_:
        main(["sweep", *TINY, *sets, "--out", str(out)])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and words in err
    assert "\n" not in err
    assert not out.exists()
