"""Long runs never lose work: checkpoints, SIGKILL, resume, byte-identical results."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time

import pytest
import torch

from trainers.cli import main

ARGS = [
    "--map",
    "maze9",
    "--agents",
    "0,0:8,8;8,8:0,0;0,8:8,0",
    "--groups",
    "all",
    "--runs",
    "2",
    "--trials",
    "8",
    "--step-cap",
    "300",
    "--seed",
    "5",
    "--no-progress",
]
# p = 0.5 (two ticks per real step, not eleven) and 8 trials: 4864 ticks, not 38912 (12
# trials at the default p); the first checkpoint comes at tick 768, and ~4100 ticks (~5 s
# here) are left to kill the run in.
TORCH_ARGS = [*ARGS, "--engine", "torch", "--p", "0.5"]
# The fused engine makes this run in a fraction of a second: a bigger one (~3 s here) leaves
# time to kill it between its checkpoints (one after each chunk of ticks).
FUSED_ARGS = [
    "--case",
    "3",
    "--runs",
    "12",
    "--trials",
    "300",
    "--seed",
    "5",
    "--no-progress",
    "--engine",
    "fused",
]
# The DQN learner's ticks cost several times the tabular one's: fewer trials keep the test
# short (two runs of a few seconds here) while its checkpoints still come before the end.
DQN_ARGS = [
    *ARGS[: ARGS.index("--trials")],
    "--trials",
    "10",
    "--step-cap",
    "200",
    "--seed",
    "5",
    "--no-progress",
    "--learner",
    "dqn",
]


def same_final(a, b) -> bool:
    fa, fb = torch.load(a, weights_only=True), torch.load(b, weights_only=True)

    def flat(d: dict, prefix: str = "") -> dict:  # nested dicts: model, DQN weights
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
        return out

    fa, fb = flat(fa), flat(fb)
    return fa.keys() == fb.keys() and all(
        torch.equal(fa[k], fb[k]) if isinstance(fa[k], torch.Tensor) else fa[k] == fb[k] for k in fa
    )


@pytest.mark.parametrize(
    "args", [TORCH_ARGS, FUSED_ARGS, DQN_ARGS], ids=["tabular-torch", "tabular-fused", "dqn"]
)
def test_a_run_killed_after_a_checkpoint_resumes_to_byte_identical_results(tmp_path, args):
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    main(["run", *args, "--out", str(whole)])
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "trainers.cli",
            "run",
            *args,
            "--out",
            str(cut),
            "--checkpoint-trials",
            "1",
            "--checkpoint-minutes",
            "0",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    deadline = time.monotonic() + 240
    while not (cut / "checkpoint-0.pt").is_file():
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() < deadline
        time.sleep(0.05)
    time.sleep(random.Random(0).uniform(0.0, 1.0))
    if proc.poll() is not None:
        pytest.fail("the run finished before it could be killed; give it more trials")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (cut / "summary.json").exists()
    main(["run", "--resume", str(cut), "--no-progress"])
    assert (cut / "trials.csv").read_bytes() == (whole / "trials.csv").read_bytes()
    assert (cut / "config.json").read_bytes() == (whole / "config.json").read_bytes()
    assert same_final(cut / "final.pt", whole / "final.pt")
    assert not (cut / "checkpoint-0.pt").exists()


def test_resume_of_a_complete_run_is_refused_with_a_message(tmp_path, capsys):
    main(
        [
            "run",
            "--map",
            "maze9",
            "--agents",
            "0,0:8,8",
            "--trials",
            "1",
            "--runs",
            "1",
            "--step-cap",
            "50",
            "--out",
            str(tmp_path / "r"),
            "--no-progress",
        ]
    )
    with pytest.raises(SystemExit) as exit_info:
        main(["run", "--resume", str(tmp_path / "r")])
    assert exit_info.value.code == 2
    assert "already complete" in capsys.readouterr().err


def _interrupted_run(tmp_path):
    """A run folder as `kshare run` leaves it when killed early: config.json only."""
    import json

    from trainers.config import TrainConfig, config_dict

    folder = tmp_path / "r"
    folder.mkdir()
    cfg = TrainConfig(map="maze9", agents="0,0:8,8;8,8:0,0", runs=2, trials=3).resolved()
    (folder / "config.json").write_text(json.dumps(config_dict(cfg)))
    return folder


def test_resume_with_a_checkpoint_of_another_config_exits_2_with_the_fix(tmp_path, capsys):
    from trainers import checkpoint
    from trainers.config import TrainConfig
    from trainers.engine import Batch

    folder = _interrupted_run(tmp_path)
    other = Batch([TrainConfig(case=3, runs=1, trials=2).resolved()])
    checkpoint.save(other, folder / "checkpoint-0.pt", {"outs": [str(folder)]})
    with pytest.raises(SystemExit) as exit_info:
        main(["run", "--resume", str(folder), "--no-progress"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "checkpoint-0.pt: the checkpoint does not fit this config" in err
    assert "delete it to start the run again" in err and "Traceback" not in err


def test_resume_with_a_torn_checkpoint_exits_2_with_the_fix(tmp_path, capsys):
    folder = _interrupted_run(tmp_path)
    (folder / "checkpoint-0.pt").write_bytes(b"PK\x03\x04 torn")
    with pytest.raises(SystemExit) as exit_info:
        main(["run", "--resume", str(folder), "--no-progress"])
    assert exit_info.value.code == 2
    assert "unreadable checkpoint" in capsys.readouterr().err
