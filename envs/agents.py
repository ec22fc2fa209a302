"""The paper's agents as data: each agent is a ((start_x, start_y), (goal_x, goal_y)) pair."""

from __future__ import annotations

Cell = tuple[int, int]
AgentSpec = tuple[Cell, Cell]

TABLE1: tuple[AgentSpec, ...] = (
    ((2, 2), (22, 22)),
    ((22, 22), (2, 2)),
    ((2, 22), (22, 2)),
    ((22, 2), (2, 22)),
    ((22, 12), (2, 12)),
    ((2, 12), (22, 12)),
    ((12, 2), (12, 22)),
    ((12, 22), (12, 2)),
)
"""Table 1: the eight agents of cases 1-6."""

AGENT_SETS: dict[str, tuple[AgentSpec, ...]] = {
    "table1": TABLE1,
    # Table 4.
    "case7": (((2, 2), (22, 22)), ((2, 2), (22, 22))),
    "case8": (((2, 2), (22, 22)), ((22, 22), (2, 2))),
    "case9": TABLE1[:4],
    # Four agents with one task (the what-to-share study's set-up b).
    "one_task4": (((2, 2), (22, 22)),) * 4,
    # Sutton & Barto (2nd ed.), chapter 8: one agent, S to G (envs/maps.py names the maps).
    "dyna_maze": (((0, 3), (8, 5)),),
    "dyna_maze_x2": (((0, 7), (16, 11)),),  # envs.maps.scaled_cell of S and G
    "dyna_maze_x3": (((0, 11), (24, 17)),),
    "blocking": (((3, 0), (8, 5)),),
    "shortcut": (((3, 0), (8, 5)),),
}


def parse_agents(text: str) -> tuple[AgentSpec, ...]:
    """Agents from a name in AGENT_SETS or from 'sx,sy:gx,gy;sx,sy:gx,gy;...'."""
    if text in AGENT_SETS:
        return AGENT_SETS[text]
    agents = []
    try:
        for item in text.split(";"):
            start, goal = item.split(":")
            sx, sy = (int(v) for v in start.split(","))
            gx, gy = (int(v) for v in goal.split(","))
            agents.append(((sx, sy), (gx, gy)))
    except ValueError:
        raise ValueError(
            f"agents {text!r}: give one of {sorted(AGENT_SETS)} or a list like "
            "'2,2:22,22;22,22:2,2' (start x,y : goal x,y, agents separated by ';')"
        ) from None
    return tuple(agents)
