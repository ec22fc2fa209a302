"""The expected-backup reading of eq. 16 (`backup="expected"`, kshare_torch/learners/expected.py):
the plug-in that shows a new learner is one module plus one registry line."""

import pytest
import torch

from envs.mdp import build_mdp, greedy_route, value_iteration
from envs.world import World
from kshare_torch.learners.expected import expected_target
from kshare_torch.learners.registry import REGISTRY, name_of
from trainers.config import ConfigError, TrainConfig
from trainers.engine import Batch
from trainers.fused import FusedEngine

# A corridor without slip: every (s, a) has one successor, so P_hat is one-hot.
CORRIDOR = World.from_cells(torch.zeros(1, 6, dtype=torch.long), slip=0.0)


def _pair(world, **kw):
    common = dict(agents="0,0:5,0;5,0:0,0", groups="all", p=0.3, runs=2, trials=8,
                  step_cap=60, seed=5, engine="torch", **kw)  # fmt: skip
    return (
        Batch([TrainConfig(backup="sample", **common).resolved()], world=world),
        Batch([TrainConfig(backup="expected", **common).resolved()], world=world),
    )


def test_the_expected_backup_is_registered_and_selected_by_the_config():
    cfg = TrainConfig(case=6, backup="expected").resolved()
    assert name_of(cfg) == "kshare-expected" and cfg.engine == "fused"
    assert REGISTRY["kshare-expected"].engines == ("torch", "fused")
    assert type(Batch([cfg]).learner).__name__ == "ExpectedKShare"


def test_it_equals_the_sampled_update_when_every_pair_has_one_successor():
    sample, expected = _pair(CORRIDOR)
    sample.run(sync_every=32)
    expected.run(sync_every=32)
    assert int(expected.n_imag) > 0
    assert torch.equal(sample.learner.q, expected.learner.q)
    assert torch.equal(sample.metrics, expected.metrics)


def test_it_differs_from_the_sampled_update_in_a_stochastic_world():
    world = World.from_cells(torch.zeros(3, 6, dtype=torch.long), slip=0.2)
    sample, expected = _pair(world)
    sample.run(sync_every=32)
    expected.run(sync_every=32)
    assert not torch.equal(sample.learner.q, expected.learner.q)


def test_it_learns_the_optimal_route_on_a_small_map():
    world = World.from_cells(torch.zeros(3, 5, dtype=torch.long), slip=0.1)
    cfg = TrainConfig(agents="0,0:4,2", groups="all", p=0.2, runs=4, trials=100, step_cap=200,
                      seed=3, backup="expected").resolved()  # fmt: skip
    batch = Batch([cfg], world=world)
    FusedEngine(batch).run()  # the torch engine's Q-tables, bit for bit
    start, goal = world.state(0, 0), world.state(4, 2)
    q_star = value_iteration(build_mdp(world, goal), gamma=cfg.gamma)
    best = greedy_route(world, q_star, start, goal)
    q = batch.learner.q.view(cfg.runs, 1, world.n_states, 4)
    for r in range(cfg.runs):
        # A shortest route (in a grid without puddles several are optimal).
        assert len(greedy_route(world, q[r, 0], start, goal)) == len(best)


@pytest.mark.parametrize(
    "kw, words",
    [
        (dict(learner="q", backup="expected"), "--backup expected --learner q"),
        (dict(case=6, backup="expected", model="dense", engine="fused"), "--engine fused"),
        (dict(case=6, backup="mean"), "--backup 'mean'"),
    ],
)
def test_bad_backup_choices_are_refused_with_the_reason(kw, words):
    with pytest.raises(ConfigError, match=words.replace("-", r"\-").replace("'", "'")):
        TrainConfig(**kw).resolved()


def test_a_hand_computed_expected_backup_with_an_own_goal_successor():
    # One agent on a 3 x 2 grid; its pair (s, a) = ((1, 0), up) was seen three times to
    # (1, 1) and once to its own goal (2, 1): P_hat = 3/4, 1/4. The goal's term has no
    # bootstrap once the goal is known, the other bootstraps from max_a' Q((1, 1), a').
    world = World.from_cells(torch.zeros(2, 3, dtype=torch.long), slip=0.2)
    cfg = TrainConfig(agents="0,0:2,1", backup="expected", runs=1, trials=1, gamma=0.9,
                      engine="torch").resolved()  # fmt: skip
    batch = Batch([cfg], world=world)
    learner, st = batch.learner, batch.state
    s, up, s1, goal = world.state(1, 0), 0, world.state(1, 1), world.state(2, 1)
    pair = st["pair_base"] + s * 4 + up
    qi = st["row4"] + s * 4 + up
    common, task = torch.zeros(1, 1), torch.zeros(1, 1)
    for s_next, r_task in ((s1, 0.0), (goal, 200.0), (s1, 0.0), (s1, 0.0)):
        learner.model.observe_pairs(pair, qi, torch.tensor([s_next]), common,
                                    task + r_task, torch.tensor([True]))  # fmt: skip
    learner.q[0, s1] = torch.tensor([1.0, 4.0, 2.0, 3.0])
    learner.q[0, goal] = torch.tensor([50.0, 50.0, 50.0, 50.0])
    succ = learner.model.sample_pairs(pair, qi, torch.tensor([0.5])).succ
    cells, prob, reward = learner.model.successors(pair, qi, succ)
    r = {int(c): float(x) for c, x in zip(cells[0], reward[0], strict=True) if c >= 0}
    assert {int(c): float(p) for c, p in zip(cells[0], prob[0], strict=True) if p > 0} == {
        s1: 0.75,
        goal: 0.25,
    }
    assert r[s1] == 0.0 and r[goal] > 0.0  # the task reward of the goal, in eq. 4's average
    got = expected_target(learner, st["row_base"], pair, qi, succ)
    bootstrap_goal = 0.75 * (0.0 + 0.9 * 4.0) + 0.25 * (r[goal] + 0.9 * 50.0)
    assert torch.allclose(got, torch.tensor([bootstrap_goal]))  # the goal not known yet
    batch.known_goal[st["row_base"][0] + goal] = True
    got = expected_target(learner, st["row_base"], pair, qi, succ)
    assert torch.allclose(got, torch.tensor([0.75 * (0.0 + 0.9 * 4.0) + 0.25 * r[goal]]))
