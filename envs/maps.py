"""Map files: parse, load and check them against a set of agents.

A map is plain text, one character per cell: ``.`` free, ``~`` puddle, ``#`` wall. The top
line is the highest y, so a file reads like the plot; `parse_map` reverses the lines so that
row index = y.

Shipped maps (``envs/maps/*.txt``):

- ``puddle25``: our reconstruction of the paper's Fig. 2, which the text lacks. A 25 x 25
  world with a large central puddle (x 7..17, y 7..17, with ragged edges) and a puddle
  barrier that runs from that block down to the bottom edge at x 17..18. The central block
  cuts every straight start-goal line of Table 1 (the four diagonals and the two axes through
  (12, 12)), so every agent must detour around it. The barrier closes the lower-right
  corridor, which breaks the symmetry between the two 40-step routes of agent 1
  ((2, 2) -> (22, 22)): its best route runs up the left side and then right along the top
  ("along the upper left", Fig. 7). Starts and goals sit at least four cells from any puddle,
  so the best routes stay puddle free even with slip. `tests/test_maps.py` checks all of this
  by value iteration on the true MDP.
- ``maze9``: a 9 x 9 maze with walls and one puddle, for tests of walls; `MAZE9_AGENTS` gives
  agents for it.
- Sutton & Barto's chapter 8 mazes (2nd ed.), 9 x 6, run with ``--slip 0``: ``dyna_maze``
  (Figure 8.2, agents ``dyna_maze``), ``blocking_before`` and ``blocking_after`` (Figure 8.4,
  agents ``blocking``), ``shortcut_before`` and ``shortcut_after`` (Figure 8.5, agents
  ``shortcut``): the book's walls, start S and goal G, with the book's row 0 as the top line;
  ``dyna_maze_x2`` and ``dyna_maze_x3`` (Example 8.4: `scaled_cells`, agents of the same
  names).
  The world pays 200 at the goal where the book pays 1, so the book's kappa is 200 times
  smaller than the same bonus here.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from envs.world import FREE, PUDDLE, WALL, World

MAP_DIR = Path(__file__).with_name("maps")
MAP_NAMES: tuple[str, ...] = tuple(sorted(p.stem for p in MAP_DIR.glob("*.txt")))
"""Names of the shipped maps, usable in `load_map`."""
CELL_CHARS = {".": FREE, "~": PUDDLE, "#": WALL}
MAZE9_AGENTS = (((0, 0), (8, 8)), ((8, 8), (0, 0)))
"""Agents for the ``maze9`` map: corner to corner, both ways."""


class MapError(ValueError):
    """A map file or an agent set that cannot be used; the message names the problem."""


def parse_map(text: str, name: str = "custom") -> np.ndarray:
    """Cells of a map text as a [height, width] int8 array, row index = y.

    Raises MapError naming the problem and the 1-based line of the file. Trailing blank
    lines are ignored; any other blank line counts as a ragged line.
    """
    lines = [line.rstrip("\r") for line in text.split("\n")]
    while lines and lines[-1] == "":
        lines.pop()
    if not lines:
        raise MapError(f"map {name!r}: empty file (line 1): no cells")
    width = len(lines[0])
    rows = []
    for number, line in enumerate(lines, start=1):
        if len(line) != width:
            raise MapError(
                f"map {name!r}: ragged lines: line {number} has {len(line)} cells, "
                f"line 1 has {width}"
            )
        for column, char in enumerate(line, start=1):
            if char not in CELL_CHARS:
                raise MapError(
                    f"map {name!r}: unknown character {char!r} at line {number}, column "
                    f"{column}; use '.' free, '~' puddle, '#' wall"
                )
        rows.append([CELL_CHARS[c] for c in line])
    return np.array(rows[::-1], dtype=np.int8)


def load_map(
    name_or_path: str | Path = "puddle25", slip: float = 0.2, device: str | torch.device = "cpu"
) -> World:
    """A World from a shipped map name (see MAP_NAMES) or from a map file path."""
    key = str(name_or_path)
    if key in MAP_NAMES:
        path, name = MAP_DIR / f"{key}.txt", key
    else:
        path = Path(key)
        if not path.is_file():
            raise MapError(
                f"unknown map {key!r}: not a file and not one of the shipped maps {list(MAP_NAMES)}"
            )
        name = path.stem
    return World.from_cells(parse_map(path.read_text(), name), slip=slip, name=name, device=device)


def reachable(world: World, start: int) -> np.ndarray:
    """[S] bool: the states a sequence of moves can reach from `start` (puddles passable)."""
    nxt = world.next_state.cpu().numpy()
    seen = np.zeros(world.n_states, dtype=bool)
    seen[start] = True
    queue = deque([start])
    while queue:
        s = queue.popleft()
        for t in nxt[s]:
            if not seen[t]:
                seen[t] = True
                queue.append(int(t))
    return seen


def scaled_cells(cells: np.ndarray, factor: int) -> np.ndarray:
    """A map at `factor` times the resolution: each cell becomes a factor x factor block (the
    book's larger Dyna mazes of Example 8.4, shipped as ``dyna_maze_x2`` and ``_x3``)."""
    return np.kron(cells, np.ones((factor, factor), dtype=cells.dtype))


def scaled_cell(x: int, y: int, height: int, factor: int) -> tuple[int, int]:
    """Where cell (x, y) of a map `height` cells high lies at `factor` times the resolution:
    the block's top-left cell, as the book scales S and G (its rows count from the top)."""
    row = height - 1 - y  # the book's row, from the top
    return x * factor, height * factor - 1 - row * factor


def shortest_steps(world: World, start: int, goal: int) -> int | None:
    """The fewest moves from `start` to `goal` (None: unreachable). Every step of the world,
    slipped or not, is one move, so no trial from start to goal is shorter."""
    nxt = world.next_state.cpu().numpy()
    dist = {start: 0}
    queue = deque([start])
    while queue:
        s = queue.popleft()
        if s == goal:
            return dist[s]
        for t in nxt[s]:
            if int(t) not in dist:
                dist[int(t)] = dist[s] + 1
                queue.append(int(t))
    return None


def check_changed_map(
    world: World, base: World, agents: Sequence[tuple[tuple[int, int], tuple[int, int]]]
) -> None:
    """Raise MapError unless `world` can replace `base` in a run (`--world-change`): the same
    size, and every agent's start and goal a free cell in it."""
    if (world.width, world.height) != (base.width, base.height):
        raise MapError(
            f"map {world.name!r} is {world.width} x {world.height}, map {base.name!r} "
            f"{base.width} x {base.height}: the maps of a run must be the same size"
        )
    cells = world.cells.cpu().numpy()
    for number, (start, goal) in enumerate(agents, start=1):
        for what, (x, y) in (("start", start), ("goal", goal)):
            if cells[world.state(x, y)] != FREE:
                raise MapError(
                    f"agent {number}: {what} ({x}, {y}) is not a free cell of map {world.name!r}"
                )


def validate_agents(
    world: World, agents: Sequence[tuple[tuple[int, int], tuple[int, int]]]
) -> None:
    """Raise MapError naming the agent (1-based) and the problem if any agent is unusable.

    Problems: start or goal outside the grid, in a wall or in a puddle; start == goal; goal
    unreachable from start.
    """
    cells = world.cells.cpu().numpy()
    for number, (start, goal) in enumerate(agents, start=1):
        for what, (x, y) in (("start", start), ("goal", goal)):
            if not (0 <= x < world.width and 0 <= y < world.height):
                raise MapError(
                    f"agent {number}: {what} ({x}, {y}) is outside the {world.width} x "
                    f"{world.height} grid of map {world.name!r}"
                )
            kind = cells[world.state(x, y)]
            if kind == WALL:
                raise MapError(f"agent {number}: {what} ({x}, {y}) is in a wall")
            if kind == PUDDLE:
                raise MapError(f"agent {number}: {what} ({x}, {y}) is in a puddle")
        if tuple(start) == tuple(goal):
            raise MapError(f"agent {number}: start == goal {tuple(start)}")
        if not reachable(world, world.state(*start))[world.state(*goal)]:
            raise MapError(
                f"agent {number}: goal {tuple(goal)} is unreachable from start {tuple(start)}"
            )


def agent_tensors(
    world: World,
    agents: Sequence[tuple[tuple[int, int], tuple[int, int]]],
    device: str | torch.device | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(start [A], goal [A]) long state indices of `agents`, on `device` (default: world's)."""
    device = world.device if device is None else device
    start = torch.tensor([world.state(*s) for s, _ in agents], dtype=torch.long, device=device)
    goal = torch.tensor([world.state(*g) for _, g in agents], dtype=torch.long, device=device)
    return start, goal
