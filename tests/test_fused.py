"""The fused engine equals the torch engine bit for bit: streams, every case, both modes,
checkpoints taken by either engine and resumed by the other."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from kshare_torch.rng import Streams
from trainers.cli import main
from trainers.config import ConfigError, TrainConfig, dqn_config
from trainers.engine import Batch
from trainers.fused import FusedEngine, uniforms_block
from trainers.run import train_many

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from tick_bench import MAZE_AGENTS, outputs  # noqa: E402

SMALL = dict(runs=2, trials=3, step_cap=100, seed=1)
MAZE = dict(map="maze9", agents=MAZE_AGENTS, runs=2, trials=3, step_cap=300, seed=4)
FEW_TICKS = dict(p=0.2)
"""Five ticks per real step in step mode, not eleven: the same real steps in half the ticks
(the torch engine pays per tick), and agents still finish at different syncs, so the torch
engine compacts its rows mid-run. Trial mode keeps the default p."""
MAZE_FEW_TICKS = dict(p=0.5)
"""On maze9, two ticks per real step (and a real trial every other trial in trial mode), a
quarter of the ticks: at the step cap of 300 some trials reach their goal, so agents still
finish at different syncs."""


def test_the_fused_streams_equal_kshare_torch_rng():
    gen = torch.Generator().manual_seed(0)
    run = torch.randint(0, 10**6, (37,), generator=gen)
    agent = torch.randint(0, 50, (37,), generator=gen)
    streams = Streams(12345, run, agent, n_purposes=17)
    for tick in (0, 1, 63, 10**6 + 3, 3 * 10**8):
        expected = streams.uniforms_block(tick, 5).numpy()
        got = uniforms_block(streams.key.numpy(), streams.purpose_key.numpy(), tick, 5)
        np.testing.assert_array_equal(got, expected)


def _configs() -> dict[str, TrainConfig]:
    step = dict(SMALL, **FEW_TICKS)
    cfgs = {
        f"case{c}_{mode}": TrainConfig(case=c, mode=mode, **(step if mode == "step" else SMALL))
        for c in range(1, 10)
        for mode in ("step", "trial")
    }
    cfgs["case6_dense"] = TrainConfig(
        case=6, model="dense", runs=1, trials=2, step_cap=100, seed=2, **FEW_TICKS
    )
    maze = dict(MAZE, **MAZE_FEW_TICKS)
    cfgs["maze_all"] = TrainConfig(learner="kshare", groups="all", **maze)
    cfgs["maze_pairs_trial"] = TrainConfig(learner="kshare", groups="1,3;2,4", mode="trial", **maze)
    cfgs["maze_dyna"] = TrainConfig(learner="dyna", **MAZE)
    # Claim 5's readings: the expected backup, the visits step size, Q snapshots.
    cfgs["case6_expected"] = TrainConfig(case=6, backup="expected", **step)
    cfgs["case3_expected_trial"] = TrainConfig(case=3, backup="expected", mode="trial", **SMALL)
    cfgs["case1_visits_q_at"] = TrainConfig(
        case=1, alpha_schedule="visits", q_snapshot_trials=(1, 3), **SMALL
    )
    cfgs["case6_visits_q_at"] = TrainConfig(
        case=6, alpha_schedule="visits", alpha_power=0.7, q_snapshot_trials=(2,), **step
    )
    cfgs["case3_q_at_trial"] = TrainConfig(
        case=3, mode="trial", q_snapshot_trials=(1, 2, 3), **SMALL
    )
    cfgs["maze_expected_visits"] = TrainConfig(
        learner="kshare", groups="all", backup="expected", alpha_schedule="visits",
        q_snapshot_trials=(1, 2), **maze,
    )  # fmt: skip
    cfgs["maze_dyna_q_at"] = TrainConfig(learner="dyna", q_snapshot_trials=(2, 3), **MAZE)
    # Sharing every K ticks: views of pending rows, exchanges, groups that finish in the
    # middle of a period (case 5: two groups per run end at different ticks).
    cfgs["case6_every7"] = TrainConfig(case=6, share_every=7, **step)
    cfgs["case5_every10_trial"] = TrainConfig(case=5, share_every=10, mode="trial", **SMALL)
    cfgs["case4_every300"] = TrainConfig(
        case=4, share_every=300, runs=1, trials=2, step_cap=100, seed=3, **FEW_TICKS
    )
    return cfgs


def _same_files_on_both_engines(tmp_path, resolve, names) -> None:
    """Train resolve(engine) (the configs of `names`) on each engine; the files must agree.

    The fused engine spreads its runs over two threads; the torch engine trains in this
    process (lanes in worker processes cost an import each; tests/test_cli.py trains those)."""
    for engine in ("torch", "fused"):
        train_many(resolve(engine), [tmp_path / engine / n for n in names], progress=False,
                   workers=2 if engine == "fused" else 1)  # fmt: skip
    for name in names:
        torch_run, fused_run = tmp_path / "torch" / name, tmp_path / "fused" / name
        for file in ("trials.csv", "final.pt"):
            assert (torch_run / file).read_bytes() == (fused_run / file).read_bytes(), (
                f"{name}/{file}"
            )
        assert '"engine": "fused"' in (fused_run / "config.json").read_text()


def test_every_case_in_both_modes_writes_byte_identical_files(tmp_path):
    cfgs = _configs()

    def resolve(engine):
        return [dataclasses.replace(c, engine=engine).resolved() for c in cfgs.values()]

    _same_files_on_both_engines(tmp_path, resolve, list(cfgs))


def _state(batch: Batch) -> dict:
    return {**outputs(batch), "tick": torch.tensor(batch.tick)}


def _run(batch: Batch, engine: str, ticks: int | None = None) -> None:
    """Run `batch` on `engine` to the end, or for `ticks` ticks."""
    if engine == "fused":
        fused = FusedEngine(batch)
        fused.run() if ticks is None else fused.ticks(ticks)
    elif ticks is None:
        batch.run()
    else:
        for _ in range(ticks):
            batch.step()


def _resumed(cfgs, first: str, then: str, ticks: int, check=None) -> tuple[Batch, Batch]:
    """(the uninterrupted run, the run checkpointed after `ticks` ticks of `first` and
    finished by `then`); check(state_dict) looks at the checkpoint.

    The uninterrupted run is the fused engine's (the engines agree bit for bit; the files
    test above): either order still compares a torch segment with the fused engine."""
    whole = Batch(cfgs)
    _run(whole, "fused")
    part = Batch(cfgs)
    _run(part, first, ticks)
    state = part.state_dict()
    if check is not None:
        check(part, state)
    resumed = Batch(cfgs)
    resumed.load_state_dict(state)
    _run(resumed, then)
    return whole, resumed


@pytest.mark.parametrize("first,then", [("torch", "fused"), ("fused", "torch")])
def test_a_checkpoint_of_either_engine_resumes_in_the_other(first, then):
    cfgs = [
        TrainConfig(case=6, mode="trial", runs=1, trials=4, step_cap=100, seed=1).resolved(),
        TrainConfig(case=4, **SMALL, **FEW_TICKS).resolved(),
        TrainConfig(case=1, **SMALL).resolved(),
    ]
    whole, resumed = _resumed(cfgs, first, then, 3 * 256)
    expected, got = _state(whole), _state(resumed)
    for key, value in expected.items():
        assert torch.equal(got[key], value), key


@pytest.mark.parametrize("first,then", [("torch", "fused"), ("fused", "torch")])
def test_a_checkpoint_in_the_middle_of_a_sharing_period_resumes_in_the_other_engine(first, then):
    """Sharing every K = 10 ticks: 768 ticks leave 8 entries pending per agent; a group of
    case 5 ends before the other (tick 1536 against 1552), so the exchange of its last rows is
    made up."""
    sharing = dict(case=5, share_every=10, runs=1, trials=3, step_cap=100, seed=5)
    cfgs = [TrainConfig(**sharing, **FEW_TICKS).resolved()]

    def mid_period(part, state):
        assert part.learner.cur == 3 * 256 % 10 and bool(part.learner.pending.n_entries.any())

    whole, resumed = _resumed(cfgs, first, then, 3 * 256, mid_period)
    expected, got = _state(whole), _state(resumed)
    for key, value in expected.items():
        assert torch.equal(got[key], value), key
    assert resumed.learner.cur == whole.learner.cur


@pytest.mark.parametrize("first,then", [("torch", "fused"), ("fused", "torch")])
def test_a_checkpoint_with_the_readings_resumes_in_the_other_engine(first, then):
    """Q snapshots, the step-size counts and the expected backup survive a checkpoint."""
    readings = dict(backup="expected", alpha_schedule="visits", q_snapshot_trials=(1, 3, 4))
    cfgs = [
        TrainConfig(case=6, mode="trial", runs=1, trials=4, step_cap=100, seed=1, **readings),
        TrainConfig(case=3, runs=1, trials=4, step_cap=100, seed=1, **readings, **FEW_TICKS),
    ]
    cfgs = [c.resolved() for c in cfgs]

    def has_readings(part, state):
        assert {"q_at", "alpha_count"} <= set(state["learner_state"])

    whole, resumed = _resumed(cfgs, first, then, 2 * 256, has_readings)
    for m_whole, m_resumed in zip(whole.members, resumed.members, strict=True):
        a, b = whole.member_results(m_whole)[1], resumed.member_results(m_resumed)[1]
        for key in ("q", "q_at", "visits"):
            assert torch.equal(a[key], b[key]), key


def test_auto_runs_the_expected_backup_fused_with_the_slot_model_and_torch_with_dense():
    assert TrainConfig(case=6, backup="expected").resolved().engine == "fused"
    assert TrainConfig(case=6, backup="expected", model="dense").resolved().engine == "torch"
    with pytest.raises(ConfigError, match="--backup expected --model dense"):
        TrainConfig(case=6, backup="expected", model="dense", engine="fused").resolved()


def test_progress_is_called_between_chunks_and_ends_with_every_trial():
    cfg = TrainConfig(case=3, runs=2, trials=6, step_cap=400, seed=0).resolved()
    batch = Batch([cfg])
    calls = []
    FusedEngine(batch).run(lambda done, real, imag: calls.append((done, real, imag)))
    assert len(calls) >= 2
    assert [c[0] for c in calls] == sorted(c[0] for c in calls)
    assert calls[-1][0] == 2 * 8 * 6
    assert calls[-1][1] == int(batch.state["real_steps"].sum()) and calls[-1][2] > 0


def test_a_model_overflow_is_an_error_in_both_engines():
    cfg = TrainConfig(case=6, runs=1, trials=2, step_cap=100, model_slots=1).resolved()
    torch_batch, fused_batch = Batch([cfg]), Batch([cfg])
    with pytest.raises(RuntimeError, match="model overflow"):
        torch_batch.run()
    with pytest.raises(RuntimeError, match="model overflow"):
        FusedEngine(fused_batch).run()


def test_auto_picks_fused_on_the_cpu_for_dqn_networks_the_kernel_runs():
    assert TrainConfig(case=3).resolved().engine == "fused"
    assert TrainConfig(case=3, engine="torch").resolved().engine == "torch"
    assert TrainConfig(case=6, learner="dqn").resolved().engine == "fused"
    assert dqn_config(case=6, encoding="xy").engine == "torch"
    assert dqn_config(case=6, hidden=(8, 8)).engine == "torch"
    assert dqn_config(case=6, hidden=()).engine == "fused"
    with pytest.raises(ConfigError, match="--engine fused --learner dqn"):
        dqn_config(case=6, hidden=(8, 8), engine="fused")


def test_the_cli_refuses_the_fused_engine_for_a_dqn_it_cannot_run_with_exit_2(tmp_path, capsys):
    args = ["run", "--case", "6", "--learner", "dqn", "--dqn.encoding", "xy", "--engine", "fused"]
    with pytest.raises(SystemExit) as exit_info:
        main([*args, "--out", str(tmp_path / "r"), "--no-progress"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "one-hot DQN networks" in err and "Traceback" not in err
    assert not (tmp_path / "r").exists()


DQN_MAZE = dict(MAZE, trials=4, step_cap=120, hidden=(16,))


def _dqn_configs() -> dict:
    """The DQN learner's paths through the kernel: the shared model, no model (p = 1), the
    network as a table (hidden (), no bias), Double DQN with several gradient steps every 3
    ticks, 3-step targets and a hard target, the exploration schedule off; agents finish
    at different ticks, so networks leave the stack (and the torch engine compacts its rows
    at tick 1536 of 1792: p = 1/3 gives those in a third of the default p's ticks)."""
    few = dict(DQN_MAZE, p=1 / 3)
    return {
        "dqn_shared": dict(few, groups="all", explore_trials=2),
        "dqn_q": dict(DQN_MAZE, p=1.0),
        "dqn_table": dict(few, groups="all", hidden=(), bias=False, lr=0.05),
        "dqn_double": dict(
            few, groups="1,2;3,4", double=True, updates=2, train_every=3, target="hard",
            target_interval=5, explore_trials=0, n_step=3,
        ),
    }  # fmt: skip


def test_the_dqn_learner_writes_byte_identical_files_on_both_engines(tmp_path):
    cfgs = _dqn_configs()

    def resolve(engine):
        return [dqn_config(engine=engine, **c) for c in cfgs.values()]

    _same_files_on_both_engines(tmp_path, resolve, list(cfgs))


@pytest.mark.parametrize("first,then", [("torch", "fused"), ("fused", "torch")])
def test_a_dqn_checkpoint_after_networks_left_the_stack_resumes_in_the_other_engine(first, then):
    # One agent of four finishes at tick 767, the last at 1040.
    cfg = dict(DQN_MAZE, runs=1, trials=2, step_cap=40, seed=0, groups="all", explore_trials=1)
    cfgs = [dqn_config(**cfg)]

    def after_a_drop(part, state):
        assert bool(part.learner.done.any()) and bool(part.state["active"].any())

    whole, resumed = _resumed(cfgs, first, then, 3 * 256, after_a_drop)
    assert whole.tick == resumed.tick
    assert torch.equal(whole.metrics[:, :-1], resumed.metrics[:, :-1])  # not the dummy column
    a, b = whole.member_results(whole.members[0]), resumed.member_results(resumed.members[0])
    for key, value in a[0].items():
        assert torch.equal(b[0][key], value), key
    for key in ("q", "visits"):
        assert torch.equal(a[1][key], b[1][key]), key
    for key, value in a[1]["weights"].items():
        assert torch.equal(b[1]["weights"][key], value), key


@pytest.mark.parametrize("n_step", [1, 3])
def test_the_kernels_minibatches_equal_the_torch_engines(n_step):
    rings = dict(buffer_size=30, imag_buffer_size=200)
    cfg = dqn_config(**dict(DQN_MAZE, runs=1, groups="all", n_step=n_step, **rings))
    batch = Batch([cfg])
    engine = FusedEngine(batch)
    learner = batch.learner
    for ticks in (1, 40, 600):  # empty rings (warm-up), then filling, then wrapped around
        engine.ticks(ticks)
        got = learner.sample_batch()
        learner.sampler = None
        expected = learner.sample_batch()
        learner.sampler = learner.sample_in_kernel
        for name, a, b in zip("s a r s_next stop weight imaginary discount".split(), got,
                              expected, strict=True):  # fmt: skip
            assert torch.equal(a, b.expand_as(a)), (ticks, name)
    assert int(learner.real_ring.count.min()) > 30 and int(learner.imag_ring.count.min()) > 200
