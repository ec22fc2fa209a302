"""The chapter 8 study's measures (kshare_torch.analysis.chapter8) on hand-made records."""

from __future__ import annotations

import numpy as np
import pandas as pd

from envs.agents import AGENT_SETS
from envs.maps import load_map, shortest_steps
from kshare_torch.analysis import chapter8 as numbers
from kshare_torch.runs import load_run


def test_cumulative_goals_count_the_goals_reached_by_each_step():
    trials = pd.DataFrame({"run": [0, 0, 1, 1, 1], "agent": 0, "trial": [0, 1, 0, 1, 2],
                           "steps": [3, 2, 1, 1, 3], "reached_goal": [1, 0, 1, 1, 1]})  # fmt: skip
    got = numbers.cumulative_goals(trials, 5)
    assert got.tolist() == [[0, 0, 0, 1, 1, 1], [0, 1, 2, 2, 2, 3]]


def optimal_q(world, goal: int) -> np.ndarray:
    """[S, 4] Q of the shortest paths to goal (gamma 0.9, reward 1 at the goal)."""
    nxt = world.next_state.numpy()
    v = np.zeros(world.n_states)
    for _ in range(200):
        q = np.where(nxt == goal, 1.0, 0.9 * v[nxt])
        v = q.max(1)
        v[goal] = 0.0
    return q


def test_the_greedy_path_is_optimal_for_the_shortest_paths_q_and_not_for_zeros():
    world = load_map("dyna_maze", slip=0.0)
    ((start, goal),) = AGENT_SETS["dyna_maze"]
    s, g = world.state(*start), world.state(*goal)
    fewest = shortest_steps(world, s, g)
    q = optimal_q(world, g)
    assert numbers.greedy_path_is_optimal(q, world, s, g, fewest)
    assert not numbers.greedy_path_is_optimal(q, world, s, g, fewest - 1)
    assert not numbers.greedy_path_is_optimal(np.zeros_like(q), world, s, g, fewest)


def test_updates_until_optimal_sum_to_the_first_optimal_snapshot_and_censor_the_rest():
    world = load_map("dyna_maze", slip=0.0)
    ((start, goal),) = AGENT_SETS["dyna_maze"]
    s, g = world.state(*start), world.state(*goal)
    fewest = shortest_steps(world, s, g)
    good, bad = optimal_q(world, g), np.zeros((world.n_states, 4))
    q_at = np.stack([np.stack([bad, good, good]), np.stack([bad, bad, bad])])  # [R, K, S, 4]
    trials = pd.DataFrame({"run": [0, 0, 0, 1, 1, 1], "agent": 0, "trial": [0, 1, 2] * 2,
                           "steps": [10, 5, 4, 10, 5, 4],
                           "imaginary_steps": [100, 50, 40, 100, 50, 40]})  # fmt: skip
    planning, censored = numbers.updates_until_optimal(
        trials, q_at, [1, 2, 3], world, s, g, fewest, real_updates=False
    )
    assert planning.tolist() == [150, 190] and censored.tolist() == [False, True]
    both, _ = numbers.updates_until_optimal(
        trials, q_at, [1, 2, 3], world, s, g, fewest, real_updates=True
    )
    assert both.tolist() == [165, 209]


def test_the_chapter8_command_writes_its_folders_figures_and_report(tmp_path):
    from trainers.cli import main

    out = tmp_path / "ch8"
    main(["chapter8", "--runs", "2", "--episodes", "10", "--example-episodes", "4",
          "--out", str(out), "--no-progress"])  # fmt: skip
    for folder in ("fig8_2/n0", "fig8_2/n50", "fig8_4/dyna-plus", "fig8_5/dyna",
                   "ex8_4/x3/prioritized"):  # fmt: skip
        assert (out / folder / "trials.csv").is_file(), folder
    report = (out / "CHAPTER8.md").read_text()
    assert "## Against the book" in report and "Example 8.4" in report
    for stem in ("fig8_2_steps_per_episode", "fig8_4_blocking_maze", "fig8_5_shortcut_maze",
                 "ex8_4_updates_until_optimal"):  # fmt: skip
        assert (out / f"{stem}.png").stat().st_size > 5_000
    # The blocking maze's runs make exactly their budget of real steps, in trials.
    trials = load_run(out / "fig8_4" / "dyna").trials
    assert (trials.groupby("run").steps.sum() == 3000).all()
