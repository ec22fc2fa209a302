"""The DQN experiment (`kshare dqn-experiment`): does sharing the model speed up the neural
learner? Claims 1 and 3 of SPEC 6 for DQN.

This module builds the three configs (`experiment_configs`) and trains them
(`dqn_experiment`, through `trainers.run.train_dqn`); the analysis, DQN.md and the figure,
is `kshare_torch.report.dqn_experiment.dqn_report`, and the command `kshare dqn-experiment`
is trainers/cli.py's. docs/dqn.md describes the experiment and its results.
"""

from __future__ import annotations

from pathlib import Path

from kshare_torch.report.dqn_experiment import dqn_report
from kshare_torch.report.layout import SMALL_MAP_FILE
from trainers.config import ConfigError, ResolvedConfig, dqn_config
from trainers.run import train_dqn

SMALL_MAP = """\
...........
...........
...........
...~~~~~...
...~~~~~...
...~~~~~...
...~~~~~...
...~~~~~...
...........
...........
...........
"""
"""An 11 x 11 puddle world: Fig. 2 scaled down (a central puddle block cuts every straight
start-goal line of the eight agents below; each agent has a puddle-free detour)."""

SMALL_AGENTS = "1,1:9,9;9,9:1,1;1,9:9,1;9,1:1,9;9,5:1,5;1,5:9,5;5,1:5,9;5,9:5,1"
"""Table 1 scaled to 11 x 11: corners (1,1), (9,9), (1,9), (9,1) and edge midpoints."""

EXPERIMENT_CASES = {
    "dqn_q": dict(p=1.0, groups="none"),
    "dqn_model": dict(groups="none"),
    "dqn_shared": dict(groups="all"),
}
"""Neural Q-learning without a model (p = 1), with the model alone, with the model shared:
the config fields of each of kshare_torch.report.dqn_experiment.CASES (the names the report
reads)."""

WORLDS = ("small11", "puddle25")
"""The experiment's worlds: small11 (SMALL_MAP, SMALL_AGENTS, step cap 500) or puddle25
(the paper's world, Table 1's agents, step cap 5000)."""


def experiment_configs(
    runs: int = 4,
    trials: int = 60,
    out: str | Path = "results-dqn",
    quick: bool = False,
    device: str = "cpu",
    world: str = "small11",
    **overrides,
) -> dict[str, ResolvedConfig]:
    """The experiment's three configs by case name (EXPERIMENT_CASES); writes small11.txt
    into `out` for the small world. `quick`: 2 runs x 15 trials, step cap 200."""
    if world not in WORLDS:
        raise ConfigError(f"--world {world!r}: choose one of {', '.join(WORLDS)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if world == "small11":
        map_path = out / SMALL_MAP_FILE
        map_path.write_text(SMALL_MAP)
        base = dict(map=str(map_path), agents=SMALL_AGENTS, step_cap=500)
    else:
        base = dict(map="puddle25", agents="table1", step_cap=5000)
    base.update(runs=runs, trials=trials, device=device)
    if quick:
        base.update(runs=2, trials=15, step_cap=200)
    base.update(overrides)
    return {name: dqn_config(**{**base, **extra}) for name, extra in EXPERIMENT_CASES.items()}


def dqn_experiment(
    runs: int = 4,
    trials: int = 60,
    out: str | Path = "results-dqn",
    quick: bool = False,
    device: str = "cpu",
    world: str = "small11",
    **overrides,
) -> Path:
    """Claims 1 and 3 of SPEC 6 for the DQN learner; writes run folders, DQN.md, a figure.

    World (`world`): small11, the 11 x 11 SMALL_MAP with the eight SMALL_AGENTS and a step
    cap of 500, or puddle25 with Table 1's agents and the step cap of 5000 (its early trials
    cost far more CPU). `quick`: 2 runs x 15 trials, step cap 200. `overrides`: any
    TrainConfig or DQNSettings field for all three cases (e.g. step_cap=100, train_every=1).
    """
    out = Path(out)
    for name, cfg in experiment_configs(
        runs, trials, out, quick, device, world, **overrides
    ).items():
        train_dqn(cfg, out / name)
    return dqn_report(out)
