"""The transition kernel: scripted routes, blocking, and the statistics of slip and puddles."""

import numpy as np
import pytest
import torch

from envs.maps import load_map, parse_map
from envs.world import (
    GOAL_REWARD,
    N_DRAWS,
    PUDDLE,
    PUDDLE_PROBS,
    PUDDLE_REWARDS,
    SLIP_DIRECTIONS,
    World,
    transition,
)

UP, DOWN, LEFT, RIGHT = range(4)


def step(world, s, a, goal, u=(0.0, 0.0)):
    s_next, rewards, term = transition(
        world, torch.tensor(s), torch.tensor(a), torch.tensor(goal), torch.tensor(u)
    )
    return int(s_next), rewards, bool(term)


def test_scripted_route_reaches_goal_terminates_and_pays_200():
    world = load_map("puddle25", slip=0.0)
    s, goal = world.state(2, 2), world.state(22, 22)
    route = [UP] * 20 + [RIGHT] * 20  # up the left side, right along the top: no puddles
    total = torch.zeros(2)
    for i, a in enumerate(route):
        s, rewards, term = step(world, s, a, goal)
        total += rewards
        assert term == (i == len(route) - 1)
    assert s == goal
    assert total.tolist() == [GOAL_REWARD, 0.0]


def test_moves_off_the_edge_and_into_walls_leave_the_agent_in_place():
    world = World.from_cells(parse_map("..#\n...\n"), slip=0.0)  # row y=1 is '..#'
    corner = world.state(0, 0)
    assert step(world, corner, DOWN, -1)[0] == corner
    assert step(world, corner, LEFT, -1)[0] == corner
    beside_wall = world.state(1, 1)
    assert step(world, beside_wall, RIGHT, -1)[0] == beside_wall
    assert step(world, world.state(2, 0), UP, -1)[0] == world.state(2, 0)
    assert step(world, beside_wall, LEFT, -1)[0] == world.state(0, 1)


def test_slip_frequencies_match_the_world_slip_probs_within_4_standard_errors():
    n = 40_000
    world = load_map("puddle25", slip=0.2)
    gen = torch.Generator().manual_seed(1)
    s0 = world.state(3, 3)  # free cell whose four neighbours are free and distinct
    for a in range(4):
        u = torch.rand(n, N_DRAWS, generator=gen)
        s_next, _, _ = transition(
            world, torch.full((n,), s0), torch.full((n,), a), torch.full((n,), -1), u
        )
        for direction, p in zip(SLIP_DIRECTIONS[a], world.slip_probs(), strict=True):
            freq = (s_next == world.next_state[s0, direction]).float().mean().item()
            se = np.sqrt(p * (1 - p) / n)
            assert abs(freq - p) < 4 * se, (a, direction, freq, p)


def test_puddle_reward_frequencies_match_puddle_probs_within_4_standard_errors():
    n = 40_000
    world = load_map("puddle25", slip=0.0)
    cells = world.cells.numpy()
    # A free cell with a puddle to its right, found from the map rather than hard-coded.
    s0 = next(
        s
        for s in range(world.n_states)
        if cells[s] != PUDDLE and cells[world.next_state[s, RIGHT]] == PUDDLE
    )
    gen = torch.Generator().manual_seed(2)
    u = torch.rand(n, N_DRAWS, generator=gen)
    _, rewards, _ = transition(
        world, torch.full((n,), s0), torch.full((n,), RIGHT), torch.full((n,), -1), u
    )
    assert (rewards[:, 0] == 0).all()
    for value, p in zip(PUDDLE_REWARDS, PUDDLE_PROBS, strict=True):
        freq = (rewards[:, 1] == value).float().mean().item()
        assert abs(freq - p) < 4 * np.sqrt(p * (1 - p) / n), (value, freq, p)
    assert torch.isin(rewards[:, 1], torch.tensor(PUDDLE_REWARDS)).all()


def test_free_cells_pay_no_puddle_reward():
    world = load_map("puddle25", slip=0.2)
    n = 1000
    u = torch.rand(n, N_DRAWS, generator=torch.Generator().manual_seed(3))
    s = torch.full((n,), world.state(2, 2))
    s_next, rewards, _ = transition(
        world, s, torch.zeros(n, dtype=torch.long), torch.full((n,), -1), u
    )
    assert not world.is_puddle[s_next].any()
    assert (rewards == 0).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_kernel_on_cuda_matches_cpu_for_the_same_draws():
    world = load_map("puddle25")
    n = 4096
    gen = torch.Generator().manual_seed(4)
    s = torch.randint(world.n_states, (n,), generator=gen)
    a = torch.randint(4, (n,), generator=gen)
    goal = torch.full((n,), world.state(22, 22))
    u = torch.rand(n, N_DRAWS, generator=gen)
    cpu = transition(world, s, a, goal, u)
    gpu = transition(world.to("cuda"), s.cuda(), a.cuda(), goal.cuda(), u.cuda())
    for x, y in zip(cpu, gpu, strict=True):
        assert torch.equal(x, y.cpu())


def test_derived_fields_are_not_arguments_and_survive_copy_pickle_and_to():
    import copy
    import dataclasses
    import pickle

    world = load_map("maze9")
    derived = {f.name for f in dataclasses.fields(World) if not f.init}
    assert derived == {"is_puddle", "moved_direction", "puddle_values"}
    with pytest.raises(TypeError):
        World(
            world.width,
            world.height,
            world.cells,
            world.next_state,
            world.slip,
            world.name,
            world.is_puddle,
        )
    for other in (
        pickle.loads(pickle.dumps(world)),
        copy.deepcopy(world),
        world.to("cpu"),
        dataclasses.replace(world, name="copy"),
    ):
        for name in derived:
            assert torch.equal(getattr(other, name), getattr(world, name)), name
    with pytest.raises(dataclasses.FrozenInstanceError):
        world.is_puddle = world.is_puddle
