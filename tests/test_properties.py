"""Property tests on random small maps and random partitions into groups (hypothesis)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from envs import World
from envs.maps import reachable
from envs.mdp import (
    build_mdp,
    epsilon_greedy_policy,
    evaluate_policy,
    monte_carlo_return,
    value_iteration,
)
from envs.world import FREE, PUDDLE, WALL
from trainers.config import TrainConfig
from trainers.engine import Batch

SETTINGS = settings(
    max_examples=15,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)


@st.composite
def small_worlds(draw, n_agents=(2, 4)):
    """A random map up to 6x6 with puddles and walls, and agents whose goals are reachable."""
    w, h = draw(st.integers(3, 6)), draw(st.integers(3, 6))
    cells = np.array(
        draw(
            st.lists(
                st.sampled_from([FREE, FREE, FREE, PUDDLE, WALL]), min_size=w * h, max_size=w * h
            )
        ),
        dtype=np.int8,
    )
    world = World.from_cells(cells.reshape(h, w), slip=draw(st.sampled_from([0.0, 0.2, 0.5])))
    free = [s for s in range(w * h) if cells[s] == FREE]
    a = draw(st.integers(*n_agents))
    agents = []
    for _ in range(a):
        start = draw(st.sampled_from(free)) if free else 0
        goals = [g for g in free if g != start and reachable(world, start)[g]]
        if not goals:
            break
        agents.append((world.xy(start), world.xy(draw(st.sampled_from(goals)))))
    if len(agents) < n_agents[0]:
        from hypothesis import reject

        reject()
    groups = draw(
        st.lists(st.integers(0, len(agents) - 1), min_size=len(agents), max_size=len(agents))
    )
    return world, agents, groups


def text(agents):
    return ";".join(f"{s[0]},{s[1]}:{g[0]},{g[1]}" for s, g in agents)


def partition(groups):
    parts = {}
    for agent, g in enumerate(groups, start=1):
        parts.setdefault(g, []).append(str(agent))
    return ";".join(",".join(p) for p in parts.values())


def trained(world, agents, groups, ticks=600):
    cfg = TrainConfig(
        learner="kshare",
        agents=text(agents),
        groups=partition(groups),
        runs=2,
        trials=50,
        step_cap=60,
        p=0.5,
        seed=1,
    ).resolved()
    batch = Batch([cfg], world=world)
    for _ in range(ticks):
        batch.step()
    return batch


@SETTINGS
@given(small_worlds())
def test_p_hat_rows_are_distributions_over_true_successors(case):
    world, agents, groups = case
    batch = trained(world, agents, groups)
    counts = batch.learner.model.counts().double()  # [G, S, 4, S]
    total = counts.sum(-1, keepdim=True)
    p_hat = torch.where(total > 0, counts / total.clamp(min=1), 0.0)
    observed = total[..., 0] > 0
    assert torch.allclose(p_hat.sum(-1)[observed], torch.ones(()).double())
    assert (p_hat >= 0).all()
    possible = torch.zeros(world.n_states, 4, world.n_states, dtype=torch.bool)
    states = torch.arange(world.n_states)
    for a in range(4):
        for branch, prob in enumerate(world.slip_probs()):
            if prob > 0:
                possible[states, a, world.next_state[:, world.moved_direction[a, branch]]] = True
    assert ((p_hat == 0) | possible[None]).all()


@SETTINGS
@given(small_worlds())
def test_shared_counts_equal_the_sum_of_the_members_own_steps(case):
    world, agents, groups = case
    batch = trained(world, agents, groups)
    S = world.n_states
    counts = batch.learner.model.counts().sum(dim=(2, 3))  # [G, S]: steps taken from each state
    visits = batch.visits[:-1].view(batch.n_rows, batch.n_bands, S).sum(1)  # [N, S]
    per_group = torch.zeros_like(counts).index_add_(0, batch.group, visits)
    assert torch.equal(counts, per_group)


@SETTINGS
@given(small_worlds(n_agents=(1, 1)))
def test_value_iteration_satisfies_the_bellman_equation(case):
    world, agents, _ = case
    mdp = build_mdp(world, world.state(*agents[0][1]))
    q = value_iteration(mdp, gamma=0.95)
    v = np.where(mdp.terminal, 0.0, q.max(1))
    backup = mdp.R + 0.95 * mdp.P @ v
    live = ~mdp.terminal & ~world.is_wall.numpy()
    assert np.abs(q - backup)[live].max() < 1e-6


@settings(
    max_examples=6,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
@given(small_worlds(n_agents=(1, 1)), st.integers(0, 2**16))
def test_exact_policy_evaluation_agrees_with_monte_carlo(case, seed):
    world, agents, _ = case
    start, goal = world.state(*agents[0][0]), world.state(*agents[0][1])
    mdp = build_mdp(world, goal)
    rng = np.random.default_rng(seed)
    policy = epsilon_greedy_policy(rng.normal(size=(world.n_states, 4)), 0.3)
    exact = evaluate_policy(mdp, policy, 0.95)[start]
    # 400 steps: the truncated tail is below 0.95**400 * 200 / 0.05, about 1e-5.
    mean, se = monte_carlo_return(
        world, policy, start, goal, gamma=0.95, episodes=3000, step_cap=400, seed=seed
    )
    assert abs(mean - exact) <= 4 * se + 1e-6, (mean, exact, se)


def test_random_streams_do_not_depend_on_the_batch_around_a_row():
    from kshare_torch.rng import Streams

    run, agent = torch.arange(16).repeat_interleave(3), torch.arange(3).repeat(16)
    many = Streams(7, run, agent, 5).uniforms_block(40, 8)
    alone = Streams(7, run[30:33], agent[30:33], 5).uniforms_block(40, 8)
    assert torch.equal(many[:, 30:33], alone)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_random_streams_are_the_same_on_cuda_as_on_cpu():
    from kshare_torch.rng import Streams

    run, agent = torch.arange(4).repeat_interleave(8), torch.arange(8).repeat(4)
    cpu = Streams(3, run, agent, 7).uniforms_block(0, 16)
    gpu = Streams(3, run.cuda(), agent.cuda(), 7).uniforms_block(0, 16)
    assert torch.equal(cpu, gpu.cpu())
