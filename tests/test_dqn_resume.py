"""DQN checkpoints: written at sync points while a run trains, resumed to the same files
(both optimisers), and a complete run is not resumed."""

import json

import pytest
import torch

from kshare_torch import load_run
from tests.fixtures import DQN_MAZE_ARGS as MAZE
from trainers import checkpoint
from trainers.cli import main
from trainers.config import config_dict, dqn_config
from trainers.engine import Batch
from trainers.run import train_dqn

CHECKPOINT_NAME = "checkpoint-0.pt"


@pytest.mark.parametrize("optimizer", ["adam", "lazy-adam"])
def test_an_interrupted_dqn_run_resumes_to_the_same_files(tmp_path, optimizer):
    # An interruption is simulated by the state a checkpoint at tick 256 would hold: the
    # folder of `kshare run` (config.json) plus checkpoint-0.pt, then kshare run --resume.
    cfg = dqn_config(
        map="maze9",
        agents="0,0:8,8;8,8:0,0;0,8:8,0",
        groups="all",
        runs=2,
        trials=4,
        step_cap=60,
        p=0.5,
        hidden=(8,),
        optimizer=optimizer,
    )
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    train_dqn(cfg, whole)
    cut.mkdir()
    (cut / "config.json").write_text(json.dumps(config_dict(cfg), indent=2, sort_keys=True))
    batch = Batch([cfg])
    for _ in range(256):
        batch.step()
    assert 0 < int(batch.state["trials_done"].sum()) < batch.n_rows * cfg.trials
    checkpoint.save(batch, cut / CHECKPOINT_NAME, {"outs": [str(cut)], "elapsed": 0.0})
    main(["run", "--resume", str(cut), "--no-progress"])
    assert (cut / "trials.csv").read_bytes() == (whole / "trials.csv").read_bytes()
    assert (cut / "config.json").read_bytes() == (whole / "config.json").read_bytes()
    a, b = torch.load(cut / "final.pt"), torch.load(whole / "final.pt")
    assert torch.equal(a["q"], b["q"])
    assert all(torch.equal(a["weights"][k], b["weights"][k]) for k in a["weights"])
    assert not (cut / CHECKPOINT_NAME).exists()


def test_a_dqn_run_writes_checkpoints_while_it_trains(tmp_path, monkeypatch):
    saved = []
    real_save = checkpoint.save
    monkeypatch.setattr(
        checkpoint,
        "save",
        lambda b, path, extra: (saved.append(b.tick), real_save(b, path, extra)),
    )
    out = tmp_path / "ck"
    main(
        [
            "run",
            "--learner",
            "dqn",
            "--runs",
            "1",
            "--trials",
            "4",
            *MAZE,
            "--groups",
            "all",
            "--p",
            "0.5",
            "--step-cap",
            "60",
            "--checkpoint-trials",
            "1",
            "--checkpoint-minutes",
            "0",
            "--out",
            str(out),
        ]
    )
    assert saved and all(t % 256 == 0 for t in saved)  # at sync points only
    assert load_run(out).summary["complete"] and not (out / CHECKPOINT_NAME).exists()


def test_resume_of_a_complete_dqn_run_is_refused(tmp_path, capsys):
    out = tmp_path / "done"
    main(
        [
            "run",
            "--learner",
            "dqn",
            "--runs",
            "1",
            "--trials",
            "1",
            *MAZE,
            "--p",
            "1",
            "--step-cap",
            "30",
            "--out",
            str(out),
        ]
    )
    with pytest.raises(SystemExit) as exit_info:
        main(["run", "--resume", str(out)])
    assert exit_info.value.code == 2 and "already complete" in capsys.readouterr().err
