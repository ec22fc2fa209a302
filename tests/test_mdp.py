"""True-MDP tools: Bellman optimality, exact evaluation and Monte Carlo through the kernel."""

import numpy as np
import pytest

from envs import TABLE1, load_map
from envs.world import GOAL_REWARD
from kshare_torch.mdp import (
    build_mdp,
    epsilon_greedy_policy,
    evaluate_policy,
    greedy_policy,
    greedy_route,
    monte_carlo_gain,
    monte_carlo_return,
    value_iteration,
)

GAMMA = 0.95


@pytest.fixture(scope="module")
def agent1():
    world = load_map("puddle25")
    (sx, sy), (gx, gy) = TABLE1[0]
    mdp = build_mdp(world, world.state(gx, gy))
    return world, mdp, value_iteration(mdp, GAMMA), world.state(sx, sy), world.state(gx, gy)


def test_transition_rows_are_distributions_and_the_goal_absorbs(agent1):
    _, mdp, _, _, goal = agent1
    assert np.allclose(mdp.P.sum(-1), 1.0)
    assert mdp.terminal.sum() == 1 and mdp.terminal[goal]
    assert (mdp.R[goal] == 0).all() and np.allclose(mdp.P[goal, :, goal], 1.0)


def test_value_iteration_q_satisfies_the_bellman_equation_to_1e_6(agent1):
    _, mdp, q, _, _ = agent1
    v = np.where(mdp.terminal, 0.0, q.max(1))
    assert np.abs(q - (mdp.R + GAMMA * mdp.P @ v)).max() < 1e-6


def test_exact_value_of_the_greedy_policy_equals_max_q_at_every_state(agent1):
    _, mdp, q, start, _ = agent1
    v = evaluate_policy(mdp, greedy_policy(q), GAMMA)
    assert abs(v[start] - q[start].max()) < 1e-6
    live = ~mdp.terminal
    assert np.abs(v[live] - q.max(1)[live]).max() < 1e-6


def test_greedy_policy_splits_ties_and_epsilon_greedy_rows_sum_to_one():
    q = np.array([[1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 2.0]])
    assert np.allclose(greedy_policy(q), [[0.5, 0.5, 0, 0], [0, 0, 0, 1]])
    pi = epsilon_greedy_policy(q, 0.1)
    assert np.allclose(pi.sum(1), 1.0) and np.allclose(pi[1], [0.025, 0.025, 0.025, 0.925])


def test_monte_carlo_discounted_return_matches_exact_value_within_4_standard_errors(agent1):
    world, mdp, q, start, goal = agent1
    policy = epsilon_greedy_policy(q, 0.1)  # exploration makes puddles and slips matter
    exact = evaluate_policy(mdp, policy, GAMMA)[start]
    mean, se = monte_carlo_return(world, policy, start, goal, GAMMA, episodes=4000,
                                  step_cap=2000, seed=0)
    assert abs(mean - exact) < 4 * se, (mean, exact, se)


def test_monte_carlo_gain_in_a_deterministic_world_is_200_over_the_route_length():
    world = load_map("puddle25", slip=0.0)
    (sx, sy), (gx, gy) = TABLE1[0]
    start, goal = world.state(sx, sy), world.state(gx, gy)
    q = value_iteration(build_mdp(world, goal), GAMMA)
    steps = len(greedy_route(world, q, start, goal)) - 1
    # Argmax everywhere (no tie split), so every episode follows greedy_route exactly.
    policy = np.eye(4)[q.argmax(1)]
    mean, se = monte_carlo_gain(world, policy, start, goal, episodes=50, step_cap=500, seed=0)
    assert mean == pytest.approx(GOAL_REWARD / steps) and se == pytest.approx(0.0, abs=1e-9)


def test_monte_carlo_gain_under_slip_lies_below_the_slip_free_gain(agent1):
    world, _, q, start, goal = agent1
    mean, se = monte_carlo_gain(world, greedy_policy(q), start, goal, episodes=2000,
                                step_cap=2000, seed=1)
    steps = len(greedy_route(world, q, start, goal)) - 1
    assert steps == 40  # the Manhattan distance: no trial can be shorter
    # Slips can only add steps (or puddles) to a shortest route, so the gain must fall.
    assert 0 < mean < GOAL_REWARD / steps and se > 0
