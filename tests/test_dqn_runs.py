"""DQN run folders: `train_dqn`, `kshare run --learner dqn` and `kshare dqn` write folders
that `load_run` and the optimality check read, and refuse what the learner cannot run."""

import numpy as np
import pytest
import torch

from kshare_torch import load_run
from tests.fixtures import DQN_MAZE_ARGS as MAZE
from trainers.cli import main
from trainers.config import dqn_config
from trainers.run import train_dqn


def test_a_tiny_dqn_run_writes_a_run_folder_that_load_run_reads(tiny_map, tmp_path):
    cfg = dqn_config(
        map=tiny_map,
        agents="0,0:4,0;4,2:0,2",
        groups="all",
        runs=2,
        trials=3,
        step_cap=20,
        p=0.5,
        hidden=(8,),
    )
    run = load_run(train_dqn(cfg, tmp_path / "run"))
    assert run.shape == (2, 2, 3)
    assert run.final["q"].shape == (2, 2, 15, 4)
    assert run.final["weights"]["w0"].shape == (4, 15, 8)
    assert run.final["visits"].shape == (2, 2, 15)
    assert run.final["visits_at"].shape == (2, 2, len(run.final["snapshot_trials"]), 15)
    assert run.final["model"]["count"].shape[:2] == (2, 1)
    assert run.config["learner"] == "dqn" and run.summary["complete"]
    assert (run.trials["imaginary_steps"] > 0).any()
    assert np.isfinite(run.trials["gain"]).all()


def test_the_same_seed_gives_the_same_trials(tiny_map, tmp_path):
    cfg = dqn_config(
        map=tiny_map, agents="0,0:4,0", runs=1, trials=3, step_cap=20, p=0.5, hidden=(8,)
    )
    a = load_run(train_dqn(cfg, tmp_path / "a")).trials
    b = load_run(train_dqn(cfg, tmp_path / "b")).trials
    assert a.equals(b)


def test_kshare_run_case_6_with_the_dqn_learner_writes_a_folder_load_run_reads(tmp_path):
    out = tmp_path / "c6"
    main(
        [
            "run",
            "--case",
            "6",
            "--learner",
            "dqn",
            "--runs",
            "2",
            "--trials",
            "2",
            *MAZE,
            "--step-cap",
            "60",
            "--dqn.train-every",
            "2",
            "--out",
            str(out),
        ]
    )
    run = load_run(out)
    assert run.shape == (2, 3, 2)
    assert run.final["q"].shape == (2, 3, 81, 4) and run.final["q"].dtype == torch.float32
    assert torch.isfinite(run.final["q"]).all()
    assert run.final["weights"]["w0"].shape == (6, 81, 8)
    assert run.final["model"]["count"].shape[:2] == (2, 1)  # case 6: one group per run
    assert int(run.final["visits"].sum()) == int(run.trials.steps.sum())
    cfg = run.config
    assert (cfg["learner"], cfg["case"], cfg["groups"]) == ("dqn", 6, [0, 0, 0])
    assert cfg["dqn"]["train_every"] == 2 and cfg["dqn"]["hidden"] == [8]
    # One gradient step every 2 ticks while any agent acts (the run ends at a sync point).
    assert (
        run.summary["complete"] and 0 < run.summary["gradient_steps"] <= run.summary["ticks"] // 2
    )
    assert (run.trials["imaginary_steps"] > 0).any()
    assert not (out / "checkpoint-0.pt").exists()
    # The optimality check reads the folder as it reads a tabular one.
    from kshare_torch.analysis.optimality import optimality_table

    table = optimality_table({"case6": run}, episodes=3)
    assert len(table) == 2 * 3 and table["v_star"].notna().all()


def test_case_1_with_the_dqn_learner_is_neural_q_learning_without_a_model(tmp_path):
    out = tmp_path / "c1"
    main(
        [
            "dqn",
            "--case",
            "1",
            "--runs",
            "1",
            "--trials",
            "2",
            *MAZE,
            "--step-cap",
            "60",
            "--out",
            str(out),
        ]
    )
    run = load_run(out)
    assert run.config["learner"] == "dqn" and run.config["p"] == 1.0
    assert run.final["model"] == {}
    assert (run.trials["imaginary_steps"] == 0).all() and (run.trials["coverage"] == 0).all()


def test_case_2_with_the_dqn_learner_is_refused_with_the_fix(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(
            [
                "run",
                "--case",
                "2",
                "--learner",
                "dqn",
                "--out",
                str(tmp_path / "o"),
                "--no-progress",
            ]
        )
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "Traceback" not in err
    assert "--case 2 --learner dqn" in err and "--case 1" in err
    assert not (tmp_path / "o").exists()
