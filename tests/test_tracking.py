"""--logger: TorchRL's CSV and TensorBoard loggers read back, against trials.csv."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pandas as pd
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from kshare_torch import load_run
from kshare_torch.analysis.claims import evaluate_claims
from trainers.cli import main
from trainers.tracking import METRICS, log_reproduction

TINY = [
    "--map",
    "maze9",
    "--agents",
    "0,0:8,8;8,8:0,0",
    "--runs",
    "2",
    "--trials",
    "3",
    "--step-cap",
    "100",
    "--no-progress",
]


@pytest.fixture(scope="module")
def plain(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("plain") / "run"
    main(["run", *TINY, "--out", str(out)])
    return out


def expected(trials: pd.DataFrame) -> dict[str, pd.Series]:
    """Tag -> values by trial, computed here from trials.csv independently of the code."""
    out = {}
    for m in METRICS:
        out[f"{m}/mean"] = trials.groupby("trial")[m].mean()
        for agent, grp in trials.groupby("agent"):
            out[f"{m}/agent{agent + 1}"] = grp.groupby("trial")[m].mean()
    return out


def test_csv_logger_writes_the_means_of_trials_csv_and_changes_no_result_file(plain, tmp_path):
    out = tmp_path / "run"
    main(["run", *TINY, "--out", str(out), "--logger", "csv"])
    for name in ("trials.csv", "config.json"):
        assert (out / name).read_bytes() == (plain / name).read_bytes(), name
    logs = out / "logs" / "run"  # the default: the run folder's logs/, named after it
    want = expected(load_run(out).trials)
    assert len(want) == 4 * 3
    for tag, series in want.items():
        got = pd.read_csv(logs / "scalars" / f"{tag}.csv", names=["step", "value"])
        assert got.step.tolist() == series.index.tolist(), tag
        assert got.value.to_numpy() == pytest.approx(series.to_numpy(), rel=1e-12), tag
    hparams = (logs / "texts" / "hparams0.txt").read_text()
    assert "map: maze9" in hparams and "step_cap: 100" in hparams


def test_tensorboard_event_files_read_back_give_the_same_scalars(tmp_path):
    out, logdir = tmp_path / "run", tmp_path / "tb"
    main(["run", *TINY, "--out", str(out), "--logger", "tensorboard", "--logger-dir", str(logdir)])
    assert not (out / "logs").exists()
    acc = EventAccumulator(str(logdir / "run")).Reload()
    want = expected(load_run(out).trials)
    assert set(acc.Tags()["scalars"]) == set(want)
    for tag, series in want.items():
        events = acc.Scalars(tag)
        assert [e.step for e in events] == series.index.tolist(), tag
        # Event files hold float32.
        assert [e.value for e in events] == pytest.approx(series.to_numpy(), rel=1e-6), tag


@pytest.mark.parametrize("command", ["run", "reproduce"])
def test_a_missing_extra_fails_with_the_install_command_before_training(
    command, tmp_path, monkeypatch, capsys
):
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a)
    )
    out = tmp_path / "out"
    args = TINY if command == "run" else ["--runs", "2", "--trials", "3", "--no-progress"]
    with pytest.raises(SystemExit) as exit_:
        main([command, *args, "--out", str(out), "--logger", "wandb"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err == "error: --logger wandb: needs the wandb extra; pip install -e .[wandb]"
    assert not out.exists()


def test_log_reproduction_logs_each_case_and_the_claims_verdicts(tmp_path):
    results = tmp_path / "results"
    for case in (1, 3):
        main(
            [
                "run",
                "--case",
                str(case),
                "--runs",
                "2",
                "--trials",
                "6",
                "--step-cap",
                "40",
                "--out",
                str(results / f"case{case}"),
                "--no-progress",
            ]
        )
    logs = log_reproduction(results, "csv", settings={"runs": 2, "out": results})
    assert logs == results / "logs"
    gain = pd.read_csv(logs / "case3" / "scalars" / "gain" / "mean.csv", names=["t", "v"])
    trials = load_run(results / "case3").trials
    assert gain.v.to_numpy() == pytest.approx(trials.groupby("trial").gain.mean().to_numpy())
    claims = evaluate_claims({c: load_run(results / c) for c in ("case1", "case3")})
    evaluated = [c for c in claims if c.holds is not None]
    assert [c.label for c in evaluated] == ["1a", "1b", "1c"]  # the rest need other cases
    for c in evaluated:
        got = pd.read_csv(
            logs / "claims" / "scalars" / "claims" / f"{c.label}.csv", names=["t", "v"]
        )
        assert got.v.tolist() == [{"holds": 1.0, "not shown": 0.0, "contradicted": -1.0}[c.verdict]]
    assert (logs / "claims" / "scalars" / "claims" / "1.csv").is_file()
    assert not (logs / "claims" / "scalars" / "claims" / "2.csv").exists()  # not evaluated
    table = (logs / "claims" / "texts" / "verdicts0.txt").read_text()
    assert "| 1a |" in table and "not evaluated" in table
    assert "runs: 2" in (logs / "claims" / "texts" / "hparams0.txt").read_text()
    # A second call replaces the logs instead of appending to them.
    log_reproduction(results, "csv")
    again = pd.read_csv(logs / "case3" / "scalars" / "gain" / "mean.csv", names=["t", "v"])
    assert len(again) == len(gain)
