"""Learners as plug-ins of the one engine (trainers/engine.py).

The engine owns the tick (SPEC 4): the uniforms, the real/imaginary choice and the rollouts,
the world kernel, known goals, visits and the trial records, compaction, checkpoints and the
results. A learner owns its value function and its model, and fills in five steps of the tick:

    values(state, x, rx)     [n, 4] the action values epsilon-greedy acts on (x: the states,
                             rx = row * S + x)
    imagine(state, qi, u)    an imaginary step of the rows' models (learners that imagine)
    learn(state, step)       the value updates of one tick; returns the planning updates per row
    observe(state, step)     the model updates from the real rows
    coverage(state)          [n] share of (s, a) pairs in each row's model

plus `export(member, state)` (its part of final.pt: "q", "model" and any other entries),
`state_dict` / `load_state_dict` (its part of a checkpoint), `check()` (at syncs),
`summary()` (its entries of summary.json) and `row_state()` (per-row vectors the engine keeps
in its state, so that compaction moves them with the rows). `state` is the engine's per-row
TensorDict of the rows that act (see engine.ROW_KEYS), and `step` a `Step`.

A new learner is one module with a `Learner` subclass and one line in `REGISTRY`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class LearnerInfo:
    """One registered learner: where its plug-in lives and how the rest of the house treats
    it (cases, batches, the cost estimate, validation)."""

    plugin: str
    """module:Class of the plug-in."""
    family: str
    """Configs of one family (and equal engine.BATCH_FIELDS) share one batch."""
    engines: tuple[str, ...]
    """Engines that run it: "torch" (trainers/engine.py), "fused" (trainers/fused/)."""
    modes: tuple[str, ...]
    """Trial choices it supports (SPEC 4: "step", "trial")."""
    cost_per_step: Callable
    """cfg -> relative cost of one real step (planning guess for balancing lanes)."""
    imagines: bool = False
    """Its rows imagine with probability 1 - p (so p applies to it)."""


REGISTRY: dict[str, LearnerInfo] = {
    "q": LearnerInfo("kshare_torch.learners.kshare:KShare", "tabular", ("torch", "fused"),
                     ("step", "trial"), lambda cfg: 1.0),
    "kshare": LearnerInfo("kshare_torch.learners.kshare:KShare", "tabular", ("torch", "fused"),
                          ("step", "trial"), lambda cfg: 1 / cfg.p, imagines=True),
    "kshare-expected": LearnerInfo("kshare_torch.learners.expected:ExpectedKShare", "expected",
                                   ("torch", "fused"), ("step", "trial"), lambda cfg: 2 / cfg.p,
                                   imagines=True),
    "dyna": LearnerInfo("kshare_torch.learners.dyna:DynaQ", "dyna", ("torch", "fused"),
                        ("step", "trial"), lambda cfg: 1.0 + cfg.planning_steps / 4),
    "dqn": LearnerInfo("kshare_torch.learners.dqn:DQN", "dqn", ("torch", "fused"), ("step",),
                       lambda cfg: 50.0 / cfg.p, imagines=True),
}  # fmt: skip
"""Every learner, by the name `plugin_name(cfg)` gives it."""


def plugin_name(cfg) -> str:
    """The registry name of a config's learner: its `learner`, with the backup reading of the
    proposed method (`backup = "expected"`: kshare_torch/learners/expected.py)."""
    if cfg.learner == "kshare" and getattr(cfg, "backup", "sample") == "expected":
        return "kshare-expected"
    return cfg.learner


def info(cfg) -> LearnerInfo:
    return REGISTRY[plugin_name(cfg)]


def make(batch):
    """The plug-in of a batch (all its configs are of one family)."""
    module, name = info(batch.cfg).plugin.split(":")
    return getattr(importlib.import_module(module), name)(batch)
