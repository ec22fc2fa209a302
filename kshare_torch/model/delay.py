"""Sharing every K ticks (the sharing period, `share_every`): what arrives late.

Between two exchanges a group's model is the one of the last exchange (the base); each
agent's own real observations since then are its pending rows, and enter its own view at
once: the agent samples from the base plus its own pending rows. At the exchange (after
ticks K, 2K, ...) every member's pending rows are applied to the base tick by tick, in
(tick, agent) order, by the model's own `observe_pairs`, as if they had come one tick at a
time; the other members' observations thus arrive at the next exchange. Agents alone in
their group have no one to wait for: their rows enter the base at once (so K changes
nothing for them). With K = 1 nothing is ever pending and the engine never calls this.

The pending rows are tick-major tables [K, N] (at most K entries per agent), not a copy of
the group model per agent. The view's averages follow eq. 4's closed form over the agent's
matching rows: eta^c * R_base + sum_j (1 - eta) eta^(c-1-j) r_j.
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
    """Each agent's own real rows since the last exchange (slot model only).

    Args: K (the sharing period), N rows, the reward kinds (common, task), eta, device.
    """

    TABLES = ("pair", "agent_pair", "s_next", "r_common", "r_task", "valid")

    def __init__(self, K: int, n_rows: int, n_common: int, n_task: int, eta: float, device):
        self.K = K
        z = dict(device=device)
        self.pair = torch.zeros(K, n_rows, dtype=torch.long, **z)
        self.agent_pair = torch.zeros(K, n_rows, dtype=torch.long, **z)
        self.s_next = torch.zeros(K, n_rows, dtype=torch.long, **z)
        self.r_common = torch.zeros(K, n_rows, n_common, **z)
        self.r_task = torch.zeros(K, n_rows, n_task, **z)
        self.valid = torch.zeros(K, n_rows, dtype=torch.bool, **z)
        powers = [torch.tensor(1.0)]
        for _ in range(K):
            powers.append(powers[-1] * torch.tensor(eta, dtype=torch.float32))
        self.eta_powers = torch.stack(powers).to(device)  # eta^0..eta^K
        self.eta = eta

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k) for k in self.TABLES}

    def record(self, j: int, rows, pair, agent_pair, s_next, r_common, r_task, valid) -> None:
        """Entry j (the tick's place in the period) of `rows` (batch rows, [n]; compiled twin:
        the `model_record` piece of `DelayedTables`)."""
        self.pair[j, rows], self.agent_pair[j, rows], self.s_next[j, rows] = (
            pair,
            agent_pair,
            s_next,
        )
        self.r_common[j, rows], self.r_task[j, rows] = r_common, r_task
        self.valid[j, rows] = valid

    def gather(self, exchange) -> None:
        """Rows in several processes: every rank's entries of its own (home) rows, so that
        each rank flushes every row (kshare_torch.model.exchange.Collective)."""
        home = exchange.home
        K = self.K
        cols = [self.pair, self.agent_pair, self.s_next, self.valid]
        mine = torch.cat(
            [torch.stack([c[:, home] for c in cols], 2).double(),
             self.r_common[:, home].double(), self.r_task[:, home].double()],
            2,
        )  # [K, n_home, C]  # fmt: skip
        C = mine.shape[2]
        every = exchange.observed(home, mine.transpose(0, 1).reshape(len(home), K * C))
        every = every.view(-1, K, C).transpose(0, 1)  # [K, N, C]
        kc = self.r_common.shape[2]
        self.pair.copy_(every[..., 0].long())
        self.agent_pair.copy_(every[..., 1].long())
        self.s_next.copy_(every[..., 2].long())
        self.valid.copy_(every[..., 3] != 0)
        self.r_common.copy_(every[..., 4 : 4 + kc].float())
        self.r_task.copy_(every[..., 4 + kc :].float())

    def flush(self, model: SlotModel) -> None:
        """Apply every row's entries to the base, tick by tick, then forget them (compiled
        twin: the `model_apply` piece of `DelayedTables`)."""
        for j in range(self.K):
            model.observe_pairs(
                self.pair[j], self.agent_pair[j], self.s_next[j], self.r_common[j],
                self.r_task[j], self.valid[j],
            )  # fmt: skip
        self.valid.zero_()

    def flush_rows(self, model: SlotModel, j: int, rows: torch.Tensor) -> None:
        """Apply entry j of `rows` (batch rows in agent order) to the base (the fused
        engine's exchange for groups that have finished, trainers.fused)."""
        model.observe_pairs(
            self.pair[j, rows], self.agent_pair[j, rows], self.s_next[j, rows],
            self.r_common[j, rows], self.r_task[j, rows], self.valid[j, rows],
        )  # fmt: skip

    # --- the agent's own view: the base and its pending rows -----------------------------

    def _mine(self, cur: int, rows: torch.Tensor, pair: torch.Tensor) -> torch.Tensor:
        """[cur, n] the rows' own pending entries for their pairs."""
        return self.valid[:cur, rows] & (self.pair[:cur, rows] == pair[None])

    def sample(self, model: SlotModel, cur: int, rows, pair, agent_pair, u) -> PairSample:
        """`model.sample_pairs` from each row's view (its first `cur` pending entries on top
        of the base). Rows without matching entries get the base's sample exactly. Compiled
        twin: `view_sample`."""
        base = model.sample_pairs(pair, agent_pair, u)
        match = self._mine(cur, rows, pair)  # [cur, n]
        if not bool(match.any()):
            return base
        S, slots = model.n_states, model.slots
        p_s = torch.where(match, self.s_next[:cur, rows], -1).T  # [n, cur]
        succ = torch.cat([base.succ, p_s], 1)  # [n, slots + cur] candidates (-1: none)
        base_cnt = model.count[:-1].view(-1, slots).index_select(0, pair)
        cnt = torch.cat([base_cnt, match.T.long()], 1)
        order = torch.argsort(torch.where(succ >= 0, succ, S), dim=1)
        k = draw_successor(cnt.gather(1, order).cumsum(1), u)
        k = k.clamp(max=succ.shape[1] - 1)
        s_next = succ.gather(1, order.gather(1, k[:, None]))[:, 0].clamp(min=0)
        # The view's averages of (pair, s_next): the base's slot (0 when s_next is new to
        # the base) and the matching pending rows, eq. 4 in their order.
        in_base = base.succ == s_next[:, None]
        slot = in_base.long().argmax(1)
        has = in_base.any(1)
        r_c = torch.where(has[:, None], model.common.index_select(0, pair * slots + slot), 0.0)
        r_t = torch.where(has[:, None], model.task.index_select(0, agent_pair * slots + slot), 0.0)
        hit = (match & (self.s_next[:cur, rows] == s_next[None])).T  # [n, cur]
        c = hit.sum(1)
        j = hit.long().cumsum(1) - 1  # the order of each matching entry
        w = torch.where(
            hit, (1 - self.eta) * self.eta_powers[(c[:, None] - 1 - j).clamp(min=0)], 0.0
        )
        pc = self.r_common[:cur, rows].transpose(0, 1)  # [n, cur, kinds]
        pt = self.r_task[:cur, rows].transpose(0, 1)
        decay = self.eta_powers[c][:, None]
        # The sum over entries as a cumsum: on the CPU it adds left to right in double and
        # rounds once, an order the fused engine can repeat exactly (a sum's order is not).
        view_c = decay * r_c + (w[:, :, None] * pc).cumsum(1)[:, -1]
        view_t = decay * r_t + (w[:, :, None] * pt).cumsum(1)[:, -1]
        # The view's s_next may be a base successor other than the base sample's, so the
        # reward is always the view's (with no matching entries it is R_base exactly).
        reward = view_c.sum(1) + view_t.sum(1)
        observed = base.observed | match.any(0)
        changed = match.any(0)
        return PairSample(
            torch.where(changed, s_next, base.s_next),
            torch.where(changed, reward, base.reward),
            observed,
            base.succ,
        )

    def coverage(self, model: SlotModel, cur: int, rows, group) -> torch.Tensor:
        """[n] the share of pairs seen in each row's view: the base's, and the row's own
        pending pairs new to the base (each counted once; compiled twin: the `model_coverage`
        piece of `DelayedTables`)."""
        base = model.coverage(group)
        if cur == 0:
            return base
        p = self.pair[:cur, rows]  # [cur, n]
        new = self.valid[:cur, rows] & (
            model.pair_count.index_select(0, p.reshape(-1)).view_as(p) == 0
        )
        if not bool(new.any()):
            return base
        key = torch.where(new, p, -1).sort(0).values
        first = (key >= 0) & torch.cat([torch.ones_like(key[:1]), key[1:] != key[:-1]], 0)
        extra = first.sum(0)
        seen = model.pairs_seen.index_select(0, group) + extra
        return torch.where(extra > 0, seen.float() / model.valid_pairs, base)


# --- the compiled twins (the fused engine, trainers/fused/kernel.py) -------------------------


class DelayedTables(NamedTuple):
    """The kernel's view of a slot model shared every K ticks: the base (the last exchange's
    model) and the pending tables (`Pending`), plus an index of each row's own entries per
    pair, so that a view reads only its matching entries (`link_pending`)."""

    base: SlotTables
    K: int
    pair: np.ndarray
    agent_pair: np.ndarray
    s_next: np.ndarray
    r_common: np.ndarray
    r_task: np.ndarray
    valid: np.ndarray
    eta_powers: np.ndarray
    """[K + 1] eta^0..eta^K."""
    alone: np.ndarray
    """[N] bool: the row is alone in its group (it shares with no one, so nothing waits)."""
    link_head: np.ndarray
    """[N * S * 4] the tick of row n's newest entry on its own (s, a) this period (else -1)."""
    link_prev: np.ndarray
    """[K, N] the tick of the entry before entry j of row n on the same pair (else -1)."""


class DelayedScratch(NamedTuple):
    observations: Observations
    hits: np.ndarray
    """[K] the entries of one view."""


def delayed_tables(pending: Pending, model: SlotModel, alone: torch.Tensor, tick: int):
    """The kernel's tables of `pending` on `model` at `tick` (its links built here)."""
    S, N = model.n_states, pending.valid.shape[1]
    M = DelayedTables(
        count_tables(model),
        pending.K,
        pending.pair.numpy(),
        pending.agent_pair.numpy(),
        pending.s_next.numpy(),
        pending.r_common.numpy(),
        pending.r_task.numpy(),
        pending.valid.numpy(),
        pending.eta_powers.numpy(),
        alone.numpy(),
        np.full(N * S * 4, -1, np.int64),
        np.full((pending.K, N), -1, np.int64),
    )
    link_pending(M, tick)
    return M


@njit(cache=True)
def link_pending(M, tick):
    """Build the index of the pending entries at `tick`: link_head[n * S * 4 + s * 4 + a] is
    the tick of row n's newest entry on (s, a), link_prev[j, n] the tick of the entry before
    entry j on the same pair (older than the period's start: none). The kernel keeps it up
    to date as it records."""
    K, S = M.K, M.base.n_states
    period_start = tick - tick % K
    M.link_head[:] = -1
    for j in range(tick % K):
        for n in range(M.pair.shape[1]):
            if M.valid[j, n]:
                local = n * S * 4 + M.pair[j, n] - M.base.group[n] * S * 4
                M.link_prev[j, n] = M.link_head[local]
                M.link_head[local] = period_start + j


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
    return DelayedScratch(observations(n_rows), np.empty(M.K, dtype=np.int64))


@model_sample.register(DelayedTables)
@piece
def _delayed_sample(M, scratch, n, tick, pair, agent_pair, u):
    if M.alone[n] or tick % M.K == 0:  # nothing of the row's own is pending
        return slot_sample(M.base, scratch.observations, n, tick, pair, agent_pair, u)
    return view_sample(M, scratch.hits, n, tick, pair, agent_pair, u)


@called_piece
def view_sample(M, hits, n, tick, pair, agent_pair, u):
    """`Pending.sample` for one row: the model's imaginary step from the row's view, the base
    (the last exchange) plus its own pending entries of this period. Returns (observed,
    s_next, reward)."""
    B = M.base
    K, p_next = M.K, M.s_next
    # The row's entries on this pair, newest first along the links, then in entry order.
    period_start = tick - tick % K
    n_match = 0
    h = M.link_head[agent_pair]  # the row's own (s, a) index
    while h >= period_start:
        j = h % K
        hits[n_match] = j
        n_match += 1
        h = M.link_prev[j, n]
    for i in range(n_match // 2):
        hits[i], hits[n_match - 1 - i] = hits[n_match - 1 - i], hits[i]
    if n_match == 0:  # the base's sample exactly
        return slot_sample(B, hits, n, tick, pair, agent_pair, u)
    successor, count = B.successor, B.count
    width = successor.shape[1]
    total = n_match
    for k in range(width):
        total += count[pair * width + k]
    target = min(int(u * np.float32(total)), max(total - 1, 0))
    # The candidates (base successors and own pending successors) in increasing s'.
    cumulative, previous, s_next = 0, -1, 0
    while True:
        v = -1
        for k in range(width):
            sk = successor[pair, k]
            if sk > previous and (v < 0 or sk < v):
                v = sk
        for i in range(n_match):
            sj = p_next[hits[i], n]
            if sj > previous and (v < 0 or sj < v):
                v = sj
        if v < 0:  # counts and successors disagree: never with the model's own writes
            return False, 0, np.float32(0.0)
        for k in range(width):
            if successor[pair, k] == v:
                cumulative += count[pair * width + k]
        for i in range(n_match):
            if p_next[hits[i], n] == v:
                cumulative += 1
        if cumulative > target:
            s_next = v
            break
        previous = v
    # The view's averages of (pair, s_next): the base's slot (0 when new to the base) and the
    # matching entries in their order, eq. 4 in closed form, summed left to right in double
    # as the torch engine's cumsum does.
    r_c, r_t = np.float32(0.0), np.float32(0.0)
    for k in range(width):
        if successor[pair, k] == s_next:
            r_c = B.common[pair * width + k, 0]
            r_t = B.task[agent_pair * width + k, 0]
            break
    c = 0
    for i in range(n_match):
        if p_next[hits[i], n] == s_next:
            c += 1
    sum_c, sum_t, pos = 0.0, 0.0, 0
    p_eta = M.eta_powers
    for i in range(n_match):
        j = hits[i]
        if p_next[j, n] == s_next:
            weight = B.one_minus_eta * p_eta[c - 1 - pos]
            sum_c += np.float64(weight * M.r_common[j, n, 0])
            sum_t += np.float64(weight * M.r_task[j, n, 0])
            pos += 1
    view_c = p_eta[c] * r_c + np.float32(sum_c)
    view_t = p_eta[c] * r_t + np.float32(sum_t)
    return True, s_next, view_c + view_t


@model_record.register(DelayedTables)
@piece
def _delayed_record(M, scratch, n, tick, pair, agent_pair, s_next, r_common, r_task):
    """`Pending.record`: rows alone in their group enter the model at the tick's end as with
    K = 1; the others' entries wait for the exchange after the K-th tick."""
    if M.alone[n]:
        record_observation(M.base, scratch.observations, n, tick, pair, agent_pair, s_next,
                           r_common, r_task)  # fmt: skip
        return
    cur = tick % M.K
    M.pair[cur, n], M.agent_pair[cur, n], M.s_next[cur, n] = pair, agent_pair, s_next
    M.r_common[cur, n, 0], M.r_task[cur, n, 0] = r_common, r_task
    M.valid[cur, n] = True
    M.link_prev[cur, n] = M.link_head[agent_pair]
    M.link_head[agent_pair] = tick


@model_apply.register(DelayedTables)
@piece
def _delayed_apply(M, scratch, rows, tick):
    """`Pending.flush` after the period's last tick: every pending entry enters the model,
    tick by tick, in agent order (a group shares no rows with another block)."""
    ob = scratch.observations
    if M.alone[rows[0]]:
        apply_observations(M.base, ob)
        return
    if (tick + 1) % M.K:
        return
    for j in range(M.K):
        size = 0
        for i in range(rows.shape[0]):
            n = rows[i]
            if M.valid[j, n]:
                ob.row[size], ob.pair[size] = n, M.pair[j, n]
                ob.agent_pair[size], ob.s_next[size] = M.agent_pair[j, n], M.s_next[j, n]
                ob.common[size], ob.task[size] = M.r_common[j, n, 0], M.r_task[j, n, 0]
                size += 1
                M.valid[j, n] = False
        ob.size[0] = size
        apply_observations(M.base, ob)


@model_coverage.register(DelayedTables)
@called_piece
def _delayed_coverage(M, scratch, n, tick):
    """`Pending.coverage` of row n after tick `tick`: the base's pairs seen plus the row's own
    pending pairs new to the base, each counted once."""
    B = M.base
    cur = (tick + 1) % M.K
    if M.alone[n] or cur == 0:
        return np.float32(B.pairs_seen[B.group[n]]) / B.valid_pairs
    hits = scratch.hits
    m = 0
    for j in range(cur):
        if M.valid[j, n] and B.pair_count[M.pair[j, n]] == 0:
            hits[m] = M.pair[j, n]
            m += 1
    extra = 0
    for i in range(m):
        first = True
        for k in range(i):
            if hits[k] == hits[i]:
                first = False
                break
        if first:
            extra += 1
    return np.float32(B.pairs_seen[B.group[n]] + extra) / B.valid_pairs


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

    def __call__(self, model: SlotModel, active: torch.Tensor, call) -> int:
        """After a kernel call (call.tick0, call.tick, call.last: each block's 1 + last
        acting tick): make up the due exchanges; returns the tick's place in the period."""
        acted = call.last > call.tick0
        self.last[acted] = call.last[acted]
        pend, K = self.pending, self.pending.K
        valid = pend.valid
        due_rows = []
        for i, rows in enumerate(self.block_rows):
            if bool(active[rows].any()) or not bool(valid[:, rows].any()):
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
        if due_rows:
            rows = torch.cat(due_rows)
            for j in range(K):
                if bool(valid[j, rows].any()):
                    pend.flush_rows(model, j, rows)
            valid[:, rows] = False
        return call.tick % K
