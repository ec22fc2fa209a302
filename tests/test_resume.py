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


def same_final(a, b) -> bool:
    fa, fb = torch.load(a, weights_only=True), torch.load(b, weights_only=True)
    flat = lambda d: {k: v for k, v in d.items() if k != "model"} | {  # noqa: E731
        f"model.{k}": v for k, v in d["model"].items()}
    fa, fb = flat(fa), flat(fb)
    return fa.keys() == fb.keys() and all(
        torch.equal(fa[k], fb[k]) if isinstance(fa[k], torch.Tensor) else fa[k] == fb[k]
        for k in fa)


def test_a_run_killed_after_a_checkpoint_resumes_to_byte_identical_results(tmp_path):
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    main(["run", *ARGS, "--out", str(whole)])
    proc = subprocess.Popen([sys.executable, "-m", "trainers.cli", "run", *ARGS, "--out",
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
