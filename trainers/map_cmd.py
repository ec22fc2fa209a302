"""`kshare map`: show a map, check an agent set on it and print each agent's optimal route."""

from __future__ import annotations

from envs.agents import parse_agents
from envs.maps import load_map, validate_agents
from kshare_torch.mdp import optimal_routes
from kshare_torch.plots import map_text, plot_map


def run_map(
    map: str = "puddle25", agents: str = "table1", out: str | None = None, slip: float = 0.2
) -> None:
    """Print the map and, per agent, its optimal greedy route (value iteration, gamma 0.95).

    Args:
        map: a shipped map name or a map file path.
        agents: an agent set name or 'sx,sy:gx,gy;...' (see envs.agents.parse_agents).
        out: where to save a PNG of the map with the routes; none if not given.
        slip: the slip probability of the world.
    """
    world = load_map(map, slip=slip)
    specs = parse_agents(agents)
    validate_agents(world, specs)
    print(map_text(world, specs))
    puddle = world.is_puddle.cpu().numpy()
    routes = []
    solved = optimal_routes(world, specs)
    for i, ((start, goal), (route, q)) in enumerate(zip(specs, solved, strict=True), start=1):
        g, s = world.state(*goal), world.state(*start)
        routes.append(route)
        reached = "reaches goal" if route[-1] == g else "does NOT reach goal"
        print(
            f"agent {i} {start}->{goal}: route {len(route) - 1} steps, {reached}, "
            f"{'puddle free' if not puddle[route].any() else 'crosses puddles'}, "
            f"optimal value {q[s].max():.3f}"
        )
    if out is not None:
        ax = plot_map(world, specs, routes)
        ax.figure.savefig(out, dpi=120, bbox_inches="tight")
        print(f"saved {out}")
