"""Worlds that change under the agents (`--world-change`), budgets of real steps
(`--real-steps`) and Sutton & Barto's mazes, on both engines."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from envs.agents import AGENT_SETS
from envs.maps import MAP_DIR, load_map, parse_map, scaled_cell, scaled_cells, shortest_steps
from kshare_torch.runs import load_run
from trainers.config import TrainConfig
from trainers.engine import Batch
from trainers.run import train_many


@pytest.fixture
def corridor(tmp_path):
    """A 3 x 1 corridor whose middle cell becomes a wall: (open map, walled map) paths."""
    open_map, walled = tmp_path / "open.txt", tmp_path / "walled.txt"
    open_map.write_text("...\n")
    walled.write_text(".#.\n")
    return str(open_map), str(walled)


def corridor_config(corridor, **fields) -> TrainConfig:
    open_map, walled = corridor
    base = dict(learner="q", map=open_map, agents="0,0:2,0", slip=0.0, epsilon=1.0, runs=64,
                step_cap=1000, seed=3)  # fmt: skip
    return TrainConfig(**(base | fields))


def positions(batch: Batch, ticks: int) -> np.ndarray:
    """[ticks + 1, N] each row's cell after each tick (the torch engine, tick by tick)."""
    out = [batch.state["s"].clone()]
    for _ in range(ticks):
        batch.step()
        out.append(batch.state["s"].clone())
    return torch.stack(out).numpy()


def test_an_agent_on_a_cell_that_becomes_a_wall_may_leave_it_and_none_enters_it(corridor):
    # The middle cell becomes a wall after one tick. With random actions, some of the 64
    # agents stand on it then; they step off it, and no agent enters it afterwards.
    cfg = corridor_config(corridor, world_change=(f"1:{corridor[1]}",), trials=3).resolved()
    batch = Batch([cfg])
    s = positions(batch, 30)
    assert batch.world_index(0) == 0 and batch.world_index(1) == 1
    on_wall = s[1] == 1
    assert 5 <= on_wall.sum() <= 60  # the change came in the middle of their first trial
    left = on_wall & (s[2] != 1)
    assert left.any(), "an agent on the new wall must be able to leave it"
    # From tick 2 on, only an agent that stood on the cell at the change is ever there.
    stayed = np.logical_and.accumulate(s[1:] == 1, axis=0)
    assert np.array_equal(s[1:] == 1, stayed)


def test_the_world_in_force_is_the_one_the_schedule_names_even_after_a_resume(corridor):
    cfg = corridor_config(corridor, world_change=(f"4:{corridor[1]}", f"9:{corridor[0]}"))
    batch = Batch([cfg.resolved()])
    assert [batch.world_index(t) for t in (0, 3, 4, 8, 9, 50)] == [0, 0, 1, 1, 2, 2]
    assert [batch.next_change(t) for t in (0, 4, 8, 9)] == [4, 9, 9, None]


def test_the_run_folder_says_where_each_agent_stood_when_the_world_changed(corridor, tmp_path):
    cfg = corridor_config(corridor, world_change=(f"5:{corridor[1]}", f"4000:{corridor[0]}"),
                          real_steps=20, runs=8).resolved()  # fmt: skip
    train_many([cfg], [tmp_path / "run"], progress=False)
    run = load_run(tmp_path / "run")
    change = run.final["world_change"]
    assert change["ticks"] == [5, 4000]
    # Q-learning makes one real step per tick: 5 real steps at the first change; the runs
    # ended (20 real steps) before the second one came: -1.
    assert (change["real_steps"][..., 0] == 5).all() and (change["real_steps"][..., 1] == -1).all()
    steps = run.trials.groupby("run").steps.apply(np.cumsum)
    done_at_5 = run.trials.assign(before=steps.to_numpy() <= 5).groupby("run").before.sum()
    assert change["trials_done"][:, 0, 0].tolist() == done_at_5.tolist()


def test_a_budget_of_real_steps_ends_each_run_and_cuts_its_last_trial(corridor, tmp_path):
    cfg = corridor_config(corridor, real_steps=7, runs=32).resolved()
    assert cfg.trials == 7 // 2 + 1  # the fewest moves to the goal are 2
    train_many([cfg], [tmp_path / "run"], progress=False)
    trials = load_run(tmp_path / "run").trials
    per_run = trials.groupby("run")
    assert (per_run.steps.sum() == 7).all()
    assert (per_run.trial.max() + 1 == per_run.size()).all()  # trials 0..k-1, each once
    last = per_run.tail(1)
    earlier = trials.drop(last.index)
    assert (earlier.reached_goal == 1).all()  # a trial ends at the goal, or at the budget
    # A cut trial does not reach the goal; an agent at the goal on its 7th step does.
    assert set(last.reached_goal) == {0, 1}


@pytest.mark.parametrize("learner", ["q", "dyna", "kshare"])
def test_both_engines_write_the_same_bytes_with_changes_and_budgets(learner, tmp_path):
    maze = dict(map="blocking_before", agents="blocking", slip=0.0, runs=2, seed=1, p=0.5,
                step_cap=150,
                world_change=("150:blocking_after", "260:blocking_before"))  # fmt: skip
    maze["planning_steps"] = 3  # Dyna-Q's torch tick plans in a Python loop: keep it short
    cfgs = {
        "budget": TrainConfig(learner=learner, real_steps=300, **maze),
        "trials": TrainConfig(learner=learner, trials=3, **maze),
    }
    if learner == "kshare":
        cfgs["trial_mode"] = TrainConfig(learner=learner, trials=2, mode="trial", **maze)
    for engine in ("torch", "fused"):
        resolved = [dataclasses.replace(c, engine=engine).resolved() for c in cfgs.values()]
        train_many(resolved, [tmp_path / engine / n for n in cfgs], progress=False)
    for name in cfgs:
        for file in ("trials.csv", "final.pt"):
            a, b = (tmp_path / e / name / file for e in ("torch", "fused"))
            assert a.read_bytes() == b.read_bytes(), f"{name}/{file}"


@pytest.mark.parametrize(
    "maps, agents, fewest",
    [
        (("dyna_maze",), "dyna_maze", [14]),  # the book's shortest path
        (("blocking_before", "blocking_after"), "blocking", [10, 16]),
        (("shortcut_before", "shortcut_after"), "shortcut", [16, 10]),
    ],
)
def test_the_books_mazes_have_its_shortest_paths(maps, agents, fewest):
    ((start, goal),) = AGENT_SETS[agents]
    for name, steps in zip(maps, fewest, strict=True):
        world = load_map(name, slip=0.0)
        assert (world.width, world.height) == (9, 6)
        assert shortest_steps(world, world.state(*start), world.state(*goal)) == steps


@pytest.mark.parametrize("factor", [2, 3])
def test_the_larger_dyna_mazes_are_the_maze_at_a_finer_resolution(factor):
    base = parse_map((MAP_DIR / "dyna_maze.txt").read_text())
    name = f"dyna_maze_x{factor}"
    assert np.array_equal(
        parse_map((MAP_DIR / f"{name}.txt").read_text()), scaled_cells(base, factor)
    )
    ((start, goal),) = AGENT_SETS["dyna_maze"]
    assert AGENT_SETS[name] == ((scaled_cell(*start, 6, factor), scaled_cell(*goal, 6, factor)),)
    world = load_map(name, slip=0.0)
    ((s, g),) = AGENT_SETS[name]
    assert shortest_steps(world, world.state(*s), world.state(*g)) >= 14 * factor
