"""The task-independent environment model of the proposed method (eqs. 2-14).

Per group: transition counts N(s, a, s') and one exponential average R_hat_k(s, a, s') per
COMMON reward kind, shared by every member. Per agent: the averages of the TASK-SPECIFIC kinds,
learnt from the agent's own transitions only.

Two storages behind one interface (`observe`, `sample`, their `observe_pairs` / `sample_pairs`
forms on precomputed pair indices, with `sample_pairs` returning a `PairSample`, `successors`
for the expected backup, `coverage`, `export`, and `state_dict` / `load_state_dict` for
checkpoints):
- `SlotModel` (the default) keeps at most `slots` observed successors per (s, a):
  memory O(S * 4 * slots). A fourth distinct successor is an error, never a silent drop.
- `DenseModel` keeps the full (S, 4, S) table: the plain reading, for small maps and tests.
Both give the same counts, P_hat, R_hat and imaginary samples for the same draws, because
`sample` walks the successors of a pair in increasing s' order in both.

Indexing: rows are agents 0..N-1 (flat over runs and agents); `group[N]` maps each agent to
its model, 0..G-1. The model is built for the whole batch's `group`; the trainer's hot path
passes each acting row's own indices (`pair_base`, `group`), so it may act on any subset of
rows without the model holding per-row vectors of that subset. A pair index is
(g * S + s) * 4 + a; each pair holds `n_successors` cells (`slots`, or S for the dense table),
cell index pair * n_successors + k; the tables carry one extra dummy row that the rows of
agents that did not act write to.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from numba import njit

from kshare_torch.compiled import called_piece, generic, numpy_view, piece
from kshare_torch.model.sharing import CombinedRows, apply_ema, cached_arange, combine_rows

N_ACTIONS = 4


class PairSample(NamedTuple):
    """What `sample_pairs` returns, the same in both storages (unpacks as a 4-tuple)."""

    s_next: torch.Tensor
    """[N] long, the imaginary successor drawn from P_hat(s, a, .)."""
    reward: torch.Tensor
    """[N] float32, sum_k R_hat_k(s, a, s_next)."""
    observed: torch.Tensor
    """[N] bool; False: the pair was never observed, nothing to imagine."""
    succ: torch.Tensor
    """[N, n_successors] long, the successor state held in each cell of the pairs (-1: an
    empty slot). Pass it back as `observe_pairs(..., succ=)` for the same pairs to save the
    lookup. DenseModel's cell k holds successor k (a view of arange(S))."""


def draw_successor(cumulative: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Index of the successor that u picks: [N, K] cumulative counts, [N] uniforms -> [N].

    cumsum + searchsorted, so the same u picks the same s' in every storage.
    """
    total = cumulative[:, -1]
    target = (u * total.float()).long().clamp(max=(total - 1).clamp(min=0))
    return torch.searchsorted(cumulative, target[:, None], right=True)[:, 0]


class _ModelBase:
    """What both storages share: the group layout, eta and the per-pair bookkeeping."""

    def __init__(
        self,
        group: torch.Tensor,
        n_states: int,
        valid_pairs: int,
        eta: float,
        n_common: int,
        n_task: int,
        n_successors: int,
    ):
        self.group = group  # [N]
        self.n_agents = group.shape[0]
        self.n_groups = int(group.max()) + 1
        self.n_states = n_states
        self.eta = eta
        self.valid_pairs = valid_pairs
        self.n_successors = n_successors
        """Successor cells held per (s, a) pair: `slots` for SlotModel, S for DenseModel.
        The cell tables (count, common, task) hold n_successors entries per pair."""
        dev = group.device
        self.n_pairs = self.n_groups * n_states * N_ACTIONS
        self.pairs_seen = torch.zeros(self.n_groups + 1, dtype=torch.long, device=dev)
        self.pair_count = torch.zeros(self.n_pairs + 1, dtype=torch.long, device=dev)
        self.common = torch.zeros(self.n_pairs * n_successors + 1, n_common, device=dev)
        self.task = torch.zeros(
            self.n_agents * n_states * N_ACTIONS * n_successors + 1, n_task, device=dev
        )
        # eta^m for m = 0..N, built by repeated products so eta^1 is exactly eta.
        powers = [torch.tensor(1.0)]
        for _ in range(self.n_agents):
            powers.append(powers[-1] * torch.tensor(eta, dtype=torch.float32))
        self.eta_powers = torch.stack(powers).to(dev)
        self.agent_index = torch.arange(self.n_agents, device=dev)
        # The (1 - eta) eta^0 weight of eq. 4 for a cell hit by one row, as combine_rows
        # computes it, so the fast path below rounds exactly as the general one.
        self.single_weight = (1.0 - eta) * self.eta_powers[0]
        self.fast_paths = dev.type == "cpu"
        """Skip the general duplicate and allocation steps when a check shows they have
        nothing to do. Each check is a host sync: cheap on CPU, costly on CUDA, so off there."""

    def pair_base(self, group: torch.Tensor) -> torch.Tensor:
        """[n] the pair index of (s, a) = (0, 0) in each row's group model: the trainer keeps
        it per row, and a row's pair index is pair_base + s * 4 + a."""
        return group * (self.n_states * N_ACTIONS)

    def pair_index(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return (self.group * self.n_states + s) * N_ACTIONS + a

    def agent_pair_index(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return (self.agent_index * self.n_states + s) * N_ACTIONS + a

    def _apply(
        self,
        cell: torch.Tensor,
        pair: torch.Tensor,
        task_cell: torch.Tensor,
        r_common: torch.Tensor,
        r_task: torch.Tensor,
        valid: torch.Tensor,
    ) -> None:
        """Parts 2 and 3 of sharing, common to both storages (see kshare_torch.model.sharing;
        compiled twin: `apply_observations`)."""
        dummy_cell = self.common.shape[0] - 1
        cell = torch.where(valid, cell, dummy_cell)
        pair = torch.where(valid, pair, self.n_pairs)
        if self.fast_paths and not _repeats(pair, self.n_pairs):
            # No two rows share a pair (the usual case): every row is the first and only
            # one of its cell, and eq. 4 is one step per row, rounded as combine_rows does.
            row_pair = pair
            new_pair = valid & (self.pair_count.index_select(0, pair) == 0)
            self.common.index_copy_(
                0,
                cell,
                self.eta_powers[1] * self.common.index_select(0, cell)
                + self.single_weight * r_common,
            )
        else:
            rows: CombinedRows = combine_rows(
                cell, pair, r_common, valid, self.eta_powers, self.eta
            )
            row_pair = rows.pair
            new_pair = rows.first_of_pair & rows.valid & (self.pair_count[rows.pair] == 0)
            apply_ema(self.common, rows)
        self.pairs_seen.index_put_(
            (torch.where(new_pair, row_pair // (self.n_states * 4), self.n_groups),),
            new_pair.long(),
            accumulate=True,
        )
        self.pair_count.index_put_((pair,), valid.long(), accumulate=True)
        self._count_add(cell, valid)
        # The task kinds: each agent writes only its own row, so no two rows collide.
        task_cell = torch.where(valid, task_cell, self.task.shape[0] - 1)
        self.task[task_cell] = (
            self.eta * self.task.index_select(0, task_cell) + (1 - self.eta) * r_task
        )

    def coverage(self, group: torch.Tensor | None = None) -> torch.Tensor:
        """[n] share of (s, a) pairs (s not a wall) observed in the models of `group` (default:
        every agent's; compiled twin of one row: `model_coverage`)."""
        group = self.group if group is None else group
        return self.pairs_seen.index_select(0, group).float() / self.valid_pairs

    TABLES = ("pairs_seen", "pair_count", "common", "task")
    """The tensors the model changes: what `state_dict` saves (storages add theirs)."""

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Every table the model changes, whole (dummy rows included), for checkpoints."""
        return {k: getattr(self, k) for k in self.TABLES}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Copy `state_dict` output back in place; ValueError naming the table if it does
        not fit."""
        load_tables(self.state_dict(), state)

    def successors(self, pair: torch.Tensor, agent_pair: torch.Tensor, succ: torch.Tensor):
        """The expected backup's terms: for each row's pair, every successor cell's state,
        probability P_hat and reward sum_k R_hat_k.

        Args: pair, agent_pair [n] as in `sample_pairs`; succ [n, n_successors] its
            `PairSample.succ`. Returns succ (-1 -> 0), prob and reward, all [n, n_successors];
            empty cells have probability 0.
        """
        w = self.n_successors
        cells = pair[:, None] * w + torch.arange(w, device=pair.device)
        count = self.count.index_select(0, cells.view(-1)).view(-1, w)
        total = count.sum(1, keepdim=True)
        prob = count.float() / total.clamp(min=1).float()
        reward = self.common.index_select(0, cells.view(-1)).sum(1).view(-1, w)
        task_cells = (agent_pair[:, None] * w + torch.arange(w, device=pair.device)).view(-1)
        reward = reward + self.task.index_select(0, task_cells).sum(1).view(-1, w)
        return succ.clamp(min=0), prob, reward

    def observed(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """[N] bool: the agent's model has seen (s[n], a[n])."""
        return self.pair_count[self.pair_index(s, a)] > 0


def _repeats(pair: torch.Tensor, dummy: int) -> bool:
    """Whether two rows hit the same pair (rows at the dummy pair aside). A host sync."""
    s = torch.sort(pair).values
    return bool(((s[1:] == s[:-1]) & (s[1:] != dummy)).any())


class DenseModel(_ModelBase):
    """Counts N[G, S, 4, S] and averages R_hat[.., S, kinds] in full.

    Args:
        group: [N] long, the model of each agent (0..G-1, any partition).
        n_states: S.  valid_pairs: the number of (s, a) pairs with s not a wall.
        eta: the averaging rate of eq. 4.  n_common, n_task: number of reward kinds of each sort.
    """

    def __init__(self, group, n_states, valid_pairs, eta, n_common=1, n_task=1):
        super().__init__(group, n_states, valid_pairs, eta, n_common, n_task, n_states)
        self.count = torch.zeros(self.n_pairs * n_states + 1, dtype=torch.long, device=group.device)

    def _count_add(self, cell, valid):
        self.count.index_put_((cell,), valid.long(), accumulate=True)

    def observe(self, s, a, s_next, r_common, r_task, valid) -> None:
        """Add one step's real transitions. s, a, s_next, valid: [N]; r_*: [N, kinds]."""
        pair = self.pair_index(s, a)
        cell = pair * self.n_states + s_next
        task_cell = self.agent_pair_index(s, a) * self.n_states + s_next
        self._apply(cell, pair, task_cell, r_common, r_task, valid)

    def observe_pairs(self, pair, agent_pair, s_next, r_common, r_task, valid, succ=None):
        """`observe` with pair = pair_index(s, a), agent_pair = agent_pair_index(s, a).

        succ: as in SlotModel.observe_pairs; the dense table needs no lookup and ignores it.
        """
        self._apply(
            pair * self.n_states + s_next,
            pair,
            agent_pair * self.n_states + s_next,
            r_common,
            r_task,
            valid,
        )

    def sample_pairs(self, pair, agent_pair, u) -> PairSample:
        """`sample` from precomputed pair indices (all [N], pair < n_pairs); see PairSample.
        Compiled twin: `dense_sample`."""
        row = self.count[:-1].view(-1, self.n_states)[pair.clamp(max=self.n_pairs - 1)]
        s_next = draw_successor(row.cumsum(1), u).clamp(max=self.n_states - 1)
        reward = self.common[pair * self.n_states + s_next].sum(1) + self.task[
            agent_pair * self.n_states + s_next
        ].sum(1)
        return PairSample(
            s_next,
            reward,
            self.pair_count[pair] > 0,
            torch.arange(self.n_states, device=pair.device).expand(pair.shape[0], -1),
        )

    def counts(self) -> torch.Tensor:
        """[G, S, 4, S] counts."""
        return self.count[:-1].view(self.n_groups, self.n_states, N_ACTIONS, self.n_states)

    def sample(self, s, a, u):
        """An imaginary step for every agent: s' ~ P_hat(s, a, .), reward = sum_k R_hat_k.

        Returns s_next [N], reward [N] float32, observed [N] bool (False: nothing to imagine).
        """
        pair = self.pair_index(s, a)
        row = self.count[:-1].view(-1, self.n_states)[pair.clamp(max=self.n_pairs - 1)]
        s_next = draw_successor(row.cumsum(1), u).clamp(max=self.n_states - 1)
        cell = pair * self.n_states + s_next
        task_cell = self.agent_pair_index(s, a) * self.n_states + s_next
        reward = self.common[cell].sum(1) + self.task[task_cell].sum(1)
        return s_next, reward, self.pair_count[pair] > 0

    TABLES = _ModelBase.TABLES + ("count",)

    def export(self) -> dict[str, torch.Tensor]:
        """The learnt counts in the dense layout and the pairs seen (for benchmarks' checks)."""
        return {"counts": self.counts().cpu(), "pairs_seen": self.pairs_seen[:-1].cpu()}


class SlotModel(_ModelBase):
    """Counts and averages of at most `slots` observed successors per (group, s, a).

    A pair's successors take slots in the order they are first observed; `sample` orders
    them by s', so it draws exactly what DenseModel draws for the same u.

    Args: as DenseModel, plus `slots`, the successors kept per pair (a move of this world
    reaches at most 3 distinct cells, so the default 4 never overflows here).
    """

    def __init__(self, group, n_states, valid_pairs, eta, n_common=1, n_task=1, slots=4):
        super().__init__(group, n_states, valid_pairs, eta, n_common, n_task, slots)
        dev = group.device
        self.slots = slots
        self.successor = torch.full((self.n_pairs + 1, slots), -1, dtype=torch.long, device=dev)
        self.count = torch.zeros(self.n_pairs * slots + 1, dtype=torch.long, device=dev)
        self.used = torch.zeros(self.n_pairs + 1, dtype=torch.long, device=dev)
        self.overflowed = torch.zeros((), dtype=torch.bool, device=dev)

    def _count_add(self, cell, valid):
        self.count.index_put_((cell,), valid.long(), accumulate=True)

    def _slot_of(self, pair, s_next, valid, succ=None):
        """The slot of s_next in each row's pair, allocating new slots (duplicates agree;
        compiled twin: the `slots_of` piece of `SlotTables`).

        succ: [N, slots] successor rows of the pairs if the caller has them; rows with valid
        False may carry any pair's row (their result is masked).
        """
        pos = cached_arange(pair.shape[0], pair.device)
        if succ is None:
            succ = self.successor.index_select(0, pair)
        match = succ == s_next[:, None]  # [N, slots]
        hit = match.any(1)
        new = valid & ~hit
        if self.fast_paths and not bool(new.any()):
            # Every successor seen this step has its slot (the usual case): none to allocate.
            return match.long().argmax(1), valid
        big = (self.n_pairs + 1) * self.n_states
        key = torch.where(new, pair * self.n_states + s_next, big)
        key_s, perm = torch.sort(key)
        is_first = torch.ones_like(new)
        is_first[1:] = key_s[1:] != key_s[:-1]
        is_first &= key_s != big
        pair_s = torch.where(key_s != big, key_s // self.n_states, self.n_pairs)
        seg_start = torch.ones_like(new)
        seg_start[1:] = pair_s[1:] != pair_s[:-1]
        firsts = is_first.long().cumsum(0)
        start = torch.cummax(torch.where(seg_start, pos, 0), 0).values
        rank = firsts - firsts[start] + is_first[start].long() - 1
        slot_s = self.used[pair_s] + rank
        overflow = (slot_s >= self.slots) & (key_s != big)
        self.overflowed |= overflow.any()
        ok = (key_s != big) & ~overflow
        write_pair = torch.where(ok, pair_s, self.n_pairs)
        self.successor[write_pair, slot_s.clamp(max=self.slots - 1)] = torch.where(
            ok, key_s % self.n_states, -1
        )
        self.used.index_put_((write_pair,), (is_first & ok).long(), accumulate=True)
        slot_new = torch.empty_like(slot_s)
        slot_new[perm] = slot_s
        new_ok = torch.empty_like(ok)
        new_ok[perm] = ok
        slot = torch.where(hit, match.long().argmax(1), slot_new.clamp(max=self.slots - 1))
        return slot, valid & (hit | new_ok)

    def observe(self, s, a, s_next, r_common, r_task, valid) -> None:
        """Add one step's real transitions. s, a, s_next, valid: [N]; r_*: [N, kinds]."""
        pair = torch.where(valid, self.pair_index(s, a), self.n_pairs)
        slot, valid = self._slot_of(pair, s_next, valid)
        cell = pair * self.slots + slot
        task_cell = self.agent_pair_index(s, a) * self.slots + slot
        self._apply(cell, pair, task_cell, r_common, r_task, valid)

    def check(self) -> None:
        """Raise if any pair ever had more distinct successors than slots (call at syncs)."""
        if bool(self.overflowed):
            raise RuntimeError(
                f"model overflow: a (state, action) pair reached more than {self.slots} "
                "distinct successor states; raise --model-slots or use --model dense"
            )

    def counts(self) -> torch.Tensor:
        """[G, S, 4, S] counts, expanded to the dense layout (for tests and final.pt)."""
        dense = torch.zeros(self.n_pairs, self.n_states, dtype=torch.long, device=self.count.device)
        succ = self.successor[:-1]
        cnt = self.count[:-1].view(self.n_pairs, self.slots)
        dense.scatter_add_(1, succ.clamp(min=0), torch.where(succ >= 0, cnt, 0))
        return dense.view(self.n_groups, self.n_states, N_ACTIONS, self.n_states)

    def sample(self, s, a, u):
        """An imaginary step for every agent: s' ~ P_hat(s, a, .), reward = sum_k R_hat_k.

        Returns s_next [N], reward [N] float32, observed [N] bool (False: nothing to imagine).
        """
        return self.sample_pairs(self.pair_index(s, a), self.agent_pair_index(s, a), u)[:3]

    def sample_pairs(self, pair, agent_pair, u) -> PairSample:
        """`sample` from precomputed pair indices (all [N], pair < n_pairs); see PairSample.

        Its `succ` is the [N, slots] successor rows, which `observe_pairs` reuses. Compiled
        twin: `slot_sample`.
        """
        succ = self.successor.index_select(0, pair)  # [N, slots]
        order = torch.argsort(torch.where(succ >= 0, succ, self.n_states), dim=1)
        cnt = self.count[:-1].view(-1, self.slots).index_select(0, pair)
        k = draw_successor(cnt.gather(1, order).cumsum(1), u).clamp(max=self.slots - 1)
        slot = order.gather(1, k[:, None])[:, 0]
        s_next = succ.gather(1, slot[:, None])[:, 0].clamp(min=0)
        reward = self.common.index_select(0, pair * self.slots + slot).sum(
            1
        ) + self.task.index_select(0, agent_pair * self.slots + slot).sum(1)
        return PairSample(s_next, reward, self.pair_count.index_select(0, pair) > 0, succ)

    def observe_pairs(self, pair, agent_pair, s_next, r_common, r_task, valid, succ=None):
        """`observe` from precomputed pair indices.

        succ: the `PairSample.succ` that `sample_pairs` returned for the same pairs, or None
        to look the rows up here.
        """
        pair = torch.where(valid, pair, self.n_pairs)
        slot, valid = self._slot_of(pair, s_next, valid, succ)
        self._apply(
            pair * self.slots + slot, pair, agent_pair * self.slots + slot, r_common, r_task, valid
        )

    TABLES = _ModelBase.TABLES + ("successor", "count", "used", "overflowed")

    def export(self) -> dict[str, torch.Tensor]:
        """The successors, counts and pairs seen, without the dummy rows."""
        return {
            "successor": self.successor[:-1].cpu(),
            "count": self.count[:-1].cpu(),
            "pairs_seen": self.pairs_seen[:-1].cpu(),
        }


def load_tables(tables: dict[str, torch.Tensor], state: dict[str, torch.Tensor]) -> None:
    """Copy state[name] into tables[name] in place, for each name of `tables` (the live
    tensors, e.g. a `state_dict()`); ValueError naming the table when one is missing or has
    another shape."""
    for name, current in tables.items():
        value = state.get(name)
        if value is None or value.shape != current.shape:
            found = "missing" if value is None else tuple(value.shape)
            raise ValueError(f"{name}: {found} against {tuple(current.shape)}")
        current.copy_(value)


# --- the compiled twins (the fused engine, trainers/fused/kernel.py) -------------------------
# A model hands the kernel its tables as a `CountTables` (numpy views of its tensors, so the
# kernel writes the model in place): `SlotTables` or `DenseTables` by storage, `NoModel` for
# learners without one. The generics below are what a learner's pieces call on them. They
# keep the torch storages' float32 operation order, so both engines stay bitwise equal. One
# common and one task reward kind (the world's): column 0 of `common` and `task`.


class NoModel(NamedTuple):
    """The tables of a learner without a group model (Q-learning, Dyna-Q's own model aside)."""

    valid_pairs: np.float32


class CountTables(NamedTuple):
    """A group model's tables (`_ModelBase`; the slot storage's `successor` and `used` are
    [1, 1] / [1] dummies in the dense one)."""

    successor: np.ndarray
    count: np.ndarray
    used: np.ndarray
    pair_count: np.ndarray
    pairs_seen: np.ndarray
    common: np.ndarray
    task: np.ndarray
    eta_powers: np.ndarray
    group: np.ndarray
    """[N] every batch row's group."""
    n_states: int
    valid_pairs: np.float32
    eta: np.float32
    one_minus_eta: np.float32
    overflowed: np.ndarray
    """[1] bool, `SlotModel.overflowed` (a fourth successor: `check` raises at the sync)."""


class SlotTables(CountTables):
    """`SlotModel`'s tables."""


class DenseTables(CountTables):
    """`DenseModel`'s tables."""


class Observations(NamedTuple):
    """A block's real transitions of one tick, in agent order, before they enter the model
    (scratch of one kernel call; `record` appends, `apply` empties)."""

    row: np.ndarray
    pair: np.ndarray
    agent_pair: np.ndarray
    s_next: np.ndarray
    slot: np.ndarray
    ok: np.ndarray
    common: np.ndarray
    task: np.ndarray
    size: np.ndarray
    """[1] int64, how many are held."""


@njit
def observations(n_rows):
    """Empty scratch for a block of n_rows agents (allocated once per kernel call)."""
    i64 = np.empty(n_rows, dtype=np.int64)
    return Observations(
        np.empty_like(i64),
        np.empty_like(i64),
        np.empty_like(i64),
        np.empty_like(i64),
        np.empty_like(i64),
        np.empty(n_rows, dtype=np.bool_),
        np.empty(n_rows, dtype=np.float32),
        np.empty(n_rows, dtype=np.float32),
        np.zeros(1, dtype=np.int64),
    )


def count_tables(model: _ModelBase) -> CountTables:
    """The kernel's view of a SlotModel or DenseModel (one reward kind of each sort)."""
    assert model.common.shape[1] == 1 and model.task.shape[1] == 1, "one kind of each sort"
    slot = isinstance(model, SlotModel)
    none = np.zeros((1, 1), np.int64)
    return (SlotTables if slot else DenseTables)(
        numpy_view(model.successor) if slot else none,
        numpy_view(model.count),
        numpy_view(model.used) if slot else none[0],
        numpy_view(model.pair_count),
        numpy_view(model.pairs_seen),
        numpy_view(model.common),
        numpy_view(model.task),
        numpy_view(model.eta_powers),
        numpy_view(model.group),
        model.n_states,
        np.float32(model.valid_pairs),
        np.float32(model.eta),
        np.float32(1 - model.eta),
        numpy_view(model.overflowed.view(1)) if slot else np.zeros(1, np.bool_),
    )


has_model = generic("has_model", "(tables) -> whether rows imagine from a group model")
model_sample = generic(
    "model_sample",
    "(tables, scratch, n, tick, pair, agent_pair, u) -> (observed, s_next, reward): an "
    "imaginary step of row n from `pair` (its group's) and `agent_pair` (its own task "
    "kinds' index), u the model's uniform",
)
model_record = generic(
    "model_record",
    "(tables, scratch, n, tick, pair, agent_pair, s_next, r_common, r_task): row n's real "
    "transition of this tick, held until the tick's end",
)
model_apply = generic(
    "model_apply", "(tables, scratch, rows, tick): the tick's real transitions enter the model"
)
model_coverage = generic(
    "model_coverage", "(tables, scratch, n, tick) -> float32 share of pairs row n has seen"
)
model_scratch = generic(
    "model_scratch", "(tables, n_rows) -> the scratch of one block", allocates=True
)


pair_index = generic(
    "pair_index", "(tables, n, x, a) -> row n's pair index of (x, a) in its group's model"
)


@pair_index.register(NoModel)
@piece
def _no_pair(M, n, x, a):
    return 0


@pair_index.register(CountTables)
@piece
def _pair(M, n, x, a):
    """`_ModelBase.pair_index` of row n: (group * S + x) * 4 + a."""
    return (M.group[n] * M.n_states + x) * 4 + a


@has_model.register(NoModel)
@piece
def _no_model(M):
    return False


@has_model.register(CountTables)
@piece
def _count_model(M):
    return True


@model_scratch.register(NoModel, CountTables)
@njit
def _observations(M, n_rows):
    return observations(n_rows)


cells_per_pair = generic("cells_per_pair", "(tables) -> successor cells held per pair")


@cells_per_pair.register(SlotTables)
@piece
def _slots(M):
    return M.successor.shape[1]


@cells_per_pair.register(DenseTables)
@piece
def _states(M):
    return M.n_states


@model_sample.register(NoModel)
@piece
def _sample_nothing(M, scratch, n, tick, pair, agent_pair, u):
    return False, 0, np.float32(0.0)


@model_record.register(NoModel)
@piece
def _record_nothing(M, scratch, n, tick, pair, agent_pair, s_next, r_common, r_task):
    pass


@model_apply.register(NoModel)
@piece
def _apply_nothing(M, scratch, rows, tick):
    pass


@model_coverage.register(NoModel)
@piece
def _cover_nothing(M, scratch, n, tick):
    return np.float32(0.0)


@model_sample.register(SlotTables)
@piece
def slot_sample(M, scratch, n, tick, pair, agent_pair, u):
    """`SlotModel.sample_pairs` for one row (`slot_draw` on the model's arrays)."""
    if M.pair_count[pair] == 0:  # an unobserved pair ends the rollout: no draw needed
        return False, 0, np.float32(0.0)
    return slot_draw(M.successor, M.count, M.common, M.task, pair, agent_pair, u)


@called_piece
def slot_draw(successor, count, common, task, pair, agent_pair, u):
    """The draw of `slot_sample`: the used slots walked in increasing s' (a few slots: a
    selection, no sort), the first whose cumulative count exceeds floor(u * total). A call
    of its own, on the arrays it reads only (a call passes each array as seven arguments)."""
    width = successor.shape[1]
    total = 0
    for k in range(width):
        if successor[pair, k] >= 0:
            total += count[pair * width + k]
    target = min(int(u * np.float32(total)), max(total - 1, 0))
    cumulative, previous, slot = 0, -1, 0
    while True:
        slot = -1
        for k in range(width):
            sk = successor[pair, k]
            if sk > previous and (slot < 0 or sk < successor[pair, slot]):
                slot = k
        if slot < 0:  # counts and successors disagree: never with the model's own writes
            return False, 0, np.float32(0.0)
        cumulative += count[pair * width + slot]
        if cumulative > target:
            break
        previous = successor[pair, slot]
    reward = common[pair * width + slot, 0] + task[agent_pair * width + slot, 0]
    return True, successor[pair, slot], reward


@model_sample.register(DenseTables)
@piece
def dense_sample(M, scratch, n, tick, pair, agent_pair, u):
    """`DenseModel.sample_pairs` for one row (`dense_draw` on the model's arrays)."""
    if M.pair_count[pair] == 0:
        return False, 0, np.float32(0.0)
    return dense_draw(M.count, M.common, M.task, M.n_states, pair, agent_pair, u)


@called_piece
def dense_draw(count, common, task, S, pair, agent_pair, u):
    """The draw of `dense_sample`: one cell per successor, walked in increasing s'."""
    total = 0
    for k in range(S):
        total += count[pair * S + k]
    target = min(int(u * np.float32(total)), max(total - 1, 0))
    cumulative, s_next = 0, S - 1
    for k in range(S):
        cumulative += count[pair * S + k]
        if cumulative > target:
            s_next = k
            break
    reward = common[pair * S + s_next, 0] + task[agent_pair * S + s_next, 0]
    return True, s_next, reward


@model_record.register(CountTables)
@piece
def record_observation(M, scratch, n, tick, pair, agent_pair, s_next, r_common, r_task):
    """Hold row n's real transition until the tick's end (`observe_pairs` takes a tick's
    rows at once, in agent order)."""
    j = scratch.size[0]
    scratch.row[j], scratch.pair[j], scratch.agent_pair[j] = n, pair, agent_pair
    scratch.s_next[j], scratch.common[j], scratch.task[j] = s_next, r_common, r_task
    scratch.size[0] = j + 1


@model_apply.register(CountTables)
@piece
def _apply_tick(M, scratch, rows, tick):
    if scratch.size[0]:  # most ticks of a small block have no real step to apply
        apply_observations(M, scratch)


@model_coverage.register(CountTables)
@piece
def _coverage(M, scratch, n, tick):
    """`_ModelBase.coverage` of row n."""
    return np.float32(M.pairs_seen[M.group[n]]) / M.valid_pairs


slots_of = generic(
    "slots_of", "(tables, scratch, n_obs): each held transition's cell in its pair (slot)"
)


@slots_of.register(DenseTables)
@piece
def _dense_slots(M, ob, n_obs):
    for j in range(n_obs):
        ob.ok[j] = True
        ob.slot[j] = ob.s_next[j]


@slots_of.register(SlotTables)
@called_piece
def _slot_slots(M, ob, n_obs):
    """`SlotModel._slot_of`: a seen successor keeps its slot; new successors of a pair take
    slots in increasing s' (the torch engine sorts the new (pair, s') keys), and rows with
    the same new key share its slot."""
    successor, used = M.successor, M.used
    width = successor.shape[1]
    for j in range(n_obs):
        ob.ok[j] = True
        ob.slot[j] = -1
        for k in range(width):
            if successor[ob.pair[j], k] == ob.s_next[j]:
                ob.slot[j] = k
    for j in range(n_obs):
        if ob.slot[j] >= 0:
            continue
        pair, first_new = ob.pair[j], True
        for i in range(j):
            if ob.pair[i] == pair and ob.slot[i] < -1:
                first_new = False
        if not first_new:
            continue  # this pair's new keys were ranked with an earlier row's
        # rank the distinct new successors of this pair; mark them with -2 - rank
        while True:
            smallest = -1
            for i in range(j, n_obs):
                if ob.pair[i] == pair and ob.slot[i] == -1:
                    if smallest < 0 or ob.s_next[i] < smallest:
                        smallest = ob.s_next[i]
            if smallest < 0:
                break
            k = used[pair]
            for i in range(j, n_obs):
                if ob.pair[i] == pair and ob.slot[i] == -1 and ob.s_next[i] == smallest:
                    ob.slot[i] = -2 - k
            if k < width:
                successor[pair, k] = smallest
                used[pair] += 1
            else:
                M.overflowed[0] = True
    for j in range(n_obs):
        if ob.slot[j] < -1:
            ob.slot[j] = -2 - ob.slot[j]
            if ob.slot[j] >= width:
                ob.ok[j] = False  # dropped; `SlotModel.check` raises at the sync


@called_piece
def apply_observations(M, ob):
    """`observe_pairs` (`_ModelBase._apply`) of the held transitions, then none are held:
    counts by addition, eq. 4 per cell for the rows of one cell in agent order in the closed
    form of `kshare_torch.model.sharing.combine_rows` (eta^m old + sum_j (1 - eta)
    eta^(m-1-j) r_j), the task kinds per agent."""
    n_obs = ob.size[0]
    if n_obs == 0:
        return
    ob.size[0] = 0
    slots_of(M, ob, n_obs)
    width = cells_per_pair(M)
    common, eta_powers, one_minus_eta = M.common, M.eta_powers, M.one_minus_eta
    for j in range(n_obs):
        if not ob.ok[j]:
            continue
        cell = ob.pair[j] * width + ob.slot[j]
        first = True
        m = 0
        for i in range(n_obs):
            if ob.ok[i] and ob.pair[i] * width + ob.slot[i] == cell:
                if i < j:
                    first = False
                m += 1
        if first:
            ema_sum = np.float32(0.0)
            pos = 0
            for i in range(j, n_obs):
                if ob.ok[i] and ob.pair[i] * width + ob.slot[i] == cell:
                    weight = one_minus_eta * eta_powers[m - 1 - pos]
                    ema_sum = ema_sum + weight * ob.common[i]
                    pos += 1
            common[cell, 0] = eta_powers[m] * common[cell, 0] + ema_sum
    for j in range(n_obs):
        if not ob.ok[j]:
            continue
        pair = ob.pair[j]
        if M.pair_count[pair] == 0:  # before this tick's rows: count the pair once
            first = True
            for i in range(j):
                if ob.ok[i] and ob.pair[i] == pair:
                    first = False
            if first:
                M.pairs_seen[M.group[ob.row[j]]] += 1
    for j in range(n_obs):
        if not ob.ok[j]:
            continue
        M.pair_count[ob.pair[j]] += 1
        M.count[ob.pair[j] * width + ob.slot[j]] += 1
        tc = ob.agent_pair[j] * width + ob.slot[j]
        M.task[tc, 0] = M.eta * M.task[tc, 0] + one_minus_eta * ob.task[j]
