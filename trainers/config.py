"""The trainer's one frozen config, the paper's cases as presets, and their validation."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

import torch

from envs.agents import AgentSpec, parse_agents


class ConfigError(ValueError):
    """A config value that cannot work; the message names the field and the fix."""


CASES: dict[int, dict[str, str]] = {
    1: {"learner": "q", "agents": "table1", "groups": "none"},
    2: {"learner": "dyna", "agents": "table1", "groups": "none"},
    3: {"learner": "kshare", "agents": "table1", "groups": "none"},
    4: {"learner": "kshare", "agents": "table1", "groups": "1,2;3,4;5,6;7,8"},
    5: {"learner": "kshare", "agents": "table1", "groups": "1,2,3,4;5,6,7,8"},
    6: {"learner": "kshare", "agents": "table1", "groups": "all"},
    7: {"learner": "kshare", "agents": "case7", "groups": "all"},
    8: {"learner": "kshare", "agents": "case8", "groups": "all"},
    9: {"learner": "kshare", "agents": "case9", "groups": "all"},
}
"""SPEC 2 / Tables 2 and 4: the learner, the agents and the sharing groups of each case."""


@dataclass(frozen=True)
class TrainConfig:
    """One experiment: R independent runs of A agents, all trained in one tensor batch."""

    case: int | None = None
    """A paper case 1-9 (SPEC 2): sets learner, agents and groups unless those are given."""
    learner: Literal["q", "dyna", "kshare"] | None = None
    """q: Q-learning; dyna: Dyna-Q; kshare: the proposed method (default: the case's, or kshare)."""
    agents: str | None = None
    """Agent set (table1, case7, case8, case9) or 'sx,sy:gx,gy;...' (default: the case's)."""
    groups: str | None = None
    """Sharing groups: none (each agent alone), all, or 1-based agent numbers like '1,2;3,4'."""
    map: str = "puddle25"
    """A shipped map name (puddle25, maze9) or the path of a map file."""
    slip: float = 0.2
    """Probability that a move slips to one of the two perpendicular directions (0.1 each)."""
    runs: int = 8
    """Independent runs, batched together."""
    trials: int = 100
    """Real trials each agent completes (the budget T)."""
    seed: int = 0
    """Seed of the counter-based random streams."""
    first_run: int = 0
    """Index of the first run: --first-run 5 --runs 1 replays run 5 of a sweep exactly."""
    mode: Literal["step", "trial"] = "step"
    """step: each step is real w.p. p, else one step of an imaginary rollout; trial: per trial."""
    p: float = 1 / 11
    """Probability of a real step (or trial). 1/11 matches Dyna-Q's 10 planning updates."""
    alpha: float = 0.5
    """Learning rate (Table 3)."""
    gamma: float = 0.95
    """Discount rate (Table 3)."""
    eta: float = 0.9
    """Model learning rate of the reward averages, eq. 4 (Table 3)."""
    epsilon: float = 0.1
    """Exploration rate of the epsilon-greedy policy (Table 3)."""
    horizon: int = 50
    """H: steps per imaginary rollout in step mode."""
    step_cap: int = 5000
    """Steps after which a trial (real or imaginary) is cut off; it still counts as a trial."""
    planning_steps: int = 10
    """Dyna-Q's planning updates per real step."""
    model: Literal["slot", "dense"] = "slot"
    """Model storage: slot keeps at most model_slots successors per (s, a); dense the full table."""
    model_slots: int = 4
    """Successors kept per (s, a) by the slot model (a move here reaches at most 3 cells)."""
    snapshot_trials: tuple[int, ...] = ()
    """Trials at which visit counts are snapshot (Fig. 13). Default: 5%, 20% and 100% of trials."""
    device: str = "cpu"
    """Torch device: cpu or cuda."""

    def resolved(self) -> TrainConfig:
        """Fill the case preset and defaults, and validate every field."""
        preset = {}
        if self.case is not None:
            if self.case not in CASES:
                raise ConfigError(f"--case {self.case}: unknown case; choose one of 1-9")
            preset = CASES[self.case]
        cfg = dataclasses.replace(
            self,
            learner=self.learner or preset.get("learner", "kshare"),
            agents=self.agents or preset.get("agents", "table1"),
            groups=self.groups or preset.get("groups", "none"),
            snapshot_trials=self.snapshot_trials or default_snapshots(self.trials),
        )
        cfg.validate()
        return cfg

    def validate(self) -> None:
        check_shared_fields(self, "1 gives plain Q-learning")
        raise_failed([
            (0 < self.alpha <= 1, f"--alpha {self.alpha}: must be in (0, 1]"),
            (self.planning_steps >= 0, f"--planning-steps {self.planning_steps}: must be >= 0"),
        ])

    def agent_specs(self) -> tuple[AgentSpec, ...]:
        return parse_agents(self.agents)

    def group_index(self) -> list[int]:
        return parse_groups(self.groups, len(self.agent_specs()))

    def label(self) -> str:
        return f"case{self.case}" if self.case is not None else f"{self.learner}"


def raise_failed(checks: list[tuple[bool, str]]) -> None:
    """Raise a ConfigError with the message of the first failed (ok, message) check."""
    for ok, message in checks:
        if not ok:
            raise ConfigError(message)


def check_shared_fields(cfg, p_note: str) -> None:
    """Validate the fields every trainer config shares (world, budget, schedule, model,
    device, agents, groups); `p_note` says what p = 1 means for that trainer."""
    raise_failed([
        (0 < cfg.p <= 1, f"--p {cfg.p}: must be in (0, 1]; {p_note}"),
        (0 <= cfg.gamma < 1, f"--gamma {cfg.gamma}: must be in [0, 1)"),
        (0 < cfg.eta < 1, f"--eta {cfg.eta}: must be in (0, 1) (eq. 4)"),
        (0 <= cfg.epsilon <= 1, f"--epsilon {cfg.epsilon}: must be in [0, 1]"),
        (0 <= cfg.slip <= 1, f"--slip {cfg.slip}: must be in [0, 1]"),
        (cfg.runs >= 1, f"--runs {cfg.runs}: need at least 1 run"),
        (cfg.trials >= 1, f"--trials {cfg.trials}: need at least 1 trial"),
        (cfg.first_run >= 0, f"--first-run {cfg.first_run}: must be >= 0"),
        (cfg.horizon >= 1, f"--horizon {cfg.horizon}: H must be at least 1"),
        (cfg.step_cap >= 1, f"--step-cap {cfg.step_cap}: must be at least 1"),
        (cfg.model_slots >= 1, f"--model-slots {cfg.model_slots}: must be at least 1"),
        (all(1 <= t <= cfg.trials for t in cfg.snapshot_trials),
         f"--snapshot-trials {cfg.snapshot_trials}: each must be in 1..{cfg.trials}"),
    ])
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"--device {cfg.device}: CUDA is not available on this machine; "
                          "use --device cpu")
    try:
        torch.device(cfg.device)
    except RuntimeError:
        raise ConfigError(f"--device {cfg.device}: not a torch device; use cpu or cuda"
                          ) from None
    try:
        agents = parse_agents(cfg.agents)
    except ValueError as err:
        raise ConfigError(f"--agents: {err}") from None
    parse_groups(cfg.groups, len(agents))


def default_snapshots(trials: int) -> tuple[int, ...]:
    return tuple(sorted({max(1, trials // 20), max(1, trials // 5), trials}))


def parse_groups(text: str, n_agents: int) -> list[int]:
    """Group index (0-based) per agent from 'none', 'all' or '1,2;3,4' (1-based agents).

    The groups must be a partition of the agents: each agent in exactly one group.
    """
    if text == "none":
        return list(range(n_agents))
    if text == "all":
        return [0] * n_agents
    group = [-1] * n_agents
    for g, part in enumerate(text.split(";")):
        for item in part.split(","):
            try:
                agent = int(item)
            except ValueError:
                raise ConfigError(f"--groups {text!r}: {item!r} is not an agent number; write "
                                  "groups like '1,2;3,4' (1-based), 'none' or 'all'") from None
            if not 1 <= agent <= n_agents:
                raise ConfigError(f"--groups {text!r}: agent {agent} is unknown; agents are "
                                  f"1..{n_agents}")
            if group[agent - 1] != -1:
                raise ConfigError(f"--groups {text!r}: agent {agent} is in two groups; each "
                                  "agent must be in exactly one")
            group[agent - 1] = g
    missing = [i + 1 for i, g in enumerate(group) if g == -1]
    if missing:
        raise ConfigError(f"--groups {text!r}: agents {missing} are in no group; groups must "
                          "cover every agent (use one group per agent for no sharing)")
    return group


def config_dict(cfg: TrainConfig) -> dict:
    out = dataclasses.asdict(cfg)
    out["snapshot_trials"] = list(cfg.snapshot_trials)
    return out


def config_from_dict(data: dict) -> TrainConfig:
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    kwargs = {k: v for k, v in data.items() if k in fields}
    kwargs["snapshot_trials"] = tuple(kwargs.get("snapshot_trials", ()))
    return TrainConfig(**kwargs)
