"""Sharing every K ticks (issue 14's sharing period, `share_every`): what arrives late.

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

import torch

from kshare_torch.model.counts import PairSample, SlotModel, draw_successor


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
        """Entry j (the tick's place in the period) of `rows` (batch rows, [n])."""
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
        """Apply every row's entries to the base, tick by tick, then forget them."""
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
        of the base). Rows without matching entries get the base's sample exactly."""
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
        pending pairs new to the base (each counted once)."""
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
