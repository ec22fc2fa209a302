"""Pictures of a map: a matplotlib plot and a text rendering (Agg backend, no screen)."""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap  # noqa: E402

from envs.world import FREE, PUDDLE, WALL, World  # noqa: E402

CELL_TEXT = {FREE: ".", PUDDLE: "~", WALL: "#"}
CELL_COLOURS = ListedColormap(["#f4f1e8", "#3b6ea8", "#333333"])  # FREE, PUDDLE, WALL
AGENT_MARKS = "123456789ABCDEFGHIJKLMNOPQRSTUVWXYZ"


def _grid(world: World) -> np.ndarray:
    """[height, width] cell kinds, row index = y."""
    return world.cells.cpu().numpy().reshape(world.height, world.width)


def map_text(world: World, agents: Sequence | None = None) -> str:
    """The map as text, top line the highest y.

    With agents, agent i's start shows its mark (1..9, then A..Z; '*' where several agents
    start) and its goal the lower-case letter of its number ('a' for agent 1) unless a start
    already marks that cell (in Table 1 every goal is another agent's start).
    """
    rows = [[CELL_TEXT[int(c)] for c in row] for row in _grid(world)]
    marks: dict[tuple[int, int], str] = {}
    agents = list(agents or ())
    for i, (start, _) in enumerate(agents):
        mark = AGENT_MARKS[i % len(AGENT_MARKS)]
        marks[tuple(start)] = "*" if tuple(start) in marks else mark
    for i, (_, goal) in enumerate(agents):
        marks.setdefault(tuple(goal), "abcdefghijklmnopqrstuvwxyz"[i % 26])
    for (x, y), mark in marks.items():
        rows[y][x] = mark
    return "\n".join("".join(row) for row in rows[::-1])


def plot_map(
    world: World,
    agents: Sequence | None = None,
    routes: Sequence[Sequence[int]] | None = None,
    ax=None,
):
    """Plot cells (free, puddle, wall), starts as circles, goals as stars, routes as lines.

    routes: one list of state indices per agent (e.g. `envs.mdp.greedy_route`).
    Returns the matplotlib Axes.
    """
    if ax is None:
        _, ax = plt.subplots(figsize=(6, 6))
    ax.imshow(
        _grid(world), origin="lower", cmap=CELL_COLOURS, vmin=0, vmax=2, interpolation="nearest"
    )
    colours = plt.get_cmap("tab10")
    for i, route in enumerate(routes or ()):
        xy = np.array([world.xy(int(s)) for s in route])
        ax.plot(xy[:, 0], xy[:, 1], "-", color=colours(i % 10), lw=2, alpha=0.8)
    for i, (start, goal) in enumerate(agents or ()):
        c = colours(i % 10)
        ax.plot(*start, "o", color=c, ms=10, mec="k")
        ax.plot(*goal, "*", color=c, ms=14, mec="k")
        ax.annotate(str(i + 1), start, ha="center", va="center", fontsize=7)
    ax.set_xlim(-0.5, world.width - 0.5)
    ax.set_ylim(-0.5, world.height - 0.5)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(world.name)
    return ax
