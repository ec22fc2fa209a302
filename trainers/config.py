"""The trainer's one frozen config, the paper's cases as presets, and their validation."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Literal

import torch
import tyro

import kshare_torch
from envs.agents import AgentSpec, parse_agents
from kshare_torch.learners import registry

LearnerName = Literal[registry.selectable()]
"""The names `--learner` takes: the registry's (kshare_torch.learners.registry.REGISTRY)."""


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
    10: {"learner": "kshare", "agents": "one_task4", "groups": "all"},
}
"""SPEC 2 / Tables 2 and 4: the learner, the agents and the sharing groups of each case.
Case 10 is this project's: case 9's four agents, all from (2, 2) to (22, 22), the control
for numbers in claim 4 (four agents from one side against case 9's four sides)."""


@dataclass(frozen=True)
class DQNSettings:
    """The DQN learner's network, replay and optimiser settings (docs/dqn.md).

    On the command line they are `--dqn.FIELD`, e.g. `kshare run --case 6 --learner dqn
    --dqn.train-every 4`. The world, budget, p, gamma, eta, epsilon, H, step cap and model
    slots are the TrainConfig fields the tabular learners use too; alpha and planning_steps
    do not apply to the DQN learner.
    """

    encoding: Literal["onehot", "xy"] = "onehot"
    """State encoding: onehot (the cell, S inputs) or xy (the cell's x, y scaled to [-1, 1])."""
    hidden: tuple[int, ...] = (64,)
    """Hidden layer sizes of each agent's MLP (ReLU); () is one linear layer, state -> Q."""
    bias: bool = True
    """Each layer has a bias (False: none; with one-hot input and hidden () the network is
    then exactly a Q-table, one weight row per state)."""
    init: Literal["uniform", "zeros"] = "uniform"
    """Initial weights: uniform (nn.Linear's, one draw per network) or zeros (every Q = 0,
    as the tabular learners start; meant for hidden (): hidden units started equal stay
    equal)."""
    optimizer: Literal["adam", "sgd", "lazy-adam"] = "lazy-adam"
    """lazy-adam: the one-hot layer by lazy Adam, only the rows (states) sampled this step
    move and only their moments decay (torch.optim.SparseAdam, bias correction by the global
    step count), the other layers by fused Adam (with xy input, which has no one-hot layer,
    it is adam); adam: fused Adam on every layer; sgd: plain SGD (no momentum),
    w <- w - lr * grad. lazy-adam is the cheaper step and learned better policies at case 6's
    200 trials (docs/dqn.md; kshare_torch/nets/lazy_adam.py)."""
    lr: float = 3e-3
    """Step size of the optimiser."""
    train: Literal["replay", "online"] = "replay"
    """replay: every train_every ticks a minibatch from the rings; online: every tick one
    gradient step on that tick's own transition of each agent (real, or imaginary), nothing
    sampled: with one-hot input, hidden (), no bias, zero init, sgd with lr alpha, loss
    half_l2, target none and reward_scale 1 this is tabular Q-learning
    (tests/test_dqn_bridge.py)."""
    batch_size: int = 32
    """Samples per agent per gradient step."""
    buffer_size: int = 20000
    """Real transitions kept per agent (the replay ring)."""
    imag_buffer_size: int = 2000
    """Imaginary transitions kept per agent (recent ones only: the model keeps improving)."""
    train_every: int = 4
    """Ticks between gradient steps (4: as good as 1 and 3.7x faster; docs/dqn.md)."""
    warmup: int = 32
    """Transitions an agent must hold (real plus imaginary) before its samples count."""
    target: Literal["soft", "hard", "none"] = "hard"
    """Target network update: hard (a copy every target_interval gradient steps) or soft
    (Polyak averaging, rate tau per step: a pass over every weight); none: no target
    network, the TD target uses the online network (held fixed in the step)."""
    tau: float = 0.01
    """Soft target update rate per gradient step."""
    target_interval: int = 200
    """Gradient steps between hard target copies."""
    loss: Literal["smooth_l1", "l2", "half_l2"] = "smooth_l1"
    """TD loss: smooth_l1 (Huber), l2 (squared TD error) or half_l2 (half of it: its
    gradient is the TD error, so an SGD step of size alpha is the tabular update)."""
    reward_scale: float = 0.01
    """Rewards are multiplied by this in the loss (final.pt's q is divided back)."""
    compile: bool = False
    """Run the loss and its backward through torch.compile. On this 2-core CPU it gains
    nothing measurable (the update's time is Adam's and the target's passes over the
    weights) and costs seconds to compile; its float rounding is inductor's, so results
    differ from uncompiled ones in the last bits. benchmarks/dqn_bench.py --compile."""
    double: bool = False
    """Double DQN: the TD target's next action is the online network's argmax, valued by the
    target network (TorchRL's DQNLoss double_dqn); False: the target network's max."""
    updates: int = 1
    """Gradient steps every train_every ticks (the replay ratio is updates / train_every
    gradient steps per tick), each on its own minibatch."""
    n_step: int = 3
    """Steps of the TD target: the discounted rewards of up to n_step consecutive transitions
    of the agent's ring (stopping at a goal, a trial's or a rollout's end, or the newest
    entry) and the target network's value after them; 1: TD(0), TorchRL's DQNLoss."""
    explore_trials: int = 10
    """Real trials over which each agent's epsilon falls linearly from 1 to --epsilon (0: off,
    --epsilon throughout). Without it most agents on puddle25 stay at the step cap (the
    sweep in docs/dqn.md)."""

    def validate(self) -> None:
        raise_failed(
            [
                (
                    self.encoding in ("onehot", "xy"),
                    f"--dqn.encoding {self.encoding!r}: choose onehot or xy",
                ),
                (
                    all(h >= 1 for h in self.hidden),
                    f"--dqn.hidden {self.hidden}: each layer needs at least 1 unit",
                ),
                (
                    self.init in ("uniform", "zeros"),
                    f"--dqn.init {self.init!r}: choose uniform or zeros",
                ),
                (
                    self.optimizer in ("adam", "sgd", "lazy-adam"),
                    f"--dqn.optimizer {self.optimizer!r}: choose adam, sgd or lazy-adam",
                ),
                (
                    self.train in ("replay", "online"),
                    f"--dqn.train {self.train!r}: choose replay or online",
                ),
                (self.lr > 0 and math.isfinite(self.lr), f"--dqn.lr {self.lr}: must be > 0"),
                (self.batch_size >= 1, f"--dqn.batch-size {self.batch_size}: must be at least 1"),
                (
                    self.buffer_size >= 1,
                    f"--dqn.buffer-size {self.buffer_size}: must be at least 1",
                ),
                (
                    self.imag_buffer_size >= 1,
                    f"--dqn.imag-buffer-size {self.imag_buffer_size}: must be at least 1",
                ),
                (
                    self.train_every >= 1,
                    f"--dqn.train-every {self.train_every}: must be at least 1",
                ),
                (self.warmup >= 0, f"--dqn.warmup {self.warmup}: must be >= 0"),
                (
                    self.target in ("soft", "hard", "none"),
                    f"--dqn.target {self.target!r}: choose soft, hard or none",
                ),
                (0 < self.tau <= 1, f"--dqn.tau {self.tau}: must be in (0, 1]"),
                (
                    self.target_interval >= 1,
                    f"--dqn.target-interval {self.target_interval}: must be at least 1",
                ),
                (
                    self.loss in ("smooth_l1", "l2", "half_l2"),
                    f"--dqn.loss {self.loss!r}: choose smooth_l1, l2 or half_l2",
                ),
                (
                    self.reward_scale > 0 and math.isfinite(self.reward_scale),
                    f"--dqn.reward-scale {self.reward_scale}: must be > 0",
                ),
                (self.updates >= 1, f"--dqn.updates {self.updates}: must be at least 1"),
                (self.n_step >= 1, f"--dqn.n-step {self.n_step}: must be at least 1"),
                (
                    not (self.double and self.target == "none"),
                    "--dqn.double needs a target network: --dqn.target soft or hard",
                ),
                (
                    self.explore_trials >= 0,
                    f"--dqn.explore-trials {self.explore_trials}: must be >= 0 (0: off)",
                ),
            ]
        )


@dataclass(frozen=True)
class TrainConfig:
    """One experiment: R independent runs of A agents, all trained in one tensor batch."""

    case: int | None = None
    """A paper case 1-9 (SPEC 2), or 10 (case 9's four agents all from one side, the control
    of claim 4): sets learner, agents and groups unless those are given."""
    learner: LearnerName | None = None
    """The learner (default: the case's, or kshare): q Q-learning, dyna Dyna-Q, kshare the
    proposed method, dqn a Q-network per agent in place of the Q-table (docs/dqn.md; with case
    1 neural Q-learning without a model, with cases 3-9 the proposed method's model and
    groups); every name of kshare_torch.learners.registry.REGISTRY."""
    agents: str | None = None
    """Agent set (table1, case7, case8, case9, one_task4) or 'sx,sy:gx,gy;...' (default: the
    case's)."""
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
    """Planning updates per real step of Dyna-Q, Dyna-Q+ and prioritized sweeping (n)."""
    kappa: float | None = None
    """The exploration bonus of Dyna-Q+ (Sutton & Barto 8.3): a planning update's reward is
    r + kappa * sqrt(tau), tau the agent's real steps since it last tried the pair for real
    (since the run's start for a pair never tried). Default: 1e-3 for --learner dyna-plus,
    0 (no bonus) for the others."""
    theta: float = 1e-4
    """Prioritized sweeping's threshold: a pair enters the queue when its priority
    |target - Q(s, a)| exceeds theta."""
    world_change: tyro.conf.UseAppendAction[tuple[str, ...]] = ()
    """TICK:MAP, may be repeated: after TICK ticks every run's world becomes MAP (a shipped
    map name or a map file; each of the same size, every agent's start and goal free). The
    learned models are not told. For learners that never imagine a tick is one real step of
    each agent."""
    real_steps: int | None = None
    """A budget of real steps per agent in place of --trials: each agent's run ends after N
    real steps; after a goal it starts a new trial at its start, and the trial the budget
    cuts is recorded as not reaching the goal."""
    share: Literal["model", "experience", "q"] = "model"
    """What a sharing group shares (docs/sharing.md): model, the group model (the paper's);
    experience, every member's real transitions of the tick, which each member learns from
    as its own (its Q; the model is the group's as with model); q, the members' Q-tables,
    replaced by their mean every --share-every ticks (each agent's model its own; members
    must have one goal). Q-learning and the proposed method."""
    share_every: int = 1
    """K: ticks between the exchanges of a group's model. An agent's own real
    observations enter its view at once, the other members' at the next exchange, every K
    ticks (kshare_torch/model/delay.py); 1 is the paper's reading (every tick). K > 1 needs the
    slot model; both engines run it, byte-identically. With --share q: the ticks between the
    Q-tables' averages."""
    backup: Literal["sample", "expected"] = "sample"
    """The proposed method's imaginary update (eq. 16): sample (one s' drawn from P_hat, the
    paper's wording) or expected (the expectation over P_hat; kshare_torch/learners/
    expected.py; both engines with the slot model, the torch engine with the dense one)."""
    alpha_schedule: Literal["constant", "visits"] = "constant"
    """The step size of the Q updates of Q-learning and the proposed method (real and
    imaginary; SPEC 3 leaves it open, Table 3 gives alpha = 0.5): constant (alpha, the
    paper's) or visits: alpha_n(s, a) = min(alpha, 1 / n(s, a)^alpha_power), where n(s, a)
    counts the updates of that agent's Q(s, a) so far, this one included (real and imaginary
    alike). With alpha_power 1 this is the sample average once 1/n falls below alpha (the
    Robbins-Monro step sizes under which tabular Q-learning converges); the values come from
    one float32 table (kshare_torch/learners/schedule.py), so both engines use the same numbers.
    Not for Dyna-Q or DQN."""
    alpha_power: float = 1.0
    """omega of the visits schedule, alpha_n = min(alpha, n^-omega); in (0.5, 1] the sum of
    alpha_n diverges and that of its squares converges (Even-Dar and Mansour 2003: omega < 1
    converges faster than 1/n)."""
    q_snapshot_trials: tuple[int, ...] = ()
    """Trials at which each agent's Q-table is copied (final.pt's q_at [R, A, len, S, 4]):
    right after the record of that trial (the trial count reaching it). Default: none (no
    q_at). Tabular learners only."""
    model: Literal["slot", "dense"] = "slot"
    """Model storage: slot keeps at most model_slots successors per (s, a); dense the full table."""
    model_slots: int = 4
    """Successors kept per (s, a) by the slot model (a move here reaches at most 3 cells)."""
    snapshot_trials: tuple[int, ...] = ()
    """Trials at which visit counts are snapshot (Fig. 13). Default: 5%, 20% and 100% of trials."""
    device: str = "cpu"
    """Torch device: cpu or cuda."""
    engine: Literal["auto", "torch", "fused"] = "auto"
    """fused: the compiled CPU engine (trainers/fused/; bitwise the same results as torch,
    many ticks per call); torch: the tensor engine (CUDA, every learner); auto: fused wherever
    it runs the config (on the CPU), else torch."""
    dqn: DQNSettings = DQNSettings()
    """The Q-network learner's own settings; used with --learner dqn only."""

    def resolved(self) -> ResolvedConfig:
        """Fill the case preset and defaults, validate every field and parse the agents and
        groups: the config every trainer takes. Resolving a ResolvedConfig returns it."""
        preset = {}
        if self.case is not None:
            if self.case not in CASES:
                raise ConfigError(f"--case {self.case}: unknown case; choose one of 1-{max(CASES)}")
            preset = CASES[self.case]
        learner = self.learner or preset.get("learner", "kshare")
        if learner not in registry.REGISTRY:
            raise ConfigError(
                f"--learner {learner}: unknown; choose one of {', '.join(registry.selectable())}"
            )
        p = self.p
        stands_in_for = registry.info_of(learner).stands_in_for
        if stands_in_for and self.case is not None:
            base = preset["learner"]
            if base not in stands_in_for:
                info = registry.info_of(learner)
                raise ConfigError(
                    f"--case {self.case} --learner {learner}: {registry.info_of(base).description}"
                    f" has no {info.description} variant here ({info.stands_in_hint})"
                )
            if not registry.info_of(base).imagines:
                p = 1.0  # the case's learner has no model: real steps only
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(TrainConfig)}
        fields.update(
            learner=learner,
            p=p,
            agents=self.agents or preset.get("agents", "table1"),
            groups=self.groups or preset.get("groups", "none"),
        )
        return ResolvedConfig(**fields)

    def label(self) -> str:
        if self.case is None:
            return f"{self.learner}"
        suffix = registry.info_of(self.learner).label if self.learner else ""
        return f"case{self.case}{suffix}"


@dataclass(frozen=True)
class ResolvedConfig(TrainConfig):
    """A TrainConfig with its preset and defaults filled in, every field validated, and the
    agents and groups parsed once (made by `TrainConfig.resolved()`; the trainers take one).

    Its init fields are TrainConfig's, so `config_dict` and config.json are unchanged. On
    construction it picks the engine that `auto` means, fills the default snapshot trials,
    validates every field and parses the agents and groups, so `dataclasses.replace(cfg, ...)`
    gives a checked ResolvedConfig too; it fills no case preset (give the fields to a
    TrainConfig and resolve that for one).
    """

    learner: LearnerName = "kshare"
    """As TrainConfig's, never None here."""
    agents: str = "table1"
    """As TrainConfig's, never None here (`specs` holds them parsed)."""
    groups: str = "none"
    """As TrainConfig's, never None here (`group_ids` holds them parsed)."""
    specs: tuple[AgentSpec, ...] = field(init=False, repr=False, compare=False)
    """The agents' (start, goal) cells, parsed from `agents`."""
    group_ids: tuple[int, ...] = field(init=False, repr=False, compare=False)
    """Each agent's 0-based sharing group, parsed from `groups`."""
    world_changes: tuple[tuple[int, str], ...] = field(init=False, repr=False, compare=False)
    """(tick, map) of each `world_change`, parsed, in tick order."""

    def __post_init__(self) -> None:
        if self.backup not in ("sample", "expected"):
            raise ConfigError(f"--backup {self.backup!r}: choose sample or expected")
        if self.backup != "sample" and (self.learner, self.backup) not in registry.READINGS:
            takes = [k for k, b in registry.READINGS if b == self.backup]
            raise ConfigError(
                f"--backup {self.backup} --learner {self.learner}: the {self.backup} backup is a "
                "reading of the proposed method's imaginary update; use --learner "
                + " or ".join(takes)
            )
        info = registry.info(self)
        if self.alpha_schedule not in ("constant", "visits"):
            raise ConfigError(
                f"--alpha-schedule {self.alpha_schedule!r}: choose constant or visits"
            )
        if self.alpha_schedule not in info.step_sizes:
            takes = [k for k in registry.selectable()
                     if self.alpha_schedule in registry.info_of(k).step_sizes]  # fmt: skip
            raise ConfigError(
                f"--alpha-schedule {self.alpha_schedule} --learner {self.learner}: the decaying "
                "step size is a reading of Q-learning's and the proposed method's update; use "
                "--learner " + " or ".join(takes)
            )
        if not 0 < self.alpha_power <= 1:
            raise ConfigError(f"--alpha-power {self.alpha_power}: must be in (0, 1]")
        if self.q_snapshot_trials and not info.snapshots:
            raise ConfigError(
                "--q-snapshot-trials: Q snapshots are of the tabular learners' tables; "
                f"leave it empty with --learner {self.learner}"
            )
        if not all(1 <= t <= self.trials for t in self.q_snapshot_trials):
            raise ConfigError(
                f"--q-snapshot-trials {self.q_snapshot_trials}: each must be in 1..{self.trials}"
            )
        object.__setattr__(self, "q_snapshot_trials", tuple(sorted(set(self.q_snapshot_trials))))
        if self.share == "model" and self.share_every != 1:
            raise_failed(
                [
                    (self.share_every >= 1, f"--share-every {self.share_every}: must be >= 1"),
                    (
                        registry.info_of(self.learner).shares_late,
                        f"--share-every {self.share_every} --learner {self.learner}: the period "
                        "applies to the proposed method's shared model (--learner kshare)",
                    ),
                    (
                        info.shares_late,
                        f"--share-every {self.share_every} --backup {self.backup}: the "
                        f"{self.backup} backup reads the exchanged model only; use --backup "
                        "sample",
                    ),
                    (
                        self.model == "slot",
                        f"--share-every {self.share_every}: delayed sharing uses the slot "
                        "model; use --model slot",
                    ),
                ]
            )
        if self.model not in info.models:
            raise ConfigError(
                f"--model {self.model}: the {self.learner} learner uses the "
                f"{' or '.join(info.models)} model; use --model {info.models[0]}"
            )
        if info.settings:
            getattr(self, info.settings).validate()
        object.__setattr__(self, "engine", self._engine())
        if self.mode not in info.modes:
            raise ConfigError(
                f"--mode {self.mode}: the {self.learner} learner runs "
                f"{' or '.join(info.modes)} mode only; use --mode step"
            )
        if not self.snapshot_trials:
            object.__setattr__(self, "snapshot_trials", default_snapshots(self.trials))
        specs, group_ids = check_shared_fields(self, "1 gives plain Q-learning")
        raise_failed(
            [
                (0 < self.alpha <= 1, f"--alpha {self.alpha}: must be in (0, 1]"),
                (self.planning_steps >= 0, f"--planning-steps {self.planning_steps}: must be >= 0"),
                (
                    math.isfinite(self.theta) and self.theta >= 0,
                    f"--theta {self.theta}: must be a finite number >= 0",
                ),
            ]
        )
        kappa = self.kappa if self.kappa is not None else info.default_kappa
        raise_failed(
            [
                (
                    math.isfinite(kappa) and kappa >= 0,
                    f"--kappa {kappa}: must be a finite number >= 0",
                ),
                (
                    kappa == 0
                    or info.takes_kappa
                    or not registry.info_of(self.learner).takes_kappa,
                    f"--kappa {kappa} --backup {self.backup}: the exploration bonus is on the "
                    "sampled planning reward; use --backup sample",
                ),
                (
                    kappa == 0 or info.takes_kappa,
                    f"--kappa {kappa} --learner {self.learner}: the exploration bonus is on "
                    "a model's planning reward; use --learner "
                    + " or ".join(
                        k for k in registry.selectable() if registry.info_of(k).takes_kappa
                    ),  # fmt: skip
                ),
            ]
        )
        object.__setattr__(self, "kappa", float(kappa))
        object.__setattr__(self, "specs", specs)
        object.__setattr__(self, "group_ids", group_ids)
        object.__setattr__(self, "world_changes", parse_world_changes(self.world_change))
        if self.share != "model":
            self._check_share(info)
        if self.world_changes or self.real_steps is not None:
            self._check_worlds()

    def _check_share(self, info) -> None:
        """The checks of --share experience and --share q (after the agents are parsed)."""
        modes = [k for k in registry.selectable() if self.share in registry.info_of(k).shares]
        raise_failed(
            [
                (
                    self.share in info.shares,
                    f"--share {self.share} --learner {self.learner}: sharing experience or "
                    "Q-values is defined for the tabular learners without planning sweeps; "
                    "use --learner " + " or ".join(modes) + " (with --backup sample)",
                ),
                (self.share_every >= 1, f"--share-every {self.share_every}: must be >= 1"),
                (
                    self.share == "q" or self.share_every == 1,
                    f"--share experience --share-every {self.share_every}: experience is "
                    "shared every tick; use --share-every 1",
                ),
            ]
        )
        if self.share == "q":
            goals: dict[int, set] = {}
            for spec, g in zip(self.specs, self.group_ids, strict=True):
                goals.setdefault(g, set()).add(spec[1])
            mixed = [g + 1 for g, v in sorted(goals.items()) if len(v) > 1]
            if mixed:
                raise ConfigError(
                    f"--share q: the members of group {mixed[0]} have different goals, so "
                    "their Q-values mean different things; share the model or experience, "
                    "or group agents with one goal"
                )

    def _check_worlds(self) -> None:
        """The maps of `world_change` fit the run's, and with a real-step budget `trials`
        becomes the most trials that budget allows (what the trial records are sized to)."""
        from envs.maps import MapError, check_changed_map, load_map, shortest_steps

        try:
            base = load_map(self.map, slip=self.slip)
            worlds = [base]
            for _tick, name in self.world_changes:
                worlds.append(load_map(name, slip=self.slip))
                check_changed_map(worlds[-1], base, self.specs)
        except MapError as err:
            raise ConfigError(f"--world-change: {err}") from None
        if self.real_steps is None:
            return
        if (
            isinstance(self.real_steps, bool)
            or not isinstance(self.real_steps, int)
            or (self.real_steps < 1)
        ):
            raise ConfigError(f"--real-steps {self.real_steps}: must be a whole number >= 1")
        # A trial takes at least the fewest moves to its goal in some map in force (or the
        # step cap), and at most one trial spans each change.
        fewest = [
            d
            for w in worlds
            for start, goal in self.specs
            if (d := shortest_steps(w, w.state(*start), w.state(*goal))) is not None
        ]
        shortest = max(1, min(min(fewest, default=1), self.step_cap))
        trials = self.real_steps // shortest + 1 + len(self.world_changes)
        if trials != self.trials:
            if self.snapshot_trials == default_snapshots(self.trials):
                object.__setattr__(self, "snapshot_trials", default_snapshots(trials))
            object.__setattr__(self, "trials", trials)

    def _engine(self) -> str:
        """The engine that runs: `auto` is the fused engine wherever it runs the config
        (`registry.fused_reason`), else torch."""
        if self.engine not in ("auto", "torch", "fused"):
            raise ConfigError(f"--engine {self.engine!r}: choose auto, torch or fused")
        if self.engine == "torch":
            return "torch"
        why = registry.fused_reason(self)
        if why and self.engine == "fused":
            if not self.device.startswith("cpu"):
                flags = f"--device {self.device}"
            else:  # the flags that chose what the fused engine cannot run
                flags = f"--learner {self.learner}"
                flags += f" --backup {self.backup}" if self.backup != "sample" else ""
                flags += f" --model {self.model}" if self.model != "slot" else ""
            raise ConfigError(f"--engine fused {flags}: {why}; use --engine torch")
        return "torch" if why else "fused"

    def resolved(self) -> ResolvedConfig:
        return self

    @property
    def n_agents(self) -> int:
        return len(self.specs)

    def agent_specs(self) -> tuple[AgentSpec, ...]:
        """The parsed agents (the same tuple as `specs`)."""
        return self.specs

    def group_index(self) -> list[int]:
        """The parsed groups as a new list (`group_ids` is the tuple)."""
        return list(self.group_ids)


DQN_FIELDS = frozenset(f.name for f in dataclasses.fields(DQNSettings))


def dqn_config(**fields) -> ResolvedConfig:
    """A resolved config for the DQN learner; DQNSettings fields may be given flat.

    The DQN learner has no config class of its own: it reads the TrainConfig fields every
    learner shares (world, budget, p, gamma, eta, epsilon, H, step cap, model slots) and its
    network settings from `cfg.dqn` (trainers.config.DQNSettings).

    Examples:
        >>> dqn_config(case=6, runs=2, hidden=(32,)).dqn.hidden
        (32,)
    """
    net = {k: fields.pop(k) for k in list(fields) if k in DQN_FIELDS}
    if net:
        fields["dqn"] = dataclasses.replace(fields.get("dqn", DQNSettings()), **net)
    return TrainConfig(**{"learner": "dqn", **fields}).resolved()


def raise_failed(checks: list[tuple[bool, str]]) -> None:
    """Raise a ConfigError with the message of the first failed (ok, message) check."""
    for ok, message in checks:
        if not ok:
            raise ConfigError(message)


def check_shared_fields(cfg, p_note: str) -> tuple[tuple[AgentSpec, ...], tuple[int, ...]]:
    """Validate the fields every trainer config shares (world, budget, schedule, model,
    device, agents, groups); `p_note` says what p = 1 means for that trainer. Returns the
    parsed agents and the group index of each agent."""
    raise_failed(
        [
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
            (
                all(1 <= t <= cfg.trials for t in cfg.snapshot_trials),
                f"--snapshot-trials {cfg.snapshot_trials}: each must be in 1..{cfg.trials}",
            ),
        ]
    )
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(
            f"--device {cfg.device}: CUDA is not available on this machine; use --device cpu"
        )
    try:
        torch.device(cfg.device)
    except RuntimeError:
        raise ConfigError(f"--device {cfg.device}: not a torch device; use cpu or cuda") from None
    try:
        agents = parse_agents(cfg.agents)
    except ValueError as err:
        raise ConfigError(f"--agents: {err}") from None
    return agents, tuple(parse_groups(cfg.groups, len(agents)))


def parse_world_changes(entries: tuple[str, ...]) -> tuple[tuple[int, str], ...]:
    """(tick, map) pairs from `--world-change TICK:MAP` entries; ConfigError (one line) for a
    malformed entry, a tick below 1 or ticks out of order."""
    out = []
    for entry in entries:
        tick, sep, name = str(entry).partition(":")
        try:
            number = int(tick)
        except ValueError:
            number = None
        if not sep or not name or number is None:
            raise ConfigError(f"--world-change {entry!r}: write TICK:MAP, e.g. 1000:blocking_after")
        if number < 1:
            raise ConfigError(f"--world-change {entry!r}: the tick must be at least 1")
        if out and number <= out[-1][0]:
            raise ConfigError(
                f"--world-change {entry!r}: ticks must increase ({out[-1][0]} comes before it)"
            )
        out.append((number, name))
    return tuple(out)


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
                raise ConfigError(
                    f"--groups {text!r}: {item!r} is not an agent number; write "
                    "groups like '1,2;3,4' (1-based), 'none' or 'all'"
                ) from None
            if not 1 <= agent <= n_agents:
                raise ConfigError(
                    f"--groups {text!r}: agent {agent} is unknown; agents are 1..{n_agents}"
                )
            if group[agent - 1] != -1:
                raise ConfigError(
                    f"--groups {text!r}: agent {agent} is in two groups; each "
                    "agent must be in exactly one"
                )
            group[agent - 1] = g
    missing = [i + 1 for i, g in enumerate(group) if g == -1]
    if missing:
        raise ConfigError(
            f"--groups {text!r}: agents {missing} are in no group; groups must "
            "cover every agent (use one group per agent for no sharing)"
        )
    return group


def config_dict(cfg: TrainConfig) -> dict:
    """Every TrainConfig field (a ResolvedConfig's parsed `specs` and `group_ids` are left
    out); the `dqn` settings only for the DQN learner (the others ignore them)."""
    out = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(TrainConfig)}
    out["dqn"] = dataclasses.asdict(cfg.dqn)
    out["snapshot_trials"] = list(cfg.snapshot_trials)
    out["q_snapshot_trials"] = list(cfg.q_snapshot_trials)
    if registry.info(cfg).settings == "dqn":
        out["dqn"]["hidden"] = list(cfg.dqn.hidden)
    else:  # the other learners ignore them
        del out["dqn"]
    # Settings that are off say nothing, so that folders made before they existed still
    # hold their config exactly.
    for name, off in OFF_SETTINGS.items():
        if out[name] in off:
            del out[name]
    if not registry.info(cfg).takes_theta:
        del out["theta"]
    if cfg.world_change:
        out["world_change"] = list(cfg.world_change)
    return out


OFF_SETTINGS = {
    "kappa": (None, 0.0),
    "world_change": ((),),
    "real_steps": (None,),
    "share": ("model",),
}
"""Fields that config.json leaves out when they are off (their defaults fill them back)."""


def config_from_dict(data: dict) -> TrainConfig:
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    kwargs = {k: v for k, v in data.items() if k in fields}
    kwargs["snapshot_trials"] = tuple(kwargs.get("snapshot_trials", ()))
    kwargs["q_snapshot_trials"] = tuple(kwargs.get("q_snapshot_trials", ()))
    kwargs["world_change"] = tuple(kwargs.get("world_change", ()))
    if isinstance(kwargs.get("dqn"), dict):
        net = {f.name for f in dataclasses.fields(DQNSettings)}
        settings = {k: v for k, v in kwargs["dqn"].items() if k in net}
        if "hidden" in settings:
            settings["hidden"] = tuple(settings["hidden"])
        kwargs["dqn"] = DQNSettings(**settings)
    return TrainConfig(**kwargs)


def run_config_dict(cfg: ResolvedConfig, world) -> dict:
    """config.json: every config field plus what the analysis needs to read the run
    (`world`: the run's envs.World)."""
    out = config_dict(cfg)
    out.update(
        {
            "agents": [[*s, *g] for s, g in cfg.specs],
            "groups": list(cfg.group_ids),
            "width": world.width,
            "height": world.height,
            "versions": {"kshare_torch": kshare_torch.__version__, "torch": torch.__version__},
        }
    )
    return out
