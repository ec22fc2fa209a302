"""Map files, agent validation and the properties SPEC 1 asks of the default map."""

import matplotlib.axes
import numpy as np
import pytest

from envs.agents import TABLE1
from envs.maps import (
    MAP_DIR,
    MAP_NAMES,
    MAZE9_AGENTS,
    MapError,
    agent_tensors,
    load_map,
    parse_map,
    validate_agents,
)
from envs.mdp import build_mdp, greedy_route, value_iteration
from envs.world import PUDDLE, WALL, World
from kshare_torch.report.plots import map_text, plot_map
from trainers.cli import run_map


@pytest.fixture(scope="module")
def puddle25():
    return load_map("puddle25")


@pytest.fixture(scope="module")
def table1_routes(puddle25):
    """Each Table 1 agent's greedy route under the optimal Q of the true MDP."""
    routes = []
    for start, goal in TABLE1:
        g = puddle25.state(*goal)
        q = value_iteration(build_mdp(puddle25, g))
        routes.append(greedy_route(puddle25, q, puddle25.state(*start), g))
    return routes


@pytest.mark.parametrize(
    ("text", "problem", "line"),
    [
        ("", "empty file", "line 1"),
        ("\n\n", "empty file", "line 1"),
        ("...\n..\n...\n", "ragged lines", "line 2"),
        ("...\n...\n\n...\n", "ragged lines", "line 3"),
        ("...\n.x.\n", "unknown character 'x'", "line 2, column 2"),
        ("..\t\n", "unknown character '\\t'", "line 1, column 3"),
    ],
)
def test_each_kind_of_bad_map_fails_naming_the_problem_and_the_line(text, problem, line):
    with pytest.raises(MapError) as err:
        parse_map(text, "bad")
    assert problem in str(err.value)
    assert line in str(err.value)


def test_map_text_puts_the_top_line_at_the_highest_y():
    cells = parse_map("#~\n..\n")
    assert cells.shape == (2, 2)
    assert cells[1, 0] == WALL and cells[1, 1] == PUDDLE and (cells[0] == 0).all()


def test_unknown_map_name_lists_the_known_names():
    with pytest.raises(MapError) as err:
        load_map("no_such_map")
    for name in MAP_NAMES:
        assert name in str(err.value)


def test_load_map_reads_a_file_path_and_shipped_maps_round_trip_through_map_text(tmp_path):
    for name in MAP_NAMES:
        text = (MAP_DIR / f"{name}.txt").read_text()
        assert map_text(load_map(name)) == text.rstrip("\n")
        path = tmp_path / f"copy_{name}.txt"
        path.write_text(text)
        world = load_map(str(path), slip=0.0)
        assert world.name == f"copy_{name}" and world.slip == 0.0
        assert np.array_equal(world.cells.numpy(), load_map(name).cells.numpy())


@pytest.mark.parametrize(
    ("agents", "problem"),
    [
        ([((2, 2), (22, 22)), ((25, 2), (2, 2))], "agent 2: start (25, 2) is outside"),
        ([((2, 2), (2, -1))], "agent 1: goal (2, -1) is outside"),
        ([((12, 12), (2, 2))], "agent 1: start (12, 12) is in a puddle"),
        ([((2, 2), (12, 12))], "agent 1: goal (12, 12) is in a puddle"),
        ([((2, 2), (2, 2))], "agent 1: start == goal"),
    ],
)
def test_bad_agents_fail_naming_the_agent_and_the_problem(puddle25, agents, problem):
    with pytest.raises(MapError, match=problem.replace("(", r"\(").replace(")", r"\)")):
        validate_agents(puddle25, agents)


def test_agents_in_walls_or_walled_off_fail_on_a_maze():
    world = load_map("maze9")
    wall = next(world.xy(s) for s in range(world.n_states) if world.is_wall[s])
    with pytest.raises(MapError, match="agent 1: goal .* is in a wall"):
        validate_agents(world, [((0, 0), wall)])
    closed = World.from_cells(parse_map("..#.\n..#.\n"))
    with pytest.raises(MapError, match="agent 1: goal \\(3, 0\\) is unreachable"):
        validate_agents(closed, [((0, 0), (3, 0))])


def test_maze9_agents_are_valid_and_their_routes_use_the_corridors():
    world = load_map("maze9")
    validate_agents(world, MAZE9_AGENTS)
    for start, goal in MAZE9_AGENTS:
        g = world.state(*goal)
        route = greedy_route(world, value_iteration(build_mdp(world, g)), world.state(*start), g)
        assert route[-1] == g
        assert not world.is_wall[route].any()
        manhattan = abs(start[0] - goal[0]) + abs(start[1] - goal[1])
        assert len(route) - 1 > manhattan  # the walls force a detour


def test_agent_tensors_give_state_indices(puddle25):
    start, goal = agent_tensors(puddle25, TABLE1)
    assert start.shape == goal.shape == (len(TABLE1),)
    assert [puddle25.xy(int(s)) for s in start] == [s for s, _ in TABLE1]
    assert [puddle25.xy(int(g)) for g in goal] == [g for _, g in TABLE1]


def test_default_map_is_25_by_25_and_table1_agents_are_valid(puddle25):
    assert (puddle25.width, puddle25.height) == (25, 25)
    validate_agents(puddle25, TABLE1)  # no start or goal in a puddle, all reachable


def test_puddles_block_every_straight_line_between_a_start_and_its_goal(puddle25):
    for start, goal in TABLE1:
        t = np.linspace(0, 1, 200)
        xs = np.rint(start[0] + t * (goal[0] - start[0])).astype(int)
        ys = np.rint(start[1] + t * (goal[1] - start[1])).astype(int)
        assert puddle25.is_puddle[ys * puddle25.width + xs].any(), (start, goal)


def test_every_agent_has_a_puddle_free_path(puddle25):
    dry = World.from_cells(
        np.where(
            puddle25.cells.numpy().reshape(25, 25) == PUDDLE,
            WALL,
            puddle25.cells.numpy().reshape(25, 25),
        )
    )
    validate_agents(dry, TABLE1)  # puddles made walls: goals still reachable


def test_every_optimal_route_reaches_its_goal_puddle_free(puddle25, table1_routes):
    for (_, goal), route in zip(TABLE1, table1_routes, strict=True):
        assert route[-1] == puddle25.state(*goal)
        assert not puddle25.is_puddle[route].any()


def test_agent1_optimal_route_runs_along_the_upper_left(puddle25, table1_routes):
    xy = [puddle25.xy(s) for s in table1_routes[0]]
    assert any(x < 12 and y > 12 for x, y in xy)
    assert not any(x > 12 and y < 12 for x, y in xy)


def test_plot_map_and_run_map_draw_and_report_every_agent(tmp_path, capsys):
    world = load_map("maze9")
    ax = plot_map(world, MAZE9_AGENTS, routes=[[0, 1, 2]])
    assert isinstance(ax, matplotlib.axes.Axes)
    out = tmp_path / "map.png"
    run_map("maze9", "0,0:8,8;8,8:0,0", out=str(out))
    text = capsys.readouterr().out
    assert out.stat().st_size > 0
    assert text.count("puddle free") == 2 and "agent 2" in text
