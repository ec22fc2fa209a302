"""Claim 5's certainty-equivalence control: value iteration on a learned model (in the slot
layout) equals the true MDP's when the model is the truth, and the control plans only on
models of one agent."""

from __future__ import annotations

import numpy as np
import pytest

from envs import load_map, mdp
from kshare_torch.analysis.optimality import _plan, certainty_equivalence_table
from tests.fixtures import make_synthetic_run


def test_planning_on_a_model_that_is_the_true_mdp_gives_its_optimal_q():
    world = load_map("maze9", slip=0.2)
    goal = world.n_states - 1
    true = mdp.build_mdp(world, goal)
    # The true MDP in the slot layout: at most 4 successors per pair, in any order.
    S = world.n_states
    s_next = np.zeros((1, S, 4, 4), dtype=np.int64)
    prob = np.zeros((1, S, 4, 4))
    for s in range(S):
        for a in range(4):
            succ = np.flatnonzero(true.P[s, a])
            s_next[0, s, a, : len(succ)] = succ[::-1]
            prob[0, s, a, : len(succ)] = true.P[s, a, succ[::-1]]
    q = _plan(prob, s_next, true.R[None], goal, 0.95)[0]
    q_star = mdp.value_iteration(true, 0.95)
    free = ~world.is_wall.numpy()
    np.testing.assert_allclose(q[free], q_star[free], atol=1e-4)


def test_the_control_needs_each_agents_own_model():
    run = make_synthetic_run(n_runs=2, n_agents=2, n_trials=5)
    with pytest.raises(ValueError, match="no slot model"):
        certainty_equivalence_table(run, "case3")
