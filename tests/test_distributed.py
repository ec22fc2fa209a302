"""Agents in separate processes: N local gloo ranks write the one-process run folder byte
for byte, a dead rank is named, and the run resumes to the same files."""

import io
import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from kshare_torch.model.exchange import Loopback
from trainers.cli import main
from trainers.config import TrainConfig
from trainers.distributed import INFO, backend, checkpoint_path, rank_config, shard_rows
from trainers.engine import Batch
from trainers.fused import FusedEngine

MAZE = ["--map", "maze9", "--agents", "0,0:8,8;8,8:0,0;0,8:8,0;8,0:0,8", "--no-progress"]


def _run(out, *args):
    main(["run", *MAZE, *args, "--out", str(out)])


def _same_folder(a, b) -> None:
    assert (a / "trials.csv").read_bytes() == (b / "trials.csv").read_bytes()
    assert (a / "final.pt").read_bytes() == (b / "final.pt").read_bytes()


def test_the_shards_are_round_robin_so_a_groups_agents_sit_on_different_ranks():
    assert shard_rows(8, 2, 0).tolist() == [0, 2, 4, 6]
    assert shard_rows(8, 4, 3).tolist() == [3, 7]
    every = torch.cat([shard_rows(10, 4, r) for r in range(4)]).sort().values
    assert every.tolist() == list(range(10))


# Few ticks, agents that still finish at different syncs (each rank compacts its own rows
# before the end): p = 0.5 (two ticks per real step, not eleven) with a step cap of 300, at
# which some trials reach their goal; trial mode with a step cap of 60 (768 ticks, not 1024),
# on 3 ranks, so that the 4 agents' shards are uneven (2, 1 and 1 rows).
@pytest.mark.parametrize(
    "nprocs, args",
    [
        (2, ["--groups", "all", "--runs", "2", "--trials", "3", "--step-cap", "300",
             "--p", "0.5"]),
        (3, ["--groups", "1,2;3,4", "--mode", "trial", "--runs", "1", "--trials", "3",
             "--step-cap", "60"]),
        (2, ["--groups", "all", "--runs", "1", "--trials", "3", "--step-cap", "300",
             "--p", "0.5", "--share-every", "10"]),
        # The fourth agent is alone in its group: its model is written on its own rank only.
        (3, ["--groups", "1,2,3;4", "--runs", "1", "--trials", "3", "--step-cap", "300",
             "--p", "0.5", "--share-every", "7"]),
        (2, ["--groups", "all", "--runs", "1", "--trials", "2", "--step-cap", "200",
             "--p", "0.5", "--engine", "torch"]),
    ],
    ids=["2-ranks-groups-all", "3-ranks-uneven-shards-trial-mode", "2-ranks-sharing-every-10",
         "3-ranks-sharing-every-7-an-agent-alone", "2-torch-ranks"],
)  # fmt: skip
def test_n_processes_write_the_one_process_run_folder_byte_for_byte(tmp_path, nprocs, args):
    one, many = tmp_path / "one", tmp_path / "many"
    _run(one, *args)
    _run(many, *args, "--nprocs", str(nprocs))
    _same_folder(one, many)
    summary = json.loads((many / "summary.json").read_text())
    assert summary["processes"] == nprocs and summary["complete"]
    assert not list(many.glob("checkpoint-*")) and not (many / INFO).exists()


def test_ranks_write_the_one_process_folder_when_the_world_changes_and_steps_are_budgeted(
    tmp_path,
):
    # Every agent's own number of trials (a real-step budget) and where each stood when the
    # wall moved come from the rows of other ranks too.
    args = ["--map", "blocking_before", "--agents", "3,0:8,5;3,0:8,5;0,5:8,0", "--groups",
            "all", "--slip", "0.1", "--runs", "2", "--real-steps", "300", "--world-change",
            "150:blocking_after"]  # fmt: skip
    one, many = tmp_path / "one", tmp_path / "many"
    _run(one, *args)
    _run(many, *args, "--nprocs", "2")
    _same_folder(one, many)


@pytest.mark.parametrize(
    "args",
    [
        ["--learner", "q", "--share", "experience"],
        # The third agent's goal is nearest: it finishes first, and its rank drops it from
        # the tick while it still takes part in the averages.
        ["--agents", "0,0:8,8;0,0:8,8;8,6:8,8", "--share", "q", "--share-every", "3",
         "--trials", "3"],
    ],
    ids=["q-experience", "kshare-q"],
)  # fmt: skip
def test_ranks_carry_the_transitions_or_the_tables_that_a_sharing_mode_needs(tmp_path, args):
    # On torch ranks (the fused ranks exchange the group model only): 2 ranks, so a group's
    # members sit on both. (The learners share Teams' code: one of each mode.)
    base = ["run", "--map", "maze9", "--agents", "0,0:8,8;8,8:0,0;0,8:8,0;8,0:0,8",
            "--groups", "all", "--runs", "1", "--trials", "2", "--step-cap", "150", "--p",
            "0.5", "--no-progress", *args]  # fmt: skip
    one, many = tmp_path / "one", tmp_path / "many"
    main([*base, "--out", str(one)])
    main([*base, "--nprocs", "2", "--out", str(many)])
    _same_folder(one, many)
    summaries = [json.loads((f / "summary.json").read_text()) for f in (one, many)]
    assert summaries[0]["communication"] == summaries[1]["communication"]


@pytest.mark.parametrize(
    "args, words",
    [
        (["--learner", "dyna", "--nprocs", "2"], "--learner dyna"),
        (["--runs", "1", "--nprocs", "5"], "more processes than agent rows"),
        (["--nprocs", "0"], "must be at least 1"),
    ],
)
def test_runs_that_cannot_be_distributed_are_refused_with_exit_2(tmp_path, capsys, args, words):
    with pytest.raises(SystemExit) as exit_info:
        _run(tmp_path / "r", *args)
    assert exit_info.value.code == 2 and words in capsys.readouterr().err


def _kill_after_the_first_checkpoint(cut, args, every_trials, victim):
    """Start `--nprocs 2`, wait until both ranks hold the checkpoint of the same sync, then
    kill rank `victim` (the run is still going: checkpoints come by trials, at the syncs where
    they are due on every rank whatever the clocks, and the first is a third of the way);
    returns the checkpoints' tick and the launcher's stderr."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "trainers.cli", "run", *MAZE, *args, "--nprocs", "2",
         "--checkpoint-trials", str(every_trials), "--checkpoint-minutes", "0",
         "--out", str(cut)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )  # fmt: skip
    files = [checkpoint_path(cut, r, 2) for r in range(2)]
    deadline = time.monotonic() + 240
    while True:  # both ranks have checkpointed the same sync
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.monotonic() < deadline
        if all(f.is_file() for f in files):
            ticks = {torch.load(f, weights_only=True)["tick"] for f in files}
            if len(ticks) == 1:
                break
        time.sleep(0.02)
    os.kill(json.loads((cut / INFO).read_text())["pids"][victim], signal.SIGKILL)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 3, err.decode()
    assert f"rank {victim} of 2 died (killed by signal 9)" in err.decode()
    assert not (cut / "summary.json").exists()
    return ticks.pop(), err.decode()


def test_a_killed_rank_is_named_and_the_run_resumes_byte_for_byte(tmp_path):
    # p = 0.5 and 12 trials: agents finish at different syncs, so the resumed ranks still
    # drop finished rows. A checkpoint every 4 trials per agent: the first at a third of the
    # run, the next seconds of ticks later (never at the kill).
    args = ["--groups", "all", "--runs", "2", "--trials", "12", "--step-cap", "300",
            "--p", "0.5"]  # fmt: skip
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    _run(whole, *args)
    _kill_after_the_first_checkpoint(cut, args, 4, victim=1)
    main(["run", "--resume", str(cut), "--no-progress"])
    _same_folder(whole, cut)
    assert not list(cut.glob("checkpoint-*"))


def test_fused_ranks_killed_inside_a_sharing_period_resume_byte_for_byte(tmp_path):
    # K = 10: the first checkpoint (by trials: the same sync in every run) falls inside a
    # period, with every rank's pending rows of its own, whose views the resume rebuilds.
    args = ["--groups", "all", "--runs", "2", "--trials", "48", "--step-cap", "300", "--p",
            "0.5", "--share-every", "10"]  # fmt: skip
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    _run(whole, *args)
    tick, _ = _kill_after_the_first_checkpoint(cut, args, 16, victim=0)
    assert tick % 10
    main(["run", "--resume", str(cut), "--no-progress"])
    _same_folder(whole, cut)
    assert not list(cut.glob("checkpoint-*"))


def test_the_ranks_run_the_fused_engine_where_one_process_would_and_torch_on_request():
    maze = dict(map="maze9", agents=MAZE[3], runs=1, trials=1)
    assert rank_config(TrainConfig(**maze).resolved()).engine == "fused"
    assert rank_config(TrainConfig(engine="torch", **maze).resolved()).engine == "torch"
    # The delayed tables that hold a rank's rows back are the slot model's.
    assert rank_config(TrainConfig(model="dense", **maze).resolved()).engine == "torch"


def _results(batch):
    """The trial columns and final.pt's bytes."""
    cols, final = batch.member_results(batch.members[0])
    buf = io.BytesIO()
    torch.save(final, buf)
    return cols, buf.getvalue()


@pytest.mark.parametrize("share_every", [1, 10])
def test_a_fused_rank_alone_in_its_world_computes_the_one_process_run(share_every):
    # One rank holding every row (Loopback: the collectives are copies) runs the ranks' code
    # path: the kernel with the delayed tables, one call per period, the exchange at its end.
    # K = 1 with groups all is the check that the delayed view with K = 1 is the K = 1 tick.
    cfg = TrainConfig(map="maze9", agents=MAZE[3], groups="1,2,3;4", runs=2, trials=2,
                      step_cap=200, p=0.5, share_every=share_every).resolved()  # fmt: skip
    one, rank = Batch([cfg]), Batch([cfg])
    rank.exchange = rank.learner.exchange = Loopback(rank.n_rows)
    FusedEngine(one, threads=1).run()
    FusedEngine(rank, threads=1).run()
    assert one.tick == rank.tick
    (cols_a, final_a), (cols_b, final_b) = _results(one), _results(rank)
    assert all(torch.equal(cols_a[k], cols_b[k]) for k in cols_a) and final_a == final_b


def test_cpu_ranks_use_gloo():
    cfg = TrainConfig(map="maze9", agents=MAZE[3], runs=1, trials=1).resolved()
    assert backend(cfg) == "gloo"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no GPU here")
def test_cuda_ranks_use_nccl_and_the_torch_engine():
    cfg = TrainConfig(map="maze9", agents=MAZE[3], runs=1, trials=1, device="cuda").resolved()
    assert backend(cfg) == "nccl" and rank_config(cfg).engine == "torch"
