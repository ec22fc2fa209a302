"""A slot model shared by agents in separate processes, on the fused engine.

A rank holds a replica of every group model but runs only its own (home) rows, so the rows
of a group's other members are not here. It runs its kernel with the delayed-sharing tables
of kshare_torch/model/delay.py, K ticks per call (K = 1 included): an agent's own real rows
enter its own view at once, the other members' at the exchange after the period's last
tick. There `RankSharing.exchange` gathers every rank's pending entries of its home rows
(one all_gather) and applies every row's, tick by tick in (tick, agent) order, with the
kernel's own `model_apply` (`flush_block`): what one process computes with the same K, bit
for bit. The other ranks' entries are written into their rows' pending entries only, never
into the views (`own`, `own_avg`, `own_new`): a rank reads only its home rows' views. With
K = 1 nothing is pending between ticks, and the delayed view is the base: every row's
tick-t transition enters the model at the tick's end and is seen by all at tick t + 1,
which is the K = 1 tick.

The coverage of a trial that ended on a period's last tick waits for the exchange too (the
kernel writes NaN there; the exchange writes the value). Agents alone in their group share
with no one: their rows enter the model at once, on their own rank only, and `whole_alone`
copies those groups from their rank when the run ends.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from numba import njit

from kshare_torch.compiled import entry_for, piece, stamp_with_sources
from kshare_torch.model.counts import (
    SlotModel,
    has_model,
    model_apply,
    model_coverage,
    model_record,
    model_sample,
    model_scratch,
    pair_index,
)
from kshare_torch.model.delay import DelayedTables, Pending, delayed_tables

COLUMNS = 6
"""An entry on the wire: pair, agent pair, s', the tick's place in the period, the common and
the task reward (after the row's count of entries: 1 + K * COLUMNS float64 per row)."""


class RankTables(NamedTuple):
    """The kernel's tables of a rank's replica: the delayed tables, whose exchange at the end
    of a period is the host's (`RankSharing.exchange`), not the kernel's."""

    inner: DelayedTables


@pair_index.register(RankTables)
@piece
def _rank_pair(M, n, x, a):
    return pair_index(M.inner, n, x, a)


@has_model.register(RankTables)
@piece
def _rank_has_model(M):
    return True


@model_scratch.register(RankTables)
@njit
def _rank_scratch(M, n_rows):
    return model_scratch(M.inner, n_rows)


@model_sample.register(RankTables)
@piece
def _rank_sample(M, scratch, n, tick, pair, agent_pair, u):
    return model_sample(M.inner, scratch, n, tick, pair, agent_pair, u)


@model_record.register(RankTables)
@piece
def _rank_record(M, scratch, n, tick, pair, agent_pair, s_next, r_common, r_task):
    model_record(M.inner, scratch, n, tick, pair, agent_pair, s_next, r_common, r_task)


@model_apply.register(RankTables)
@piece
def _rank_apply(M, scratch, rows, tick):
    """The delayed tables' tick end, but for the flush after a period's last tick of a
    shared group: the other ranks' entries are not here yet."""
    D = M.inner
    if D.alone[rows[0]] or (tick + 1) % D.K:
        model_apply(D, scratch, rows, tick)


@model_coverage.register(RankTables)
@piece
def _rank_coverage(M, scratch, n, tick):
    """The delayed tables' coverage, but NaN after a period's last tick of a shared group:
    the exchange changes the model before the trial's record is final (it writes it)."""
    D = M.inner
    if not D.alone[n] and (tick + 1) % D.K == 0:
        return np.float32(np.nan)
    return model_coverage(D, scratch, n, tick)


@njit(cache=True)
def _scratch(D, n_rows):
    return model_scratch(D, n_rows)


@njit(cache=True)
def _pack(D, home, send):
    """send[i]: home row home[i]'s count of entries, then its entries (send [shard, 1 + K *
    COLUMNS]; only the count's first are read)."""
    kc = D.n_common
    for i in range(home.shape[0]):
        n = home[i]
        held = D.n_entries[n]
        send[i, 0] = held
        for c in range(held):
            o = 1 + c * COLUMNS
            send[i, o] = D.entries[n, c, 0]
            send[i, o + 1] = D.entries[n, c, 1]
            send[i, o + 2] = D.entries[n, c, 2]
            send[i, o + 3] = D.entries[n, c, 3]
            send[i, o + 4] = D.rewards[n, c, 0]
            send[i, o + 5] = D.rewards[n, c, kc]


@njit(cache=True)
def _apply_exchange(D, scratch, recv, homes, me, order, blocks, tick, cover, trials_done):
    """The exchange after tick `tick` (a period's last): the other ranks' entries (recv
    [world * shard, 1 + K * COLUMNS], rank r's rows homes[r], -1 padded) into the pending
    entries of their rows (not into views: only a rank's own rows' views are read, and the
    other rows' stay empty), every shared group's entries into its model (`model_apply`,
    (tick, agent) order, which forgets the views), then the coverage of the home rows'
    trials that ended at this tick (cover [N, T + 1])."""
    world, shard = homes.shape
    kc = D.n_common
    for r in range(world):
        if r == me:
            continue
        for i in range(shard):
            n = homes[r, i]
            if n < 0:
                continue
            w = recv[r * shard + i]
            held = np.int32(w[0])
            for c in range(held):
                o = 1 + c * COLUMNS
                D.entries[n, c, 0] = np.int32(w[o])
                D.entries[n, c, 1] = np.int32(w[o + 1])
                D.entries[n, c, 2] = np.int32(w[o + 2])
                D.entries[n, c, 3] = np.int32(w[o + 3])
                D.rewards[n, c, 0] = np.float32(w[o + 4])
                D.rewards[n, c, kc] = np.float32(w[o + 5])
            D.n_entries[n] = held
    for b in range(blocks.shape[0] - 1):
        rows = order[blocks[b] : blocks[b + 1]]
        if not D.alone[rows[0]]:
            model_apply(D, scratch, rows, tick)
    for i in range(shard):
        n = homes[me, i]
        if n < 0 or trials_done[n] == 0:
            continue
        t = trials_done[n] - 1
        if np.isnan(cover[n, t]):
            cover[n, t] = model_coverage(D, scratch, n, tick)


# They compile the model's pieces into themselves: their caches go stale with any model file.
for _fn in (_scratch, _pack, _apply_exchange):
    stamp_with_sources(_fn, sorted(Path(__file__).resolve().parent.glob("*.py")))


class RankSharing:
    """The exchanges of one rank's replica of the group models (the fused engine's).

    Args:
        pending: the rows' pending tables (the learner's, K > 1; a K = 1 one otherwise).
        model: the replica.  alone: [N] bool, rows alone in their group.
        exchange: the batch's `Collective` (its `home` is this rank's rows).
    """

    def __init__(self, pending: Pending, model: SlotModel, alone: torch.Tensor, exchange):
        self.pending, self.model, self.alone, self.exchange = pending, model, alone, exchange
        self.K = pending.K
        homes = exchange.homes()  # [world, shard] every rank's rows, -1 padded
        self.homes = homes.numpy()
        self.me = exchange.rank
        self.home = exchange.home.numpy()
        world, shard = homes.shape
        # The wire: preallocated, so an exchange allocates nothing (K = 1: one per tick).
        width = 1 + self.K * COLUMNS
        self.send = torch.zeros(shard, width, dtype=torch.float64)
        self.recv = torch.zeros(world * shard, width, dtype=torch.float64)
        self._send, self._recv = self.send.numpy(), self.recv.numpy()
        self.tables: DelayedTables | None = None
        self._scratch = None
        self._pack = self._apply = None  # their compiled entries for these tables

    def kernel_tables(self, tick: int) -> RankTables:
        """The kernel's tables at `tick` (the exchange works on the same arrays)."""
        self.tables = delayed_tables(self.pending, self.model, self.alone)
        self._scratch = _scratch(self.tables, len(self.alone))
        self._pack = self._apply = None
        return RankTables(self.tables)

    def exchange_at(self, tick: int, order, blocks, cover, trials_done) -> None:
        """The exchange after the period that ends at `tick` (the ticks done): see
        `_apply_exchange`; order and blocks: the host's blocks (agent order)."""
        D = self.tables
        pack_args = (D, self.home, self._send)
        args = (D, self._scratch, self._recv, self.homes, self.me, order, blocks, tick - 1,
                cover, trials_done)  # fmt: skip
        if self._pack is None:  # once per tables: K = 1 exchanges every tick
            self._pack, self._apply = (
                entry_for(_pack, *pack_args),
                entry_for(_apply_exchange, *args),
            )
        self._pack(*pack_args)
        self.exchange.gather_into(self.send, self.recv)
        self._apply(*args)


def whole_alone(model: SlotModel, alone: torch.Tensor, owner: torch.Tensor, exchange) -> None:
    """After a distributed run: the models of the groups of one agent, from the agent's rank
    (only it wrote them). owner [N]: each row's rank."""
    rows = alone.nonzero()[:, 0]
    if not len(rows):
        return
    S4, w = model.n_states * 4, model.slots
    g = model.group.index_select(0, rows)
    span = torch.arange(S4)
    cells = torch.arange(S4 * w)
    where = {
        "successor": (g[:, None] * S4 + span).reshape(-1),
        "used": (g[:, None] * S4 + span).reshape(-1),
        "pair_count": (g[:, None] * S4 + span).reshape(-1),
        "count": (g[:, None] * S4 * w + cells).reshape(-1),
        "common": (g[:, None] * S4 * w + cells).reshape(-1),
        "pairs_seen": g,
        "task": (rows[:, None] * S4 * w + cells).reshape(-1),
    }
    per_row = {"pairs_seen": 1, "task": S4 * w, "count": S4 * w, "common": S4 * w}
    own = owner.index_select(0, rows)
    for name, index in where.items():
        table = getattr(model, name)
        parts = exchange.gather_tables(table)
        rank_of = own.repeat_interleave(per_row.get(name, S4))
        for r, part in enumerate(parts):
            sel = index[rank_of == r]
            table.index_copy_(0, sel, part.index_select(0, sel))
