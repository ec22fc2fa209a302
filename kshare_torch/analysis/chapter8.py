"""The numbers of the chapter 8 study (Sutton & Barto, 2nd ed.) from its run folders: steps
per episode (Figure 8.2), cumulative reward against real steps (Figures 8.4 and 8.5) and
updates until the greedy path is optimal (Example 8.4). Every agent here is alone in its
world (one agent per run), so a run's numbers are its agent's.

Examples:
    >>> import pandas as pd
    >>> t = pd.DataFrame({"run": [0, 0, 0], "agent": 0, "trial": [0, 1, 2],
    ...                   "steps": [4, 3, 5], "reached_goal": [1, 1, 0]})
    >>> cumulative_goals(t, 8)[0].tolist()  # goals at steps 4 and 7; the third is cut
    [0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 2.0, 2.0]
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from envs.world import World

PATH_TOLERANCE = 1.2
"""Example 8.4's "optimal": a greedy path to the goal within 1.2 times the fewest moves. With
alpha 0.5 and 50 episodes a quarter of the runs settle on a path of 16 moves where 14 is
the fewest, so the exact optimum would censor them; the book does not say its tolerance."""


def steps_per_episode(trials: pd.DataFrame) -> np.ndarray:
    """[R, T] the real steps of each run's episodes (its one agent's trials)."""
    runs = sorted(trials["run"].unique())
    return np.stack(
        [trials.loc[trials["run"] == r].sort_values("trial")["steps"].to_numpy(float) for r in runs]
    )


def cumulative_goals(trials: pd.DataFrame, horizon: int) -> np.ndarray:
    """[R, horizon + 1] the goals each run's agent has reached after t real steps, t = 0 ..
    horizon: the book's cumulative reward, which pays 1 per goal (this world pays 200)."""
    out = []
    for _, part in trials.sort_values(["run", "trial"]).groupby("run", sort=True):
        at = np.cumsum(part["steps"].to_numpy())[part["reached_goal"].to_numpy() == 1]
        out.append(np.searchsorted(at, np.arange(horizon + 1), side="right").astype(float))
    return np.stack(out)


def greedy_path_is_optimal(q: np.ndarray, world: World, start: int, goal: int, moves: int) -> bool:
    """Whether following argmax_a Q(s, a) from start (ties: the first action, as np.argmax)
    in the world without slips reaches the goal within `moves` moves. q: [S, 4]."""
    nxt = world.next_state.cpu().numpy()
    s = start
    for _ in range(moves):
        s = int(nxt[s, int(np.argmax(q[s]))])
        if s == goal:
            return True
    return False


def updates_until_optimal(
    trials: pd.DataFrame, q_at: np.ndarray, snapshot_trials, world: World, start: int,
    goal: int, moves: int, real_updates: bool,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Example 8.4's measure, per run: the Q updates made up to the end of the first episode
    after which the greedy path is optimal, within `moves` moves (episodes: the Q snapshots'
    trials). A run whose
    greedy path is never optimal counts all its updates and is censored.

    Args:
        trials: the runs' trials (one agent per run).
        q_at: [R, K, S, 4] the snapshots (final.pt's q_at of agent 0).
        snapshot_trials: [K] the trial count of each snapshot.
        real_updates: each real step updates Q too (Dyna-Q; prioritized sweeping's real step
            only queues its pair), besides the planning updates (`imaginary_steps`).
    Returns: (updates [R] float, censored [R] bool).
    """
    updates, censored = [], []
    for r, (_, part) in enumerate(trials.sort_values(["run", "trial"]).groupby("run", sort=True)):
        per_trial = part["imaginary_steps"].to_numpy(float)
        if real_updates:
            per_trial = per_trial + part["steps"].to_numpy(float)
        total = np.cumsum(per_trial)
        hit = next(
            (t for k, t in enumerate(snapshot_trials)
             if greedy_path_is_optimal(q_at[r, k], world, start, goal, moves)),
            None,
        )  # fmt: skip
        updates.append(total[(hit or len(total)) - 1])
        censored.append(hit is None)
    return np.array(updates), np.array(censored)
