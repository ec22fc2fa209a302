"""The kshare command end to end, with tiny budgets, and its answers to bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from kshare_torch import RunFolderError, load_run
from trainers.cli import main

MAZE = ["--map", "maze9", "--agents", "0,0:8,8;8,8:0,0;0,8:8,0", "--step-cap", "300"]


def kshare(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "trainers.cli", *args], capture_output=True, text=True, timeout=300
    )


def test_run_writes_a_folder_that_load_run_reads(tmp_path):
    out = tmp_path / "run"
    main(
        [
            "run",
            "--runs",
            "2",
            "--trials",
            "3",
            "--groups",
            "1,2;3",
            *MAZE,
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    run = load_run(out)
    assert run.shape == (2, 3, 3)
    assert list(run.trials.columns) == [
        "run",
        "agent",
        "trial",
        "steps",
        "return",
        "gain",
        "puddle_hits",
        "reached_goal",
        "imaginary_steps",
        "coverage",
    ]
    assert len(run.trials) == 2 * 3 * 3
    assert run.final["q"].shape == (2, 3, 81, 4)
    assert run.final["visits"].shape == (2, 3, 81)
    assert run.final["visits_at"].shape[:3] == (2, 3, len(run.final["snapshot_trials"]))
    # Every real step is counted once in the visits.
    assert int(run.final["visits"].sum()) == int(run.trials.steps.sum())
    assert run.config["groups"] == [0, 0, 1]
    assert run.config["versions"]["torch"] == torch.__version__
    assert run.summary["complete"] is True


def test_same_seed_gives_byte_identical_trials_csv(tmp_path):
    for name in ("a", "b"):
        main(
            [
                "run",
                "--case",
                "6",
                "--runs",
                "2",
                "--trials",
                "2",
                *MAZE,
                "--seed",
                "3",
                "--out",
                str(tmp_path / name),
                "--no-progress",
            ]
        )
    assert (tmp_path / "a" / "trials.csv").read_bytes() == (
        tmp_path / "b" / "trials.csv"
    ).read_bytes()


@pytest.mark.parametrize(
    "args, message",
    [
        (["--p", "0"], "--p 0"),
        (["--p", "1.5"], "must be in (0, 1]"),
        (["--alpha", "0"], "--alpha"),
        (["--gamma", "1"], "--gamma"),
        (["--eta", "1"], "--eta"),
        (["--epsilon", "-0.1"], "--epsilon"),
        (["--runs", "0"], "--runs"),
        (["--trials", "0"], "--trials"),
        (["--horizon", "0"], "--horizon"),
        (["--case", "12"], "unknown case"),
        (["--groups", "1,2;2,3"], "in two groups"),
        (["--groups", "1,2"], "in no group"),
        (["--groups", "1,9"], "agent 9 is unknown"),
        (["--map", "nosuchmap"], "nosuchmap"),
        (["--agents", "0,0:30,30"], "agent 1"),
        (["--device", "cuda:0"] if not torch.cuda.is_available() else ["--p", "-1"], "--"),
        (["--out", "/proc/kshare/run"], "cannot create"),
        (["--case", "2", "--learner", "dqn"], "--case 2 --learner dqn: Dyna-Q has no DQN variant"),
        (["--learner", "dqn", "--dqn.lr", "0"], "--dqn.lr 0.0: must be > 0"),
        (["--world-change", "blocking_after"], "write TICK:MAP"),
        (["--world-change", "0:puddle25"], "the tick must be at least 1"),
        (["--world-change", "9:puddle25", "--world-change", "5:puddle25"], "ticks must increase"),
        (["--world-change", "5:maze9"], "the maps of a run must be the same size"),
        (["--world-change", "5:nosuchmap"], "nosuchmap"),
        (
            [
                "--map",
                "blocking_after",
                "--agents",
                "0,2:8,5",
                "--world-change",
                "5:blocking_before",
            ],
            "start (0, 2) is not a free cell",
        ),  # fmt: skip
        (["--real-steps", "0"], "--real-steps 0: must be a whole number >= 1"),
        (["--case", "6", "--share", "q"], "have different goals"),
    ],
)
def test_bad_input_ends_with_a_message_and_exit_status_2(tmp_path, capsys, args, message):
    with pytest.raises(SystemExit) as exit_info:
        main(
            [
                "run",
                "--trials",
                "1",
                "--runs",
                "1",
                "--out",
                str(tmp_path / "o"),
                "--no-progress",
                *args,
            ]
        )
    err = capsys.readouterr().err
    assert exit_info.value.code == 2, err
    assert message in err
    assert "Traceback" not in err
    assert not (tmp_path / "o").exists()
    assert not Path("/proc/kshare").exists()


def test_bad_input_in_a_real_process_prints_no_traceback(tmp_path):
    result = kshare("run", "--groups", "1,2", "--out", str(tmp_path / "o"), "--no-progress")
    assert result.returncode == 2
    assert "in no group" in result.stderr and "Traceback" not in result.stderr


def test_a_non_empty_out_folder_is_refused_unless_forced(tmp_path, capsys):
    (tmp_path / "keep.txt").write_text("x")
    args = ["run", "--trials", "1", "--runs", "1", *MAZE, "--out", str(tmp_path), "--no-progress"]
    with pytest.raises(SystemExit) as exit_info:
        main(args)
    assert exit_info.value.code == 2 and "not empty" in capsys.readouterr().err
    main([*args, "--force"])
    assert load_run(tmp_path).shape == (1, 3, 1)


def test_load_run_names_the_problem_of_a_damaged_folder(tmp_path):
    out = tmp_path / "run"
    main(["run", "--runs", "1", "--trials", "2", *MAZE, "--out", str(out), "--no-progress"])
    lines = (out / "trials.csv").read_text().splitlines()
    (out / "trials.csv").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(RunFolderError, match="truncated"):
        load_run(out)
    (out / "final.pt").write_bytes(b"not a checkpoint")
    (out / "trials.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(RunFolderError, match="final.pt"):
        load_run(out)
    (out / "config.json").write_text(json.dumps({"hello": 1}))
    with pytest.raises(RunFolderError, match="not a kshare run folder"):
        load_run(out)
    with pytest.raises(RunFolderError, match="missing"):
        load_run(tmp_path)
    with pytest.raises(SystemExit):
        main(["report", str(tmp_path / "nothing")])
    (tmp_path / "foreign").mkdir()
    with pytest.raises(SystemExit):
        main(["report", str(tmp_path / "foreign")])


def test_map_command_prints_the_map_and_routes(tmp_path, capsys):
    main(["map", "--out", str(tmp_path / "map.png")])
    printed = capsys.readouterr().out
    assert printed.count("\n") >= 25 + 8
    assert (tmp_path / "map.png").stat().st_size > 10_000


def test_training_in_two_processes_gives_the_same_folders_as_one(tmp_path):
    from trainers.config import TrainConfig
    from trainers.run import split_lanes, train_many

    # The torch engine trains lanes in processes (the fused engine would use two threads);
    # p = 0.5 keeps its ticks few.
    base = dict(map="maze9", agents="0,0:8,8;8,8:0,0", runs=2, trials=2, step_cap=60,
                engine="torch", p=0.5)  # fmt: skip
    cfgs = [TrainConfig(learner=learner, **base).resolved() for learner in ("q", "kshare")]
    cfgs.append(TrainConfig(learner="kshare", groups="all", **base).resolved())
    assert sorted(i for lane in split_lanes(cfgs, 2) for i in lane) == [0, 1, 2]
    one = [tmp_path / "one" / str(i) for i in range(3)]
    two = [tmp_path / "two" / str(i) for i in range(3)]
    train_many(cfgs, one, progress=False)
    train_many(cfgs, two, progress=False, workers=2)
    for a, b in zip(one, two, strict=True):
        assert (a / "trials.csv").read_bytes() == (b / "trials.csv").read_bytes()
