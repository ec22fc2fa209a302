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

ARGS = ["--map", "maze9", "--agents", "0,0:8,8;8,8:0,0;0,8:8,0", "--groups", "all",
        "--runs", "2", "--trials", "12", "--step-cap", "300", "--seed", "5", "--no-progress"]
# The DQN learner's ticks cost ~10x the tabular one's: fewer trials keep the test short
# (two runs of ~10 s here) while its checkpoints still come before the end.
DQN_ARGS = [*ARGS[:ARGS.index("--trials")], "--trials", "4", "--step-cap", "200", "--seed", "5",
            "--no-progress", "--learner", "dqn"]


def same_final(a, b) -> bool:
    fa, fb = torch.load(a, weights_only=True), torch.load(b, weights_only=True)
    def flat(d: dict, prefix: str = "") -> dict:  # nested dicts: model, DQN weights
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v})
        return out

    fa, fb = flat(fa), flat(fb)
    return fa.keys() == fb.keys() and all(
        torch.equal(fa[k], fb[k]) if isinstance(fa[k], torch.Tensor) else fa[k] == fb[k]
        for k in fa)


@pytest.mark.parametrize("args", [ARGS, DQN_ARGS], ids=["tabular", "dqn"])
def test_a_run_killed_after_a_checkpoint_resumes_to_byte_identical_results(tmp_path, args):
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    main(["run", *args, "--out", str(whole)])
    proc = subprocess.Popen([sys.executable, "-m", "trainers.cli", "run", *args, "--out",
                             str(cut), "--checkpoint-trials", "1", "--checkpoint-minutes", "0"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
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
    main(["run", "--map", "maze9", "--agents", "0,0:8,8", "--trials", "1", "--runs", "1",
          "--step-cap", "50", "--out", str(tmp_path / "r"), "--no-progress"])
    with pytest.raises(SystemExit) as exit_info:
        main(["run", "--resume", str(tmp_path / "r")])
    assert exit_info.value.code == 2
    assert "already complete" in capsys.readouterr().err
