"""CHAPTER8.md and its figures: the chapter 8 study's run folders (trainers/studies/chapter8.py)
read as Sutton & Barto's Figures 8.2, 8.4, 8.5 and Example 8.4, with 95% bands over runs.

The numbers are `kshare_torch.analysis.chapter8`'s; the intervals are percentile bootstraps
over runs (`analysis.stats`), and run i of every arm shares its random streams, so the
differences are paired by run.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from envs.agents import AGENT_SETS
from envs.maps import load_map, shortest_steps
from kshare_torch.analysis import chapter8 as numbers
from kshare_torch.analysis import stats
from kshare_torch.report import layout
from kshare_torch.report import markdown as md
from kshare_torch.runs import load_run

LEARNER_WORDS = {"dyna": "Dyna-Q", "dyna-plus": "Dyna-Q+", "prioritized": "prioritized sweeping"}
CHANGES = {"fig8_4": ("blocking", 1000, 3000), "fig8_5": ("shortcut", 3000, 6000)}
"""Figure -> (maze, the step of the change, the real-step budget), as the study runs them."""


def _maze(agents: str, map_name: str | None = None):
    """(world, start, goal, fewest moves) of a shipped maze (`map_name`, default the agent
    set's name) and its agent set."""
    world = load_map(map_name or agents, slip=0.0)
    ((start, goal),) = AGENT_SETS[agents]
    s, g = world.state(*start), world.state(*goal)
    return world, s, g, shortest_steps(world, s, g)


def chapter8_numbers(root: Path) -> dict:
    """Every number of the report from the run folders under root: curves and per-run values."""
    out: dict = {"fig8_2": {}, "fig8_4": {}, "fig8_5": {}, "ex8_4": {}}
    for n in (0, 5, 50):
        out["fig8_2"][n] = numbers.steps_per_episode(load_run(root / f"fig8_2/n{n}").trials)
    for fig, (_, _, steps) in CHANGES.items():
        for learner in ("dyna", "dyna-plus"):
            trials = load_run(root / f"{fig}/{learner}").trials
            out[fig][learner] = numbers.cumulative_goals(trials, steps)
    for factor in (1, 2, 3):
        maze = "dyna_maze" if factor == 1 else f"dyna_maze_x{factor}"
        world, s, g, fewest = _maze(maze)
        size = int((~world.is_wall).sum())
        for learner in ("dyna", "prioritized"):
            run = load_run(root / f"ex8_4/x{factor}/{learner}")
            q_at = run.final["q_at"][:, 0].numpy()
            moves = int(numbers.PATH_TOLERANCE * fewest)
            updates, censored = numbers.updates_until_optimal(
                run.trials, q_at, run.final["q_snapshot_trials"], world, s, g, moves,
                real_updates=learner == "dyna",
            )  # fmt: skip
            out["ex8_4"][(size, learner)] = (updates, censored)
    return out


def save_figures(nums: dict, out_dir: Path, dpi: int = 110) -> dict[str, Path]:
    """The study's four figures into out_dir; stem -> path."""
    from kshare_torch.report import figures  # matplotlib loads only when figures are drawn

    plt = figures.plt
    paths = {}
    stems = layout.CHAPTER8_FIGURES

    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for n, curves in nums["fig8_2"].items():
        episodes = np.arange(1, curves.shape[1] + 1)
        figures._band(ax, episodes[1:], curves[:, 1:], f"{n} planning steps")
    ax.set(xlabel="episode", ylabel="steps per episode", ylim=(0, 800),
           title="Figure 8.2: Dyna-Q on the Dyna maze")  # fmt: skip
    ax.legend()
    fig.tight_layout()
    paths[stems["fig8_2"]] = figures.save(fig, out_dir / layout.png(stems["fig8_2"]), dpi)

    for key, title in (("fig8_4", "Figure 8.4: the blocking maze"),
                       ("fig8_5", "Figure 8.5: the shortcut maze")):  # fmt: skip
        fig, ax = plt.subplots(figsize=(5.5, 3.6))
        _, change, steps = CHANGES[key]
        for learner, curves in nums[key].items():
            figures._band(ax, np.arange(steps + 1), curves, LEARNER_WORDS[learner])
        ax.axvline(change, color="grey", lw=0.8, ls="--")
        ax.set(xlabel="time steps", ylabel="cumulative reward (goals)", title=title)
        ax.legend()
        fig.tight_layout()
        paths[stems[key]] = figures.save(fig, out_dir / layout.png(stems[key]), dpi)

    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for learner in ("dyna", "prioritized"):
        sizes = sorted(s for s, lr in nums["ex8_4"] if lr == learner)
        est = [stats.bootstrap_ci(nums["ex8_4"][(s, learner)][0]) for s in sizes]
        mean = np.array([e[0] for e in est])
        err = np.array([[e[0] - e[1] for e in est], [e[2] - e[0] for e in est]])
        ax.errorbar(sizes, mean, yerr=err, marker="o", capsize=3, label=LEARNER_WORDS[learner])
    ax.set(xscale="log", yscale="log", xlabel="free states", ylabel="updates until optimal",
           title="Example 8.4: prioritized sweeping against Dyna-Q")  # fmt: skip
    ax.legend()
    fig.tight_layout()
    paths[stems["ex8_4"]] = figures.save(fig, out_dir / layout.png(stems["ex8_4"]), dpi)
    return paths


def chapter8_reading(nums: dict) -> list[str]:
    """One line per comparison the book's figures make, computed from the runs."""
    lines = []
    c = nums["fig8_2"]
    lines.append(
        "Figure 8.2: steps in episode 2 for n = 0, 5, 50: "
        + ", ".join(md.boot(c[n][:, 1], 0) for n in (0, 5, 50))
        + "; mean steps per episode over the last 10: "
        + ", ".join(md.boot(c[n][:, -10:].mean(1), 1) for n in (0, 5, 50))
        + f" (the shortest path is {_maze('dyna_maze')[3]})."
    )
    for key in ("fig8_4", "fig8_5"):
        _, change, steps = CHANGES[key]
        after = {lr: v[:, steps] - v[:, change] for lr, v in nums[key].items()}
        diff = stats.bootstrap_diff_ci(after["dyna-plus"], after["dyna"])
        lines.append(
            f"Figure {key[3]}.{key[5]}: goals in the {steps - change} steps after the change, "
            f"Dyna-Q {md.boot(after['dyna'], 1)}, Dyna-Q+ {md.boot(after['dyna-plus'], 1)}; "
            f"Dyna-Q+ minus Dyna-Q {md.ci(*diff, digits=1)} (paired by run); goals before it: "
            + ", ".join(
                f"{LEARNER_WORDS[lr]} {md.boot(v[:, change], 1)}" for lr, v in nums[key].items()
            )  # fmt: skip
            + "."
        )
        last = {lr: v[:, steps] - v[:, steps - 1000] for lr, v in nums[key].items()}
        lines.append(
            f"Figure {key[3]}.{key[5]}: goals in the last 1000 steps, "
            + ", ".join(f"{LEARNER_WORDS[lr]} {md.boot(v, 1)}" for lr, v in last.items())
            + f" (at most {1000 / _fewest(key, 'after'):.0f} on the shortest path after the "
            f"change, {_fewest(key, 'after')} moves; {_fewest(key, 'before')} before it)."
        )
    parts = []
    for size in sorted({s for s, _ in nums["ex8_4"]}):
        d, dc = nums["ex8_4"][(size, "dyna")]
        p, pc = nums["ex8_4"][(size, "prioritized")]
        parts.append(
            f"{size} states: Dyna-Q {md.boot(d, 0)} ({int(dc.sum())} censored), prioritized "
            f"{md.boot(p, 0)} ({int(pc.sum())} censored), ratio "
            f"{md.ci(*_ratio(nums, size), digits=2)}"
        )
    lines.append("Example 8.4, updates until the greedy path is optimal: " + "; ".join(parts) + ".")
    return lines


def _fewest(key: str, when: str) -> int:
    """The fewest moves from S to G in a changing maze's map before or after the change."""
    maze = CHANGES[key][0]
    return _maze(maze, f"{maze}_{when}")[3]


def _ratio(nums: dict, size: int) -> tuple[float, float, float]:
    """Dyna-Q's updates over prioritized sweeping's at one size: the geometric mean over
    runs, with its 95% interval."""
    d, p = nums["ex8_4"][(size, "dyna")][0], nums["ex8_4"][(size, "prioritized")][0]
    return tuple(float(np.exp(v)) for v in stats.bootstrap_ci(np.log(d) - np.log(p)))


def against_the_book(nums: dict) -> list[str]:
    """Where the runs' shapes meet Sutton & Barto's figures and where they part, each
    comparison computed from the runs."""
    c = nums["fig8_2"]
    order = [c[n][:, 1].mean() for n in (0, 5, 50)]
    _, change, steps = CHANGES["fig8_4"]
    after = {lr: v[:, steps] - v[:, change] for lr, v in nums["fig8_4"].items()}
    recovers = (
        stats.interval_direction(stats.bootstrap_diff_ci(after["dyna-plus"], after["dyna"])) > 0
    )
    stuck_runs = nums["fig8_4"]["dyna"][:, steps] - nums["fig8_4"]["dyna"][:, steps - 1000]
    stuck = int((stuck_runs == 0).sum())
    short = nums["fig8_5"]
    pace = {lr: 1000 / max(float((v[:, -1] - v[:, -1001]).mean()), 1e-9) for lr, v in short.items()}
    old = _fewest("fig8_5", "before")
    ratios = {s: _ratio(nums, s) for s in sorted({s for s, _ in nums["ex8_4"]})}
    sizes = list(ratios)
    takes = pace["dyna"] >= old > pace["dyna-plus"]
    return [
        "- Figure 8.2: more planning steps, shorter second episodes "
        + ("(as in the book)" if order[0] > order[1] > order[2] else "(NOT as in the book)")
        + f"; every curve ends a few steps above the shortest path ({_maze('dyna_maze')[3]}), "
        "as epsilon = 0.1 explores in every episode.",
        "- Figure 8.4: after the wall moves, Dyna-Q+ reaches the goal more often than Dyna-Q "
        + ("(separated, as in the book)" if recovers else "(NOT separated)")
        + f". Here Dyna-Q reaches no goal in the last 1000 steps in {stuck} of {len(stuck_runs)} "
        "runs, where the book's average Dyna-Q recovers, more slowly. In a stuck run the "
        "cells behind the wall keep small positive values (planning keeps gamma times the best "
        "neighbour's, so a closed loop fades only geometrically), while the actions never "
        "tried at the new gap stay at 0, below them: only epsilon's random moves find it.",
        f"- Figure 8.5: over the last 1000 steps Dyna-Q takes {pace['dyna']:.1f} steps per "
        f"goal and Dyna-Q+ {pace['dyna-plus']:.1f}; the old shortest path is {old} moves, so "
        + (
            "Dyna-Q never takes the shortcut and Dyna-Q+ does, as in the book"
            if takes
            else "the book's reading does NOT hold"
        )  # fmt: skip
        + ". The book's kappa multiplies a reward of 1; it is scaled here by the goal's 200.",
        "- Example 8.4: prioritized sweeping needs fewer updates at every size "
        + ("(as in the book)" if all(r[1] > 1 for r in ratios.values()) else "(NOT at every size)")
        + f", {ratios[sizes[0]][0]:.1f}x at {sizes[0]} states and {ratios[sizes[-1]][0]:.1f}x "
        f"at {sizes[-1]} (geometric means over runs). The book's gap widens with the maze's "
        "size, up to 6,016 states; here the mazes stop at 3x the resolution, and 'optimal' is "
        f"a greedy path within {numbers.PATH_TOLERANCE:g} times the fewest moves, checked "
        "after each episode, so a count includes the rest of the episode in which the path "
        "became optimal.",
    ]


def write_chapter8(root: Path) -> tuple[Path, list[str]]:
    """Figures and CHAPTER8.md of a chapter 8 study folder; returns (its path, the reading)."""
    settings = json.loads((root / layout.CHAPTER8_JSON).read_text())
    nums = chapter8_numbers(root)
    figs = save_figures(nums, root)
    lines = chapter8_reading(nums)
    text = [
        "# Sutton & Barto, chapter 8, with this library's learners",
        "",
        f"{settings['runs']} runs per arm, one agent per run, no slips, gamma 0.95, epsilon 0.1, "
        "no step cap; the goal pays 200 where the book's pays 1, so the book's kappa is "
        f"multiplied by {settings['kappa_scale']:g} (cumulative reward is counted in goals). "
        "Bands and intervals: 95% percentile bootstrap over runs. Arms: "
        + "; ".join(
            f"`{k}` {v['learner']} alpha {v['alpha']} n {v['planning_steps']}"
            + (f" kappa {v['kappa']:g}" if v["kappa"] else "")
            for k, v in settings["folders"].items()
        )  # fmt: skip
        + ".",
        "",
        *[f"- {line}" for line in lines],
        "",
        "## Against the book",
        "",
        *against_the_book(nums),
        "",
        *[md.image(stem, layout.png(stem)) for stem in figs],
        "",
    ]
    path = root / layout.CHAPTER8_MD
    path.write_text("\n".join(text), encoding="utf-8")
    return path, lines
