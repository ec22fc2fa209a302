"""Every learner, once: its module and what it is. The one place a learner is named.

The rest of the house asks the registry what a config's learner is (does it imagine, which
family batches it, which engines run it, may its agents live in separate processes, which
options apply to it), never tests a learner's name itself. A new learner is one module in
this package (its `Learner` subclass with its torch methods and its compiled pieces, see
`kshare_torch.learners.base`) and one line in `REGISTRY`.

Examples:
    >>> info_of("kshare").imagines, info_of("q").imagines
    (True, False)
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class LearnerInfo:
    """One registered learner: where it lives and how the rest of the house treats it."""

    plugin: str
    """module:Class of its `Learner` subclass."""
    family: str
    """Configs of one family (and equal trainers.engine.BATCH_FIELDS) share one batch."""
    description: str
    """What it is, in a few words (messages name it so)."""
    cost_per_step: Callable
    """cfg -> relative cost of one real step (a planning guess for balancing lanes)."""
    imagines: bool = False
    """Its rows imagine with probability 1 - p from a group model (so p applies to it)."""
    engines: tuple[str, ...] = ("torch", "fused")
    """Engines that run it: "torch" (trainers/engine.py), "fused" (trainers/fused/)."""
    modes: tuple[str, ...] = ("step", "trial")
    """Trial choices it supports (SPEC 4)."""
    selectable: bool = True
    """`--learner NAME` picks it (else a reading of another learner's does: `name_of`)."""
    step_sizes: tuple[str, ...] = ("constant",)
    """`--alpha-schedule` values it takes."""
    snapshots: bool = True
    """It keeps a Q-table that `--q-snapshot-trials` can copy."""
    shares_late: bool = False
    """Its group model can be exchanged every K > 1 ticks (`--share-every`)."""
    models: tuple[str, ...] = ("slot", "dense")
    """`--model` storages it runs with."""
    distributable: bool = False
    """Its agents may live in separate processes (`--nprocs`, torchrun)."""
    trains_alone: bool = False
    """A config of it is a batch of its own (its settings and runs are one tensor program)."""
    stands_in_for: tuple[str, ...] = ()
    """Case learners it may replace (`--case 6 --learner dqn`): the case keeps its agents and
    groups, and a case learner that does not imagine leaves it without a model (p = 1)."""
    stands_in_hint: str = ""
    """What to do instead when a case's learner is not one it stands in for."""
    settings: str = ""
    """The TrainConfig field that holds its own settings (validated with the config)."""
    label: str = ""
    """Suffix of a case's run-folder label (`case6-dqn`)."""
    takes_kappa: bool = False
    """`--kappa` (an exploration bonus on the planning reward) applies to it."""
    default_kappa: float = 0.0
    """Its `--kappa` when none is given."""
    takes_theta: bool = False
    """`--theta` (prioritized sweeping's queue threshold) applies to it."""
    shares: tuple[str, ...] = ("model",)
    """`--share` modes it runs (trainers.teams: experience and Q-values need a Q-table that
    only its own step writes)."""


SHARES = ("model", "experience", "q")
"""Every `--share` mode."""

REGISTRY: dict[str, LearnerInfo] = {
    "q": LearnerInfo(
        "kshare_torch.learners.kshare:KShare", "tabular", "Q-learning",
        lambda cfg: 1.0, step_sizes=("constant", "visits"), distributable=True,
        shares=SHARES,
    ),
    "kshare": LearnerInfo(
        "kshare_torch.learners.kshare:KShare", "tabular", "the proposed method",
        lambda cfg: 1 / cfg.p, imagines=True, step_sizes=("constant", "visits"),
        shares_late=True, distributable=True, takes_kappa=True, shares=SHARES,
    ),
    "kshare-bonus": LearnerInfo(
        "kshare_torch.learners.bonus:BonusKShare", "kshare-bonus",
        "the proposed method with an exploration bonus", lambda cfg: 1 / cfg.p,
        imagines=True, selectable=False, step_sizes=("constant", "visits"), shares_late=True,
        takes_kappa=True,
    ),
    "kshare-expected": LearnerInfo(
        "kshare_torch.learners.expected:ExpectedKShare", "expected",
        "the proposed method with the expected backup",
        lambda cfg: 2 / cfg.p, imagines=True, selectable=False,
        step_sizes=("constant", "visits"),
    ),
    "expected-sarsa": LearnerInfo(
        "kshare_torch.learners.expected_sarsa:ExpectedSarsa", "expected-sarsa",
        "expected SARSA with the proposed method's model", lambda cfg: 1 / cfg.p,
        imagines=True, step_sizes=("constant", "visits"), shares_late=True,
    ),
    "dyna": LearnerInfo(
        "kshare_torch.learners.dyna:DynaQ", "dyna", "Dyna-Q",
        lambda cfg: 1.0 + cfg.planning_steps / 4,
    ),
    "dyna-plus": LearnerInfo(
        "kshare_torch.learners.dyna_plus:DynaPlus", "dyna-plus", "Dyna-Q+",
        lambda cfg: 1.0 + cfg.planning_steps / 4, takes_kappa=True, default_kappa=1e-3,
    ),
    "prioritized": LearnerInfo(
        "kshare_torch.learners.prioritized:PrioritizedSweeping", "prioritized",
        "prioritized sweeping", lambda cfg: 1.0 + 2 * cfg.planning_steps, takes_theta=True,
    ),
    "prioritized-expected": LearnerInfo(
        "kshare_torch.learners.prioritized:ExpectedPrioritizedSweeping",
        "prioritized-expected", "prioritized sweeping with the expected backup",
        lambda cfg: 1.0 + 3 * cfg.planning_steps, selectable=False, takes_theta=True,
    ),
    "dqn": LearnerInfo(
        "kshare_torch.learners.dqn:DQN", "dqn", "DQN", lambda cfg: 50.0 / cfg.p,
        imagines=True, modes=("step",), snapshots=False, models=("slot",), trains_alone=True,
        stands_in_for=("q", "kshare"), label="-dqn", settings="dqn",
        stands_in_hint="the network learns from replay, not from planning sweeps; use --case "
        "1 for neural Q-learning without a model, or a case 3-9 for the shared model",
    ),
}  # fmt: skip
"""Every learner, by the name `name_of(cfg)` gives it."""

READINGS = {
    ("kshare", "expected"): "kshare-expected",
    ("prioritized", "expected"): "prioritized-expected",
}
"""(learner, --backup) pairs that name another registry entry."""
BONUS_READINGS = {"kshare": "kshare-bonus"}
"""Learners whose exploration bonus (`--kappa` > 0) is another registry entry."""


def name_of(cfg) -> str:
    """The registry name of a config's learner: its `learner`, or the entry its reading of the
    update names (`backup = "expected"`: kshare-expected; `kappa > 0`: kshare-bonus)."""
    name = READINGS.get((cfg.learner, getattr(cfg, "backup", "sample")), cfg.learner)
    if (getattr(cfg, "kappa", None) or 0) > 0:
        name = BONUS_READINGS.get(name, name)
    return name


def info(cfg) -> LearnerInfo:
    """The registry entry of a config's learner."""
    return REGISTRY[name_of(cfg)]


def info_of(name: str) -> LearnerInfo:
    return REGISTRY[name]


def selectable() -> tuple[str, ...]:
    """The names `--learner` takes."""
    return tuple(k for k, v in REGISTRY.items() if v.selectable)


def learner_class(name: str):
    """The `Learner` subclass of a registry name (its module is imported here, on demand)."""
    module, cls = REGISTRY[name].plugin.split(":")
    return getattr(importlib.import_module(module), cls)


def make(batch):
    """The learner of a batch (all its configs are of one family)."""
    return learner_class(name_of(batch.cfg))(batch)


def fused_reason(cfg) -> str | None:
    """Why the fused engine cannot run a config, or None when it can: the one answer that the
    config's engine choice (`--engine auto`, `--engine fused`) and the fused engine use."""
    name = name_of(cfg)
    if "fused" not in REGISTRY[name].engines:
        runs = ", ".join(k for k, v in REGISTRY.items() if "fused" in v.engines)
        return f"the fused engine runs the learners {runs}"
    if not str(cfg.device).startswith("cpu"):
        return "the fused engine runs on the CPU"
    return learner_class(name).fused_reason(cfg)
