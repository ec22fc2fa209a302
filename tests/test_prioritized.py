"""Prioritized sweeping on the proposed method's model (kshare_torch/learners/prioritized.py):
its queue on both sides, what it learns, and both engines byte for byte."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from numba import njit

from envs.mdp import build_mdp, greedy_route, value_iteration
from envs.world import World
from kshare_torch.learners.prioritized import (
    PriorityQueue,
    queue_build,
    queue_offer,
    queue_pop,
)
from kshare_torch.learners.registry import name_of
from trainers.cli import main
from trainers.config import TrainConfig, config_dict
from trainers.engine import Batch
from trainers.fused import FusedEngine
from trainers.run import train_many

MAP = "......\n.~..#.\n..~...\n...~..\n.#..~.\n......\n"
"""6 x 6, puddles on a diagonal and two walls: its agents reach their goals and the puddles
within a few ticks, so priorities, ties and the reverse index all see work."""
SMALL = dict(agents="0,0:5,5;5,5:0,0;0,5:5,0;5,0:0,5", runs=2, trials=3, step_cap=60, seed=4,
             planning_steps=5)  # fmt: skip


@pytest.fixture
def small(tmp_path):
    path = tmp_path / "small.txt"
    path.write_text(MAP)
    return dict(map=str(path), **SMALL)


OFFERS = [(5, 2.0), (7, 3.0), (9, 2.0), (5, 1.0), (11, 2.0), (3, 1.0), (4, 1.0), (3, 1.0),
          (6, 0.5), (6, 1.0)]  # fmt: skip
"""(pair, priority) offers to one row: 5 keeps 2.0 (a smaller offer), 3 keeps its first stamp
(an equal one), 6 is raised to 1.0 (a new stamp, after 3's and 4's)."""
POP_ORDER = [7, 5, 9, 11, 3, 4, 6]


@njit(cache=True)
def _compiled_queue(Qu, n, offers, ops):
    """Offers (ops[i] = 1) and pops (0) of row n on the kernel's heap; the pops' pairs."""
    queue_build(Qu, n)
    out = np.full(ops.shape[0], -2, np.int64)
    k = 0
    for i in range(ops.shape[0]):
        if ops[i]:
            queue_offer(Qu, n, int(offers[k, 0]), np.float32(offers[k, 1]), True)
            k += 1
        else:
            out[i] = queue_pop(Qu, n)
    return out


def _torch_queue(queue, n, offers, ops):
    rows, yes = torch.tensor([n]), torch.tensor([[True]])
    out, k = [], 0
    for op in ops:
        if op:
            j, value = offers[k]
            queue.offer(rows, torch.tensor([[int(j)]]), torch.tensor([[np.float32(value)]]), yes)
            k += 1
            out.append(-2)
        else:
            j, ok = queue.pop(rows, yes[0])
            out.append(int(j[0]) if bool(ok[0]) else -1)
    return out


@pytest.mark.parametrize("side", ["torch", "compiled"])
def test_the_queue_keeps_the_larger_priority_and_pops_ties_in_the_order_they_were_set(side):
    offers = np.array(OFFERS, np.float64)
    ops = np.array([1] * len(OFFERS) + [0] * (len(POP_ORDER) + 1))
    queue = PriorityQueue(2, 16, "cpu")
    if side == "torch":
        got = _torch_queue(queue, 1, OFFERS, ops)
    else:
        got = _compiled_queue(queue.kernel_tables(), 1, offers, ops).tolist()
    assert got[len(OFFERS) :] == POP_ORDER + [-1]  # then empty
    assert queue.priority.abs().sum() == 0 and queue.clock.tolist() == [0, 8]


def test_the_heap_pops_what_the_argmax_pops_through_offers_and_pops_mixed():
    rng = np.random.default_rng(0)
    n_ops = 400
    ops = (rng.random(n_ops) < 0.6).astype(np.int64)
    offers = np.stack([rng.integers(0, 40, n_ops), rng.choice([0.5, 1.0, 1.5, 2.0], n_ops)], 1)
    torch_queue, kernel_queue = PriorityQueue(1, 40, "cpu"), PriorityQueue(1, 40, "cpu")
    expected = _torch_queue(torch_queue, 0, offers.tolist(), ops)
    got = _compiled_queue(kernel_queue.kernel_tables(), 0, offers, ops).tolist()
    assert got == expected and expected.count(-1) > 0  # it also ran empty
    for name, table in torch_queue.state_dict().items():
        assert torch.equal(table, kernel_queue.state_dict()[name]), name
    # A heap built from the tables (as a checkpoint's are) pops the same order.
    rebuilt = PriorityQueue(1, 40, "cpu")
    rebuilt.load_state_dict(torch_queue.state_dict())
    pops = np.zeros(41, np.int64)
    heap_pops = _compiled_queue(rebuilt.kernel_tables(), 0, offers, pops).tolist()
    assert heap_pops == _torch_queue(torch_queue, 0, [], pops)


def _reach(batch, world, start, goal, advance, ticks):
    """Each run's real steps until its greedy route first reaches the goal, the route
    lengths at the end, and the optimal length."""
    cfg = batch.cfg
    q = batch.learner.q.view(cfg.runs, world.n_states, 4)
    reached = [None] * cfg.runs
    for _ in range(ticks // 4):
        advance()
        for r in range(cfg.runs):
            if reached[r] is None and greedy_route(world, q[r].numpy(), start, goal)[-1] == goal:
                reached[r] = int(batch.state["real_steps"][r])
    return reached, [len(greedy_route(world, q[r].numpy(), start, goal)) for r in range(cfg.runs)]


def test_it_finds_the_optimal_route_with_fewer_real_steps_than_q_learning():
    world = World.from_cells(np.zeros((3, 8), dtype=np.int64), slip=0.0)
    start, goal = world.state(0, 0), world.state(7, 2)
    best = len(greedy_route(world, value_iteration(build_mdp(world, goal), 0.95), start, goal))
    common = dict(agents="0,0:7,2", runs=8, trials=1000, step_cap=500, seed=3, planning_steps=5)
    prio = Batch([TrainConfig(learner="prioritized", **common).resolved()], world=world)
    fused = FusedEngine(prio, threads=1)
    reached, lengths = _reach(prio, world, start, goal, lambda: fused.ticks(4), 1600)
    assert lengths == [best] * 8  # every run's greedy route is a shortest one
    q = Batch([TrainConfig(learner="q", engine="torch", **common).resolved()], world=world)
    q_reached, _ = _reach(q, world, start, goal, lambda: [q.step() for _ in range(4)], 800)
    # Q-learning: most runs have no greedy route to the goal after 800 real steps.
    q_steps = [800 if r is None else r for r in q_reached]
    assert all(r is not None for r in reached)
    assert np.median(reached) * 3 < np.median(q_steps), (reached, q_reached)


@pytest.mark.parametrize("backup", ["sample", "expected"])
def test_it_writes_byte_identical_files_on_both_engines(tmp_path, small, backup):
    """Alone and in one sharing group, step and trial mode: one batch per engine."""
    configs = {
        "alone_step": TrainConfig(learner="prioritized", backup=backup, **small),
        "alone_trial": TrainConfig(learner="prioritized", backup=backup, mode="trial", **small),
        "group_step": TrainConfig(learner="prioritized", backup=backup, groups="all", **small),
        "group_trial": TrainConfig(learner="prioritized", backup=backup, groups="all",
                                   mode="trial", q_snapshot_trials=(1,), **small),
    }  # fmt: skip
    names = list(configs)
    for engine in ("torch", "fused"):
        cfgs = [dataclasses.replace(configs[n], engine=engine).resolved() for n in names]
        assert {name_of(c) for c in cfgs} == {f"prioritized{'-expected' * (backup != 'sample')}"}
        train_many(cfgs, [tmp_path / engine / n for n in names], progress=False)
    for n in names:
        for file in ("trials.csv", "final.pt"):
            torch_file, fused_file = tmp_path / "torch" / n / file, tmp_path / "fused" / n / file
            assert torch_file.read_bytes() == fused_file.read_bytes(), f"{n}/{file}"
    final = torch.load(tmp_path / "fused" / "group_trial" / "final.pt")
    assert final["priority"].shape == (2, 4, 36, 4) and bool((final["priority"] > 0).any())
    assert int(final["model"]["n_predecessors"].sum()) == int((final["model"]["count"] > 0).sum())


def test_the_dense_model_gives_the_slot_models_results_on_the_torch_engine(tmp_path, small):
    """The sampled backup draws the same successors from either storage, and the reverse
    index lists the same pairs (the dense model's cell of s' is s' itself)."""
    names = ("slot", "dense")
    cfgs = [TrainConfig(learner="prioritized", groups="all", model=m, engine="torch", **small)
            for m in names]  # fmt: skip
    assert cfgs[1].resolved().engine == "torch"  # auto would not run it fused
    train_many([c.resolved() for c in cfgs], [tmp_path / n for n in names], progress=False)
    assert (tmp_path / "slot/trials.csv").read_bytes() == (
        tmp_path / "dense/trials.csv"
    ).read_bytes()
    a, b = (torch.load(tmp_path / n / "final.pt") for n in names)
    assert torch.equal(a["q"], b["q"]) and torch.equal(a["priority"], b["priority"])


@pytest.mark.parametrize("first,then", [("torch", "fused"), ("fused", "torch")])
def test_a_checkpoint_resumes_byte_identically_in_the_other_engine(small, first, then):
    cfgs = [TrainConfig(learner="prioritized", groups="all", **small).resolved()]
    whole = Batch(cfgs)
    FusedEngine(whole).run()
    part = Batch(cfgs)
    if first == "fused":
        FusedEngine(part).ticks(64)
    else:
        for _ in range(64):
            part.step()
    state = part.state_dict()
    assert {"queue", "predecessors"} <= set(state["learner_state"])
    resumed = Batch(cfgs)
    resumed.load_state_dict(state)
    FusedEngine(resumed).run() if then == "fused" else resumed.run()
    assert torch.equal(resumed.metrics[:, :-1], whole.metrics[:, :-1])  # not the dummy trial
    for name in ("q", "queue", "predecessors", "model"):
        a, b = whole.learner.state_dict()[name], resumed.learner.state_dict()[name]
        for key in a if isinstance(a, dict) else [None]:
            assert torch.equal(a[key] if key else a, b[key] if key else b), (name, key)


def test_theta_is_in_its_config_json_and_the_expected_backup_is_a_reading():
    cfg = TrainConfig(learner="prioritized", theta=0.5, backup="expected").resolved()
    assert name_of(cfg) == "prioritized-expected" and config_dict(cfg)["theta"] == 0.5
    assert "theta" not in config_dict(TrainConfig(learner="kshare").resolved())


def test_a_negative_theta_is_a_one_line_error_with_exit_status_2(tmp_path, capsys):
    args = ["run", "--learner", "prioritized", "--theta", "-1", "--trials", "1", "--runs", "1"]
    with pytest.raises(SystemExit) as exit_info:
        main([*args, "--out", str(tmp_path / "o"), "--no-progress"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2, err
    assert "--theta -1.0: must be a finite number >= 0" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "o").exists()
