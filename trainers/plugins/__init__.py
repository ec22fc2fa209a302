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
from typing import NamedTuple

import torch

from trainers.exchange import Local


class Step(NamedTuple):
    """What one tick computed, for the learner's `learn` and `observe` (all [n])."""

    x: torch.Tensor
    """The state each row acted from (real or imaginary)."""
    a: torch.Tensor
    qi: torch.Tensor
    """The flat index of Q(x, a) in the rows' tables: (row * S + x) * 4 + a."""
    real: torch.Tensor | None
    """True where the row took a real step (None: every row is real)."""
    real_act: torch.Tensor
    """Active and real: the rows whose real step counts."""
    s_real: torch.Tensor
    rewards: torch.Tensor
    """[n, kinds] the real step's rewards by kind (envs.world.COMMON_KINDS order)."""
    r_real: torch.Tensor
    term: torch.Tensor
    u: torch.Tensor
    """[n, extra_purposes] the learner's own uniforms of the tick."""
    imag_ok: torch.Tensor | None = None
    """Active, imaginary, and the model had the pair: the rows whose imaginary step counts."""
    dream: object = None
    """What `imagine` returned (a kshare_torch.models.PairSample and the learner's context)."""
    stop_im: torch.Tensor | None = None
    """The imaginary successor is a known own goal (no bootstrap)."""


class Learner:
    """The plug-in interface; see the module docstring. Subclasses set the class fields."""

    imagines: bool = False
    """Rows may take imaginary steps in the model (step or trial mode, with probability p)."""
    extra_purposes: int = 0
    """Uniforms per row and tick the learner draws beyond the engine's (engine.U_PLAN...)."""
    compacts: bool = True
    """The learner's tables take any subset of rows, so the engine may drop finished rows."""
    exchange = Local()
    """Where the model updates of other processes' rows come from (`Batch.restrict`)."""

    def __init__(self, batch):
        self.cfg = batch.cfg

    def row_state(self) -> dict[str, torch.Tensor]:
        return {}

    def values(self, state, x: torch.Tensor, rx: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def epsilon(self, state):
        return self.cfg.epsilon

    def imagine(self, state, qi: torch.Tensor, u: torch.Tensor):
        raise NotImplementedError

    def learn(self, state, step: Step) -> torch.Tensor | None:
        raise NotImplementedError

    def observe(self, state, step: Step) -> None:
        pass

    def coverage(self, state):
        return 0.0

    def after_tick(self, state, step: Step, ended: torch.Tensor, tick: int) -> None:
        """After the trial records (tick: the ticks done); ended [n]: rows whose trial ended."""

    def check(self) -> None:
        pass

    def summary(self) -> dict:
        """Entries of the run's summary.json beyond the engine's."""
        return {}

    def row_tables(self) -> dict[str, torch.Tensor]:
        """Its tables with one entry per batch row in dim 0 (see Batch.row_tables)."""
        return {}

    def export(self, member, state) -> dict:
        raise NotImplementedError

    def state_dict(self) -> dict:
        raise NotImplementedError

    def load_state_dict(self, state: dict) -> None:
        raise NotImplementedError


class QTable(Learner):
    """What the tabular learners share: one Q-table [N, S, 4] indexed by batch row, and its
    snapshots at the configs' `q_snapshot_trials` (final.pt's q_at)."""

    def __init__(self, batch):
        super().__init__(batch)
        self.n_states = batch.n_states
        self.q = torch.zeros(batch.n_rows, batch.n_states, 4, device=batch.device)
        self._init_snapshots(batch)

    def _init_snapshots(self, batch) -> None:
        """q_at [N * K + 1, S, 4] (K: the most snapshots of a config; the last entry a dummy)
        and q_slot [N * (T + 1)]: the q_at entry of a row whose trial count just reached a
        snapshot trial, else -1. Both None when no config asks for snapshots."""
        self.q_at = self.q_slot = None
        n_snap = max(len(m.cfg.q_snapshot_trials) for m in batch.members)
        if not n_snap:
            return
        T1 = batch.max_trials + 1
        slot = torch.full((batch.n_rows, T1), -1, dtype=torch.long)
        for m in batch.members:
            for j, t in enumerate(m.cfg.q_snapshot_trials):
                slot[m.start : m.stop, t] = torch.arange(m.start, m.stop) * n_snap + j
        self.n_q_snap = n_snap
        self.q_slot = slot.view(-1).to(batch.device)
        self.q_at = torch.zeros(batch.n_rows * n_snap, batch.n_states, 4, device=batch.device)

    def values(self, state, x, rx):
        return self.q.view(-1, 4).index_select(0, rx)

    def row_tables(self) -> dict[str, torch.Tensor]:
        out = {"q": self.q}
        if self.q_at is not None:  # row-major: row n's snapshots are entries n*K..n*K+K-1
            out["q_at"] = self.q_at.view(self.q.shape[0], -1)
        return out

    def after_tick(self, state, step: Step, ended: torch.Tensor, tick: int) -> None:
        """Copy the tables of the rows whose trial count just reached a snapshot trial (a
        trial ended this tick: one check per tick, a copy only at a snapshot)."""
        if self.q_at is None or not bool(ended.any()):
            return
        slot = self.q_slot.index_select(0, state["row_trials"] + state["trials_done"])
        hit = (ended & (slot >= 0)).nonzero()[:, 0]
        if hit.numel():
            self.q_at[slot[hit]] = self.q[state["row"][hit]]

    def member_q(self, m) -> torch.Tensor:
        """[R, A, S, 4] the Q-tables of one config's rows (a copy)."""
        return self.q[m.start : m.stop].cpu().view(m.cfg.runs, m.n_agents, self.n_states, 4).clone()

    def member_snapshots(self, m) -> dict:
        """final.pt's q_at [R, A, K, S, 4] and q_snapshot_trials of one config (empty when
        it asks for none, so other configs' final.pt stay as they were)."""
        k = len(m.cfg.q_snapshot_trials)
        if not k:
            return {}
        q_at = self.q_at.view(self.q.shape[0], self.n_q_snap, self.n_states, 4)
        q_at = q_at[m.start : m.stop, :k].cpu().reshape(m.cfg.runs, m.n_agents, k, self.n_states, 4)
        return {"q_at": q_at.clone(), "q_snapshot_trials": list(m.cfg.q_snapshot_trials)}

    def table_state(self) -> dict:
        """The tables every tabular learner checkpoints: q, and q_at when snapshots are on."""
        return {"q": self.q} | ({"q_at": self.q_at} if self.q_at is not None else {})

    def load_q(self, state: dict) -> None:
        from kshare_torch.models import load_tables

        load_tables(self.table_state(), state)


@dataclass(frozen=True)
class LearnerInfo:
    """One registered learner: where its plug-in lives and how the rest of the house treats
    it (cases, batches, the cost estimate, validation)."""

    plugin: str
    """module:Class of the plug-in."""
    family: str
    """Configs of one family (and equal engine.BATCH_FIELDS) share one batch."""
    engines: tuple[str, ...]
    """Engines that run it: "torch" (trainers/engine.py), "fused" (trainers/fused.py)."""
    modes: tuple[str, ...]
    """Trial choices it supports (SPEC 4: "step", "trial")."""
    cost_per_step: Callable
    """cfg -> relative cost of one real step (planning guess for balancing lanes)."""
    imagines: bool = False
    """Its rows imagine with probability 1 - p (so p applies to it)."""


REGISTRY: dict[str, LearnerInfo] = {
    "q": LearnerInfo("trainers.plugins.kshare:KShare", "tabular", ("torch", "fused"),
                     ("step", "trial"), lambda cfg: 1.0),
    "kshare": LearnerInfo("trainers.plugins.kshare:KShare", "tabular", ("torch", "fused"),
                          ("step", "trial"), lambda cfg: 1 / cfg.p, imagines=True),
    "kshare-expected": LearnerInfo("trainers.plugins.expected:ExpectedKShare", "expected",
                                   ("torch", "fused"), ("step", "trial"), lambda cfg: 2 / cfg.p,
                                   imagines=True),
    "dyna": LearnerInfo("trainers.plugins.dyna:DynaQ", "dyna", ("torch", "fused"),
                        ("step", "trial"), lambda cfg: 1.0 + cfg.planning_steps / 4),
    "dqn": LearnerInfo("trainers.plugins.dqn:DQN", "dqn", ("torch", "fused"), ("step",),
                       lambda cfg: 50.0 / cfg.p, imagines=True),
}  # fmt: skip
"""Every learner, by the name `plugin_name(cfg)` gives it."""


def plugin_name(cfg) -> str:
    """The registry name of a config's learner: its `learner`, with the backup reading of the
    proposed method (`backup = "expected"`: trainers/plugins/expected.py)."""
    if cfg.learner == "kshare" and getattr(cfg, "backup", "sample") == "expected":
        return "kshare-expected"
    return cfg.learner


def info(cfg) -> LearnerInfo:
    return REGISTRY[plugin_name(cfg)]


def make(batch) -> Learner:
    """The plug-in of a batch (all its configs are of one family)."""
    module, name = info(batch.cfg).plugin.split(":")
    return getattr(importlib.import_module(module), name)(batch)
