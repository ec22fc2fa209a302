"""The puddle world's constants and its one transition kernel.

Every rule of the world lives in this file: how a move slips, what a wall or the edge does,
what a puddle pays and when a trial ends. `transition` is the kernel; `PuddleWorldEnv._step`,
the trainers and the true-MDP tools (`envs.mdp`) all read their rules from here, and the
fused engine compiles `world_step`, its twin of one agent, on the same tables.

Coordinates: cell (x, y), 0-based, x to the right and y up; state index s = y * width + x.
Actions: 0 up (+y), 1 down (-y), 2 left (-x), 3 right (+x).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch

ACTIONS = ("up", "down", "left", "right")
N_ACTIONS = 4
# (dx, dy) per action, in ACTIONS order.
ACTION_DELTAS = ((0, 1), (0, -1), (-1, 0), (1, 0))
# For each action: the intended direction, then the two perpendicular ones (Fig. 3).
SLIP_DIRECTIONS = ((0, 2, 3), (1, 3, 2), (2, 1, 0), (3, 0, 1))

FREE, PUDDLE, WALL = 0, 1, 2

REWARD_KINDS = ("goal", "puddle")
"""Reward kinds, in the order of the last axis of `transition`'s rewards."""
COMMON_KINDS = (False, True)
"""Whether each reward kind is common (task independent, shared in a group)."""
GOAL_REWARD = 200.0
PUDDLE_REWARDS = (-150.0, -100.0, -50.0)
PUDDLE_PROBS = (0.25, 0.5, 0.25)
N_DRAWS = 2
"""Uniforms `transition` consumes per step: [..., 0] the slip, [..., 1] the puddle reward."""


@dataclass(frozen=True, eq=False)
class World:
    """Constant tensors of one map. Build it with `World.from_cells` or `envs.load_map`.

    Attributes:
        width, height: grid size; S = width * height states.
        cells: [S] int8, FREE / PUDDLE / WALL per state.
        next_state: [S, 4] long, the cell a move in each direction reaches (walls and edges
            already applied: such a move stays put).
        slip: probability that a move goes to one of the two perpendicular directions
            (split evenly); 0 gives a deterministic world.
        name: the map's name, for reports.

    Derived (`field(init=False)`, made in `__post_init__` from the fields above):
        is_puddle: [S] bool; moved_direction: [4, 3] long (SLIP_DIRECTIONS);
        puddle_values: [3] float32 (PUDDLE_REWARDS).
    """

    width: int
    height: int
    cells: torch.Tensor
    next_state: torch.Tensor
    slip: float
    name: str = "custom"
    is_puddle: torch.Tensor = field(init=False)  # [S] bool, from cells
    moved_direction: torch.Tensor = field(init=False)  # [4, 3] long, SLIP_DIRECTIONS
    puddle_values: torch.Tensor = field(init=False)  # [3] float32, PUDDLE_REWARDS

    def __post_init__(self):
        # Derived constants, made once so the kernel allocates nothing per call.
        dev = self.next_state.device
        object.__setattr__(self, "is_puddle", self.cells == PUDDLE)
        object.__setattr__(self, "moved_direction", torch.tensor(SLIP_DIRECTIONS, device=dev))
        object.__setattr__(self, "puddle_values", torch.tensor(PUDDLE_REWARDS, device=dev))

    @staticmethod
    def from_cells(
        cells: np.ndarray,
        slip: float = 0.2,
        name: str = "custom",
        device: str | torch.device = "cpu",
    ) -> World:
        """Build a world from a [height, width] array of FREE/PUDDLE/WALL, row index = y."""
        if not 0.0 <= slip <= 1.0:
            raise ValueError(f"slip must be in [0, 1], got {slip}")
        cells = np.asarray(cells, dtype=np.int8)
        height, width = cells.shape
        flat = cells.reshape(-1)
        ys, xs = np.divmod(np.arange(width * height), width)
        nxt = np.empty((width * height, N_ACTIONS), dtype=np.int64)
        for a, (dx, dy) in enumerate(ACTION_DELTAS):
            tx, ty = xs + dx, ys + dy
            inside = (tx >= 0) & (tx < width) & (ty >= 0) & (ty < height)
            target = np.where(inside, ty.clip(0, height - 1) * width + tx.clip(0, width - 1), 0)
            blocked = ~inside | (flat[target] == WALL)
            nxt[:, a] = np.where(blocked, np.arange(width * height), target)
        return World(
            width,
            height,
            torch.as_tensor(flat, device=device),
            torch.as_tensor(nxt, device=device),
            float(slip),
            name,
        )

    @property
    def n_states(self) -> int:
        return self.width * self.height

    @property
    def device(self) -> torch.device:
        return self.next_state.device

    @property
    def is_wall(self) -> torch.Tensor:
        return self.cells == WALL

    def to(self, device: str | torch.device) -> World:
        return World(
            self.width,
            self.height,
            self.cells.to(device),
            self.next_state.to(device),
            self.slip,
            self.name,
        )

    def state(self, x: int, y: int) -> int:
        return y * self.width + x

    def xy(self, s: int) -> tuple[int, int]:
        return s % self.width, s // self.width

    def slip_probs(self) -> tuple[float, float, float]:
        """Probabilities of the intended and the two perpendicular directions."""
        return (1.0 - self.slip, self.slip / 2, self.slip / 2)

    def expected_puddle_reward(self) -> float:
        return float(np.dot(PUDDLE_REWARDS, PUDDLE_PROBS))


def transition(
    world: World, s: torch.Tensor, a: torch.Tensor, goal: torch.Tensor, u: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of the world for any batch of agents: the kernel (its twin of one agent,
    compiled by the fused engine: `world_step`).

    Args:
        s, a, goal: [...] long, the current state, the action and each agent's own goal state.
        u: [..., N_DRAWS] uniforms in [0, 1): u[..., 0] picks the slip branch and u[..., 1]
            the puddle reward. The draws come in from outside so that the env, the trainers
            and the tests share this one function.

    Returns:
        s_next: [...] long.
        rewards: [..., 2] float32, one column per REWARD_KINDS entry (goal, puddle); their
            sum is the scalar reward.
        terminated: [...] bool, the agent entered its own goal.
    """
    p_intended, p_side, _ = world.slip_probs()
    branch = (u[..., 0] >= p_intended).long() + (u[..., 0] >= p_intended + p_side).long()
    direction = world.moved_direction[a, branch]
    s_next = world.next_state[s, direction]
    terminated = s_next == goal
    low, mid, _ = PUDDLE_PROBS
    level = (u[..., 1] >= low).long() + (u[..., 1] >= low + mid).long()
    puddle_reward = world.puddle_values[level]
    rewards = torch.stack(
        [
            terminated.float() * GOAL_REWARD,
            torch.where(world.is_puddle[s_next], puddle_reward, 0.0),
        ],
        dim=-1,
    )
    return s_next, rewards, terminated


class WorldTables(NamedTuple):
    """`transition`'s tables for compiled code (`kernel_tables`), numpy arrays on the CPU."""

    next_state: np.ndarray
    """[S, 4] int64, World.next_state."""
    moved: np.ndarray
    """[4, 3] int64, World.moved_direction: the direction of each action's three branches."""
    is_puddle: np.ndarray
    """[S] bool."""
    puddle_values: np.ndarray
    """[3] float32, PUDDLE_REWARDS."""
    thresholds: np.ndarray
    """[4] float32: the uniforms `transition` compares in float32: intended, intended plus
    first side (the slip), then the two puddle levels."""
    goal_reward: np.float32


def kernel_tables(world: World) -> WorldTables:
    """`transition`'s tables for `world_step` (the fused engine's world)."""
    p_intended, p_side, _ = world.slip_probs()
    low, mid, _ = PUDDLE_PROBS
    thresholds = np.array([p_intended, p_intended + p_side, low, low + mid], dtype=np.float32)
    return WorldTables(
        world.next_state.cpu().numpy().astype(np.int64),
        world.moved_direction.cpu().numpy().astype(np.int64),
        world.is_puddle.cpu().numpy().astype(np.bool_),
        world.puddle_values.cpu().numpy().astype(np.float32),
        thresholds,
        np.float32(GOAL_REWARD),
    )


def world_step(tables: WorldTables, x, a, goal, u_slip, u_puddle):
    """`transition` for one agent on `kernel_tables(world)`: its twin, which the fused engine
    compiles (`kshare_torch.compiled.world_step`). The same comparisons in float32 and the
    same tables, so both give the same step for the same uniforms (tested).

    Returns (s_next, goal reward, puddle reward, terminated): the rewards in REWARD_KINDS
    order.
    """
    th = tables.thresholds
    branch = (1 if u_slip >= th[0] else 0) + (1 if u_slip >= th[1] else 0)
    s_next = tables.next_state[x, tables.moved[a, branch]]
    terminated = s_next == goal
    r_goal = tables.goal_reward if terminated else np.float32(0.0)
    r_puddle = np.float32(0.0)
    if tables.is_puddle[s_next]:
        level = (1 if u_puddle >= th[2] else 0) + (1 if u_puddle >= th[3] else 0)
        r_puddle = tables.puddle_values[level]
    return s_next, r_goal, r_puddle, terminated
