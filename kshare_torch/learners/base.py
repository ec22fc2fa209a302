"""The learner interface, on both engines, and the tabular base every table learner shares.

The engine owns the tick (SPEC 4, `trainers.engine.Batch.step`, parts 1-7): the uniforms,
the real/imaginary choice and the rollouts, the world, known goals, visits, the trial
records, compaction, checkpoints and the results. A learner owns its value function and its
model, and fills in its parts of the tick, once in torch and once compiled:

    part  torch method (Learner)     compiled generic (this module)   what it does
    3     values(state, x, rx)       values(L, n, x, out)             action values to act on
    3     epsilon(state)             epsilon(L, n, trials_done, eps)  the exploration rate
    4     imagine(state, qi, u)      imagine(L, W, n, tick, ...)      an imaginary step
    5     learn(state, step)         learn(L, n, real, ...)           the value updates
    6     observe(state, step)       observe(L, W, n, ...)            real steps to the model
    6                                tick_end(L, W, rows, tick)       ... entering it
    7     coverage(state)            coverage(L, W, n, tick)          the model's coverage
    7     after_tick(...)            trial_end(L, n, trials_done)     at a trial's end

`L` is the learner's tables (`Learner.kernel_tables()`: a NamedTuple of numpy views of its
tensors, of the learner's own class) and `W` the scratch of one block of rows
(`scratch(L, n_rows)`). A learner module holds both sides: its `Learner` subclass and its
compiled pieces, registered for its tables' class (`kshare_torch.compiled.generic`). The
target rule (`QTable.target` / `target`) is one hook with one copy per engine.

A new learner is one module and one line in `kshare_torch.learners.registry.REGISTRY`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from numba import njit

from kshare_torch.compiled import called_piece, generic, max4, numpy_view, piece, uniform
from kshare_torch.model.counts import load_tables
from kshare_torch.model.exchange import Local
from kshare_torch.rng import U_ACTION, U_EXPLORE, U_TIE

N_ACTIONS = 4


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
    """What `imagine` returned (a `PairSample` of kshare_torch.model.counts, and the
    learner's context)."""
    stop_im: torch.Tensor | None = None
    """The imaginary successor is a known own goal (no bootstrap)."""


class Learner:
    """The interface; see the module docstring. Subclasses set the class fields.

    Besides the parts of the tick: `export(member, state)` (its part of final.pt: "q",
    "model" and any other entries), `state_dict` / `load_state_dict` (its part of a
    checkpoint), `check()` (at syncs), `summary()` (its entries of summary.json) and
    `row_state()` (per-row vectors the engine keeps in its state, so that compaction moves
    them with the rows). `state` is the engine's per-row TensorDict of the rows that act
    (trainers.engine.ROW_KEYS), and `step` a `Step`.
    """

    imagines: bool = False
    """Rows may take imaginary steps in the model (step or trial mode, with probability p)."""
    extra_purposes: int = 0
    """Uniforms per row and tick the learner draws beyond the engine's (rng.U_PLAN...)."""
    compacts: bool = True
    """The learner's tables take any subset of rows, so the engine may drop finished rows."""
    exchange = Local()
    """Where the model updates of other processes' rows come from (`Batch.restrict`)."""

    def __init__(self, batch):
        self.cfg = batch.cfg
        self.info = batch.info
        """The learner's registry entry (kshare_torch.learners.registry.LearnerInfo)."""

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

    # --- the fused engine (trainers/fused): what its host asks of a learner ---------------

    @staticmethod
    def fused_reason(cfg) -> str | None:
        """Why the fused engine cannot run this learner with `cfg`'s settings (None: it can;
        `registry.fused_reason` asks)."""
        return None

    def kernel_tables(self, state, tick: int) -> NamedTuple:
        """The tables the compiled pieces read and write: numpy views of this learner's
        tensors (the kernel changes them in place), as a NamedTuple of the learner's class."""
        raise NotImplementedError

    def kernel_blocks(self) -> np.ndarray:
        """[N] the block of each batch row: rows that share a table (a group model) form one
        block, which the kernel ticks in agent order; blocks run side by side."""
        return np.arange(self.n_rows)

    def kernel_ticks(self, tick: int, n_ticks: int) -> int:
        """How many of the next n_ticks ticks one kernel call may run (the host has work for
        the learner after it: `after_kernel`)."""
        return n_ticks

    def after_kernel(self, state, call) -> bool:
        """After a kernel call (`trainers.fused.host.KernelCall`: its ticks, the blocks' last
        acting ticks); True when `kernel_tables` must be made again."""
        return False

    def gather_replicas(self, owner: torch.Tensor) -> None:
        """After a distributed run on the fused engine: make whole the tables that only a
        row's own rank wrote, besides `row_tables` (owner [N]: each row's rank)."""


# --- the tabular base -----------------------------------------------------------------------


def epsilon_greedy(
    q_rows: torch.Tensor,
    u_explore: torch.Tensor,
    u_action: torch.Tensor,
    u_tie: torch.Tensor,
    epsilon: float,
) -> torch.Tensor:
    """Epsilon-greedy actions with ties among the maxima broken uniformly at random (compiled
    twin: `epsilon_greedy_row`).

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


def best_values(q, rs) -> torch.Tensor:
    """[n] max_a Q(s, a) at rows rs = row * S + s of q.view(-1, 4) (compiled twin:
    `max_value`)."""
    return q.view(-1, N_ACTIONS).index_select(0, rs).amax(1)


def max_target(q, reward, rs_next, stop, gamma) -> torch.Tensor:
    """The max rule of eq. 1 / 15 / 16, [n]: r + gamma max_a' Q(s', a'), no bootstrap where
    `stop` (s' terminal). rs_next: [n] long, row * S + s'."""
    return reward + gamma * torch.where(stop, 0.0, best_values(q, rs_next))


def q_write(q, idx, target, valid, alpha: float) -> None:
    """Q(s, a) <- (1 - alpha) Q(s, a) + alpha target at the flat indices idx [n] (valid rows
    only), each product rounded to float32 (compiled twin: the `learn` piece of `QTables`
    learners with `ConstantStep`)."""
    flat = q.view(-1)
    old = flat.index_select(0, idx)
    # Rows are distinct, so the indices are too: index_copy_ needs no accumulation.
    flat.index_copy_(0, idx, torch.where(valid, (1 - alpha) * old + alpha * target, old))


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


def q_update_flat(q, idx, reward, rs_next, stop, valid, alpha: float, gamma: float) -> None:
    """`q_update` on precomputed flat indices: idx = (row * S + s) * 4 + a, rs_next = row * S
    + s' (the same arithmetic)."""
    q_write(q, idx, max_target(q, reward, rs_next, stop, gamma), valid, alpha)


class ConstantStepSize:
    """The constant step size alpha (Table 3): `write` is `q_write`."""

    def __init__(self, alpha: float):
        self.alpha = alpha

    def write(self, q, idx, target, valid) -> None:
        q_write(q, idx, target, valid, self.alpha)

    def kernel_tables(self):
        return ConstantStep(np.float32(1 - self.alpha), np.float32(self.alpha))

    def state_dict(self) -> dict:
        return {}


class QTable(Learner):
    """What the tabular learners share: one Q-table [N, S, 4] indexed by batch row, its
    snapshots at the configs' `q_snapshot_trials` (final.pt's q_at), the target rule
    (`target`, the max rule) and the step size (`step_size`: constant, or a schedule)."""

    def __init__(self, batch):
        super().__init__(batch)
        self.n_states = batch.n_states
        self.n_rows = batch.n_rows
        self.q = torch.zeros(batch.n_rows, batch.n_states, 4, device=batch.device)
        self.step_size = ConstantStepSize(batch.cfg.alpha)
        self._init_snapshots(batch)

    def _init_snapshots(self, batch) -> None:
        """q_at [N * K, S, 4] (K: the most snapshots of a config) and q_slot [N * (T + 1)]:
        the q_at entry of a row whose trial count just reached a snapshot trial, else -1.
        Both None when no config asks for snapshots."""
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
        """[n, 4] Q(x, .) of each row (compiled twin: `tabular_values`)."""
        return self.q.view(-1, 4).index_select(0, rx)

    def state_value(self, rs: torch.Tensor) -> torch.Tensor:
        """[n] the value a target bootstraps from at rows rs = row * S + s: max_a Q(s, a)
        (compiled twin: `tabular_state_value`, by the rule of `rule_tables`)."""
        return best_values(self.q, rs)

    def target(self, state, reward, s_next, stop, step: Step) -> torch.Tensor:
        """The target rule, [n]: reward + gamma * V(s'), V = `state_value`, none where `stop`
        (compiled twin: `tabular_target`). step: the tick (a rule may read more of it)."""
        best = self.state_value(state["row_base"] + s_next)
        return reward + self.cfg.gamma * torch.where(stop, 0.0, best)

    def update(self, idx, target, valid) -> None:
        """Move Q(idx) towards target by the step size (valid rows only; compiled twin:
        `q_learn`)."""
        self.step_size.write(self.q, idx, target, valid)

    def row_tables(self) -> dict[str, torch.Tensor]:
        out = {"q": self.q}
        if self.q_at is not None:  # row-major: row n's snapshots are entries n*K..n*K+K-1
            out["q_at"] = self.q_at.view(self.q.shape[0], -1)
        return out

    def after_tick(self, state, step: Step, ended: torch.Tensor, tick: int) -> None:
        """Copy the tables of the rows whose trial count just reached a snapshot trial (a
        trial ended this tick: one check per tick, a copy only at a snapshot; compiled twin:
        `trial_end`)."""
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
        """The tables every tabular learner checkpoints: q, q_at when snapshots are on, and
        the step size's (the visits schedule's counts)."""
        out = {"q": self.q} | ({"q_at": self.q_at} if self.q_at is not None else {})
        return out | self.step_size.state_dict()

    def load_q(self, state: dict) -> None:
        load_tables(self.table_state(), state)

    def q_tables(self) -> QTables:
        """The kernel's view of the Q-table, its snapshots and the step size."""
        none = np.zeros(1, np.int64)
        return QTables(
            numpy_view(self.q.view(-1)),
            numpy_view(self.q_at.view(-1)) if self.q_at is not None else np.zeros(1, np.float32),
            numpy_view(self.q_slot) if self.q_slot is not None else none,
            self.n_states,
            self.q_slot.shape[0] // self.n_rows if self.q_slot is not None else 1,
            np.float32(self.cfg.gamma),
            self.step_size.kernel_tables(),
            self.rule_tables(),
        )

    def rule_tables(self) -> NamedTuple:
        """The compiled `state_value`'s tables: `MaxRule()` for max_a Q(s, a)."""
        return MaxRule()


# --- the compiled side: the generics the kernel calls, and the tabular base's pieces --------

imagines = generic("imagines", "(L) -> whether the learner's rows may imagine (a constant)")
values = generic("values", "(L, n, x, out) -> None: row n's 4 action values at x into out[0:4]")
epsilon = generic("epsilon", "(L, n, trials_done, eps) -> float32 exploration rate of row n")
imagine = generic(
    "imagine",
    "(L, W, n, tick, x, a, qi, u) -> (observed, s_next, reward): row n's imaginary step "
    "from (x, a) (qi its flat Q index), u the model's uniform",
)
learn = generic(
    "learn",
    "(L, n, real, x, a, qi, reward, s_next, stop, base, purpose_key, known_goal) -> int: "
    "row n's update for its step (real or imaginary); returns the planning updates made",
)
target = generic(
    "target",
    "(L, n, real, x, a, qi, reward, s_next, stop, known_goal) -> float32: the target rule",
)
state_value = generic("state_value", "(L, n, s) -> float32 the value row n bootstraps from at s")
observe = generic(
    "observe",
    "(L, W, n, tick, x, a, qi, s_next, rewards) -> None: row n's real transition for the "
    "model (rewards: a tuple by kind, envs.world.REWARD_KINDS order)",
)
tick_end = generic("tick_end", "(L, W, rows, tick) -> None: the tick's transitions enter the model")
coverage = generic("coverage", "(L, W, n, tick) -> float32: row n's model coverage after tick")
trial_end = generic("trial_end", "(L, n, trials_done) -> None: row n's trial count just moved")
scratch = generic(
    "scratch", "(L, n_rows) -> the scratch of one block (allocated per call)", allocates=True
)
step_size = generic("step_size", "(step, qi) -> (1 - alpha, alpha) of the update of Q entry qi")
rule_value = generic(
    "rule_value", "(rule, Q, n, s) -> float32 the value row n bootstraps from at s"
)


class ConstantStep(NamedTuple):
    """`ConstantStepSize`'s tables (its `write` is `q_write`; compiled: `_constant_step`)."""

    one_minus_alpha: np.float32
    alpha: np.float32


class QTables(NamedTuple):
    """`QTable.q_tables()`: the kernel's view of a Q-table."""

    q: np.ndarray
    """[N * S * 4] float32."""
    q_at: np.ndarray
    """[N * K * S * 4] the snapshots ([1] when off)."""
    q_slot: np.ndarray
    """[N * (T + 1)] the snapshot entry of a row at a trial count, or -1 ([1] when off)."""
    n_states: int
    T1: int
    """Trials + 1: q_slot's row length."""
    gamma: np.float32
    step: NamedTuple
    """`ConstantStep`, or a schedule's tables (kshare_torch.learners.schedule)."""
    rule: NamedTuple
    """What `state_value` bootstraps from: `MaxRule`, or a learner's own rule."""


class MaxRule(NamedTuple):
    """max_a Q(s, a): Q-learning's bootstrap value (`best_values`)."""


@njit(inline="always")
def epsilon_greedy_row(q, i, base, purpose_key, epsilon):
    """`epsilon_greedy` of one row, the four Q-values q[i:i+4] (compiled); draws only the
    uniforms it reads (the random action's or the tie's)."""
    if uniform(base, purpose_key[U_EXPLORE]) < epsilon:
        return min(int(uniform(base, purpose_key[U_ACTION]) * np.float32(4.0)), 3)
    best = max4(q, i)
    n_ties = 0
    for a in range(4):
        if q[i + a] == best:
            n_ties += 1
    k = int(uniform(base, purpose_key[U_TIE]) * np.float32(n_ties))
    # greedy = #{a : ties among actions 0..a <= k}, as the torch cumsum computes it
    seen, greedy = 0, 0
    for a in range(4):
        if q[i + a] == best:
            seen += 1
        if seen <= k:
            greedy += 1
    return greedy


# Defaults for every tables class (a NamedTuple is a tuple): what most learners do.


@epsilon.register(tuple)
@piece
def _constant_epsilon(L, n, trials_done, eps):
    return eps


@trial_end.register(tuple)
@piece
def _nothing_at_trial_end(L, n, trials_done):
    pass


@step_size.register(ConstantStep)
@piece
def _constant_step(step, qi):
    return step.one_minus_alpha, step.alpha


@piece
def q_values(Q, n, x, out):
    """`QTable.values` of row n at x."""
    j = (n * Q.n_states + x) * 4
    out[0], out[1], out[2], out[3] = Q.q[j], Q.q[j + 1], Q.q[j + 2], Q.q[j + 3]


@piece
def max_value(Q, n, s):
    """`best_values` of row n at s: max_a Q(s, a)."""
    return max4(Q.q, (n * Q.n_states + s) * 4)


@piece
def q_learn(L, n, qi, target_value):
    """`QTable.update` of entry qi of row n: the step size's (1 - alpha) Q + alpha target
    (`q_write`, `VisitsStepSize.write`)."""
    keep, step = step_size(L.q.step, qi)
    q = L.q.q
    q[qi] = keep * q[qi] + step * target_value


@called_piece
def q_snapshot(Q, n, trials_done):
    """`QTable.after_tick`: copy row n's table when its trial count is a snapshot trial."""
    if Q.q_slot.shape[0] <= 1:
        return
    slot = Q.q_slot[n * Q.T1 + trials_done]
    if slot >= 0:
        table = Q.n_states * 4
        for k in range(table):
            Q.q_at[slot * table + k] = Q.q[n * table + k]


# The tabular base's parts of the tick, for any tables with a `q` (QTables) field: a tabular
# learner registers these for its tables' class (and its own where it differs).


@piece
def tabular_values(L, n, x, out):
    """`QTable.values` of row n at x into out[0:4]."""
    q_values(L.q, n, x, out)


@piece
def tabular_state_value(L, n, s):
    """`QTable.state_value` of row n at s: its rule's value (max_a Q(s, a) by default)."""
    return rule_value(L.q.rule, L.q, n, s)


@rule_value.register(MaxRule)
@piece
def _max_rule(rule, Q, n, s):
    return max_value(Q, n, s)


@piece
def tabular_target(L, n, real, x, a, qi, reward, s_next, stop, known_goal):
    """`QTable.target`: reward + gamma * V(s'), none at a stop (V: `state_value`)."""
    best = np.float32(0.0)
    if not stop:
        best = state_value(L, n, s_next)
    return reward + L.q.gamma * best


@piece
def tabular_learn(L, n, real, x, a, qi, reward, s_next, stop, base_hash, purpose_key, known_goal):
    """`QTable.update(qi, QTable.target(...))` of row n; no planning."""
    q_learn(L, n, qi, target(L, n, real, x, a, qi, reward, s_next, stop, known_goal))
    return 0


@piece
def tabular_trial_end(L, n, trials_done):
    """`QTable.after_tick` of row n."""
    q_snapshot(L.q, n, trials_done)
