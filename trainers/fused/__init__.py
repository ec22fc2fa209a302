"""The fused CPU engine: many ticks of a `Batch` per call, in compiled code (numba).

`Batch.step` is the reference: this file runs the same tick (its docstring lists the
seven parts) for Q-learning, Dyna-Q and the proposed method (sampled or expected backup, the
constant or the visits step size, Q snapshots at chosen trials), with no Python and no torch
dispatch per tick, in place on the batch's own tensors (numpy views of their storage), and
bitwise equal to the torch engine (tests/test_fused.py: trials.csv and final.pt byte for
byte, every case, both modes, resume). To be bitwise equal it keeps the torch engine's
float32 operation order everywhere:
- uniforms: the counter-based hash of `kshare_torch.rng` (seed, run, agent, tick, purpose);
- the Q update `(1 - alpha) * Q + alpha * (r + gamma * max Q(s'))`, each product rounded;
- eq. 4 for rows of one group that hit one model cell in one tick in the closed form of
  `kshare_torch.model.sharing.combine_rows` (eta^m old + sum_j (1 - eta) eta^(m-1-j) r_j, the sum
  in agent order), and new successors taking slots in increasing s' within a tick;
- the world's step from `envs.world.kernel_tables` (next_state, slip and puddle thresholds,
  puddle values, goal reward), so no rule of the world is written here as a constant;
- sharing every K ticks (`kshare_torch.model.delay`): a group's real rows wait in the pending
  tables and enter the model after the period's last tick, tick by tick; an agent's view adds
  its own entries (eq. 4's closed form summed left to right in double, as the torch
  engine's cumsum), found through a per-(row, pair) chain of entries, not a scan.

Parallelism: the rows of one (config, run) form a block that never touches another block's
tables (groups never span runs), so blocks run side by side (`prange`) and each block runs
all the ticks of a call by itself; inside a block the agents of a tick go in agent order,
each sampling the model as it stood at the start of the tick, and then the tick's real
transitions enter the model in agent order, as in the torch engine.
"""

from __future__ import annotations

import math
import time

import numba
import numpy as np
import torch
from numba import njit, prange

from envs.world import COMMON_KINDS, REWARD_KINDS, kernel_tables
from kshare_torch.learners import registry
from kshare_torch.learners.dyna import LastObservationModel
from kshare_torch.model.counts import DenseModel, SlotModel, _ModelBase
from kshare_torch.rng import (
    _MASK,
    _MULT,
    _TICK_SALT,
    U_ACTION,
    U_CHOICE,
    U_EXPLORE,
    U_MODEL,
    U_PLAN,
    U_TIE,
    U_WORLD,
)
from trainers.config import dqn_fused_reason
from trainers.engine import SYNC_EVERY, Batch

FUSED_PLUGINS = tuple(k for k, v in registry.REGISTRY.items() if "fused" in v.engines)
"""The learners (registry names) the kernel below implements."""

CHUNK_SECONDS = 1.0
"""Wall time a kernel call aims at: progress, checkpoints and Ctrl-C happen between calls."""

# The world's reward kinds in `transition`'s order, and which of them the model shares.
_GOAL = REWARD_KINDS.index("goal")
_PUDDLE = REWARD_KINDS.index("puddle")
_COMMON_KIND = COMMON_KINDS.index(True)
_TASK_KIND = COMMON_KINDS.index(False)
# Model kinds of the kernel.
NO_MODEL, SLOT, DENSE, DYNA = 0, 1, 2, 3


# --- random streams (kshare_torch.rng, element by element) ------------------------------------


@njit(inline="always")
def _mix32(x):
    x = x ^ (x >> 16)
    x = (x * _MULT) & _MASK
    x = x ^ (x >> 16)
    x = (x * _MULT) & _MASK
    return x ^ (x >> 16)


@njit(inline="always")
def _tick_salt(tick):
    return _mix32((tick * _TICK_SALT + 7) & _MASK)


@njit(inline="always")
def _uniform(base, purpose_key):
    return np.float32(_mix32(base ^ purpose_key) >> 8) * np.float32(1.0 / (1 << 24))


@njit(cache=True)
def uniforms_block(key, purpose_key, tick, n_ticks):
    """[n_ticks, N, P] float32: `Streams.uniforms_block` computed here (tested equal)."""
    out = np.empty((n_ticks, key.shape[0], purpose_key.shape[0]), dtype=np.float32)
    for t in range(n_ticks):
        salt = _tick_salt(tick + t)
        for n in range(key.shape[0]):
            base = _mix32(key[n] ^ salt)
            for p in range(purpose_key.shape[0]):
                out[t, n, p] = _uniform(base, purpose_key[p])
    return out


# --- the pieces of a tick -------------------------------------------------------------------
# _nrt=False: these take arrays but never allocate, and without numba's reference counts at
# each call the proposed method's tick is about 10% cheaper (measured).


@njit(cache=True, _nrt=False)
def _epsilon_greedy(q, i, base, purpose_key, epsilon):
    """`kshare_torch.learners.base.epsilon_greedy` for the four Q-values q[i:i+4]; draws only
    the uniforms it reads (the random action's or the tie's)."""
    if _uniform(base, purpose_key[U_EXPLORE]) < epsilon:
        return min(int(_uniform(base, purpose_key[U_ACTION]) * np.float32(4.0)), 3)
    best = max(max(q[i], q[i + 1]), max(q[i + 2], q[i + 3]))
    n_ties = 0
    for a in range(4):
        if q[i + a] == best:
            n_ties += 1
    k = int(_uniform(base, purpose_key[U_TIE]) * np.float32(n_ties))
    # greedy = #{a : ties among actions 0..a <= k}, as the torch cumsum computes it
    seen, greedy = 0, 0
    for a in range(4):
        if q[i + a] == best:
            seen += 1
        if seen <= k:
            greedy += 1
    return greedy


@njit(cache=True, _nrt=False)
def _dqn_values(out, w0, b0, w1, b1, net, x, S, H, hidden, bias):
    """`DQNLearner.q_values` of network `net` at state x into out[0:4]: the one-hot layer's
    row (plus bias); with a hidden layer, its ReLU times w1 summed left to right in double
    (each product rounded to float32), rounded once, plus the bias."""
    if not hidden:
        r0 = (net * S + x) * 4
        for a in range(4):
            out[a] = w0[r0 + a] + b0[net * 4 + a] if bias else w0[r0 + a]
        return
    r0 = (net * S + x) * H
    acc0 = acc1 = acc2 = acc3 = 0.0
    for j in range(H):
        h = w0[r0 + j] + b0[net * H + j] if bias else w0[r0 + j]
        if not h > 0:
            h = np.float32(0.0)
        k = (net * H + j) * 4
        acc0 += np.float64(h * w1[k])
        acc1 += np.float64(h * w1[k + 1])
        acc2 += np.float64(h * w1[k + 2])
        acc3 += np.float64(h * w1[k + 3])
    out[0], out[1], out[2], out[3] = (
        np.float32(acc0),
        np.float32(acc1),
        np.float32(acc2),
        np.float32(acc3),
    )
    if bias:
        for a in range(4):
            out[a] = out[a] + b1[net * 4 + a]


@njit(cache=True, _nrt=False)
def _ring_add(ring, n, s, a, r, s_next, stop):
    """`AgentRing.add` of one transition to row n's ring."""
    r_s, r_a, r_r, r_next, r_stop, r_count, r_base, cap = ring
    i = r_base[n] + r_count[n] % cap
    r_s[i], r_a[i], r_r[i], r_next[i], r_stop[i] = s, a, r, s_next, stop
    r_count[n] += 1


@njit(cache=True, _nrt=False)
def _ring_take(ring, n, k, steps, gamma, out, i, b):
    """`AgentRing.n_step` of entry k of row n's ring into out[...][i, b]."""
    r_s, r_a, r_r, r_next, r_stop, r_count, r_base, cap = ring
    base = r_base[n]
    newest = (r_count[n] - 1) % cap
    j = base + k
    s_next, stop, r, disc = r_next[j], r_stop[j], r_r[j], gamma
    out[0][i, b], out[1][i, b] = r_s[j], r_a[j]
    alive = not stop and k != newest
    weight = gamma
    for _ in range(steps - 1):
        k = (k + 1) % cap
        j = base + k
        go = alive and r_s[j] == s_next
        if go:
            r = r + weight * r_r[j]
            s_next, stop, disc = r_next[j], r_stop[j], disc * gamma
        weight = weight * gamma
        alive = go and not r_stop[j] and k != newest
    out[2][i, b], out[3][i, b], out[4][i, b], out[7][i, b] = r, s_next, stop, disc


@njit(cache=True)
def _dqn_sample(held, u, p_row, batch, warmup, steps, gamma, real_ring, imag_ring, out):
    """`DQN.sample_batch` of the held networks (rows `held`) from this step's uniforms
    u [M, 2B] (`Streams.uniforms_block`): the ring entries, imaginary w.p. 1 - p."""
    real_cap, imag_cap = real_ring[7], imag_ring[7]
    for i in range(held.shape[0]):
        n = held[i]
        real_size = min(real_ring[5][n], real_cap)
        imag_size = min(imag_ring[5][n], imag_cap)
        enough = real_size + imag_size >= max(warmup, 1)
        for b in range(batch):
            imag = u[i, batch + b] >= p_row[n] and imag_size > 0
            if imag:
                k = min(int(u[i, b] * np.float32(imag_size)), imag_cap - 1)
                _ring_take(imag_ring, n, k, steps, gamma, out, i, b)
            else:
                k = min(int(u[i, b] * np.float32(real_size)), real_cap - 1)
                _ring_take(real_ring, n, k, steps, gamma, out, i, b)
            out[5][i, b] = enough and (imag or real_size > 0)
            out[6][i, b] = imag


@njit(cache=True, _nrt=False)
def _q_update(q, qi, reward, rs_next, stop, one_minus_alpha, alpha, gamma):
    """`kshare_torch.learners.base.q_update_flat` for one row."""
    j = rs_next * 4
    best = np.float32(0.0)
    if not stop:
        best = max(max(q[j], q[j + 1]), max(q[j + 2], q[j + 3]))
    target = reward + gamma * best
    q[qi] = one_minus_alpha * q[qi] + alpha * target


@njit(cache=True, _nrt=False)
def _step_size(decay, count, qi, alpha_t, one_minus_t, one_minus_alpha, alpha):
    """(1 - alpha, alpha) of the update of Q entry qi: the constant's, or the visits
    schedule's alpha_n, n counted here (`kshare_torch.learners.schedule.Schedule.update`)."""
    if not decay:
        return one_minus_alpha, alpha
    n = count[qi] + 1
    count[qi] = n
    k = min(n, alpha_t.shape[0] - 1)
    return one_minus_t[k], alpha_t[k]


@njit(cache=True, _nrt=False)
def _expected_target(n, pair, agent_pair, successor, count, common, task, q, known_goal, S, gamma):
    """The expected backup's target of an imaginary step (slot model):
    `kshare_torch.learners.expected.ExpectedKShare.learn`, sum_k P_hat_k (R_hat_k + gamma max Q),
    summed over the slots in slot order as torch's sum does."""
    width = successor.shape[1]
    total = 0
    for k in range(width):
        total += count[pair * width + k]
    denominator = np.float32(max(total, 1))
    out = np.float32(0.0)
    for k in range(width):
        sk = max(successor[pair, k], 0)
        prob = np.float32(count[pair * width + k]) / denominator
        reward = common[pair * width + k, 0] + task[agent_pair * width + k, 0]
        best = np.float32(0.0)
        if not known_goal[n * S + sk]:
            j = (n * S + sk) * 4
            best = max(max(q[j], q[j + 1]), max(q[j + 2], q[j + 3]))
        out = out + prob * (reward + gamma * best)
    return out


@njit(cache=True, _nrt=False)
def _world_step(
    x,
    a,
    goal,
    u_slip,
    u_puddle,
    next_state,
    moved,
    is_puddle,
    puddle_values,
    thresholds,
    goal_reward,
):
    """`envs.world.transition` for one agent: (s_next, goal reward, puddle reward, term)."""
    branch = (1 if u_slip >= thresholds[0] else 0) + (1 if u_slip >= thresholds[1] else 0)
    s_next = next_state[x, moved[a, branch]]
    term = s_next == goal
    r_goal = goal_reward if term else np.float32(0.0)
    r_puddle = np.float32(0.0)
    if is_puddle[s_next]:
        level = (1 if u_puddle >= thresholds[2] else 0) + (1 if u_puddle >= thresholds[3] else 0)
        r_puddle = puddle_values[level]
    return s_next, r_goal, r_puddle, term


@njit(cache=True, _nrt=False)
def _sample(kind, pair, agent_pair, u, successor, count, pair_count, common, task, S):
    """The model's imaginary step from a pair: (observed, s_next, slot, reward); as
    `SlotModel.sample_pairs` / `DenseModel.sample_pairs`: successors walked in increasing s'."""
    if pair_count[pair] == 0:
        return False, 0, 0, np.float32(0.0)
    if kind == SLOT:
        width = successor.shape[1]
        total = 0
        for k in range(width):
            if successor[pair, k] >= 0:
                total += count[pair * width + k]
        target = min(int(u * np.float32(total)), max(total - 1, 0))
        # Walk the used slots in increasing successor (a few slots: a selection, no sort).
        cumulative, previous, slot = 0, -1, 0
        while True:
            slot = -1
            for k in range(width):
                sk = successor[pair, k]
                if sk > previous and (slot < 0 or sk < successor[pair, slot]):
                    slot = k
            if slot < 0:  # counts and successors disagree: never with the model's own writes
                return False, 0, 0, np.float32(0.0)
            cumulative += count[pair * width + slot]
            if cumulative > target:
                break
            previous = successor[pair, slot]
        s_next = successor[pair, slot]
    else:  # DENSE: one cell per successor
        width = S
        total = 0
        for k in range(S):
            total += count[pair * S + k]
        target = min(int(u * np.float32(total)), max(total - 1, 0))
        cumulative, slot = 0, S - 1
        for k in range(S):
            cumulative += count[pair * S + k]
            if cumulative > target:
                slot = k
                break
        s_next = slot
    reward = common[pair * width + slot, 0] + task[agent_pair * width + slot, 0]
    return True, s_next, slot, reward


@njit(cache=True, _nrt=False)
def _sample_view(n, tick, pair, agent_pair, u, successor, count, pair_count, common, task,
                 S, P, hits):  # fmt: skip
    """`kshare_torch.model.delay.Pending.sample` for one row: the model's imaginary step from the
    row's view, the base (last exchange) plus its own pending entries of this period.
    Returns (observed, s_next, reward); hits is scratch space of K entries."""
    K, p_next, p_common, p_task, p_eta, one_minus_eta = P[0], P[3], P[4], P[5], P[7], P[9]
    link_head, link_prev = P[10], P[11]
    # The row's entries on this pair, newest first along the links, then in entry order.
    period_start = tick - tick % K
    n_match = 0
    h = link_head[agent_pair]  # the row's own (s, a) index
    while h >= period_start:
        j = h % K
        hits[n_match] = j
        n_match += 1
        h = link_prev[j, n]
    for i in range(n_match // 2):
        hits[i], hits[n_match - 1 - i] = hits[n_match - 1 - i], hits[i]
    if n_match == 0:  # the base's sample exactly
        if pair_count[pair] == 0:
            return False, 0, np.float32(0.0)
        observed, s_next, _, reward = _sample(
            SLOT, pair, agent_pair, u, successor, count, pair_count, common, task, S
        )
        return observed, s_next, reward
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
            r_c = common[pair * width + k, 0]
            r_t = task[agent_pair * width + k, 0]
            break
    c = 0
    for i in range(n_match):
        if p_next[hits[i], n] == s_next:
            c += 1
    sum_c, sum_t, pos = 0.0, 0.0, 0
    for i in range(n_match):
        j = hits[i]
        if p_next[j, n] == s_next:
            weight = one_minus_eta * p_eta[c - 1 - pos]
            sum_c += np.float64(weight * p_common[j, n, 0])
            sum_t += np.float64(weight * p_task[j, n, 0])
            pos += 1
    view_c = p_eta[c] * r_c + np.float32(sum_c)
    view_t = p_eta[c] * r_t + np.float32(sum_t)
    return True, s_next, view_c + view_t


@njit(cache=True)
def _link_pending(tick, S, group, p_pair, p_valid, link_head, link_prev):
    """The fused engine's index of the pending rows: link_head[n * S * 4 + s * 4 + a] is the
    tick of row n's newest entry on (s, a) and link_prev[j, n] the tick of the entry before
    entry j on the same pair (older than the period start: none), so a view reads only its
    matching entries. Built from the tables at `tick` (the kernel keeps it up to date)."""
    K = p_pair.shape[0]
    period_start = tick - tick % K
    link_head[:] = -1
    for j in range(tick % K):
        for n in range(p_pair.shape[1]):
            if p_valid[j, n]:
                local = n * S * 4 + p_pair[j, n] - group[n] * S * 4
                link_prev[j, n] = link_head[local]
                link_head[local] = period_start + j


@njit(cache=True, _nrt=False)
def _coverage_view(n, cur, g, pair_count, pairs_seen, valid_pairs, P, hits):
    """`kshare_torch.model.delay.Pending.coverage` for one row: the base's pairs seen plus the
    row's own pending pairs new to the base, each counted once."""
    p_pair, p_valid = P[1], P[6]
    m = 0
    for j in range(cur):
        if p_valid[j, n] and pair_count[p_pair[j, n]] == 0:
            hits[m] = p_pair[j, n]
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
    return np.float32(pairs_seen[g] + extra) / valid_pairs


@njit(cache=True, _nrt=False)
def _plan(
    n,
    x,
    a,
    s_next,
    reward,
    term,
    base,
    d_next,
    d_reward,
    d_term,
    d_seen,
    visited,
    n_visited,
    q,
    purpose_key,
    S,
    n_plan,
    one_minus_alpha,
    alpha,
    gamma,
):
    """Dyna-Q (`kshare_torch.learners.dyna.DynaQ.learn`): record the real step, then n planning
    updates."""
    pair = x * 4 + a
    idx = n * S * 4 + pair
    if not d_seen[idx]:
        visited[n, n_visited[n]] = pair
        n_visited[n] += 1
    d_seen[idx] = True
    d_next[idx], d_reward[idx], d_term[idx] = s_next, reward, term
    nv = n_visited[n]
    for i in range(n_plan):
        u = _uniform(base, purpose_key[U_PLAN + i])
        k = min(int(u * np.float32(nv)), max(nv - 1, 0))
        j = n * S * 4 + visited[n, k]
        _q_update(q, j, d_reward[j], n * S + d_next[j], d_term[j], one_minus_alpha, alpha, gamma)


@njit(cache=True)
def _run_block(rows, tick0, salts, R, X, C, W, kind, M, Dm, E, P, Q):
    """Ticks tick0.. of one block (salts[t]: tick tick0 + t's hash), `rows` in agent order;
    returns 1 + the last tick in which a row of the block acted (tick0 if none did).

    P: the pending tables of sharing every K ticks (`kshare_torch.model.delay.Pending`); a block
    of more than one agent then records its real rows there and applies every row of the
    period, tick by tick, after the K-th tick.

    Q: the DQN learner's networks and replay rings (`FusedEngine._dqn_tables`): its rows act
    on their network's Q-values (epsilon falling over the first trials) and write their
    transitions to the rings instead of updating a table; the gradient steps are the
    driver's, between calls."""
    (
        key,
        start,
        goal,
        group,
        p,
        trial_mode,
        horizon,
        budget,
        uses_model,
        visit_base,
        purpose_key,
    ) = R
    (
        s,
        im_s,
        im_len,
        trial_real,
        acc,
        trials_done,
        active,
        real_steps,
        imag_steps,
        q,
        known_goal,
        metrics,
        visits,
        overflow,
    ) = X
    (
        S,
        T1,
        step_cap,
        n_plan,
        valid_pairs,
        epsilon,
        one_minus_alpha,
        alpha,
        gamma,
        eta,
        one_minus_eta,
    ) = C
    # Unpacked once: a tuple unpacked in the hot loop costs reference counts per array.
    next_state, moved, is_puddle, puddle_values, thresholds, goal_reward = W
    successor, count, used, pair_count, pairs_seen, common, task, eta_powers = M
    d_next, d_reward, d_term, d_seen, visited, n_visited = Dm
    decay, alpha_count, alpha_t, one_minus_t, expected, q_at, q_slot = E
    has_q_at = q_slot.shape[0] > 1
    dqn, w0, b0, w1, b1, net_slot, H, hidden = Q[0], Q[1], Q[2], Q[3], Q[4], Q[5], Q[6], Q[7]
    bias, eps_fall, explore, scale = Q[8], Q[9], Q[10], Q[11]
    real_ring = (Q[12], Q[13], Q[14], Q[15], Q[16], Q[17], Q[18], Q[19])
    imag_ring = (Q[20], Q[21], Q[22], Q[23], Q[24], Q[25], Q[26], Q[27])
    q4 = np.empty(4, dtype=np.float32)
    K = P[0]
    p_pair, p_agent_pair, p_next, p_common, p_task, p_valid = P[1], P[2], P[3], P[4], P[5], P[6]
    delayed = K > 1 and not P[8][rows[0]]  # P[8]: alone in the group (shares with no one)
    link_head, link_prev = P[10], P[11]  # each row's entries per pair (see _link_pending)
    hits = np.empty(K, dtype=np.int64)
    table = S * 4
    has_model = kind == SLOT or kind == DENSE
    n_rows = rows.shape[0]
    ob_row = np.empty(n_rows, dtype=np.int64)
    ob_pair = np.empty(n_rows, dtype=np.int64)
    ob_agent_pair = np.empty(n_rows, dtype=np.int64)
    ob_next = np.empty(n_rows, dtype=np.int64)
    ob_slot = np.empty(n_rows, dtype=np.int64)
    ob_ok = np.empty(n_rows, dtype=np.bool_)
    ob_common = np.empty(n_rows, dtype=np.float32)
    ob_task = np.empty(n_rows, dtype=np.float32)
    ended = np.zeros(n_rows, dtype=np.bool_)
    ended_term = np.zeros(n_rows, dtype=np.bool_)
    new_trial_choice = np.zeros(n_rows, dtype=np.bool_)
    last = tick0
    for t in range(salts.shape[0]):
        tick = tick0 + t
        salt = salts[t]
        cur = tick % K  # the tick's place in the sharing period (entries pending before it)
        n_obs = 0
        any_active = False
        for i in range(n_rows):
            n = rows[i]
            ended[i] = False
            if not active[n]:
                continue
            any_active = True
            base = _mix32(key[n] ^ salt)
            real = True
            choice = True
            ims = s[n]
            if has_model:
                choice = _uniform(base, purpose_key[U_CHOICE]) < p[n]
                real = trial_real[n] if trial_mode[n] else choice
                # A fresh rollout starts from the real state (step mode) or the start (trial).
                if im_len[n] == 0:
                    ims = start[n] if trial_mode[n] else s[n]
                else:
                    ims = im_s[n]
            x = s[n] if real else ims
            qrow = (n * S + x) * 4
            if dqn:
                eps = epsilon
                if explore > 0:  # DQN.epsilon: from 1 down to epsilon over the first trials
                    eps = max(np.float32(1.0) - eps_fall * np.float32(trials_done[n]) / explore,
                              epsilon)  # fmt: skip
                _dqn_values(q4, w0, b0, w1, b1, net_slot[n], x, S, H, hidden, bias)
                a = _epsilon_greedy(q4, 0, base, purpose_key, eps)
            else:
                a = _epsilon_greedy(q, qrow, base, purpose_key, epsilon)
            qi = qrow + a
            if real:
                s_next, r_goal, r_puddle, term = _world_step(
                    x,
                    a,
                    goal[n],
                    _uniform(base, purpose_key[U_WORLD]),
                    _uniform(base, purpose_key[U_WORLD + 1]),
                    next_state,
                    moved,
                    is_puddle,
                    puddle_values,
                    thresholds,
                    goal_reward,
                )
                r_real = r_goal + r_puddle
                if dqn:
                    _ring_add(real_ring, n, x, a, r_real * scale, s_next, term)
                else:
                    keep, step = _step_size(
                        decay, alpha_count, qi, alpha_t, one_minus_t, one_minus_alpha, alpha
                    )
                    _q_update(q, qi, r_real, n * S + s_next, term, keep, step, gamma)
                if has_model:
                    im_s[n] = ims
                    if uses_model[n] and delayed:  # pending until the exchange
                        p_pair[cur, n] = (group[n] * S + x) * 4 + a
                        p_agent_pair[cur, n] = qi
                        p_next[cur, n] = s_next
                        p_common[cur, n, 0] = r_puddle if _COMMON_KIND == _PUDDLE else r_goal
                        p_task[cur, n, 0] = r_goal if _TASK_KIND == _GOAL else r_puddle
                        p_valid[cur, n] = True
                        link_prev[cur, n] = link_head[qi]
                        link_head[qi] = tick
                    elif uses_model[n]:
                        ob_row[n_obs] = n
                        ob_pair[n_obs] = (group[n] * S + x) * 4 + a
                        ob_agent_pair[n_obs] = qi
                        ob_next[n_obs] = s_next
                        ob_common[n_obs] = r_puddle if _COMMON_KIND == _PUDDLE else r_goal
                        ob_task[n_obs] = r_goal if _TASK_KIND == _GOAL else r_puddle
                        n_obs += 1
                elif kind == DYNA:
                    _plan(
                        n,
                        x,
                        a,
                        s_next,
                        r_real,
                        term,
                        base,
                        d_next,
                        d_reward,
                        d_term,
                        d_seen,
                        visited,
                        n_visited,
                        q,
                        purpose_key,
                        S,
                        n_plan,
                        one_minus_alpha,
                        alpha,
                        gamma,
                    )
                    acc[n, 4] += n_plan
                    imag_steps[n] += n_plan
                if term:
                    known_goal[n * S + s_next] = True
                visits[visit_base[n * T1 + trials_done[n]] + x] += 1
                real_steps[n] += 1
                acc[n, 0] += 1.0
                acc[n, 1] += r_real
                if r_puddle != 0:
                    acc[n, 2] += 1.0
                if term or acc[n, 0] >= step_cap:
                    ended[i] = True
                    ended_term[i] = term
                    new_trial_choice[i] = choice
                else:
                    s[n] = s_next
            else:
                pair = (group[n] * S + x) * 4 + a
                # An unobserved pair ends the rollout: no draw needed (early in learning more
                # than half of the imaginary steps end so).
                observed, s_im, r_im = pair_count[pair] > 0, 0, np.float32(0.0)
                if delayed and cur > 0:
                    observed, s_im, r_im = _sample_view(
                        n,
                        tick,
                        pair,
                        qi,
                        _uniform(base, purpose_key[U_MODEL]),
                        successor,
                        count,
                        pair_count,
                        common,
                        task,
                        S,
                        P,
                        hits,
                    )
                elif observed:
                    observed, s_im, _, r_im = _sample(
                        kind,
                        pair,
                        qi,
                        _uniform(base, purpose_key[U_MODEL]),
                        successor,
                        count,
                        pair_count,
                        common,
                        task,
                        S,
                    )
                stop_im = observed and known_goal[n * S + s_im]
                length = 0
                if observed:
                    keep, step = np.float32(0.0), np.float32(0.0)
                    if not dqn:
                        keep, step = _step_size(
                            decay, alpha_count, qi, alpha_t, one_minus_t, one_minus_alpha, alpha
                        )
                    if dqn:
                        _ring_add(imag_ring, n, x, a, r_im * scale, s_im, stop_im)
                    elif expected:  # the target is the expectation; no further bootstrap
                        r_e = _expected_target(
                            n, pair, qi, successor, count, common, task, q, known_goal, S, gamma
                        )
                        _q_update(q, qi, r_e, 0, True, keep, step, gamma)
                    else:
                        _q_update(q, qi, r_im, n * S + s_im, stop_im, keep, step, gamma)
                    acc[n, 4] += 1.0
                    imag_steps[n] += 1
                    length = im_len[n] + 1
                    im_s[n] = s_im
                else:
                    im_s[n] = ims
                # Rollouts end at a known own goal, an unobserved pair, or after H steps.
                if not observed or stop_im or length >= horizon[n]:
                    im_len[n] = 0
                    if trial_mode[n]:  # the next trial is real w.p. p
                        trial_real[n] = choice
                else:
                    im_len[n] = length
        if not any_active:
            break
        last = tick + 1
        # The tick's real transitions enter the group models in agent order, as
        # `SlotModel.observe_pairs` / `DenseModel.observe_pairs` and `_ModelBase._apply` do.
        # Written out here, not called: a numba call with this many array arguments costs
        # ~100 ns (reference counts), more than the work itself.
        # Sharing every K ticks: after the period's last tick every pending row enters the
        # model, tick by tick (one pass per tick of the period), then the entries are cleared.
        passes = 1 if n_obs else 0
        if delayed:
            passes = K if (tick + 1) % K == 0 else 0
        for jj in range(passes):
            if delayed:
                n_obs = 0
                for i in range(n_rows):
                    n = rows[i]
                    if p_valid[jj, n]:
                        ob_row[n_obs] = n
                        ob_pair[n_obs] = p_pair[jj, n]
                        ob_agent_pair[n_obs] = p_agent_pair[jj, n]
                        ob_next[n_obs] = p_next[jj, n]
                        ob_common[n_obs] = p_common[jj, n, 0]
                        ob_task[n_obs] = p_task[jj, n, 0]
                        n_obs += 1
                        p_valid[jj, n] = False
                if n_obs == 0:
                    continue
            width = successor.shape[1] if kind == SLOT else S
            for j in range(n_obs):
                ob_ok[j] = True
                if kind == DENSE:
                    ob_slot[j] = ob_next[j]
                    continue
                ob_slot[j] = -1
                for k in range(width):
                    if successor[ob_pair[j], k] == ob_next[j]:
                        ob_slot[j] = k
            if kind == SLOT:
                # New successors of a pair take slots in increasing s' (the torch engine sorts the
                # new (pair, s') keys); rows with the same new key share its slot.
                for j in range(n_obs):
                    if ob_slot[j] >= 0:
                        continue
                    pair, first_new = ob_pair[j], True
                    for i in range(j):
                        if ob_pair[i] == pair and ob_slot[i] < -1:
                            first_new = False
                    if not first_new:
                        continue  # this pair's new keys were ranked with an earlier row's
                    # rank the distinct new successors of this pair; mark them with -2 - rank
                    while True:
                        smallest = -1
                        for i in range(j, n_obs):
                            if ob_pair[i] == pair and ob_slot[i] == -1:
                                if smallest < 0 or ob_next[i] < smallest:
                                    smallest = ob_next[i]
                        if smallest < 0:
                            break
                        k = used[pair]
                        for i in range(j, n_obs):
                            if ob_pair[i] == pair and ob_slot[i] == -1 and ob_next[i] == smallest:
                                ob_slot[i] = -2 - k
                        if k < width:
                            successor[pair, k] = smallest
                            used[pair] += 1
                        else:
                            overflow[0] = True
                for j in range(n_obs):
                    if ob_slot[j] < -1:
                        ob_slot[j] = -2 - ob_slot[j]
                        if ob_slot[j] >= width:
                            ob_ok[j] = False  # dropped; `SlotModel.check` raises at the sync
            # eq. 4 per cell: the rows of one cell in agent order, in the closed form
            for j in range(n_obs):
                if not ob_ok[j]:
                    continue
                cell = ob_pair[j] * width + ob_slot[j]
                first = True
                m = 0
                for i in range(n_obs):
                    if ob_ok[i] and ob_pair[i] * width + ob_slot[i] == cell:
                        if i < j:
                            first = False
                        m += 1
                if first:
                    ema_sum = np.float32(0.0)
                    pos = 0
                    for i in range(j, n_obs):
                        if ob_ok[i] and ob_pair[i] * width + ob_slot[i] == cell:
                            weight = one_minus_eta * eta_powers[m - 1 - pos]
                            ema_sum = ema_sum + weight * ob_common[i]
                            pos += 1
                    common[cell, 0] = eta_powers[m] * common[cell, 0] + ema_sum
            for j in range(n_obs):
                if not ob_ok[j]:
                    continue
                pair = ob_pair[j]
                if pair_count[pair] == 0:  # before this tick's rows: count the pair once
                    first = True
                    for i in range(j):
                        if ob_ok[i] and ob_pair[i] == pair:
                            first = False
                    if first:
                        pairs_seen[group[ob_row[j]]] += 1
            for j in range(n_obs):
                if not ob_ok[j]:
                    continue
                pair_count[ob_pair[j]] += 1
                count[ob_pair[j] * width + ob_slot[j]] += 1
                tc = ob_agent_pair[j] * width + ob_slot[j]
                task[tc, 0] = eta * task[tc, 0] + one_minus_eta * ob_task[j]
        for i in range(n_rows):
            if not ended[i]:
                continue
            n = rows[i]
            acc[n, 3] = 1.0 if ended_term[i] else 0.0
            if delayed and (tick + 1) % K > 0:  # the row's view (after this tick's entry)
                acc[n, 5] = _coverage_view(
                    n, (tick + 1) % K, group[n], pair_count, pairs_seen, valid_pairs, P, hits
                )
            elif has_model:
                acc[n, 5] = np.float32(pairs_seen[group[n]]) / valid_pairs
            elif kind == DYNA:
                acc[n, 5] = np.float32(n_visited[n]) / valid_pairs
            else:
                acc[n, 5] = 0.0
            for f in range(acc.shape[1]):
                metrics[n, trials_done[n], f] = acc[n, f]
                acc[n, f] = 0.0
            trials_done[n] += 1
            if has_q_at:  # a snapshot trial: copy the row's table (QTable.after_tick)
                slot = q_slot[n * T1 + trials_done[n]]
                if slot >= 0:
                    for k in range(table):
                        q_at[slot * table + k] = q[n * table + k]
            s[n] = start[n]
            if has_model and trial_mode[n]:
                trial_real[n] = new_trial_choice[i]
            active[n] = trials_done[n] < budget[n]
    return last


@njit(cache=True, parallel=True)
def _run_ticks(order, blocks, tick0, n_ticks, R, X, C, W, kind, M, Dm, E, P, Q):
    """Every block for n_ticks ticks from tick0; block b is the rows
    order[blocks[b]:blocks[b + 1]]. Returns [blocks] 1 + the last tick a row of each block
    acted in (tick0 if none did)."""
    last = np.empty(blocks.shape[0] - 1, dtype=np.int64)
    salts = np.empty(n_ticks, dtype=np.int64)  # once per call, not once per block
    for t in range(n_ticks):
        salts[t] = _tick_salt(tick0 + t)
    for b in prange(blocks.shape[0] - 1):
        last[b] = _run_block(
            order[blocks[b] : blocks[b + 1]], tick0, salts, R, X, C, W, kind, M, Dm, E, P, Q
        )
    return last


@njit(cache=True)
def _run_dqn_ticks(order, blocks, tick0, n_ticks, train_every, R, X, C, W, kind, M, Dm, E, P, Q):
    """Ticks of the DQN learner from tick0, every block in each tick, up to the first tick
    after which the driver has work: a gradient step (the tick count is a multiple of
    train_every), a row that finished its last trial, or no row acting. Returns (ticks
    done, whether a row acted in the last one, whether a row finished in it)."""
    active = X[6]
    salts = np.empty(n_ticks, dtype=np.int64)
    for t in range(n_ticks):
        salts[t] = _tick_salt(tick0 + t)
    acted = False
    for t in range(n_ticks):
        tick = tick0 + t
        before = 0
        for n in range(active.shape[0]):
            before += active[n]
        acted = False
        for b in range(blocks.shape[0] - 1):
            rows = order[blocks[b] : blocks[b + 1]]
            last = _run_block(rows, tick, salts[t : t + 1], R, X, C, W, kind, M, Dm, E, P, Q)
            acted = acted or last > tick
        after = 0
        for n in range(active.shape[0]):
            after += active[n]
        if after < before or (tick + 1) % train_every == 0 or not acted:
            return t + 1, acted, after < before
    return n_ticks, acted, False


# --- the driver -----------------------------------------------------------------------------


def supports(batch: Batch) -> str | None:
    """Why the fused engine cannot run this batch, or None when it can."""
    if batch.world.device.type != "cpu":
        return "the fused engine runs on the CPU; use --engine torch for CUDA"
    model = getattr(batch.learner, "model", None)
    if registry.plugin_name(batch.cfg) not in FUSED_PLUGINS:
        return f"the fused engine runs {', '.join(FUSED_PLUGINS)}; use --engine torch"
    if isinstance(model, _ModelBase) and (model.common.shape[1] != 1 or model.task.shape[1] != 1):
        return "the fused engine handles one common and one task reward kind"
    if registry.plugin_name(batch.cfg) == "dqn":
        why = dqn_fused_reason(batch.cfg.dqn)
        if why:
            return why
    if registry.plugin_name(batch.cfg) == "kshare-expected" and isinstance(model, DenseModel):
        return "the fused engine runs the expected backup with the slot model; use --engine torch"
    return None


def _np(t: torch.Tensor) -> np.ndarray:
    """A numpy view of a CPU tensor's storage (no copy): the kernel writes the batch."""
    assert t.is_contiguous(), "the fused engine works in place on contiguous tensors"
    return t.numpy()


class FusedEngine:
    """Runs a `Batch` in compiled chunks of ticks; the batch's tensors are the state.

    Args:
        batch: a batch built by `Batch(cfgs)` on the CPU, not compacted.
        threads: numba threads over the blocks (0: numba's default, one per core).
    """

    def __init__(self, batch: Batch, threads: int = 0):
        why = supports(batch)
        if why:
            raise ValueError(why)
        batch.expand()  # the kernel skips finished rows itself; it needs every row
        self.batch, self.threads = batch, threads
        self.dqn = batch.learner if registry.plugin_name(batch.cfg) == "dqn" else None
        cfg, S = batch.cfg, batch.n_states
        # Blocks are groups: rows of different groups never touch each other's tables (a
        # Dyna-Q or Q-learning row is a group of its own). In agent order inside a group.
        learner, st = batch.learner, batch.state
        md = learner.model
        group = batch.group.numpy() if isinstance(md, _ModelBase) else np.arange(batch.n_rows)
        self.order = np.lexsort((np.arange(batch.n_rows), group)).astype(np.int64)
        starts = np.flatnonzero(np.diff(group[self.order])) + 1
        self.blocks = np.concatenate([[0], starts, [batch.n_rows]]).astype(np.int64)
        b = batch
        self.R = (
            _np(st["stream_key"]),
            _np(st["start"]),
            _np(st["goal"]),
            _np(st["group"]),
            _np(st["p"]),
            _np(st["trial_mode"]),
            _np(st["horizon"]),
            _np(st["budget"]),
            _np(st["uses_model"]),
            _np(b.visit_bases),
            _np(b.streams.purpose_key),
        )
        overflow = (
            md.overflowed.view(1) if isinstance(md, SlotModel) else torch.zeros(1, dtype=bool)
        )
        self.X = (
            _np(st["s"]),
            _np(st["im_s"]),
            _np(st["im_len"]),
            _np(st["trial_real"]),
            _np(st["trial_acc"]),
            _np(st["trials_done"]),
            _np(st["active"]),
            _np(st["real_steps"]),
            _np(st["imag_steps"]),
            _np(learner.q.view(-1)) if self.dqn is None else np.zeros(1, np.float32),
            _np(b.known_goal),
            _np(b.metrics),
            _np(b.visits),
            _np(overflow),
        )
        f32 = np.float32
        self.C = (
            S,
            b.max_trials + 1,
            cfg.step_cap,
            cfg.planning_steps if isinstance(md, LastObservationModel) else 0,
            f32(b.valid_pairs),
            f32(cfg.epsilon),
            f32(1 - cfg.alpha),
            f32(cfg.alpha),
            f32(cfg.gamma),
            f32(cfg.eta),
            f32(1 - cfg.eta),
        )
        self.W = kernel_tables(b.world)
        empty_i, empty_f = np.zeros(1, np.int64), np.zeros((1, 1), np.float32)
        if isinstance(md, SlotModel):
            self.kind = SLOT
            self.M = (
                _np(md.successor),
                _np(md.count),
                _np(md.used),
                _np(md.pair_count),
                _np(md.pairs_seen),
                _np(md.common),
                _np(md.task),
                _np(md.eta_powers),
            )
        elif isinstance(md, DenseModel):
            self.kind = DENSE
            self.M = (
                np.zeros((1, 1), np.int64),
                _np(md.count),
                empty_i,
                _np(md.pair_count),
                _np(md.pairs_seen),
                _np(md.common),
                _np(md.task),
                _np(md.eta_powers),
            )
        else:
            self.kind = DYNA if isinstance(md, LastObservationModel) else NO_MODEL
            self.M = (
                np.zeros((1, 1), np.int64),
                empty_i,
                empty_i,
                empty_i,
                empty_i,
                empty_f,
                empty_f,
                np.zeros(1, np.float32),
            )
        d = md
        if isinstance(d, LastObservationModel):
            self.Dm = (
                _np(d.next_state),
                _np(d.reward),
                _np(d.terminal),
                _np(d.seen),
                _np(d.visited),
                _np(d.n_visited),
            )
        else:
            self.Dm = (
                empty_i,
                np.zeros(1, np.float32),
                np.zeros(1, np.bool_),
                np.zeros(1, np.bool_),
                np.zeros((1, 1), np.int64),
                empty_i,
            )

        sched = getattr(learner, "schedule", None)
        q_at, q_slot = getattr(learner, "q_at", None), getattr(learner, "q_slot", None)
        one_f = np.zeros(2, np.float32)
        self.E = (
            sched is not None,
            _np(sched.count) if sched is not None else empty_i,
            _np(sched.alpha) if sched is not None else one_f,
            _np(sched.one_minus) if sched is not None else one_f,
            registry.plugin_name(cfg) == "kshare-expected",
            _np(q_at.view(-1)) if q_at is not None else np.zeros(1, np.float32),
            _np(q_slot) if q_slot is not None else empty_i,
        )
        pend = getattr(learner, "pending", None)
        self.pending = pend
        if pend is not None:  # sharing every K > 1 ticks (kshare_torch.model.delay)
            self.P = (
                pend.K,
                _np(pend.pair),
                _np(pend.agent_pair),
                _np(pend.s_next),
                _np(pend.r_common),
                _np(pend.r_task),
                _np(pend.valid),
                _np(pend.eta_powers),
                _np(st["alone"]),
                f32(1 - cfg.eta),
                np.full(batch.n_rows * S * 4, -1, np.int64),
                np.full((pend.K, batch.n_rows), -1, np.int64),
            )
            _link_pending(batch.tick, S, self.R[3], self.P[1], self.P[6], self.P[10], self.P[11])
            n_blocks = len(self.blocks) - 1
            self._block_rows = [
                torch.from_numpy(self.order[self.blocks[i] : self.blocks[i + 1]])
                for i in range(n_blocks)
            ]
            self._block_last = np.full(n_blocks, -1, np.int64)
            self._block_due = np.zeros(n_blocks, np.int64)
            self._tick_made = batch.tick
        else:
            self.P = (
                1,
                np.zeros((1, 1), np.int64),
                np.zeros((1, 1), np.int64),
                np.zeros((1, 1), np.int64),
                np.zeros((1, 1, 1), np.float32),
                np.zeros((1, 1, 1), np.float32),
                np.zeros((1, 1), np.bool_),
                np.ones(2, np.float32),
                np.ones(1, np.bool_),
                f32(1 - cfg.eta),
                np.zeros(1, np.int64),
                np.zeros((1, 1), np.int64),
            )

        self.Q = self._dqn_tables()
        if self.dqn is not None:
            self.dqn.sampler = self._dqn_sample_batch

    def _dqn_tables(self) -> tuple:
        """The kernel's view of the DQN learner (numpy views of its tensors, so the torch
        gradient steps between calls are what the kernel reads); dummies for the tabular
        learners. Made again after networks leave the stack (`DQNLearner.keep` copies)."""
        f32, i64 = np.float32, np.int64
        if self.dqn is None:
            z_f, z_i, z_b = np.zeros(1, f32), np.zeros(1, i64), np.zeros(1, np.bool_)
            ring = (z_i, z_i, z_f, z_i, z_b, z_i, z_i, 1)
            net = (False, z_f, z_f, z_f, z_f, z_i, 1, False, False, f32(0), f32(0), f32(1))
            return net + ring + ring
        learner, cfg = self.dqn, self.batch.cfg
        qnet = learner.dqn.net
        p = {k: v.detach().view(-1).numpy() for k, v in qnet.named_parameters()}
        hidden = qnet.n_layers == 2
        none = np.zeros(1, f32)
        net = (
            True,
            p["w0"],
            p.get("b0", none),
            p.get("w1", none),
            p.get("b1", none),
            _np(learner.slot),
            int(qnet.w0.shape[-1]) if hidden else 4,
            hidden,
            bool(qnet.bias),
            f32(1 - cfg.epsilon),
            f32(cfg.dqn.explore_trials),
            f32(cfg.dqn.reward_scale),
        )

        def ring(r):
            return (
                _np(r.s),
                _np(r.a),
                _np(r.r),
                _np(r.s_next),
                _np(r.stop),
                _np(r.count),
                _np(r.base),
                int(r.capacity),
            )

        self._rings = ring(learner.real_ring), ring(learner.imag_ring)
        # One flat tuple: numba's parallel wrapper takes no nested tuples of arrays.
        return net + self._rings[0] + self._rings[1]

    def _dqn_sample_batch(self) -> tuple[torch.Tensor, ...]:
        """`DQN.sample_batch` computed in the kernel (the same values; tests/test_fused.py):
        the uniforms by `uniforms_block`, the ring entries and n-step sums by `_dqn_sample`."""
        learner, d = self.dqn, self.batch.cfg.dqn
        held = learner.held.numpy()
        streams = learner.batch_streams
        u = uniforms_block(
            streams.key.numpy()[held], streams.purpose_key.numpy(), learner.dqn.steps, 1
        )[0]
        M, B = held.shape[0], d.batch_size
        out = (
            np.empty((M, B), np.int64),
            np.empty((M, B), np.int64),
            np.empty((M, B), np.float32),
            np.empty((M, B), np.int64),
            np.empty((M, B), np.bool_),
            np.empty((M, B), np.bool_),
            np.empty((M, B), np.bool_),
            np.empty((M, B), np.float32),
        )
        gamma = np.float32(learner.dqn.gamma.item())
        _dqn_sample(held, u, _np(learner.p_row), B, d.warmup, d.n_step, gamma, *self._rings, out)
        return tuple(torch.from_numpy(x) for x in out)

    def ticks(self, n_ticks: int, catch_up: bool = True) -> int:
        """Advance the batch by up to n_ticks ticks; returns 1 + the last tick any row acted
        in (the batch's tick moves by n_ticks, as n_ticks torch steps would; the DQN learner:
        the batch's tick). catch_up: see `_catch_up` (run() calls it itself, at the tick the
        torch engine stops at)."""
        b = self.batch
        tick0 = b.tick
        if self.dqn is not None:  # the gradient steps run between kernel calls
            self._dqn_ticks(n_ticks)
            return b.tick
        threads = self.threads or numba.config.NUMBA_NUM_THREADS
        previous = numba.get_num_threads()
        numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        try:
            with numba.parallel_chunksize(1):  # blocks finish at different ticks: deal one
                last = _run_ticks(
                    self.order,
                    self.blocks,
                    b.tick,
                    n_ticks,
                    self.R,
                    self.X,
                    self.C,
                    self.W,
                    self.kind,
                    self.M,
                    self.Dm,
                    self.E,
                    self.P,
                    self.Q,
                )
        finally:
            numba.set_num_threads(previous)
        b.tick += n_ticks
        # The next torch step reads visit_base (the visit band of each row's trial count).
        st = b.state
        st["visit_base"] = b.visit_bases.index_select(0, st["row_trials"] + st["trials_done"])
        if self.pending is not None:
            acted = last > tick0
            self._block_last[acted] = last[acted]
            if catch_up:
                self._catch_up()
        return int(last.max())

    def _catch_up(self) -> None:
        """Sharing every K ticks: the exchanges the torch engine makes up to the batch's
        tick for groups whose agents have all finished (the kernel stops ticking a finished
        group, but the torch engine still exchanges their last rows when the period ends),
        and the learner's place in the period. Exact: blocks share no tables, and a group
        with no active agent only changes its model here."""
        b, pend = self.batch, self.pending
        K = pend.K
        active, valid = b.state["active"], pend.valid
        due_rows = []
        for i, rows in enumerate(self._block_rows):
            if bool(active[rows].any()) or not bool(valid[:, rows].any()):
                continue
            if self._block_due[i] == 0:
                # Its rows wait for the end of the period of its last acting tick; a group
                # that finished before this engine was made (a resume) is in the period of
                # that tick, as every earlier period was caught up before the checkpoint.
                last = self._block_last[i]
                self._block_due[i] = (
                    -(-last // K) * K if last >= 0 else (self._tick_made // K + 1) * K
                )
            if self._block_due[i] <= b.tick:
                due_rows.append(rows)
                self._block_due[i] = 0
        if due_rows:
            rows = torch.cat(due_rows)
            for j in range(K):
                if bool(valid[j, rows].any()):
                    pend.flush_rows(b.learner.model, j, rows)
            valid[:, rows] = False
        b.learner.cur = b.tick % K

    def run(self, progress=None) -> None:
        """Tick until every agent has its trials, as `Batch.run` does (same final
        tick); `progress(done, real, imag)` runs between chunks."""
        if self.dqn is not None:
            self._run_dqn(progress)
            return
        b = self.batch
        chunk = SYNC_EVERY
        while b.any_active:
            t0 = time.perf_counter()
            start = b.tick
            last = self.ticks(chunk, catch_up=False)
            b.learner.check()
            if not b.any_active:
                # The torch engine stops at the first sync after the last row finished.
                b.tick = start + SYNC_EVERY * math.ceil((last - start) / SYNC_EVERY)
            if self.pending is not None:
                self._catch_up()
            if progress is not None:
                progress(int(b.n_trials), int(b.n_real), int(b.n_imag))
            seconds = time.perf_counter() - t0
            # Aim at CHUNK_SECONDS per call, in whole syncs, growing at most 4x at a time.
            scale = CHUNK_SECONDS / max(seconds, 1e-3)
            chunk = SYNC_EVERY * max(
                1, min(4 * chunk // SYNC_EVERY, int(chunk * scale) // SYNC_EVERY)
            )

    def _run_dqn(self, progress) -> None:
        """`Batch.run` of the DQN learner: progress (and checkpoints) at the same syncs, the
        same final tick."""
        b = self.batch
        while b.any_active:
            self._dqn_ticks(SYNC_EVERY)
            b.learner.check()
            if progress is not None:
                progress(int(b.n_trials), int(b.n_real), int(b.n_imag))

    def _dqn_ticks(self, n_ticks: int) -> None:
        """n_ticks ticks of the DQN learner, as n_ticks `Batch.step` calls: the kernel ticks
        up to the next tick after which `DQN.after_tick` has work (the finished agents'
        networks frozen and dropped, the gradient steps), which is then called here, in
        torch, as the torch engine calls it (with `ended` the rows that finished: the
        other rows' ended trials need nothing of it)."""
        b, learner, cfg = self.batch, self.dqn, self.batch.cfg
        st = b.state
        active = st["active"]
        end = b.tick + n_ticks
        while b.tick < end:
            was = active.clone()
            k, acted, finished = _run_dqn_ticks(
                self.order, self.blocks, b.tick, end - b.tick, cfg.dqn.train_every,
                self.R, self.X, self.C, self.W, self.kind, self.M, self.Dm, self.E,
                self.P, self.Q,
            )  # fmt: skip
            b.tick += k
            if not acted:  # every row is done: the other ticks are idle
                b.tick = end
                break
            if finished or b.tick % cfg.dqn.train_every == 0:
                # The plug-in's own step: rows that finished their last trial this tick are
                # frozen and dropped, then the gradient steps of a training tick.
                learner.after_tick(st, None, was & ~active, b.tick)
                if finished:
                    self.Q = self._dqn_tables()  # the stack was copied
        # The next torch step reads visit_base (the visit band of each row's trial count).
        st["visit_base"] = b.visit_bases.index_select(0, st["row_trials"] + st["trials_done"])


def warm_up() -> float:
    """Compile the kernels (or load them from numba's cache) on a tiny batch; seconds taken.

    `make test` calls it once before its workers start, so the suite compiles at most once.
    """
    from trainers.config import TrainConfig

    t0 = time.perf_counter()
    cfg = TrainConfig(
        case=6, runs=1, trials=1, step_cap=5, map="maze9", agents="0,0:8,8;8,8:0,0", groups="all"
    ).resolved()
    FusedEngine(Batch([cfg]), threads=1).ticks(SYNC_EVERY)
    return time.perf_counter() - t0
