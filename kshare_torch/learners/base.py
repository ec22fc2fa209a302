"""Tabular learners as batched tensor updates: rows are agents (flat over runs and agents).

Q-tables are [N, S, 4]. Every function works on all N rows at once and changes state in
place; a row that should not change is masked with `valid`, never skipped by Python.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from kshare_torch.model.counts import load_tables
from kshare_torch.model.exchange import Local

N_ACTIONS = 4


def epsilon_greedy(
    q_rows: torch.Tensor,
    u_explore: torch.Tensor,
    u_action: torch.Tensor,
    u_tie: torch.Tensor,
    epsilon: float,
) -> torch.Tensor:
    """Epsilon-greedy actions with ties among the maxima broken uniformly at random.

    Args:
        q_rows: [N, 4] the Q-values of each row's state.
        u_explore, u_action, u_tie: [N] uniforms: explore if u_explore < epsilon, then the
            random action is floor(4 u_action); otherwise u_tie picks one of the tied maxima.
    Returns: [N] long actions.
    """
    ties = q_rows == q_rows.amax(1, keepdim=True)
    n_ties = ties.sum(1)
    k = (u_tie * n_ties).long()  # which of the tied actions, 0-based
    greedy = (ties.cumsum(1) <= k[:, None]).sum(1)
    random_action = (u_action * N_ACTIONS).long().clamp(max=N_ACTIONS - 1)
    return torch.where(u_explore < epsilon, random_action, greedy)


def q_update(
    q: torch.Tensor,
    s: torch.Tensor,
    a: torch.Tensor,
    reward: torch.Tensor,
    s_next: torch.Tensor,
    stop: torch.Tensor,
    valid: torch.Tensor,
    alpha: float,
    gamma: float,
) -> None:
    """Eq. 1 / 15 / 16 in place: Q(s,a) <- (1-alpha) Q(s,a) + alpha (r + gamma max Q(s',.)).

    Args:
        q: [N, S, 4].  s, a, s_next: [N] long.  reward: [N] float32.
        stop: [N] bool, no bootstrap (s' is terminal).  valid: [N] bool, rows to update.
    """
    n_rows, n_states, _ = q.shape
    row_base = torch.arange(n_rows, device=q.device) * n_states
    q_update_flat(
        q, (row_base + s) * N_ACTIONS + a, reward, row_base + s_next, stop, valid, alpha, gamma
    )


def q_update_flat(
    q: torch.Tensor,
    idx: torch.Tensor,
    reward: torch.Tensor,
    rs_next: torch.Tensor,
    stop: torch.Tensor,
    valid: torch.Tensor,
    alpha: float,
    gamma: float,
) -> None:
    """`q_update` on precomputed indices (the trainer's hot path; same arithmetic).

    Args:
        idx: [N] long, the flat index of Q(s, a) in q.view(-1): (row * S + s) * 4 + a.
        rs_next: [N] long, row * S + s', the row of Q(s', .) in q.view(-1, 4).
        Others as in `q_update`.
    """
    flat = q.view(-1)
    best_next = q.view(-1, N_ACTIONS).index_select(0, rs_next).amax(1)
    target = reward + gamma * torch.where(stop, 0.0, best_next)
    old = flat.index_select(0, idx)
    # Rows are distinct, so the indices are too: index_copy_ needs no accumulation.
    flat.index_copy_(0, idx, torch.where(valid, (1 - alpha) * old + alpha * target, old))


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
    """What `imagine` returned (a kshare_torch.model.counts.PairSample and the learner's context)."""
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
        load_tables(self.table_state(), state)
