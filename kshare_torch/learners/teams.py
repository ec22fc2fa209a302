"""What a sharing group shares (`--share`): its model, its members' real transitions, or
their Q-tables; on both engines, with the same arithmetic (docs/sharing.md).

A team is one run's sharing group: its rows, in agent order. With `model` (the paper's)
the team's model is the group model and nothing else passes. With `experience` the model
is the team's too, and at the end of each tick every member learns from each other member's
real transition of the tick as from its own:

    receiver i, sender j != i, j in agent order (after the tick's own updates):
        stop   = s' is one of i's known goals
        reward = R_goal [stop] + r_common(j's step)    (float32, as the world sums its kinds)
        Q_i(s, a) <- the learner's update towards reward + gamma max_a' Q_i(s', a') (none at
                     a stop)

Every member receives, finished ones too; senders are the members whose step was real.
With `q` each agent keeps a model of its own, and after ticks K, 2K, ... the Q-tables of a
team with a member that acted in the tick are replaced by their mean: an entry where the
members differ becomes fl(sum in agent order) / G, one where they agree stays as it is
(its mean is that value). So between averages only entries some member wrote can differ,
and the compiled side averages just those (a list per team: `TeamTables`).

Teams of one share nothing in any mode.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from numba import njit

from envs.world import COMMON_KINDS, GOAL_REWARD
from kshare_torch.compiled import called_piece, generic, mix32_one, numpy_view, piece
from kshare_torch.learners.base import learn
from kshare_torch.model.exchange import Local

MODES = ("model", "experience", "q")
"""`--share` values, in the order of their codes (`MODEL`, `EXPERIENCE`, `VALUES`)."""
MODEL, EXPERIENCE, VALUES = range(len(MODES))
COMMON = COMMON_KINDS.index(True)
"""The world's common reward kind (envs.world.REWARD_KINDS order): what a sender's step
brings besides its state; the task part is the receiver's own."""


def team_of(group_ids: list[int], n_agents: int, runs: int, first: int) -> list[int]:
    """Each row's team (row order: run-major, then agent) of a config whose teams are
    numbered from `first`: the config's groups, one set per run."""
    n_groups = max(group_ids) + 1
    return [first + r * n_groups + group_ids[a] for r in range(runs) for a in range(n_agents)]


class Teams:
    """The teams of a batch and what passes between their members.

    Args:
        team: [N] long, each batch row's team (rows of a team in agent order).
        mode: one of MODES.  every: K, the ticks between averages (q).
        n_states: S.
    """

    def __init__(self, team: torch.Tensor, mode: str, every: int, n_states: int):
        self.team, self.mode, self.code, self.every = team, mode, MODES.index(mode), every
        self.n_states = n_states
        n, dev = team.shape[0], team.device
        self.size = torch.bincount(team)  # [T] members per team
        n_teams, width = self.size.shape[0], int(self.size.max()) if n else 0
        order = torch.argsort(team * n + torch.arange(n, device=dev))
        first = torch.cumsum(self.size, 0) - self.size  # each team's first place in order
        place = torch.arange(n, device=dev) - first[team[order]]
        self.members = torch.full((n_teams, max(width, 1)), n, dtype=torch.long, device=dev)
        """[T, G] each team's rows in agent order (n: none)."""
        self.members[team[order], place] = order
        self.entries = torch.zeros(n_teams, dtype=torch.long, device=dev)
        """[T] the entries each member of a team has sent (and received) so far with q: at
        each average, those where the members' tables differ (the others need nothing)."""
        self.receivers = (self.size.index_select(0, team) > 1).nonzero()[:, 0]
        """[n] the rows in teams of two or more: the rows that receive (experience)."""
        senders = self.members.index_select(0, team.index_select(0, self.receivers))
        self.senders = torch.where(senders == self.receivers[:, None], n, senders)
        """[n, G] each receiver's team in agent order, itself replaced by n (none)."""
        self._shared = self.size > 1
        self.exchange = Local()
        """Where the other processes' rows come from (`restrict`)."""

    def restrict(self, home: torch.Tensor, exchange) -> None:
        """This process runs the rows `home` (a distributed run's shard): only they receive
        here, and the exchange brings the others' transitions or Q-tables."""
        self.exchange = exchange
        mine = torch.isin(self.receivers, home)
        self.receivers, self.senders = self.receivers[mine], self.senders[mine]

    @property
    def shares(self) -> bool:
        """Something passes besides the model (experience or Q-values, in a team of two+)."""
        return self.code != MODEL and bool(self._shared.any())

    # --- the torch engine ------------------------------------------------------------------

    def after_tick(self, learner, known_goal, state, step, tick: int) -> None:
        """The tick's sharing (tick: the ticks done): experience or the average (compiled
        twin: `team_tick`)."""
        if self.code == EXPERIENCE:
            self._experience(learner, known_goal, state, step)
        elif self.code == VALUES and tick % self.every == 0:
            active = state["active"]
            if self.exchange.distributed:
                # Every process's tables (its home rows', finished ones too: they take part)
                # and which rows acted in the tick.
                n, flat = learner.q.shape[0], learner.q.view(learner.q.shape[0], -1)
                home = self.exchange.home
                acting = torch.zeros(n, dtype=torch.bool)
                acting[state["row"]] = active
                mine = torch.cat([flat[home].double(), acting[home, None].double()], 1)
                every = self.exchange.observed(home, mine)
                theirs = ~torch.isin(torch.arange(n), home)
                flat[theirs] = every[theirs, :-1].float()
                acted_rows = self.team[every[:, -1] != 0]
            else:
                acted_rows = state["team"][active]
            acted = torch.zeros_like(self._shared)
            acted[acted_rows] = True
            self._average(learner.q, acted & self._shared)

    def _experience(self, learner, known_goal, state, step) -> None:
        n, S = self.team.shape[0], self.n_states
        rows = state["row"]
        sent = torch.zeros(n + 1, dtype=torch.bool, device=rows.device)
        sent[rows] = step.real_act
        if not self.exchange.distributed and not bool(sent.any()):
            return
        x = torch.zeros(n + 1, dtype=torch.long, device=rows.device)
        a, s_next = x.clone(), x.clone()
        r_common = torch.zeros(n + 1, device=rows.device)
        x[rows], a[rows], s_next[rows] = step.x, step.a, step.s_real
        r_common[rows] = step.rewards[:, COMMON]
        if self.exchange.distributed:  # every process's transitions of the tick
            mine = torch.stack([sent[rows], x[rows], a[rows], s_next[rows]], 1).double()
            every = self.exchange.observed(rows, torch.cat([mine, r_common[rows, None]], 1))
            sent[:n] = every[:, 0] != 0
            x[:n], a[:n], s_next[:n] = (every[:, k].long() for k in (1, 2, 3))
            r_common[:n] = every[:, 4].float()
        row_base = self.receivers * S
        view = {"row_base": row_base}
        for k in range(self.senders.shape[1]):
            j = self.senders[:, k]
            valid = sent.index_select(0, j)
            if not bool(valid.any()):
                continue
            sj = s_next.index_select(0, j)
            stop = known_goal.index_select(0, row_base + sj)
            reward = torch.where(stop, GOAL_REWARD, 0.0) + r_common.index_select(0, j)
            qi = (row_base + x.index_select(0, j)) * 4 + a.index_select(0, j)
            learner.update(qi, learner.target(view, reward, sj, stop, None), valid)

    def _average(self, q: torch.Tensor, teams: torch.Tensor) -> None:
        """The mean of the Q-tables of `teams` [T] bool, by the rule of the module docstring."""
        members = self.members[teams]  # [t, G]
        if not members.numel():
            return
        n = q.shape[0]
        flat = q.view(n, -1)
        valid = members < n
        tables = flat.index_select(0, members.clamp(max=n - 1).view(-1)).view(
            *members.shape, -1
        )  # [t, G, S * 4]
        total, same = tables[:, 0].clone(), torch.ones_like(tables[:, 0], dtype=torch.bool)
        for k in range(1, members.shape[1]):
            here = valid[:, k, None]
            total = torch.where(here, total + tables[:, k], total)
            same &= ~here | (tables[:, k] == tables[:, 0])
        mean = total / valid.sum(1, keepdim=True).float()
        new = torch.where(same[:, None], tables, mean[:, None])
        flat[members[valid]] = new[valid]
        self.entries[teams] += (~same).sum(1)

    # --- results and checkpoints -----------------------------------------------------------

    def communication(self, member, steps: torch.Tensor, rows: slice) -> dict:
        """summary.json's `communication` of one config: what each agent sent and received
        (transitions with the model or experience, Q entries with q), [R][A] totals and
        the totals per real step. steps: [R, A] real steps; rows: the config's batch rows."""
        team = self.team[rows].view(steps.shape)
        size = self.size.index_select(0, team.view(-1)).view(steps.shape)
        if self.code == VALUES:
            sent = received = self.entries.index_select(0, team.view(-1)).view(steps.shape)
            unit = "table entries"
        else:
            # The model passes what a row with a model observes; experience every real step.
            shares = member.imagines or self.code == EXPERIENCE
            mine = steps if shares else torch.zeros_like(steps)
            sent = mine * (size - 1)
            team_total = torch.zeros(int(self.size.shape[0]), dtype=torch.long)
            team_total.index_add_(0, team.view(-1).cpu(), mine.view(-1).cpu())
            received = team_total.index_select(0, team.view(-1).cpu()).view(steps.shape) - mine
            unit = "transitions"
        real = max(int(steps.sum()), 1)
        return {
            "mode": self.mode,
            "unit": unit,
            "sent": sent.tolist(),
            "received": received.tolist(),
            "sent_per_real_step": float(sent.sum()) / real,
            "received_per_real_step": float(received.sum()) / real,
        }

    # --- the fused engine ------------------------------------------------------------------

    def kernel_tables(self, q: torch.Tensor | None) -> TeamTables:
        """The kernel's view; with q, each team's entries where its members differ (the
        entries the next average must look at) are listed from the tables as they are."""
        S4 = self.n_states * 4
        n_teams = self.size.shape[0]
        mark = np.zeros(n_teams * S4 if self.code == VALUES else 1, dtype=np.bool_)
        listed = np.zeros(mark.shape[0], dtype=np.int64)
        count = np.zeros(n_teams, dtype=np.int64)
        if self.code == VALUES:
            n = q.shape[0]
            flat = q.view(n, -1)
            for t in self._shared.nonzero()[:, 0].tolist():
                rows = self.members[t][self.members[t] < n]
                differ = (flat[rows] != flat[rows[0]]).any(0).nonzero()[:, 0].numpy()
                listed[t * S4 : t * S4 + differ.shape[0]] = differ
                mark[t * S4 + differ] = True
                count[t] = differ.shape[0]
        return TeamTables(
            self.code,
            self.every,
            numpy_view(self.team),
            mark,
            listed,
            count,
            numpy_view(self.entries),
            np.float32(GOAL_REWARD),
        )


class TeamTables(NamedTuple):
    """`Teams.kernel_tables()`."""

    code: int
    """MODEL, EXPERIENCE or VALUES."""
    every: int
    team: np.ndarray
    """[N] each row's team."""
    marked: np.ndarray
    """[T * S * 4] bool: the entry is in its team's list (q; [1] otherwise)."""
    listed: np.ndarray
    """[T * S * 4] each team's written entries since its last average, its first `count`."""
    count: np.ndarray
    """[T]"""
    entries: np.ndarray
    """[T] `Teams.entries` (a view)."""
    goal_reward: np.float32


class Sent(NamedTuple):
    """One block's real transitions of the tick (experience; the kernel's scratch)."""

    real: np.ndarray
    """[n] bool: the row's step was real."""
    move: np.ndarray
    """[3, n] x, a, s' of it."""
    common: np.ndarray
    """[n] float32 its common reward."""


average_team = generic(
    "average_team",
    "(L, H, rows, n_states) -> None: replace the Q-tables of the block's rows by their mean "
    "at the entries H lists (a learner without one does nothing)",
)


@average_team.register(tuple)
@piece
def _no_table(L, H, rows, n_states):
    pass


@piece
def tabular_average(L, H, rows, n_states):
    """`Teams._average` of one team (its rows in agent order) on a `QTables` learner."""
    q = L.q.q
    S4 = n_states * 4
    t = H.team[rows[0]]
    off = t * S4
    members = rows.shape[0]
    for d in range(H.count[t]):
        e = H.listed[off + d]
        H.marked[off + e] = False
        first = q[rows[0] * S4 + e]
        total, same = first, True
        for k in range(1, members):
            v = q[rows[k] * S4 + e]
            total += v
            if v != first:
                same = False
        if not same:
            mean = total / np.float32(members)
            for k in range(members):
                q[rows[k] * S4 + e] = mean
            H.entries[t] += 1
    H.count[t] = 0


@called_piece
def note_write(H, n, qi, n_states):
    """Row n wrote its Q entry qi (flat): list it for its team's next average (call it with
    q only). A call, not inlined: inlined after a learner's `learn`, numba dropped some of
    its writes."""
    t = H.team[n]
    S4 = n_states * 4
    e = qi - n * S4
    if not H.marked[t * S4 + e]:
        H.marked[t * S4 + e] = True
        H.listed[t * S4 + H.count[t]] = e
        H.count[t] += 1


@njit(_nrt=False)
def team_tick(H, L, rows, tick, n_states, known_goal, sent, key, salt, purpose_key):
    """`Teams.after_tick` of one block (a team) after tick `tick` (0-based): the others'
    transitions, by the learner's own `learn` (experience), or the average (q). key, salt,
    purpose_key: the engine's (a receiver's draws, which the tabular update does not read)."""
    members = rows.shape[0]
    if members < 2:
        return
    if H.code == EXPERIENCE:
        for i in range(members):
            n = rows[i]
            base = mix32_one(key[n] ^ salt)
            for j in range(members):
                if j == i or not sent.real[j]:
                    continue
                x, a, s_next = sent.move[0, j], sent.move[1, j], sent.move[2, j]
                stop = known_goal[n * n_states + s_next]
                reward = (H.goal_reward if stop else np.float32(0.0)) + sent.common[j]
                qi = (n * n_states + x) * 4 + a
                learn(L, n, True, x, a, qi, reward, s_next, stop, base, purpose_key, known_goal)
    elif H.code == VALUES and (tick + 1) % H.every == 0:
        average_team(L, H, rows, n_states)
