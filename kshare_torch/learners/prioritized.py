"""Prioritized sweeping (`--learner prioritized`; A. W. Moore and C. G. Atkeson,
"Prioritized sweeping: reinforcement learning with less data and less time", Machine
Learning 13, 1993; the box of section 8.4 of Sutton and Barto, 2nd ed.) on the proposed
method's model.

The model is the proposed method's (kshare_torch.model.counts: counts, the common reward
and each agent's own task reward), shared by a sharing group as the proposed method shares
it, learnt from the real steps only; it enters at the tick's end, as the proposed method's
does. The Q-table and the queue are each agent's own. Rows never imagine (p does not
apply): each tick is one real step of each agent, which

1. computes P = |r + gamma max_a' Q(s', a') - Q(s, a)| (no bootstrap at the agent's own
   goal) and queues (s, a) when P > theta (`--theta`); the real step makes no Q update;
2. pops the top pair n = `--planning-steps` times (fewer when the queue empties) and
   updates it with the config's alpha: `--backup sample` (the default) from one successor
   drawn from the model's counts with the row's own uniform and the model's reward, as the
   proposed method's imaginary step; `--backup expected` with the expectation over the
   model's successors (kshare_torch/learners/expected.py);
3. after each update of a pair from state s, gives every predecessor (s_bar, a_bar) that
   the model predicts leads to s the priority |target - Q(s_bar, a_bar)| and queues it when
   that exceeds theta. Its target follows the backup: sample, the book's R_hat(s_bar,
   a_bar, s) + gamma max_a Q(s, a) (no bootstrap when s is a known own goal); expected,
   the full expected target of (s_bar, a_bar).

Conventions (both engines):
- A queued pair keeps the larger of its priorities. Every priority that is set or raised
  takes the row's next stamp (a counter); of equal priorities the smaller stamp pops first,
  so ties pop the pair whose current priority was set first (a heap with an insertion
  counter). A popped pair leaves the queue (priority 0: 0 is "not queued", as every queued
  priority exceeds theta >= 0).
- The real step's pair waits out the tick's planning when the model does not hold it yet
  (its first observation by the group enters at the tick's end): it is queued, with its
  stamp, but cannot be popped until the next tick.
- The predecessors come from a reverse index of the group model (`Predecessors`): for each
  group and successor state, the model's cells (s_bar, a_bar, slot) with a nonzero count, in
  order of first observation (a tick's new successors in agent order). The index grows
  where the model gains a new successor, at the tick's end. A predecessor's target reads
  the group model and the agent's own task reward, as the proposed method's samples do.

Engines: the torch engine keeps the queue as a priority and a stamp table [N, S * 4 + 1]
(a dummy column last) and pops by an argmax, ties by the stamp; the kernel keeps the same
tables and, beside them, a binary heap per row (rebuilt from the tables when a kernel's
tables are made, so checkpoints hold the tables only). (priority, stamp) is a strict total
order, so the heap pops what the argmax pops.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from numba import njit

from kshare_torch.compiled import called_piece, numpy_view, piece, uniform
from kshare_torch.learners import base
from kshare_torch.learners.base import N_ACTIONS, QTable, QTables, Step
from kshare_torch.learners.expected import _expected_target, expected_target
from kshare_torch.learners.kshare import COMMON_KIND, TASK_KIND, KShare, pair_of
from kshare_torch.model.counts import (
    SlotModel,
    count_tables,
    load_tables,
    model_apply,
    model_coverage,
    model_record,
    model_sample,
    model_scratch,
)
from kshare_torch.rng import U_PLAN

NEIGHBOURS = 5
"""A cell is reached from itself and its four neighbours (envs.world: a move reaches the next
cell or stays), each by any of its 4 actions: at most 20 predecessor pairs per state."""

STAMP_NONE = torch.iinfo(torch.long).max


# --- the queue ------------------------------------------------------------------------------


class PriorityQueue:
    """Each row's priority queue over its pairs j = s * 4 + a (torch side; compiled twins:
    `queue_offer`, `queue_pop`).

    Args: n_rows N, n_pairs J = S * 4, device. `priority` and `stamp` are [N, J + 1], the last
    column a dummy that masked writes go to; `clock` [N] the next stamp of each row.
    """

    def __init__(self, n_rows: int, n_pairs: int, device):
        self.n_pairs = n_pairs
        self.width = n_pairs + 1
        self.priority = torch.zeros(n_rows, n_pairs + 1, device=device)
        self.stamp = torch.zeros(n_rows, n_pairs + 1, dtype=torch.long, device=device)
        self.clock = torch.zeros(n_rows, dtype=torch.long, device=device)
        self.built = torch.zeros(n_rows, dtype=torch.bool, device=device)
        """The kernel's heaps agree with the tables (the torch side clears it)."""

    def offer(self, rows, j, value, want) -> torch.Tensor:
        """Queue pair j[n, m] of row rows[n] with priority value[n, m] where want, keeping the
        larger priority; raised entries take stamps in column order (the pairs of one row
        must be distinct). Returns [n, m] bool: set or raised."""
        flat = rows[:, None] * self.width + torch.where(want, j, self.n_pairs)
        old = self.priority.view(-1)[flat]
        up = want & (value > old)
        stamps = self.clock.index_select(0, rows)[:, None] + up.long().cumsum(1) - 1
        flat = rows[:, None] * self.width + torch.where(up, j, self.n_pairs)
        self.priority.view(-1)[flat] = torch.where(up, value, 0.0)
        self.stamp.view(-1)[flat] = torch.where(up, stamps, 0)
        self.clock.index_add_(0, rows, up.long().sum(1))
        self.built.fill_(False)
        return up

    def pop(self, rows, want) -> tuple[torch.Tensor, torch.Tensor]:
        """Each wanting row's top pair (the largest priority, of equal ones the smallest
        stamp) leaves its queue. Returns j [n] and ok [n] (False: not wanted, or empty)."""
        prio = self.priority.index_select(0, rows)[:, : self.n_pairs]
        top = prio.amax(1)
        ok = want & (top > 0)
        stamp = self.stamp.index_select(0, rows)[:, : self.n_pairs]
        j = torch.where(prio == top[:, None], stamp, STAMP_NONE).argmin(1)
        flat = rows * self.width + torch.where(ok, j, self.n_pairs)
        self.priority.view(-1)[flat] = 0.0
        self.built.fill_(False)
        return j, ok

    TABLES = ("priority", "stamp", "clock")

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k) for k in self.TABLES}

    def load_state_dict(self, state: dict) -> None:
        load_tables(self.state_dict(), state)
        self.built.fill_(False)

    def kernel_tables(self) -> QueueTables:
        """The tables and fresh heaps (built from the tables by the kernel, row by row, on
        first use: `built`)."""
        n_rows = self.priority.shape[0]
        self.built.fill_(False)
        return QueueTables(
            numpy_view(self.priority),
            numpy_view(self.stamp),
            numpy_view(self.clock),
            np.zeros((n_rows, self.n_pairs), np.int64),
            np.full((n_rows, self.n_pairs), -1, np.int64),
            np.zeros(n_rows, np.int64),
            numpy_view(self.built),
        )


class QueueTables(NamedTuple):
    """`PriorityQueue.kernel_tables()`: its tables and a heap per row."""

    priority: np.ndarray
    """[N, J + 1] float32."""
    stamp: np.ndarray
    """[N, J + 1] int64."""
    clock: np.ndarray
    """[N] int64."""
    heap: np.ndarray
    """[N, J] the queued pairs of each row, heap[n, :size[n]] a binary heap."""
    where: np.ndarray
    """[N, J] each pair's position in its row's heap, -1 when not in it."""
    size: np.ndarray
    """[N]."""
    built: np.ndarray
    """[N] bool: the row's heap holds its queued pairs."""


@njit(_nrt=False, inline="always")
def _before(Qu, n, i, j):
    """Pair i pops before pair j: a larger priority, or an equal one set earlier."""
    pi, pj = Qu.priority[n, i], Qu.priority[n, j]
    return pi > pj or (pi == pj and Qu.stamp[n, i] < Qu.stamp[n, j])


@called_piece
def _sift_up(Qu, n, k):
    heap, where = Qu.heap, Qu.where
    j = heap[n, k]
    while k > 0:
        parent = (k - 1) >> 1
        above = heap[n, parent]
        if not _before(Qu, n, j, above):
            break
        heap[n, k] = above
        where[n, above] = k
        k = parent
    heap[n, k] = j
    where[n, j] = k


@called_piece
def _sift_down(Qu, n, k):
    heap, where, size = Qu.heap, Qu.where, Qu.size[n]
    j = heap[n, k]
    while True:
        child = 2 * k + 1
        if child >= size:
            break
        if child + 1 < size and _before(Qu, n, heap[n, child + 1], heap[n, child]):
            child += 1
        below = heap[n, child]
        if not _before(Qu, n, below, j):
            break
        heap[n, k] = below
        where[n, below] = k
        k = child
    heap[n, k] = j
    where[n, j] = k


@called_piece
def queue_push(Qu, n, j):
    """Put pair j (its priority set) into row n's heap, or move it up after a raise."""
    k = Qu.where[n, j]
    if k < 0:
        k = Qu.size[n]
        Qu.size[n] = k + 1
        Qu.heap[n, k] = j
        Qu.where[n, j] = k
    _sift_up(Qu, n, k)


@called_piece
def queue_build(Qu, n):
    """Row n's heap from its priority table (`built`)."""
    Qu.size[n] = 0
    n_pairs = Qu.where.shape[1]
    for j in range(n_pairs):
        Qu.where[n, j] = -1
    for j in range(n_pairs):
        if Qu.priority[n, j] > 0:
            queue_push(Qu, n, j)
    Qu.built[n] = True


@called_piece
def queue_offer(Qu, n, j, value, push):
    """`PriorityQueue.offer` of one pair: the larger priority stays; a set or raised one takes
    the row's next stamp (and enters the heap if push). Returns whether it was set."""
    if not value > Qu.priority[n, j]:
        return False
    Qu.priority[n, j] = value
    Qu.stamp[n, j] = Qu.clock[n]
    Qu.clock[n] += 1
    if push:
        queue_push(Qu, n, j)
    return True


@called_piece
def queue_pop(Qu, n):
    """`PriorityQueue.pop` of row n: its top pair, out of the queue; -1 when it is empty."""
    size = Qu.size[n]
    if size == 0:
        return -1
    heap = Qu.heap
    j = heap[n, 0]
    Qu.where[n, j] = -1
    Qu.priority[n, j] = np.float32(0.0)
    size -= 1
    Qu.size[n] = size
    if size > 0:
        last = heap[n, size]
        heap[n, 0] = last
        Qu.where[n, last] = 0
        _sift_down(Qu, n, 0)
    return j


# --- the reverse index of the group model ---------------------------------------------------


class Predecessors:
    """For each group and state s, the model's cells that lead to s: entries c = (s_bar * 4
    + a_bar) * w + k (k: the cell of s in the pair, w: the model's cells per pair), in order of
    first observation. `index[g * S + s, :length[g * S + s]]`, a dummy row last.

    Args: the group model, and its capacity per state (`capacity`).
    """

    def __init__(self, model, capacity: int):
        self.model = model
        self.n_states = model.n_states
        self.capacity = capacity
        dev = model.count.device
        rows = model.n_groups * model.n_states + 1
        self.index = torch.full((rows, capacity), -1, dtype=torch.long, device=dev)
        self.length = torch.zeros(rows, dtype=torch.long, device=dev)
        self.overflowed = torch.zeros(1, dtype=torch.bool, device=dev)

    def holds(self, pair, s_next, valid) -> torch.Tensor:
        """[n] the model has s_next among the successors of pair (valid rows only)."""
        md = self.model
        pair = torch.where(valid, pair, md.n_pairs)
        if isinstance(md, SlotModel):
            return valid & (md.successor.index_select(0, pair) == s_next[:, None]).any(1)
        cell = torch.where(valid, pair * md.n_states + s_next, md.count.shape[0] - 1)
        return valid & (md.count.index_select(0, cell) > 0)

    def add(self, pair, s_next) -> None:
        """The new successors of this tick's rows (their pairs now hold them), in row order;
        a pair seen twice in the tick enters once (compiled twin: `predecessors_add`)."""
        md, S = self.model, self.n_states
        w = md.n_successors
        slot_model = isinstance(md, SlotModel)
        for p, s in zip(pair.tolist(), s_next.tolist(), strict=True):
            if slot_model:
                hit = (md.successor[p] == s).nonzero()
                if not hit.numel():
                    continue  # the model overflowed and dropped it (its check raises)
                k = int(hit[0, 0])
            else:
                k = s
            key = (p // (S * N_ACTIONS)) * S + s
            entry = (p % (S * N_ACTIONS)) * w + k
            n = int(self.length[key])
            if bool((self.index[key, :n] == entry).any()):
                continue
            if n >= self.capacity:
                self.overflowed[0] = True
                continue
            self.index[key, n] = entry
            self.length[key] = n + 1

    def check(self) -> None:
        if bool(self.overflowed):
            raise RuntimeError(
                f"prioritized sweeping: a state has more than {self.capacity} predecessor "
                "pairs in the model"
            )

    TABLES = ("index", "length", "overflowed")

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k) for k in self.TABLES}


def predecessor_capacity(worlds) -> int:
    """Predecessor pairs a state can have in the model of any of `worlds` (one map, or the
    maps of `--world-change`): 4 actions from each of the cells that can move into it (itself
    and its neighbours on a grid; more if a world's moves jump)."""
    S = worlds[0].n_states
    sources = torch.zeros(S, S, dtype=torch.bool)
    for world in worlds:
        nxt = world.next_state.cpu()
        sources[torch.arange(S)[:, None].expand_as(nxt), nxt] = True
    most = int(sources.sum(0).max())
    return min(N_ACTIONS * max(most, NEIGHBOURS), S * N_ACTIONS)


# --- the learner ------------------------------------------------------------------------------


class PrioritizedSweeping(KShare):
    """Prioritized sweeping on the group model (the module docstring); `--backup expected`
    is `ExpectedPrioritizedSweeping`."""

    def __init__(self, batch):
        QTable.__init__(self, batch)
        self._init_model(batch, True)
        self.imagines = False
        self.known_goal = batch.known_goal  # [N * S + 1] the engine's table, read only
        cfg = batch.cfg
        self.extra_purposes = cfg.planning_steps
        self.theta = torch.tensor(np.float32(cfg.theta), device=batch.device)
        self.queue = PriorityQueue(batch.n_rows, batch.n_states * N_ACTIONS, batch.device)
        worlds = [w for _, w in getattr(batch, "worlds", ((0, batch.world),))]
        self.pred = Predecessors(self.model, predecessor_capacity(worlds))

    @staticmethod
    def fused_reason(cfg) -> str | None:
        if cfg.model != "slot":
            return "the fused engine runs prioritized sweeping with the slot model"
        return None

    def learn(self, state, step: Step) -> torch.Tensor:
        """The real step's priority, then up to n planning updates, each followed by its
        predecessors' priorities (compiled twin: `_learn`)."""
        act, rows = step.real_act, state["row"]
        row4 = state["row4"]
        q = self.q.view(-1)
        local = step.qi - row4
        target = self.target(state, step.r_real, step.s_real, step.term, step)
        value = (target - q.index_select(0, step.qi)).abs()
        offered = self.queue.offer(rows, local[:, None], value[:, None],
                                   (act & (value > self.theta))[:, None])[:, 0]  # fmt: skip
        # A pair new to the model waits out the tick (its observation enters at the end).
        pair = state["pair_base"] + local
        held = offered & (self.model.pair_count.index_select(0, pair) == 0)
        any_held = bool(held.any())
        if any_held:
            flat = rows * self.queue.width + torch.where(held, local, self.queue.n_pairs)
            self.queue.priority.view(-1)[flat] = 0.0
        planned = torch.zeros_like(rows)
        for i in range(self.cfg.planning_steps):
            j, ok = self.queue.pop(rows, act)
            if not bool(ok.any()):
                break
            planned += ok
            qi = row4 + j
            self.update(qi, self.plan_target(state, state["pair_base"] + j, qi, step.u[:, i]), ok)
            self._sweep(state, j // N_ACTIONS, ok)
        if any_held:
            self.queue.priority.view(-1)[flat] = torch.where(held, value, 0.0)
        return planned

    def plan_target(self, state, pair, qi, u) -> torch.Tensor:
        """[n] a planning update's target of the pairs (group model index pair, Q index qi):
        one successor drawn with u and the model's reward (compiled twin: `tabular_target`
        on `model_sample`'s draw)."""
        sample = self.model.sample_pairs(pair, qi, u)
        stop = self.known_goal.index_select(0, state["row_base"] + sample.s_next)
        return self.target(state, sample.reward, sample.s_next, stop, None)

    def predecessor_target(self, state, s, pair, qi, cell, K) -> torch.Tensor:
        """[n * K] the targets of the predecessors (pair, Q index qi, model cell `cell`, all
        [n * K]) of the rows' states s [n]: R_hat(s_bar, a_bar, s) + gamma max_a Q(s, a)."""
        md = self.model
        w = md.n_successors
        reward = md.common[pair * w + cell, 0] + md.task[qi * w + cell, 0]
        row_base = state["row_base"].repeat_interleave(K)
        s = s.repeat_interleave(K)
        stop = self.known_goal.index_select(0, row_base + s)
        return self.target({"row_base": row_base}, reward, s, stop, None)

    def _sweep(self, state, s, ok) -> None:
        """The priorities of the predecessors of each updated row's state s [n] (ok rows)."""
        entry = self.pred.index.index_select(0, state["group"] * self.n_states + s)  # [n, K]
        K = entry.shape[1]
        valid = ok[:, None] & (entry >= 0)
        entry = entry.clamp(min=0)
        w = self.model.n_successors
        j = entry // w  # the predecessor pair s_bar * 4 + a_bar
        pair = (state["pair_base"][:, None] + j).view(-1)
        qi = (state["row4"][:, None] + j).view(-1)
        target = self.predecessor_target(state, s, pair, qi, (entry % w).view(-1), K)
        value = (target - self.q.view(-1).index_select(0, qi)).abs().view_as(entry)
        self.queue.offer(state["row"], j, value, valid & (value > self.theta))

    def observe(self, state, step: Step) -> None:
        """The real steps into the group model, and their new successors into the reverse
        index (compiled twin: `_observe` and `_tick_end`)."""
        valid = step.real_act
        pair = state["pair_base"] + (step.qi - state["row4"])
        fresh = valid & ~self.pred.holds(pair, step.s_real, valid)
        r_common = step.rewards.index_select(1, self._common_idx)
        r_task = step.rewards.index_select(1, self._task_idx)
        self.model.observe_pairs(pair, step.qi, step.s_real, r_common, r_task, valid)
        if bool(fresh.any()):
            self.pred.add(pair[fresh], step.s_real[fresh])

    def check(self) -> None:
        super().check()
        self.pred.check()

    def export(self, m, state) -> dict:
        R, A, S = m.cfg.runs, m.n_agents, self.n_states
        G = m.n_groups
        span = slice(m.group_offset * S, (m.group_offset + R * G) * S)
        model = {
            **self._member_model(m),
            "predecessor": self.pred.index[span].view(R, G, S, -1).cpu().clone(),
            "n_predecessors": self.pred.length[span].view(R, G, S).cpu().clone(),
        }
        priority = self.queue.priority[m.start : m.stop, : S * N_ACTIONS]
        return {
            "q": self.member_q(m),
            **self.member_snapshots(m),
            "priority": priority.reshape(R, A, S, N_ACTIONS).cpu().clone(),
            "model": model,
        }

    def state_dict(self) -> dict:
        return {
            **super().state_dict(),
            "queue": self.queue.state_dict(),
            "predecessors": self.pred.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.queue.load_state_dict(state["queue"])
        load_tables(self.pred.state_dict(), state["predecessors"])

    # --- the fused engine --------------------------------------------------------------

    TABLES_CLASS: type = None  # set below: PrioTables

    def kernel_tables(self, state, tick: int) -> PrioTables:
        return self.TABLES_CLASS(
            self.q_tables(),
            count_tables(self.model),
            self.queue.kernel_tables(),
            numpy_view(self.pred.index),
            numpy_view(self.pred.length),
            numpy_view(self.pred.overflowed),
            self.cfg.planning_steps,
            np.float32(self.cfg.theta),
        )


class ExpectedPrioritizedSweeping(PrioritizedSweeping):
    """`--learner prioritized --backup expected`: the planning updates and the predecessors'
    priorities take the expectation over the model's successors (`expected_target`)."""

    def _succ(self, pair) -> torch.Tensor:
        md = self.model
        if isinstance(md, SlotModel):
            return md.successor.index_select(0, pair)
        return torch.arange(md.n_states, device=pair.device).expand(pair.shape[0], -1)

    def plan_target(self, state, pair, qi, u) -> torch.Tensor:
        return expected_target(self, state["row_base"], pair, qi, self._succ(pair))

    def predecessor_target(self, state, s, pair, qi, cell, K) -> torch.Tensor:
        row_base = state["row_base"].repeat_interleave(K)
        return expected_target(self, row_base, pair, qi, self._succ(pair))


# --- the compiled pieces (the fused engine's kernel, trainers/fused/kernel.py) ---------------


class PrioTables(NamedTuple):
    """`PrioritizedSweeping.kernel_tables()`."""

    q: QTables
    model: NamedTuple
    """SlotTables (kshare_torch.model.counts)."""
    queue: QueueTables
    pred: np.ndarray
    """[G * S + 1, K] `Predecessors.index`."""
    pred_length: np.ndarray
    pred_overflowed: np.ndarray
    n_plan: int
    theta: np.float32


class ExpectedPrioTables(PrioTables):
    """The expected backup's tables: the target of a planning update is `_expected_target`."""


PrioritizedSweeping.TABLES_CLASS = PrioTables
ExpectedPrioritizedSweeping.TABLES_CLASS = ExpectedPrioTables


class PrioScratch(NamedTuple):
    """A block's scratch: the model's held observations and which of them are new successors."""

    obs: NamedTuple
    fresh: np.ndarray


base.values.register(PrioTables)(base.tabular_values)
base.target.register(PrioTables)(base.tabular_target)
base.target.register(ExpectedPrioTables)(_expected_target)
base.state_value.register(PrioTables)(base.tabular_state_value)
base.trial_end.register(PrioTables)(base.tabular_trial_end)


@base.imagines.register(PrioTables)
@piece
def _imagines(L):
    return False


@base.imagine.register(PrioTables)
@piece
def _imagine(L, W, n, tick, x, a, qi, u):
    return False, 0, np.float32(0.0)


@piece
def _sweep(L, n, s, known_goal):
    """`PrioritizedSweeping._sweep` of row n: the predecessors of s, in index order."""
    M, S = L.model, L.q.n_states
    width = M.successor.shape[1]
    key = M.group[n] * S + s
    group_pair = M.group[n] * S * 4
    stop = known_goal[n * S + s]
    for e in range(L.pred_length[key]):
        entry = L.pred[key, e]
        j, k = entry // width, entry % width
        qi = n * S * 4 + j
        reward = M.common[(group_pair + j) * width + k, 0] + M.task[qi * width + k, 0]
        t = base.target(L, n, False, j // 4, j % 4, qi, reward, s, stop, known_goal)
        value = abs(t - L.q.q[qi])
        if value > L.theta:
            queue_offer(L.queue, n, j, value, True)


@base.learn.register(PrioTables)
@piece
def _learn(L, n, real, x, a, qi, reward, s_next, stop, base_hash, purpose_key, known_goal):
    """`PrioritizedSweeping.learn` of row n; returns the planning updates made."""
    Qu = L.queue
    if not Qu.built[n]:
        queue_build(Qu, n)
    t = base.target(L, n, True, x, a, qi, reward, s_next, stop, known_goal)
    value = abs(t - L.q.q[qi])
    j0 = x * 4 + a
    held = False
    if value > L.theta:
        held = L.model.pair_count[pair_of(L, n, x, a)] == 0
        queue_offer(Qu, n, j0, value, not held)
    S = L.q.n_states
    done = 0
    for i in range(L.n_plan):
        j = queue_pop(Qu, n)
        if j < 0:
            break
        done += 1
        s, b = j // 4, j % 4
        pqi = (n * S + s) * 4 + b
        u = uniform(base_hash, purpose_key[U_PLAN + i])
        moved, s2, r2 = model_sample(L.model, 0, n, 0, pair_of(L, n, s, b), pqi, u)
        t = base.target(L, n, False, s, b, pqi, r2, s2, known_goal[n * S + s2], known_goal)
        base.q_learn(L, n, pqi, t)
        _sweep(L, n, s, known_goal)
    if held:
        queue_push(Qu, n, j0)
    return done


@base.observe.register(PrioTables)
@piece
def _observe(L, W, n, tick, x, a, qi, s_next, rewards):
    """`PrioritizedSweeping.observe` of row n (the model's part waits for the tick's end)."""
    pair = pair_of(L, n, x, a)
    model_record(L.model, W.obs, n, tick, pair, qi, s_next, rewards[COMMON_KIND],
                 rewards[TASK_KIND])  # fmt: skip


@called_piece
def _slot_holds(successor, pair, s):
    """The slot of successor s in pair, -1 when the model does not hold it."""
    for k in range(successor.shape[1]):
        if successor[pair, k] == s:
            return k
    return -1


@called_piece
def predecessors_add(index, length, overflowed, successor, n_states, pair, s):
    """`Predecessors.add` of one held observation whose successor is new to its pair."""
    k = _slot_holds(successor, pair, s)
    if k < 0:
        return
    per_group = n_states * 4
    key = (pair // per_group) * n_states + s
    entry = (pair % per_group) * successor.shape[1] + k
    n = length[key]
    for e in range(n):
        if index[key, e] == entry:
            return
    if n >= index.shape[1]:
        overflowed[0] = True
        return
    index[key, n] = entry
    length[key] = n + 1


@base.tick_end.register(PrioTables)
@piece
def _tick_end(L, W, rows, tick):
    """The tick's real steps enter the model, then their new successors the reverse index."""
    ob, M = W.obs, L.model
    n_obs = ob.size[0]
    for j in range(n_obs):
        W.fresh[j] = _slot_holds(M.successor, ob.pair[j], ob.s_next[j]) < 0
    model_apply(M, ob, rows, tick)
    for j in range(n_obs):
        if W.fresh[j]:
            predecessors_add(L.pred, L.pred_length, L.pred_overflowed, M.successor,
                             M.n_states, ob.pair[j], ob.s_next[j])  # fmt: skip


@base.coverage.register(PrioTables)
@piece
def _coverage(L, W, n, tick):
    return model_coverage(L.model, W.obs, n, tick)


@base.scratch.register(PrioTables)
@njit
def _scratch(L, n_rows):
    return PrioScratch(model_scratch(L.model, n_rows), np.zeros(n_rows, np.bool_))
