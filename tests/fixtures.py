"""Test fixtures: synthetic runs with the fields of a loaded run folder, and what the DQN
tests share.

`make_synthetic_run` builds a stand-in for `kshare_torch.runs.Run` whose gain curve has a
chosen shape, for the tests of the measures, claims, figures and report (and the examples
in their docstrings, run from the repository root). `TINY_MAP` (the `tiny_map` fixture of
tests/conftest.py), `DQN_MAZE_ARGS` and `random_updates` serve the DQN tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd


@dataclass
class SyntheticRun:
    """A stand-in with the fields of `kshare_torch.runs.Run`, for tests and examples."""

    path: Path
    config: dict
    trials: pd.DataFrame
    final: dict
    summary: dict = field(default_factory=dict)


def make_synthetic_run(
    n_runs: int = 4,
    n_agents: int = 8,
    n_trials: int = 100,
    final: float = 4.0,
    start: float = -2.0,
    tau: float = 20.0,
    noise: float = 0.3,
    coverage_tau: float = 10.0,
    imaginary_per_trial: int = 100,
    width: int = 6,
    height: int = 5,
    learner: str = "proposed",
    groups: list[int] | None = None,
    seed: int = 0,
    name: str = "synthetic",
    snapshot_trials: list[int] | None = None,
) -> SyntheticRun:
    """A run whose gain curve is start + (final - start)(1 - exp(-t / tau)) plus noise.

    `final`, `start`, `tau` may also be per-agent sequences. The final state holds random
    small Q-tables and visit counts of the documented shapes; `snapshot_trials` are three
    trials spread over the run unless given.
    """
    import torch

    rng = np.random.default_rng(seed)
    t = np.arange(n_trials)

    def per_agent(x):
        return np.broadcast_to(np.asarray(x, dtype=np.float64), (n_agents,))[None, :, None]

    f, s0, ta = per_agent(final), per_agent(start), per_agent(tau)
    g = (
        s0
        + (f - s0) * (1 - np.exp(-t / ta))
        + noise * rng.standard_normal((n_runs, n_agents, n_trials))
    )
    steps = np.maximum(1, (200.0 / np.maximum(g + 3.0, 0.5))).astype(np.int64)
    cov = np.broadcast_to(1 - np.exp(-(t + 1) / coverage_tau), g.shape)
    r, a, tt = np.meshgrid(np.arange(n_runs), np.arange(n_agents), t, indexing="ij")
    trials = pd.DataFrame(
        {
            "run": r.ravel(),
            "agent": a.ravel(),
            "trial": tt.ravel(),
            "steps": steps.ravel(),
            "return": (g * steps).ravel(),
            "gain": g.ravel(),
            "puddle_hits": np.zeros(g.size, dtype=np.int64),
            "reached_goal": np.ones(g.size, dtype=np.int64),
            "imaginary_steps": np.full(g.size, imaginary_per_trial, dtype=np.int64),
            "coverage": cov.ravel(),
        }
    )
    n_states = width * height
    snaps = (
        sorted({max(1, n_trials // 10), max(1, n_trials // 2), n_trials})
        if snapshot_trials is None
        else [int(t) for t in snapshot_trials]
    )
    gen = torch.Generator().manual_seed(seed)
    final_state = {
        "q": torch.rand(n_runs, n_agents, n_states, 4, generator=gen),
        "visits": torch.randint(0, 50, (n_runs, n_agents, n_states), generator=gen),
        "visits_at": torch.cumsum(
            torch.randint(0, 10, (n_runs, n_agents, len(snaps), n_states), generator=gen), dim=2
        ),
        "snapshot_trials": snaps,
        "model": {},
    }
    agents = [[0, 0, width - 1, height - 1] for _ in range(n_agents)]
    config = {
        "learner": learner,
        "runs": n_runs,
        "trials": n_trials,
        "seed": seed,
        "agents": agents,
        "groups": list(groups if groups is not None else range(n_agents)),
        "width": width,
        "height": height,
        "snapshot_trials": snaps,
        "gamma": 0.95,
        "epsilon": 0.1,
        "map": "synthetic",
        "slip": 0.2,
        "versions": {"kshare_torch": "0.1.0", "torch": "synthetic"},
    }
    summary = {
        "wall_seconds": 1.5,
        "ticks": int(steps.sum()),
        "real_steps": int(steps.sum()),
        "imaginary_steps": int(imaginary_per_trial * g.size),
        "complete": True,
    }
    return SyntheticRun(Path(name), config, trials, final_state, summary)


TINY_MAP = """\
.....
.~~~.
.....
"""
"""A 5 x 3 world with a row of three puddles in the middle."""

DQN_MAZE_ARGS = [
    "--map",
    "maze9",
    "--agents",
    "0,0:8,8;8,8:0,0;0,8:8,0",
    "--dqn.hidden",
    "8",
    "--no-progress",
]
"""`kshare run` flags of the DQN command-line tests: three agents on maze9, small networks."""


def random_updates(learner, n: int, steps: int, gen, keep=None) -> None:
    """`steps` updates of a `DQNLearner` on random minibatches for n networks of 15 states
    (rows `keep` of each minibatch when the learner holds only those); `gen` is a
    torch.Generator."""
    import torch

    for _ in range(steps):
        s = torch.randint(0, 15, (n, 8), generator=gen)
        a = torch.randint(0, 4, (n, 8), generator=gen)
        r = torch.randn(n, 8, generator=gen)
        s2 = torch.randint(0, 15, (n, 8), generator=gen)
        stop = torch.rand(n, 8, generator=gen) < 0.2
        w = torch.rand(n, 8, generator=gen) < 0.8
        batch = (s, a, r, s2, stop, w)
        learner.update(*(batch if keep is None else [x[keep] for x in batch]))
