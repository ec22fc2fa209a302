"""Expected SARSA with the proposed method's model (kshare_torch/learners/expected_sarsa.py): a
learner that changes only the target rule is one module and one registry line, on both
engines."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from envs.mdp import build_mdp, greedy_route, value_iteration
from envs.world import World
from kshare_torch.learners.registry import name_of
from trainers.config import TrainConfig
from trainers.engine import Batch
from trainers.run import train_many

MAZE = dict(map="maze9", agents="0,0:8,8;8,8:0,0;0,8:8,0;8,0:0,8", runs=2, trials=2,
            step_cap=300, seed=4, p=0.5)  # fmt: skip


def test_the_state_value_is_the_epsilon_greedy_policys_expectation():
    cfg = TrainConfig(learner="expected-sarsa", epsilon=0.2, runs=1, agents="2,2:22,22")
    batch = Batch([cfg.resolved()])
    learner = batch.learner
    q = torch.tensor([[3.0, -1.0, 3.0, 0.5], [-2.0, -4.0, -1.0, -8.0]])
    learner.q.view(-1, 4)[:2] = q
    got = learner.state_value(torch.tensor([0, 1]))
    # pi(a) = eps / 4 + (1 - eps) [a greedy] / ties: the tied maxima share the greedy mass.
    expected = 0.8 * q.amax(1) + 0.2 * q.mean(1)
    np.testing.assert_allclose(got.numpy(), expected.numpy(), rtol=1e-6)


def test_it_writes_byte_identical_files_on_both_engines(tmp_path):
    # Its defaults, and every other piece it can be composed with (the visits step size,
    # sharing every K ticks, trial mode, Q snapshots) in one config: two compiled kernels.
    names = ("maze_step", "maze_trial_visits_every7")
    base = {
        "maze_step": TrainConfig(learner="expected-sarsa", groups="all", **MAZE),
        "maze_trial_visits_every7": TrainConfig(
            learner="expected-sarsa",
            groups="1,3;2,4",
            mode="trial",
            alpha_schedule="visits",
            share_every=7,
            q_snapshot_trials=(1, 2),
            **MAZE,
        ),  # fmt: skip
    }
    for engine in ("torch", "fused"):
        cfgs = [dataclasses.replace(base[n], engine=engine).resolved() for n in names]
        assert all(name_of(c) == "expected-sarsa" for c in cfgs)
        train_many(cfgs, [tmp_path / engine / n for n in names], progress=False)
    for n in names:
        for file in ("trials.csv", "final.pt"):
            torch_file, fused_file = tmp_path / "torch" / n / file, tmp_path / "fused" / n / file
            assert torch_file.read_bytes() == fused_file.read_bytes(), f"{n}/{file}"


def test_with_epsilon_zero_it_is_the_proposed_method_byte_for_byte(tmp_path):
    common = dict(groups="all", epsilon=0.0, **MAZE)
    cfgs = [TrainConfig(learner=name, **common).resolved() for name in ("kshare", "expected-sarsa")]
    outs = [tmp_path / "kshare", tmp_path / "esarsa"]
    train_many(cfgs, outs, progress=False)
    assert (outs[0] / "trials.csv").read_bytes() == (outs[1] / "trials.csv").read_bytes()
    a, b = (torch.load(o / "final.pt") for o in outs)
    assert torch.equal(a["q"], b["q"])


def test_it_learns_the_optimal_route_on_a_small_map():
    world = World.from_cells(np.zeros((3, 5), dtype=np.int64), slip=0.1)
    cfg = TrainConfig(learner="expected-sarsa", agents="0,0:4,2", groups="all", p=0.2,
                      runs=4, trials=100, step_cap=200, seed=3).resolved()  # fmt: skip
    batch = Batch([cfg], world=world)
    batch.run(sync_every=64)
    start, goal = world.state(0, 0), world.state(4, 2)
    q_star = value_iteration(build_mdp(world, goal), gamma=cfg.gamma)
    best = greedy_route(world, q_star, start, goal)
    q = batch.learner.q.view(cfg.runs, 1, world.n_states, 4)
    for r in range(cfg.runs):
        # A shortest route (in a grid without puddles several are optimal).
        assert len(greedy_route(world, q[r, 0], start, goal)) == len(best)
