"""Dyna-Q (the paper's baseline, SPEC 3): Q-learning plus n planning updates per real step,
drawn uniformly from the agent's own visited pairs (its last observation of each).

Both engines: `DynaQ` (torch) and the compiled pieces for `DynaTables` below."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from numba import njit

from kshare_torch.compiled import numpy_view, piece, uniform
from kshare_torch.learners import base
from kshare_torch.learners.base import N_ACTIONS, QTable, QTables, Step
from kshare_torch.model.counts import load_tables
from kshare_torch.rng import U_PLAN


class DynaQ(QTable):
    def __init__(self, batch):
        super().__init__(batch)
        self.valid_pairs = batch.valid_pairs
        self.extra_purposes = batch.cfg.planning_steps
        self.model = LastObservationModel(batch.n_rows, batch.n_states, batch.device)

    def learn(self, state, step: Step) -> torch.Tensor:
        """The real update, then n planning updates from visited pairs (compiled twin:
        `_learn`).

        Only acting rows plan, and each has at least the pair just observed, so every
        planning update of an acting row is valid: the counters move by n at once.
        The draws of all n updates depend on u only, so they are gathered together; the
        Q updates themselves stay sequential.
        """
        n, real_act = self.cfg.planning_steps, step.real_act
        target = self.target(state, step.r_real, step.s_real, step.term, step)
        self.update(step.qi, target, real_act)
        rows = state["row"]
        self.model.observe(rows, step.x, step.a, step.s_real, step.r_real, step.term, real_act)
        if n == 0:
            return real_act * n
        idx, s_next, reward, stop = self.model.draw_flat(rows, step.u[:, :n])
        for i in range(n):
            target = self.target(state, reward[:, i], s_next[:, i], stop[:, i], step)
            self.update(idx[:, i], target, real_act)
        return real_act * n

    def coverage(self, state):
        """Compiled twin: the `coverage` piece of `DynaTables`."""
        return self.model.coverage(state["row"], self.valid_pairs)

    def export(self, m, state) -> dict:
        R, A, S = m.cfg.runs, m.n_agents, self.n_states
        d = self.model
        span = slice(m.start * S * 4, m.stop * S * 4)
        return {
            "q": self.member_q(m),
            **self.member_snapshots(m),
            "model": {
                "next_state": d.next_state[span].view(R, A, S, 4).cpu().clone(),
                "reward": d.reward[span].view(R, A, S, 4).cpu().clone(),
                "n_visited": d.n_visited[m.start : m.stop].view(R, A).cpu().clone(),
            },
        }

    def state_dict(self) -> dict:
        return {**self.table_state(), "model": self.model.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.load_q(state)
        self.model.load_state_dict(state["model"])

    def kernel_tables(self, state, tick: int) -> DynaTables:
        d = self.model
        return DynaTables(
            self.q_tables(),
            numpy_view(d.next_state),
            numpy_view(d.reward),
            numpy_view(d.terminal),
            numpy_view(d.seen),
            numpy_view(d.visited),
            numpy_view(d.n_visited),
            self.cfg.planning_steps,
            np.float32(self.valid_pairs),
        )


class LastObservationModel:
    """Dyna-Q's model: for each visited (s, a) of each agent, the last s', reward and ending.

    Planning draws uniformly from the pairs the agent has visited, kept in order of first
    visit: visited[n, :n_visited[n]]. The methods take the rows they act on (batch row
    indices, distinct), so the trainer may pass any subset of rows.

    Args: n_rows N, n_states S, device.
    """

    TABLES = ("next_state", "reward", "terminal", "seen", "visited", "n_visited")
    """The tensors the model changes: what `state_dict` saves."""

    def __init__(self, n_rows: int, n_states: int, device):
        self.n_states = n_states
        size = n_rows * n_states * N_ACTIONS
        self.next_state = torch.zeros(size, dtype=torch.long, device=device)
        self.reward = torch.zeros(size, device=device)
        self.terminal = torch.zeros(size, dtype=torch.bool, device=device)
        self.seen = torch.zeros(size + 1, dtype=torch.bool, device=device)
        self.visited = torch.zeros(
            n_rows, n_states * N_ACTIONS + 1, dtype=torch.long, device=device
        )
        self.n_visited = torch.zeros(n_rows, dtype=torch.long, device=device)

    def observe(self, rows, s, a, s_next, reward, terminal, valid) -> None:
        """Record one real step per row. All [n]; rows with valid False are ignored."""
        pair = s * N_ACTIONS + a
        idx = torch.where(valid, rows * self.n_states * N_ACTIONS + pair, self.seen.shape[0] - 1)
        new = valid & ~self.seen[idx]
        keep = idx.clamp(max=self.next_state.shape[0] - 1)
        self.next_state[keep] = torch.where(valid, s_next, self.next_state[keep])
        self.reward[keep] = torch.where(valid, reward, self.reward[keep])
        self.terminal[keep] = torch.where(valid, terminal, self.terminal[keep])
        self.seen[idx] = True
        # A new pair goes to the end of the row's list; others write to the spare column.
        n_visited = self.n_visited.index_select(0, rows)
        column = torch.where(new, n_visited, self.visited.shape[1] - 1)
        self.visited[rows, column] = pair
        self.n_visited.index_copy_(0, rows, n_visited + new.long())

    def draw_flat(self, rows: torch.Tensor, u: torch.Tensor):
        """K uniformly drawn visited pairs per row, as flat indices: u [n, K] ->
        idx [n, K] (row * S * 4 + pair, the flat Q index too), s_next, reward, terminal.

        Rows with no visited pair get garbage (the trainer masks them).
        """
        n = self.n_visited.index_select(0, rows)[:, None]
        k = (u * n).long().clamp_(max=(n - 1).clamp(min=0))
        width = self.visited.shape[1]
        pair = self.visited.view(-1)[(rows * width)[:, None] + k]
        idx = (rows * (self.n_states * N_ACTIONS))[:, None] + pair
        return idx, self.next_state[idx], self.reward[idx], self.terminal[idx]

    def coverage(self, rows: torch.Tensor, valid_pairs: int) -> torch.Tensor:
        """[n] share of the valid (s, a) pairs each row has visited."""
        return self.n_visited.index_select(0, rows).float() / valid_pairs

    def export(self) -> dict[str, torch.Tensor]:
        """The learnt tables (for benchmarks' checks)."""
        return {
            "next_state": self.next_state.cpu(),
            "reward": self.reward.cpu(),
            "n_visited": self.n_visited.cpu(),
        }

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Every table the model changes, for checkpoints."""
        return {k: getattr(self, k) for k in self.TABLES}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        load_tables(self.state_dict(), state)


# --- the compiled pieces (the fused engine's kernel, trainers/fused/kernel.py) ---------------


class DynaTables(NamedTuple):
    """`DynaQ.kernel_tables()`: the Q-table and `LastObservationModel`'s tables."""

    q: QTables
    next_state: np.ndarray
    reward: np.ndarray
    terminal: np.ndarray
    seen: np.ndarray
    visited: np.ndarray
    n_visited: np.ndarray
    n_plan: int
    valid_pairs: np.float32


@base.imagines.register(DynaTables)
@piece
def _imagines(L):
    return False


base.values.register(DynaTables)(base.tabular_values)
base.target.register(DynaTables)(base.tabular_target)
base.state_value.register(DynaTables)(base.tabular_state_value)
base.trial_end.register(DynaTables)(base.tabular_trial_end)


@base.learn.register(DynaTables)
@piece
def _learn(L, n, real, x, a, qi, reward, s_next, stop, base_hash, purpose_key, known_goal):
    """`DynaQ.learn` of row n: the real update, the model's record
    (`LastObservationModel.observe`), then n planning updates (`draw_flat`)."""
    base.tabular_learn(L, n, real, x, a, qi, reward, s_next, stop, base_hash, purpose_key,
                       known_goal)  # fmt: skip
    S = L.q.n_states
    pair = x * 4 + a
    idx = n * S * 4 + pair
    if not L.seen[idx]:
        L.visited[n, L.n_visited[n]] = pair
        L.n_visited[n] += 1
    L.seen[idx] = True
    L.next_state[idx], L.reward[idx], L.terminal[idx] = s_next, reward, stop
    nv = L.n_visited[n]
    for i in range(L.n_plan):
        u = uniform(base_hash, purpose_key[U_PLAN + i])
        k = min(int(u * np.float32(nv)), max(nv - 1, 0))
        j = n * S * 4 + L.visited[n, k]
        p_next = L.next_state[j]
        p_target = base.target(L, n, True, x, a, j, L.reward[j], p_next, L.terminal[j], known_goal)
        base.q_learn(L, n, j, p_target)
    return L.n_plan


@base.imagine.register(DynaTables)
@piece
def _imagine(L, W, n, tick, x, a, qi, u):
    return False, 0, np.float32(0.0)


@base.observe.register(DynaTables)
@piece
def _observe(L, W, n, tick, x, a, qi, s_next, rewards):
    pass  # its model records in `learn`, as `DynaQ.learn` does


@base.tick_end.register(DynaTables)
@piece
def _tick_end(L, W, rows, tick):
    pass


@base.coverage.register(DynaTables)
@piece
def _coverage(L, W, n, tick):
    """`LastObservationModel.coverage` of row n."""
    return np.float32(L.n_visited[n]) / L.valid_pairs


@base.scratch.register(DynaTables)
@njit
def _scratch(L, n_rows):
    return np.zeros(1, np.int64)
