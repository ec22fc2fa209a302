"""Sharing every K ticks (the sharing period, `share_every`): what arrives late.

Between two exchanges a group's model is the one of the last exchange (the base); each
agent's own real observations since then are its pending rows, and enter its own view at
once: the agent samples from the base plus its own pending rows. At the exchange (after
ticks K, 2K, ...) every member's pending rows are applied to the base tick by tick, in
(tick, agent) order, by the model's own `observe_pairs`, as if they had come one tick at a
time; the other members' observations thus arrive at the next exchange. Agents alone in
their group have no one to wait for: their rows enter the base at once (so K changes
nothing for them). With K = 1 nothing is ever pending and the engine never calls this.

The pending rows are row-major tables [N, K] (at most K entries per agent, each agent's in
tick order, so that it writes them as a stream, whatever K is): the exchange
needs every entry, in order. A view does not read them: each agent keeps its view of the
pairs it observed this period, per (agent, s, a) and successor, as running values (the
count of its own entries, and eq. 4's average as the base's cell would hold it had only
the agent's own rows been applied to it, one at a time, by the model's rule). A view thus
costs the same whatever K is, and these view tables do not grow with K.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from numba import njit

from kshare_torch.compiled import called_piece, piece
from kshare_torch.model.counts import (
    Observations,
    PairSample,
    SlotModel,
    SlotTables,
    apply_observations,
    count_tables,
    draw_successor,
    has_model,
    model_apply,
    model_coverage,
    model_record,
    model_sample,
    model_scratch,
    observations,
    pair_index,
    record_observation,
    slot_sample,
)


class Pending:
    """Each agent's own real rows since the last exchange, and its view of them (slot model
    only).

    Args: K (the sharing period), the group model (its rows, reward kinds, successor slots
    and eta size the tables).
    """

    TABLES = ("entries", "rewards", "n_entries")
    """The entries: what a checkpoint saves (the view tables are rebuilt from them)."""

    def __init__(self, K: int, model: SlotModel):
        self.K = K
        n_rows, n_common, n_task = model.n_agents, model.common.shape[1], model.task.shape[1]
        dev = model.count.device
        i32 = dict(dtype=torch.int32, device=dev)  # indices < 2^31: half the bytes of long
        # Each agent's entries in tick order, appended at its real steps only: a stream of
        # its own (whatever K) that touches only the memory it fills.
        self.entries = torch.zeros(n_rows, K, 4, **i32)
        """[N, K, 4] entry i of row n: pair, agent pair, s', the tick's place in the period."""
        self.rewards = torch.zeros(n_rows, K, n_common + n_task, device=dev)
        """[N, K, kinds] its rewards, the common kinds then the task's."""
        self.n_entries = torch.zeros(n_rows, **i32)
        """[N] the entries each row holds."""
        # The view tables, per agent pair (row * S + s) * 4 + a and successor slot; a pair's
        # cells are adjacent, so a view reads one or two cache lines.
        W, cells = model.slots, n_rows * model.n_states * 4
        self.slots, self.n_common = W, n_common
        self.own = torch.full((cells, W, 2), -1, **i32)
        """[..., 0] the successor of the agent's own entries on the pair in slot k (slots in
        order of first entry; -1: none), [..., 1] their count."""
        self.own_avg = torch.zeros(cells * W, n_common + n_task, device=dev)
        """The view's averages of (pair, successor), the common kinds then the task's: the
        base cell's, then eq. 4 per own entry."""
        self.own_new = torch.zeros(n_rows, **i32)
        """[N] the distinct pairs of the agent's entries that the base has not seen."""

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k) for k in self.TABLES}

    def record(self, j: int, model, rows, pair, agent_pair, s_next, r_common, r_task, valid):
        """The valid rows' entries at place j of the period (rows: batch rows [n]), and the
        rows' views (compiled twin: the `model_record` piece of `DelayedTables`)."""
        v = valid.nonzero()[:, 0]
        if v.numel():
            r = rows[v]
            at = self.n_entries.index_select(0, r).long()
            self.entries[r, at] = torch.stack(
                [pair[v], agent_pair[v], s_next[v], torch.full_like(pair[v], j)], 1
            ).int()
            self.rewards[r, at] = torch.cat([r_common[v], r_task[v]], 1)
            self.n_entries[r] += 1
        self._view_add(model, rows, pair, agent_pair, s_next, r_common, r_task, valid)

    def _held(self, row_mask: torch.Tensor):
        """The entries of the rows in `row_mask` [N], ordered by (tick, row): their rows [m],
        entries [m, 4] and rewards [m, kinds]."""
        counts = torch.where(row_mask, self.n_entries, 0).long()
        rows = torch.repeat_interleave(torch.arange(len(counts), device=counts.device), counts)
        first = torch.repeat_interleave(counts.cumsum(0) - counts, counts)
        at = torch.arange(len(rows), device=rows.device) - first
        entries, rewards = self.entries[rows, at], self.rewards[rows, at]
        order = torch.argsort(entries[:, 3].long() * len(counts) + rows)
        return rows[order], entries[order], rewards[order]

    def _view_add(self, model, rows, pair, agent_pair, s_next, r_common, r_task, valid):
        """Add the valid rows' entries to their views (a row's agent pairs are its own, so
        no two rows touch one cell)."""
        v = valid.nonzero()[:, 0]
        if not v.numel():
            return
        rows, pair, ap, s2 = rows[v], pair[v].long(), agent_pair[v].long(), s_next[v].long()
        W, kc = self.slots, self.n_common
        own = self.own.index_select(0, ap)  # [m, W, 2]
        match = own[:, :, 0] == s2[:, None]
        hit = match.any(1)
        free = own[:, :, 0] < 0
        fits = hit | free.any(1)
        if not bool(fits.all()):  # more successors than slots: `SlotModel.check` raises
            model.overflowed |= True
            rows, pair, ap, s2, v = rows[fits], pair[fits], ap[fits], s2[fits], v[fits]
            own, match, hit, free = own[fits], match[fits], hit[fits], free[fits]
        first = own[:, 0, 0] < 0  # the agent's first entry on the pair this period
        slot = torch.where(hit, match.long().argmax(1), free.long().argmax(1))
        cell = ap * W + slot
        # A successor new to the view starts from the base's cell (0 if the base has none).
        in_base = model.successor.index_select(0, pair) == s2[:, None]
        base_slot = in_base.long().argmax(1)
        has = in_base.any(1)[:, None]
        r = torch.cat([r_common[v], r_task[v]], 1)
        start = torch.cat(
            [model.common.index_select(0, pair * W + base_slot),
             model.task.index_select(0, ap * W + base_slot)], 1
        )  # fmt: skip
        start = torch.where(has, start, torch.zeros_like(start))
        old = torch.where(hit[:, None], self.own_avg.index_select(0, cell), start)
        # eq. 4 for one row, as the model's update rounds it (_ModelBase._apply).
        self.own_avg[cell, :kc] = (
            model.eta_powers[1] * old[:, :kc] + model.single_weight * r[:, :kc]
        )
        self.own_avg[cell, kc:] = model.eta * old[:, kc:] + (1 - model.eta) * r[:, kc:]
        count = torch.where(hit, own[torch.arange(len(v)), slot, 1], 0) + 1
        self.own[ap, slot] = torch.stack([s2, count], 1).int()
        new_pair = first & (model.pair_count.index_select(0, pair) == 0)
        self.own_new[rows] += new_pair.int()

    def rebuild(self, model: SlotModel, cur: int) -> None:
        """The view tables from the entries (after loading a checkpoint: the base has not
        changed since they were recorded). Rows' views are independent: entry i of every
        row at once."""
        self.own.fill_(-1)
        self.own_new.zero_()
        kc = self.n_common
        for i in range(int(self.n_entries.max()) if self.n_entries.numel() else 0):
            rows = (self.n_entries > i).nonzero()[:, 0]
            e, w = self.entries[rows, i].long(), self.rewards[rows, i]
            self._view_add(model, rows, e[:, 0], e[:, 1], e[:, 2], w[:, :kc], w[:, kc:],
                           torch.ones_like(rows, dtype=torch.bool))  # fmt: skip

    def gather(self, exchange) -> None:
        """Rows in several processes: every rank's entries of its own (home) rows, so that
        each rank flushes every row (kshare_torch.model.exchange.Collective)."""
        home, K = exchange.home, self.K
        mine = torch.cat([self.entries[home].double(), self.rewards[home].double()], 2)
        C = mine.shape[2]  # [n_home, K, C]
        values = torch.cat([self.n_entries[home, None].double(), mine.view(len(home), -1)], 1)
        every = exchange.observed(home, values)
        self.n_entries.copy_(every[:, 0])
        every = every[:, 1:].view(-1, K, C)
        self.entries.copy_(every[..., :4])
        self.rewards.copy_(every[..., 4:].float())

    def flush(self, model: SlotModel) -> None:
        """Apply every row's entries to the base, tick by tick, then forget them (compiled
        twin: the `model_apply` piece of `DelayedTables`)."""
        self.flush_rows(model, torch.arange(self.n_entries.shape[0], device=model.count.device))

    def flush_rows(self, model: SlotModel, rows: torch.Tensor) -> None:
        """Apply the entries of `rows` (batch rows in agent order) to the base, tick by tick,
        as `observe_pairs` of the rows' entries of each tick, then forget them (also the
        fused engine's exchange for groups that have finished, `CatchUp`)."""
        mask = torch.zeros_like(self.n_entries, dtype=torch.bool)
        mask[rows] = True
        held_rows, e, w = self._held(mask)
        self.own[e[:, 1].long()] = -1  # the views' pairs
        self.own_new[rows] = 0
        self.n_entries[rows] = 0
        if not len(held_rows):
            return
        # where each batch row sits in `rows`, for the tick's [len(rows)] tables
        place = torch.full_like(self.n_entries, -1, dtype=torch.long)
        place[rows] = torch.arange(len(rows), device=rows.device)
        kc, n = self.n_common, len(rows)
        ticks, counts = torch.unique_consecutive(e[:, 3], return_counts=True)
        start = 0
        for c in counts.tolist():
            at = place[held_rows[start : start + c]]
            cols = torch.zeros(n, 3, dtype=torch.long, device=rows.device)
            cols[at] = e[start : start + c, :3].long()
            reward = torch.zeros(n, w.shape[1], device=w.device)
            reward[at] = w[start : start + c]
            valid = torch.zeros(n, dtype=torch.bool, device=rows.device)
            valid[at] = True
            model.observe_pairs(cols[:, 0], cols[:, 1], cols[:, 2], reward[:, :kc],
                                reward[:, kc:], valid)  # fmt: skip
            start += c

    # --- the agent's own view: the base and its pending rows -----------------------------

    def sample(self, model: SlotModel, cur: int, rows, pair, agent_pair, u) -> PairSample:
        """`model.sample_pairs` from each row's view (its pending entries on top of the
        base; `cur`: the entries of the period so far). Rows without entries on the pair
        get the base's sample exactly. Compiled twin: `view_sample`."""
        base = model.sample_pairs(pair, agent_pair, u)
        own = self.own.index_select(0, agent_pair).long()  # [n, W, 2]
        changed = own[:, 0, 0] >= 0
        if not bool(changed.any()):
            return base
        S, W, kc = model.n_states, model.slots, self.n_common
        own_succ, own_cnt = own[:, :, 0], own[:, :, 1].clamp(min=0)
        succ = torch.cat([base.succ, own_succ], 1)  # [n, 2W] candidates (-1: none)
        base_cnt = model.count[:-1].view(-1, W).index_select(0, pair)
        cnt = torch.cat([base_cnt, own_cnt], 1)
        order = torch.argsort(torch.where(succ >= 0, succ, S), dim=1)
        k = draw_successor(cnt.gather(1, order).cumsum(1), u).clamp(max=2 * W - 1)
        s_next = succ.gather(1, order.gather(1, k[:, None]))[:, 0].clamp(min=0)
        # The view's averages of (pair, s_next): its own cell's where it has entries on
        # s_next, else the base's (0 where s_next is new to the base).
        in_base = base.succ == s_next[:, None]
        slot = in_base.long().argmax(1)
        has = in_base.any(1)[:, None]
        r_c = torch.where(has, model.common.index_select(0, pair * W + slot), 0.0)
        r_t = torch.where(has, model.task.index_select(0, agent_pair * W + slot), 0.0)
        in_own = own_succ == s_next[:, None]
        mine = in_own.any(1)[:, None]
        avg = self.own_avg.index_select(0, agent_pair * W + in_own.long().argmax(1))
        view_c = torch.where(mine, avg[:, :kc], r_c)
        view_t = torch.where(mine, avg[:, kc:], r_t)
        # The view's s_next may be a base successor other than the base sample's, so the
        # reward is always the view's.
        reward = view_c.sum(1) + view_t.sum(1)
        return PairSample(
            torch.where(changed, s_next, base.s_next),
            torch.where(changed, reward, base.reward),
            base.observed | changed,
            base.succ,
        )

    def coverage(self, model: SlotModel, cur: int, rows, group) -> torch.Tensor:
        """[n] the share of pairs seen in each row's view: the base's, and the row's own
        pending pairs new to the base (each counted once; compiled twin: the `model_coverage`
        piece of `DelayedTables`)."""
        base = model.coverage(group)
        if cur == 0:
            return base
        extra = self.own_new.index_select(0, rows)
        seen = model.pairs_seen.index_select(0, group) + extra
        return torch.where(extra > 0, seen.float() / model.valid_pairs, base)


# --- the compiled twins (the fused engine, trainers/fused/kernel.py) -------------------------


class DelayedTables(NamedTuple):
    """The kernel's view of a slot model shared every K ticks: the base (the last exchange's
    model), the pending entries and the views (`Pending`'s tables, numpy views)."""

    base: SlotTables
    K: int
    entries: np.ndarray
    rewards: np.ndarray
    n_entries: np.ndarray
    alone: np.ndarray
    """[N] bool: the row is alone in its group (it shares with no one, so nothing waits)."""
    own: np.ndarray
    own_avg: np.ndarray
    own_new: np.ndarray
    n_common: int
    """own_avg's column of the task kind."""


class DelayedScratch(NamedTuple):
    observations: Observations
    candidates: np.ndarray
    """[4, 2 * slots] a view's successors: state, count, own slot, base slot (-1: none)."""
    cursor: np.ndarray
    """[n_rows] the exchange's place in each row's entries."""


def delayed_tables(pending: Pending, model: SlotModel, alone: torch.Tensor):
    """The kernel's tables of `pending` on `model`."""
    return DelayedTables(
        count_tables(model),
        pending.K,
        *(getattr(pending, k).numpy() for k in Pending.TABLES),
        alone.numpy(),
        pending.own.numpy(),
        pending.own_avg.numpy(),
        pending.own_new.numpy(),
        pending.n_common,
    )


@pair_index.register(DelayedTables)
@piece
def _delayed_pair(M, n, x, a):
    return (M.base.group[n] * M.base.n_states + x) * 4 + a


@has_model.register(DelayedTables)
@piece
def _delayed_has_model(M):
    return True


@model_scratch.register(DelayedTables)
@njit
def _delayed_scratch(M, n_rows):
    width = M.own.shape[1]
    return DelayedScratch(
        observations(n_rows),
        np.empty((4, 2 * width), dtype=np.int64),
        np.empty(n_rows, dtype=np.int64),
    )


@model_sample.register(DelayedTables)
@piece
def _delayed_sample(M, scratch, n, tick, pair, agent_pair, u):
    if M.own[agent_pair, 0, 0] < 0:  # no entry of the row's own on the pair: the base's
        return slot_sample(M.base, scratch.observations, n, tick, pair, agent_pair, u)
    B = M.base
    return view_sample(B.successor, B.count, B.common, B.task, M.own, M.own_avg, M.n_common,
                       scratch.candidates, pair, agent_pair, u)  # fmt: skip


@called_piece
def view_sample(successor, count, common, task, own, own_avg, kc, cand, pair, agent_pair, u):
    """`Pending.sample` for one row with entries of its own on the pair: the imaginary step
    from the row's view, the base (the last exchange) plus its own entries of this period.
    Returns (observed, s_next, reward)."""
    width = successor.shape[1]
    # The view's successors: the base's, with the row's own counts added, then the row's
    # own successors new to the base.
    m = 0
    for k in range(width):
        if successor[pair, k] >= 0:
            cand[0, m], cand[1, m] = successor[pair, k], count[pair * width + k]
            cand[2, m], cand[3, m] = -1, k
            m += 1
    n_base = m
    for k in range(width):
        sk = own[agent_pair, k, 0]
        if sk < 0:
            break
        i = 0
        while i < n_base and cand[0, i] != sk:
            i += 1
        if i == n_base:  # new to the base
            i = m
            cand[0, i], cand[1, i], cand[3, i] = sk, 0, -1
            m += 1
        cand[1, i] += own[agent_pair, k, 1]
        cand[2, i] = k
    total = 0
    for i in range(m):
        total += cand[1, i]
    target = min(int(u * np.float32(total)), max(total - 1, 0))
    # The successors walked in increasing s' (a few: a selection, no sort), the first whose
    # cumulative count exceeds floor(u * total), as `slot_draw`.
    cumulative, previous, best = 0, -1, -1
    while True:
        best = -1
        for i in range(m):
            if cand[0, i] > previous and (best < 0 or cand[0, i] < cand[0, best]):
                best = i
        if best < 0:  # counts and successors disagree: never with the model's own writes
            return False, 0, np.float32(0.0)
        cumulative += cand[1, best]
        if cumulative > target:
            break
        previous = cand[0, best]
    # The view's averages of (pair, s'): the row's own cell where it has entries on s',
    # else the base's.
    if cand[2, best] >= 0:
        cell = agent_pair * width + cand[2, best]
        return True, cand[0, best], own_avg[cell, 0] + own_avg[cell, kc]
    k = cand[3, best]
    return True, cand[0, best], common[pair * width + k, 0] + task[agent_pair * width + k, 0]


@model_record.register(DelayedTables)
@piece
def _delayed_record(M, scratch, n, tick, pair, agent_pair, s_next, r_common, r_task):
    """`Pending.record`: rows alone in their group enter the model at the tick's end as with
    K = 1; the others' entries wait for the exchange after the K-th tick, and enter their
    own view now."""
    if M.alone[n]:
        record_observation(M.base, scratch.observations, n, tick, pair, agent_pair, s_next,
                           r_common, r_task)  # fmt: skip
        return
    i = M.n_entries[n]
    e = M.entries
    e[n, i, 0], e[n, i, 1], e[n, i, 2], e[n, i, 3] = pair, agent_pair, s_next, tick % M.K
    M.rewards[n, i, 0], M.rewards[n, i, M.n_common] = r_common, r_task
    M.n_entries[n] = i + 1
    B = M.base
    view_add(B.successor, B.common, B.task, B.pair_count, B.eta, B.one_minus_eta,
             B.overflowed, M.own, M.own_avg, M.n_common, M.own_new, n, pair, agent_pair,
             s_next, r_common, r_task)  # fmt: skip


@called_piece
def view_add(successor, common, task, pair_count, eta, one_minus_eta, overflowed, own,
             own_avg, kc, own_new, n, pair, agent_pair, s_next, r_common, r_task):  # fmt: skip
    """`Pending._view_add` of one row's entry."""
    width = successor.shape[1]
    first = own[agent_pair, 0, 0] < 0  # the row's first entry on the pair this period
    slot = 0
    while slot < width and own[agent_pair, slot, 0] >= 0:
        if own[agent_pair, slot, 0] == s_next:
            break
        slot += 1
    if slot == width:
        overflowed[0] = True  # more successors than slots: `SlotModel.check` raises
        return
    cell = agent_pair * width + slot
    if own[agent_pair, slot, 0] < 0:
        # a successor new to the view starts from the base's cell (0 if the base has none)
        own[agent_pair, slot, 0], own[agent_pair, slot, 1] = s_next, 0
        own_avg[cell, 0], own_avg[cell, kc] = np.float32(0.0), np.float32(0.0)
        for k in range(width):
            if successor[pair, k] == s_next:
                own_avg[cell, 0] = common[pair * width + k, 0]
                own_avg[cell, kc] = task[agent_pair * width + k, 0]
                break
    own_avg[cell, 0] = eta * own_avg[cell, 0] + one_minus_eta * r_common
    own_avg[cell, kc] = eta * own_avg[cell, kc] + one_minus_eta * r_task
    own[agent_pair, slot, 1] += 1
    if first and pair_count[pair] == 0:
        own_new[n] += 1


@model_apply.register(DelayedTables)
@piece
def _delayed_apply(M, scratch, rows, tick):
    """`Pending.flush` after the period's last tick: every pending entry enters the model,
    tick by tick, in agent order (a group shares no rows with another block), and the
    views are forgotten."""
    ob = scratch.observations
    if M.alone[rows[0]]:
        apply_observations(M.base, ob)
        return
    if (tick + 1) % M.K:
        return
    flush_block(M.base, ob, scratch.cursor, M.K, M.entries, M.rewards, M.n_common,
                M.n_entries, M.own, M.own_new, rows)  # fmt: skip


@called_piece
def flush_block(B, ob, cursor, K, entries, rewards, kc, n_entries, own, own_new, rows):
    """`_delayed_apply`'s exchange of one block's entries: each tick's, in agent order (the
    rows' entries merged by tick)."""
    n_rows = rows.shape[0]
    left = 0
    for i in range(n_rows):
        cursor[i] = 0
        left += n_entries[rows[i]]
    j = 0
    while left:
        size = 0
        for i in range(n_rows):
            n, c = rows[i], cursor[i]
            if c < n_entries[n] and entries[n, c, 3] == j:
                ob.row[size], ob.pair[size] = n, entries[n, c, 0]
                ob.agent_pair[size], ob.s_next[size] = entries[n, c, 1], entries[n, c, 2]
                ob.common[size], ob.task[size] = rewards[n, c, 0], rewards[n, c, kc]
                size += 1
                cursor[i] = c + 1
                own[entries[n, c, 1], :, :] = -1  # forget the view of the pair
        if size:
            ob.size[0] = size
            apply_observations(B, ob)
            left -= size
        j += 1
    for i in range(n_rows):
        n_entries[rows[i]] = 0
        own_new[rows[i]] = 0


@model_coverage.register(DelayedTables)
@piece
def _delayed_coverage(M, scratch, n, tick):
    """`Pending.coverage` of row n after tick `tick`: the base's pairs seen plus the row's own
    pending pairs new to the base."""
    B = M.base
    return np.float32(B.pairs_seen[B.group[n]] + M.own_new[n]) / B.valid_pairs


class CatchUp:
    """The fused engine's exchanges for groups whose agents have all finished: the kernel
    stops ticking a finished group, but the torch engine still exchanges its last rows when
    the period ends, so they are made up here at the batch's tick. Exact: blocks share no
    tables, and a group with no active agent only changes its model here.

    Args: the pending rows, each block's batch rows (agent order), the tick the fused engine
    started at.
    """

    def __init__(self, pending: Pending, block_rows: list[torch.Tensor], tick_made: int):
        self.pending, self.block_rows, self.tick_made = pending, block_rows, tick_made
        self.last = np.full(len(block_rows), -1, np.int64)
        self.due = np.zeros(len(block_rows), np.int64)
        self.done = np.zeros(len(block_rows), np.bool_)
        """Finished blocks with nothing pending: nothing more to make up (a check of their
        entries would cost O(K) per call)."""

    def __call__(self, model: SlotModel, active: torch.Tensor, call) -> int:
        """After a kernel call (call.tick0, call.tick, call.last: each block's 1 + last
        acting tick): make up the due exchanges; returns the tick's place in the period."""
        acted = call.last > call.tick0
        self.last[acted] = call.last[acted]
        pend, K = self.pending, self.pending.K
        held = pend.n_entries
        due_rows = []
        for i, rows in enumerate(self.block_rows):
            if self.done[i] or bool(active[rows].any()):
                continue
            if not bool(held[rows].any()):
                self.done[i] = True
                continue
            if self.due[i] == 0:
                # Its rows wait for the end of the period of its last acting tick; a group
                # that finished before this engine was made (a resume) is in the period of
                # that tick, as every earlier period was caught up before the checkpoint.
                last = self.last[i]
                self.due[i] = -(-last // K) * K if last >= 0 else (self.tick_made // K + 1) * K
            if self.due[i] <= call.tick:
                due_rows.append(rows)
                self.due[i] = 0
                self.done[i] = True
        if due_rows:
            pend.flush_rows(model, torch.cat(due_rows))
        return call.tick % K
