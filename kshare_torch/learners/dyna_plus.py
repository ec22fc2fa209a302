"""Dyna-Q+ (`--learner dyna-plus`; Sutton & Barto, Reinforcement Learning, 2nd ed., 8.3):
Dyna-Q (kshare_torch/learners/dyna.py) with an exploration bonus on the planning reward, for
worlds that change.

Everything is Dyna-Q's (the real update, the last observation of each pair, n planning
updates per real step on pairs drawn uniformly from the row's list) except two things:

- **The bonus.** A planning update on (s, a) uses the reward r + kappa * sqrt(tau), r the
  model's, tau the agent's real steps since it last tried (s, a) for real. The convention:
  at the agent's t-th real step (t = 1, 2, ...), once the model has recorded it,
  last_tried[s, a] = t for the pair just tried; each planning update of that step uses
  tau = t - last_tried[pair] (0 for the pair just tried); a pair never tried has
  last_tried = 0, so tau = t, the steps since the run's start. The real update has no
  bonus. Both engines compute it in float32: kappa as np.float32(cfg.kappa), tau as the
  float32 of the integer difference, its correctly rounded float32 root (`sqrt_f32`),
  then r + kappa * sqrt(tau), in that order.
- **The book's footnote.** Actions never tried from a state the agent has acted from enter
  the model as leading back to the same state with reward 0, not terminal, so planning may
  draw them (and their bonus grows). They enter at the agent's first real step from the
  state: its four pairs join the row's list of planning candidates at once, in action order
  0-3, before the real observation replaces the entry of the pair tried. The list is thus
  the visited states in the order of their first real step, four pairs each; a uniform u
  picks entry floor(u * len), as Dyna-Q's. A later real try of a footnote pair replaces its
  entry (the list does not change).

Coverage stays the share of the valid pairs tried for real (the footnote's entries do not
count). final.pt's "model" holds Dyna-Q's next_state, reward and n_visited (the list's
length: the pairs in the model, footnote entries included), and n_tried, last_tried and
steps (each agent's real steps so far). With planning_steps 0 it is Q-learning (as Dyna-Q
is): the bonus and the footnote act on planning only.

Both engines: `DynaPlus` (torch) and the compiled pieces for `DynaPlusTables` below.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from kshare_torch.compiled import numpy_view, piece, uniform
from kshare_torch.learners import base
from kshare_torch.learners.base import N_ACTIONS
from kshare_torch.learners.dyna import DynaQ, DynaTables, LastObservationModel
from kshare_torch.rng import U_PLAN


class DynaPlus(DynaQ):
    """`DynaQ` on a `BonusModel`: its `learn` is Dyna-Q's, the model's draws carry the bonus."""

    def __init__(self, batch):
        super().__init__(batch)
        self.model = BonusModel(batch.n_rows, batch.n_states, batch.device, batch.cfg.kappa)

    def export(self, m, state) -> dict:
        out = super().export(m, state)
        R, A, S, d = m.cfg.runs, m.n_agents, self.n_states, self.model
        span = slice(m.start * S * 4, m.stop * S * 4)
        out["model"] |= {
            "n_tried": d.n_tried[m.start : m.stop].view(R, A).cpu().clone(),
            "last_tried": d.last_tried[span].view(R, A, S, 4).cpu().clone(),
            "steps": d.steps[m.start : m.stop].view(R, A).cpu().clone(),
        }
        return out

    def kernel_tables(self, state, tick: int) -> DynaPlusTables:
        d = self.model
        return DynaPlusTables(
            *super().kernel_tables(state, tick),
            numpy_view(d.tried),
            numpy_view(d.n_tried),
            numpy_view(d.last_tried),
            numpy_view(d.steps),
            d.kappa_f32,
        )


class BonusModel(LastObservationModel):
    """Dyna-Q's last observations, with the footnote's entries and the times of the real
    tries (see the module docstring). Extra tables: tried [N * S * 4] (tried for real),
    n_tried [N], last_tried [N * S * 4] (the real step of the last try, 0: never) and steps
    [N] (real steps so far: the engine's count, which the compiled `learn` does not see).
    `state_dict` saves them all (`TABLES`)."""

    TABLES = LastObservationModel.TABLES + ("tried", "n_tried", "last_tried", "steps")

    def __init__(self, n_rows: int, n_states: int, device, kappa: float):
        super().__init__(n_rows, n_states, device)
        size = n_rows * n_states * N_ACTIONS
        self.tried = torch.zeros(size, dtype=torch.bool, device=device)
        self.n_tried = torch.zeros(n_rows, dtype=torch.long, device=device)
        self.last_tried = torch.zeros(size, dtype=torch.long, device=device)
        self.steps = torch.zeros(n_rows, dtype=torch.long, device=device)
        self.kappa_f32 = np.float32(kappa)
        # A 0-dim float32 tensor: the product rounds as the compiled twin's.
        self.kappa = torch.tensor(self.kappa_f32, device=device)
        self._actions = torch.arange(N_ACTIONS, device=device)

    def observe(self, rows, s, a, s_next, reward, terminal, valid) -> None:
        """Record one real step per row (the rows' t-th: steps += 1): the footnote's entries
        of s at its first real step, the observation (`LastObservationModel.observe`), and
        last_tried = t. All [n]; rows with valid False are ignored."""
        S4 = self.n_states * N_ACTIONS
        steps = self.steps.index_select(0, rows) + valid.long()
        self.steps.index_copy_(0, rows, steps)
        # The footnote: s's four pairs, in action order, where s is new ((s, 0) not in the
        # model). Every row writes its own four entries (old values where s is not new).
        first = rows * S4 + s * N_ACTIONS
        new = (valid & ~self.seen[first])[:, None]
        cells = first[:, None] + self._actions
        self.next_state[cells] = torch.where(new, s[:, None], self.next_state[cells])
        self.reward[cells] = torch.where(new, 0.0, self.reward[cells])
        self.terminal[cells] &= ~new
        self.seen[cells] |= new
        n_visited = self.n_visited.index_select(0, rows)
        spare = self.visited.shape[1] - 1
        column = torch.where(new, n_visited[:, None] + self._actions, spare)
        self.visited[rows[:, None], column] = s[:, None] * N_ACTIONS + self._actions
        self.n_visited.index_copy_(0, rows, n_visited + N_ACTIONS * new[:, 0].long())
        # The real observation: the pair is in the list now, so only its entry changes.
        super().observe(rows, s, a, s_next, reward, terminal, valid)
        idx = first + a
        tried = self.tried[idx]
        self.tried[idx] = tried | valid
        self.n_tried.index_copy_(0, rows, self.n_tried.index_select(0, rows) + (valid & ~tried))
        self.last_tried[idx] = torch.where(valid, steps, self.last_tried[idx])

    def draw_flat(self, rows: torch.Tensor, u: torch.Tensor):
        """`LastObservationModel.draw_flat` with the planning reward r + kappa * sqrt(tau),
        tau = steps - last_tried of the drawn pair (compiled twin: in `_learn`)."""
        idx, s_next, reward, terminal = super().draw_flat(rows, u)
        tau = self.steps.index_select(0, rows)[:, None] - self.last_tried[idx]
        return idx, s_next, reward + self.kappa * sqrt_f32(tau.float()), terminal

    def coverage(self, rows: torch.Tensor, valid_pairs: int) -> torch.Tensor:
        """[n] share of the valid (s, a) pairs each row has tried for real (`DynaQ.coverage`
        asks; compiled twin: `_coverage`)."""
        return self.n_tried.index_select(0, rows).float() / valid_pairs


def sqrt_f32(x: torch.Tensor) -> torch.Tensor:
    """The correctly rounded float32 square root of float32 x: numba's np.sqrt of a float32,
    the compiled twin's. torch's own float32 sqrt on the CPU is only faithful (its
    vectorised loop is one ulp off for about a fifth of the integers below 2**24); the
    root of float64(x), within an ulp too, rounds to the correct float32 (float64 has more
    than twice float32's digits, so no root lies within its error of a rounding midpoint;
    tests/test_dyna_plus.py checks every tau below 2**20)."""
    return torch.sqrt(x.double()).float()


# --- the compiled pieces (the fused engine's kernel, trainers/fused/kernel.py) ---------------


class DynaPlusTables(NamedTuple):
    """`DynaPlus.kernel_tables()`: `DynaTables`' fields, then `BonusModel`'s own."""

    q: base.QTables
    next_state: np.ndarray
    reward: np.ndarray
    terminal: np.ndarray
    seen: np.ndarray
    visited: np.ndarray
    n_visited: np.ndarray
    n_plan: int
    valid_pairs: np.float32
    tried: np.ndarray
    n_tried: np.ndarray
    last_tried: np.ndarray
    steps: np.ndarray
    kappa: np.float32
    PIECES_FROM = DynaTables  # Dyna-Q's pieces on the same fields, but `learn` and `coverage`


assert DynaPlusTables._fields[: len(DynaTables._fields)] == DynaTables._fields


@base.learn.register(DynaPlusTables)
@piece
def _learn(L, n, real, x, a, qi, reward, s_next, stop, base_hash, purpose_key, known_goal):
    """`DynaQ.learn` of row n on a `BonusModel`: the real update, the model's record
    (`BonusModel.observe`), then n planning updates with the bonus (`BonusModel.draw_flat`)."""
    base.tabular_learn(L, n, real, x, a, qi, reward, s_next, stop, base_hash, purpose_key,
                       known_goal)  # fmt: skip
    S = L.q.n_states
    L.steps[n] += 1
    t = L.steps[n]
    first = n * S * 4 + x * 4
    if not L.seen[first]:  # the first real step from x: its four pairs enter the model
        for b in range(4):
            L.visited[n, L.n_visited[n]] = x * 4 + b
            L.n_visited[n] += 1
            L.seen[first + b] = True
            L.next_state[first + b], L.reward[first + b] = x, np.float32(0.0)
            L.terminal[first + b] = False
    idx = first + a
    if not L.tried[idx]:
        L.tried[idx] = True
        L.n_tried[n] += 1
    L.next_state[idx], L.reward[idx], L.terminal[idx] = s_next, reward, stop
    L.last_tried[idx] = t
    nv = L.n_visited[n]
    for i in range(L.n_plan):
        u = uniform(base_hash, purpose_key[U_PLAN + i])
        k = min(int(u * np.float32(nv)), max(nv - 1, 0))
        j = n * S * 4 + L.visited[n, k]
        bonus = L.kappa * np.sqrt(np.float32(t - L.last_tried[j]))
        p_reward = L.reward[j] + bonus
        p_target = base.target(L, n, True, x, a, j, p_reward, L.next_state[j], L.terminal[j],
                               known_goal)  # fmt: skip
        base.q_learn(L, n, j, p_target)
    return L.n_plan


@base.coverage.register(DynaPlusTables)
@piece
def _coverage(L, W, n, tick):
    """`BonusModel.coverage` of row n."""
    return np.float32(L.n_tried[n]) / L.valid_pairs
