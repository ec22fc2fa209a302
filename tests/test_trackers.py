"""--logger wandb (offline) and --logger mlflow (a local SQLite store): a run and a
reproduction's logs read back against trials.csv and the claims' verdicts."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from kshare_torch import load_run
from kshare_torch.analysis.claims import evaluate_claims
from trainers.cli import main
from trainers.tracking import claim_scalars, log_reproduction, mlflow_uri

TINY = ["--map", "maze9", "--agents", "0,0:8,8;8,8:0,0", "--runs", "2", "--trials", "3",
        "--step-cap", "100", "--no-progress"]  # fmt: skip


def _means(trials: pd.DataFrame) -> dict[str, list[float]]:
    """gain/mean and gain/agent1 by trial, computed here from trials.csv."""
    return {
        "gain/mean": trials.groupby("trial").gain.mean().tolist(),
        "gain/agent1": trials[trials.agent == 0].groupby("trial").gain.mean().tolist(),
    }


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> Path:
    """A reproduction's results folder of two tiny cases (what `kshare reproduce --logger`
    logs after training)."""
    out = tmp_path_factory.mktemp("results")
    for case in (1, 3):
        main(["run", "--case", str(case), "--runs", "2", "--trials", "6", "--step-cap", "40",
              "--out", str(out / f"case{case}"), "--no-progress"])  # fmt: skip
    return out


BLOCK, HEADER = 32768, 7
"""A .wandb file is a LevelDB-style log: a 7-byte file header (":W&B", magic, version),
then 32 KiB blocks of records, each with a 7-byte header (crc32, length, type)."""
FULL, FIRST, MIDDLE, LAST = 1, 2, 3, 4


def _records(path: Path):
    """The protobuf records of one .wandb file (wandb 0.31 reads them in its Go core)."""
    data = path.read_bytes()
    assert data[:4] == b":W&B"
    pos, parts = HEADER, b""
    while pos + HEADER <= len(data):
        left = BLOCK - pos % BLOCK
        if left < HEADER:  # the block's tail is padding
            pos += left
            continue
        length = int.from_bytes(data[pos + 4 : pos + 6], "little")
        kind = data[pos + 6]
        if kind == 0 and length == 0:
            break
        parts += data[pos + HEADER : pos + HEADER + length]
        pos += HEADER + length
        if kind in (FULL, LAST):
            yield parts
            parts = b""


def _wandb_runs(root: Path) -> dict[str, dict[str, list]]:
    """Run name -> key -> values in step order, from the offline .wandb files under root."""
    from wandb.proto import wandb_internal_pb2

    out = {}
    for path in sorted(root.rglob("run-*.wandb")):
        name, history = None, {}
        for data in _records(path):
            record = wandb_internal_pb2.Record()
            record.ParseFromString(data)
            kind = record.WhichOneof("record_type")
            if kind == "run":
                name = record.run.display_name
            elif kind == "history":
                items = {i.key or "/".join(i.nested_key): json.loads(i.value_json)
                         for i in record.history.item}  # fmt: skip
                for key, value in items.items():
                    if not key.startswith("_") and not key.endswith("/step"):  # the axes
                        history.setdefault(key, []).append(value)
        out[name] = history
    return out


def test_wandb_offline_logs_a_run_and_a_reproduction_that_read_back(tmp_path, results,
                                                                   monkeypatch):  # fmt: skip
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    out, logs = tmp_path / "run", tmp_path / "wandb-logs"
    main(["run", *TINY, "--out", str(out), "--logger", "wandb", "--logger-dir", str(logs)])
    got = _wandb_runs(logs)["run"]
    for tag, values in _means(load_run(out).trials).items():
        assert got[tag] == pytest.approx(values, rel=1e-12), tag
    log_reproduction(results, "wandb", tmp_path / "reproduction")
    runs = _wandb_runs(tmp_path / "reproduction")
    assert set(runs) == {"case1", "case3", "claims"}
    assert runs["case3"]["gain/mean"] == pytest.approx(
        _means(load_run(results / "case3").trials)["gain/mean"], rel=1e-12
    )
    claims = claim_scalars(evaluate_claims({c: load_run(results / c) for c in ("case1", "case3")}))
    assert {k: v[0] for k, v in runs["claims"].items() if k.startswith("claims/")} == claims


def test_mlflow_logs_a_run_and_a_reproduction_that_read_back(tmp_path, results):
    from mlflow.tracking import MlflowClient

    out, logs = tmp_path / "run", tmp_path / "mlflow-logs"
    main(["run", *TINY, "--out", str(out), "--logger", "mlflow", "--logger-dir", str(logs)])
    client = MlflowClient(mlflow_uri(logs))

    def history(experiment: str, key: str) -> list[float]:
        (run,) = client.search_runs([client.get_experiment_by_name(experiment).experiment_id])
        points = sorted(client.get_metric_history(run.info.run_id, key), key=lambda m: m.step)
        return [m.value for m in points]

    for tag, values in _means(load_run(out).trials).items():
        assert history("run", tag) == pytest.approx(values, rel=1e-12), tag
    (run,) = client.search_runs([client.get_experiment_by_name("run").experiment_id])
    assert run.data.params["map"] == "maze9" and run.data.params["step_cap"] == "100"
    # The reproduction into the same store (its database is set up once: most of the time).
    log_reproduction(results, "mlflow", logs)
    assert history("case3", "gain/mean") == pytest.approx(
        _means(load_run(results / "case3").trials)["gain/mean"], rel=1e-12
    )
    claims = claim_scalars(evaluate_claims({c: load_run(results / c) for c in ("case1", "case3")}))
    assert {k: history("claims", k)[0] for k in claims} == claims
    verdicts = list((logs / "artifacts").rglob("verdicts.md"))
    assert len(verdicts) == 1 and "| 1a |" in verdicts[0].read_text()
