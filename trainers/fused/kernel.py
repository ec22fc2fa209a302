"""The fused engine's kernel: the tick of `trainers.engine.Batch.step`, compiled, for any
learner.

It runs the seven parts of the tick with the same numbers as `Batch.step`. Parts 3-7 call
the learner's compiled pieces (`kshare_torch.learners.base`: `values`, `imagine`, `learn`,
`observe`, `tick_end`, `coverage`, `trial_end`) on its tables `L`, which numba dispatches by
the tables' class when it compiles the kernel for them; nothing here names a learner. The
rest is the engine's: the draws, the real/imaginary choice and the rollouts, the world, the
known goals, the visits and the trial records.

A block is the rows that share tables (a group's agents; a row alone otherwise): blocks
never touch one another's tables, so each block runs all the ticks of a call by itself, and
blocks run side by side (`run_blocks` releases the GIL; trainers/fused/host.py deals them to
threads). Inside a block the agents of a tick go in agent order, each imagining from the
model as it stood at the start of the tick; the tick's real transitions enter the model at
its end (`tick_end`), in agent order, as in the torch engine.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
from numba import njit

from envs.world import world_step as _world_step_py
from kshare_torch.compiled import mix32_one, stamp_with_sources, tick_salt, uniform
from kshare_torch.learners.base import (
    coverage,
    epsilon,
    epsilon_greedy_row,
    imagine,
    imagines,
    learn,
    observe,
    scratch,
    tick_end,
    trial_end,
    values,
)
from kshare_torch.learners.teams import (
    COMMON,
    EXPERIENCE,
    MODEL,
    VALUES,
    Sent,
    note_write,
    team_tick,
)
from kshare_torch.rng import U_CHOICE, U_MODEL, U_WORLD
from trainers.engine import COVERAGE, IMAGINARY_STEPS, PUDDLE_HITS, REACHED_GOAL, RETURN, STEPS

world_step = njit(inline="always")(_world_step_py)
"""`envs.world.world_step` (the twin of `envs.world.transition`), compiled."""


class Rows(NamedTuple):
    """What a row is (constant): the engine's per-row vectors (`Batch.state`), numpy views."""

    key: np.ndarray
    start: np.ndarray
    goal: np.ndarray
    p: np.ndarray
    trial_mode: np.ndarray
    horizon: np.ndarray
    budget: np.ndarray
    real_budget: np.ndarray
    visit_bases: np.ndarray
    """[N * (T + 1)] `Batch.visit_bases`: a row's visit counts for its trial count's band."""
    purpose_key: np.ndarray
    """[P] `Streams.purpose_key`."""


class Ticking(NamedTuple):
    """What the tick changes: the engine's per-row vectors and tables, numpy views."""

    s: np.ndarray
    im_s: np.ndarray
    im_len: np.ndarray
    trial_real: np.ndarray
    acc: np.ndarray
    """[N, METRICS] the running record of each row's trial (`trial_acc`)."""
    trials_done: np.ndarray
    active: np.ndarray
    real_steps: np.ndarray
    imag_steps: np.ndarray
    known_goal: np.ndarray
    metrics: np.ndarray
    visits: np.ndarray


class Constants(NamedTuple):
    n_states: int
    T1: int
    """Trials + 1: a row's entries in `visit_bases` and `metrics`."""
    step_cap: int
    epsilon: np.float32


@njit(_nrt=False)
def run_block(rows, tick0, salts, R, X, C, W, L, H, block, q4, ended, ended_term,
              new_trial_choice, sent):  # fmt: skip
    """`Batch.step` for ticks tick0.. of one block (salts[t]: tick tick0 + t's hash), `rows`
    in agent order; returns 1 + the last tick in which a row of the block acted (tick0 if
    none did). H: the team's sharing (`kshare_torch.learners.teams.TeamTables`). block, q4
    and the rest: scratch (`run_blocks` allocates it: this loop counts no references, which
    would cost a count per array read out of a tuple)."""
    S, T1, step_cap, eps0 = C.n_states, C.T1, C.step_cap, C.epsilon
    key, start, goal, p, trial_mode, horizon, budget, real_budget, visit_bases, purpose_key = R
    s, im_s, im_len, trial_real, acc, trials_done, active, real_steps, imag_steps = X[:9]
    known_goal, metrics, visits = X[9:]
    dreams = imagines(L)  # a constant of the learner: the imaginary branch compiles away
    n_rows = rows.shape[0]
    last = tick0
    for t in range(salts.shape[0]):
        tick = tick0 + t
        salt = salts[t]
        any_active = False
        for i in range(n_rows):
            n = rows[i]
            ended[i] = False
            if H.code == EXPERIENCE:
                sent.real[i] = False
            if not active[n]:
                continue
            any_active = True
            # 1. the row's draws of this tick (each uniform is drawn where it is read)
            base = mix32_one(key[n] ^ salt)
            # 2. real or imaginary; a fresh rollout starts from the real state (step mode)
            # or the start (trial mode)
            real, choice, ims = True, True, s[n]
            if dreams:
                choice = uniform(base, purpose_key[U_CHOICE]) < p[n]
                real = trial_real[n] if trial_mode[n] else choice
                if im_len[n] == 0:
                    ims = start[n] if trial_mode[n] else s[n]
                else:
                    ims = im_s[n]
            x = s[n] if real else ims
            # 3. epsilon-greedy on the learner's values
            values(L, n, x, q4)
            eps = epsilon(L, n, trials_done[n], eps0)
            a = epsilon_greedy_row(q4, 0, base, purpose_key, eps)
            qi = (n * S + x) * 4 + a
            # 4. the world's step, or the model's
            r_goal, r_puddle = np.float32(0.0), np.float32(0.0)
            if real:
                s_next, r_goal, r_puddle, stop = world_step(
                    W,
                    x,
                    a,
                    goal[n],
                    uniform(base, purpose_key[U_WORLD]),
                    uniform(base, purpose_key[U_WORLD + 1]),
                )
                reward, moved = r_goal + r_puddle, True
            else:
                moved, s_next, reward = imagine(
                    L, block, n, tick, x, a, qi, uniform(base, purpose_key[U_MODEL])
                )  # moved: the model had the pair (an unobserved one ends the rollout)
                stop = moved and known_goal[n * S + s_next]
            # 5. the learner's update (and its planning, if any)
            planned = 0
            if moved:
                planned = learn(
                    L, n, real, x, a, qi, reward, s_next, stop, base, purpose_key, known_goal
                )
                if H.code == VALUES:  # the entry the team's next average looks at
                    note_write(H, n, qi, S)
            if real:
                if H.code == EXPERIENCE:  # for the other members, at the tick's end
                    sent.real[i] = True
                    sent.move[0, i], sent.move[1, i], sent.move[2, i] = x, a, s_next
                    sent.common[i] = (r_goal, r_puddle)[COMMON]
                # 6. the real transition, for the model (it enters at the tick's end)
                observe(L, block, n, tick, x, a, qi, s_next, (r_goal, r_puddle))
                if dreams:
                    im_s[n] = ims
                acc[n, IMAGINARY_STEPS] += planned
                imag_steps[n] += planned
                # 7. known goals, visits, the trial's record
                if stop:
                    known_goal[n * S + s_next] = True
                visits[visit_bases[n * T1 + trials_done[n]] + x] += 1
                real_steps[n] += 1
                acc[n, STEPS] += 1.0
                acc[n, RETURN] += reward
                if r_puddle != 0:
                    acc[n, PUDDLE_HITS] += 1.0
                if stop or acc[n, STEPS] >= step_cap or real_steps[n] >= real_budget[n]:
                    ended[i] = True
                    ended_term[i] = stop
                    new_trial_choice[i] = choice
                else:
                    s[n] = s_next
            else:
                length = 0
                if moved:
                    acc[n, IMAGINARY_STEPS] += 1.0
                    imag_steps[n] += 1
                    length = im_len[n] + 1
                    im_s[n] = s_next
                else:
                    im_s[n] = ims
                # 7. rollouts end at a known own goal, an unobserved pair, or after H steps
                if not moved or stop or length >= horizon[n]:
                    im_len[n] = 0
                    if trial_mode[n]:  # the next trial is real w.p. p
                        trial_real[n] = choice
                else:
                    im_len[n] = length
        if not any_active:
            break
        last = tick + 1
        # 6. the tick's real transitions enter the model, in agent order; what else the
        # team shares (the others' transitions, or the average of the Q-tables)
        tick_end(L, block, rows, tick)
        if H.code != MODEL and n_rows > 1:  # a call: only where a team shares more
            team_tick(H, L, rows, tick, S, known_goal, sent, key, salt, purpose_key)
        # 7. the records of the trials that ended
        for i in range(n_rows):
            if not ended[i]:
                continue
            n = rows[i]
            acc[n, REACHED_GOAL] = 1.0 if ended_term[i] else 0.0
            acc[n, COVERAGE] = coverage(L, block, n, tick)
            for f in range(acc.shape[1]):
                metrics[n, trials_done[n], f] = acc[n, f]
                acc[n, f] = 0.0
            trials_done[n] += 1
            trial_end(L, n, trials_done[n])
            s[n] = start[n]
            if dreams and trial_mode[n]:
                trial_real[n] = new_trial_choice[i]
            active[n] = trials_done[n] < budget[n] and real_steps[n] < real_budget[n]
    return last


@njit(nogil=True, cache=True)
def run_blocks(order, blocks, which, tick0, n_ticks, R, X, C, W, L, H):
    """Blocks `which` for n_ticks ticks from tick0; block b is the rows
    order[blocks[b]:blocks[b + 1]]. Returns [len(which)] 1 + the last tick a row of each block
    acted in (tick0 if none did). Releases the GIL, so threads run disjoint blocks at once."""
    last = np.empty(which.shape[0], dtype=np.int64)
    salts = np.empty(n_ticks, dtype=np.int64)  # once per call, not once per block
    for t in range(n_ticks):
        salts[t] = tick_salt(tick0 + t)
    q4 = np.empty(4, dtype=np.float32)
    for i in range(which.shape[0]):
        b = which[i]
        rows = order[blocks[b] : blocks[b + 1]]
        n = rows.shape[0]
        flags = np.zeros((3, n), dtype=np.bool_)  # ended, its terminal, its next trial's choice
        sent = Sent(np.zeros(n, np.bool_), np.zeros((3, n), np.int64), np.zeros(n, np.float32))
        last[i] = run_block(rows, tick0, salts, R, X, C, W, L, H, scratch(L, n), q4, flags[0],
                            flags[1], flags[2], sent)  # fmt: skip
    return last


# The kernel compiles the learners' pieces into itself: its cache must go stale when any of
# them changes (numba watches the kernel's own file only).
_ROOT = Path(__file__).resolve().parents[2]
stamp_with_sources(
    run_blocks,
    [_ROOT / "envs" / "world.py", _ROOT / "trainers" / "engine.py", Path(__file__)]
    + sorted((_ROOT / "kshare_torch").glob("*.py"))
    + sorted((_ROOT / "kshare_torch" / "learners").glob("*.py"))
    + sorted((_ROOT / "kshare_torch" / "model").glob("*.py"))
    + sorted((_ROOT / "kshare_torch" / "nets").glob("*.py")),
)
