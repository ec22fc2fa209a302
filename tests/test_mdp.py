"""True-MDP tools: Bellman optimality, exact evaluation and Monte Carlo through the kernel."""

import numpy as np
import pytest
import torch

from envs import TABLE1, load_map
from envs.mdp import (
    build_mdp,
    epsilon_greedy_policy,
    evaluate_policies,
    evaluate_policy,
    greedy_policy,
    greedy_route,
    monte_carlo_gain,
    monte_carlo_gains,
    monte_carlo_return,
    optimal_q,
    simulate,
    simulate_many,
    value_iteration,
)
from envs.world import GOAL_REWARD, PUDDLE, WALL, World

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
    mean, se = monte_carlo_return(
        world, policy, start, goal, GAMMA, episodes=4000, step_cap=2000, seed=0
    )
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
    mean, se = monte_carlo_gain(
        world, greedy_policy(q), start, goal, episodes=2000, step_cap=2000, seed=1
    )
    steps = len(greedy_route(world, q, start, goal)) - 1
    assert steps == 40  # the Manhattan distance: no trial can be shorter
    # Slips can only add steps (or puddles) to a shortest route, so the gain must fall.
    assert 0 < mean < GOAL_REWARD / steps and se > 0


def _walled_world() -> World:
    """7 wide, 5 high (not square), with walls and puddles."""
    cells = np.zeros((5, 7), dtype=np.int8)
    cells[1, 1:4] = WALL
    cells[3, 4:6] = WALL
    cells[2, 2:5] = PUDDLE
    return World.from_cells(cells, slip=0.2)


@pytest.mark.parametrize("which", ["puddle25", "walls"])
def test_batched_exact_values_match_the_dense_solve_to_round_off(which):
    world = load_map("puddle25") if which == "puddle25" else _walled_world()
    mdp = build_mdp(world, world.n_states - 2)
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, world.n_states, 4))
    q[1] = value_iteration(mdp, GAMMA)
    policies = np.concatenate([greedy_policy(q), epsilon_greedy_policy(q[:2], 0.3)])
    dense = np.stack([evaluate_policy(mdp, p, GAMMA) for p in policies])
    banded = evaluate_policies(mdp, policies, GAMMA, block=world.width)
    np.testing.assert_allclose(banded, dense, rtol=1e-10, atol=1e-9)
    # Without the block size (or with a wrong one) every policy gets the dense solve.
    np.testing.assert_array_equal(evaluate_policies(mdp, policies[:2], GAMMA), dense[:2])
    assert np.array_equal(evaluate_policies(mdp, policies[:2], GAMMA, block=1), dense[:2])


def test_batched_simulations_draw_and_score_exactly_as_one_at_a_time(agent1):
    world, _, q_star, start, goal = agent1
    rng = np.random.default_rng(1)
    n = 7
    q = rng.normal(size=(n, world.n_states, 4))
    q[0] = q[3] = q_star  # these finish early, the random ones run to their caps
    policies = epsilon_greedy_policy(q, 0.1)
    starts = np.full(n, start)
    starts[4] = world.state(12, 12)
    goals = np.full(n, goal)
    goals[5] = world.state(0, 24)
    caps = np.array([300, 5, 40, 60, 40, 1, 300])
    seeds = np.array([0, 1, 1, 0, 2, 1, 1])  # shared seeds share one generator
    total, steps = simulate_many(world, policies, starts, goals, 30, caps, seeds)
    for i in range(n):
        t, k, _ = simulate(
            world, policies[i], int(starts[i]), int(goals[i]), 30, int(caps[i]), int(seeds[i])
        )
        assert torch.equal(total[i], t) and torch.equal(steps[i], k), i
    mean, se = monte_carlo_gains(world, policies, starts, goals, 30, caps, seeds, max_rows=60)
    for i in range(n):  # chunks of two simulations give the numbers of one at a time
        assert (mean[i], se[i]) == monte_carlo_gain(
            world, policies[i], int(starts[i]), int(goals[i]), 30, int(caps[i]), int(seeds[i])
        ), i
    assert steps[0].max() < 300 and (steps[2] == 40).all()


def test_optimal_q_remembers_value_iteration_and_hands_out_copies(agent1):
    world, _, q, _, goal = agent1
    first = optimal_q(world, goal, GAMMA)
    np.testing.assert_array_equal(first, q)
    first[:] = 0.0
    np.testing.assert_array_equal(optimal_q(load_map("puddle25"), goal, GAMMA), q)
