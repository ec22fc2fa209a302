"""Dyna-Q (the paper's baseline, SPEC 3): Q-learning plus n planning updates per real step,
drawn uniformly from the agent's own visited pairs (its last observation of each)."""

from __future__ import annotations

import torch

from kshare_torch.learners.base import N_ACTIONS, QTable, Step, q_update_flat
from kshare_torch.model.counts import load_tables


class DynaQ(QTable):
    def __init__(self, batch):
        super().__init__(batch)
        self.valid_pairs = batch.valid_pairs
        self.extra_purposes = batch.cfg.planning_steps
        self.model = LastObservationModel(batch.n_rows, batch.n_states, batch.device)

    def learn(self, state, step: Step) -> torch.Tensor:
        """The real update, then n planning updates from visited pairs.

        Only acting rows plan, and each has at least the pair just observed, so every
        planning update of an acting row is valid: the counters move by n at once.
        The draws of all n updates depend on u only, so they are gathered together; the
        Q updates themselves stay sequential.
        """
        cfg, n = self.cfg, self.cfg.planning_steps
        row_base, real_act = state["row_base"], step.real_act
        q_update_flat(
            self.q,
            step.qi,
            step.r_real,
            row_base + step.s_real,
            step.term,
            real_act,
            cfg.alpha,
            cfg.gamma,
        )
        rows = state["row"]
        self.model.observe(rows, step.x, step.a, step.s_real, step.r_real, step.term, real_act)
        if n == 0:
            return real_act * n
        idx, ps_next, pr, pterm = self.model.draw_flat(rows, step.u[:, :n])
        rs_next = row_base[:, None] + ps_next
        for i in range(n):
            q_update_flat(
                self.q, idx[:, i], pr[:, i], rs_next[:, i], pterm[:, i], real_act,
                cfg.alpha, cfg.gamma,
            )  # fmt: skip
        return real_act * n

    def coverage(self, state):
        return self.model.coverage(state["row"], self.valid_pairs)

    def export(self, m, state) -> dict:
        R, A, S = m.cfg.runs, m.n_agents, self.n_states
        d = self.model
        span = slice(m.start * S * 4, m.stop * S * 4)
        return {
            "q": self.member_q(m),
            **self.member_snapshots(m),
            "model": {
                "next_state": d.next_state[span].view(R, A, S, 4).cpu().clone(),
                "reward": d.reward[span].view(R, A, S, 4).cpu().clone(),
                "n_visited": d.n_visited[m.start : m.stop].view(R, A).cpu().clone(),
            },
        }

    def state_dict(self) -> dict:
        return {**self.table_state(), "model": self.model.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.load_q(state)
        self.model.load_state_dict(state["model"])


class LastObservationModel:
    """Dyna-Q's model: for each visited (s, a) of each agent, the last s', reward and ending.

    Planning draws uniformly from the pairs the agent has visited, kept in order of first
    visit: visited[n, :n_visited[n]]. The methods take the rows they act on (batch row
    indices, distinct), so the trainer may pass any subset of rows.

    Args: n_rows N, n_states S, device.
    """

    TABLES = ("next_state", "reward", "terminal", "seen", "visited", "n_visited")
    """The tensors the model changes: what `state_dict` saves."""

    def __init__(self, n_rows: int, n_states: int, device):
        self.n_states = n_states
        size = n_rows * n_states * N_ACTIONS
        self.next_state = torch.zeros(size, dtype=torch.long, device=device)
        self.reward = torch.zeros(size, device=device)
        self.terminal = torch.zeros(size, dtype=torch.bool, device=device)
        self.seen = torch.zeros(size + 1, dtype=torch.bool, device=device)
        self.visited = torch.zeros(
            n_rows, n_states * N_ACTIONS + 1, dtype=torch.long, device=device
        )
        self.n_visited = torch.zeros(n_rows, dtype=torch.long, device=device)

    def observe(self, rows, s, a, s_next, reward, terminal, valid) -> None:
        """Record one real step per row. All [n]; rows with valid False are ignored."""
        pair = s * N_ACTIONS + a
        idx = torch.where(valid, rows * self.n_states * N_ACTIONS + pair, self.seen.shape[0] - 1)
        new = valid & ~self.seen[idx]
        keep = idx.clamp(max=self.next_state.shape[0] - 1)
        self.next_state[keep] = torch.where(valid, s_next, self.next_state[keep])
        self.reward[keep] = torch.where(valid, reward, self.reward[keep])
        self.terminal[keep] = torch.where(valid, terminal, self.terminal[keep])
        self.seen[idx] = True
        # A new pair goes to the end of the row's list; others write to the spare column.
        n_visited = self.n_visited.index_select(0, rows)
        column = torch.where(new, n_visited, self.visited.shape[1] - 1)
        self.visited[rows, column] = pair
        self.n_visited.index_copy_(0, rows, n_visited + new.long())

    def draw_flat(self, rows: torch.Tensor, u: torch.Tensor):
        """K uniformly drawn visited pairs per row, as flat indices: u [n, K] ->
        idx [n, K] (row * S * 4 + pair, the flat Q index too), s_next, reward, terminal.

        Rows with no visited pair get garbage (the trainer masks them).
        """
        n = self.n_visited.index_select(0, rows)[:, None]
        k = (u * n).long().clamp_(max=(n - 1).clamp(min=0))
        width = self.visited.shape[1]
        pair = self.visited.view(-1)[(rows * width)[:, None] + k]
        idx = (rows * (self.n_states * N_ACTIONS))[:, None] + pair
        return idx, self.next_state[idx], self.reward[idx], self.terminal[idx]

    def coverage(self, rows: torch.Tensor, valid_pairs: int) -> torch.Tensor:
        """[n] share of the valid (s, a) pairs each row has visited."""
        return self.n_visited.index_select(0, rows).float() / valid_pairs

    def export(self) -> dict[str, torch.Tensor]:
        """The learnt tables (for benchmarks' checks)."""
        return {
            "next_state": self.next_state.cpu(),
            "reward": self.reward.cpu(),
            "n_visited": self.n_visited.cpu(),
        }

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Every table the model changes, for checkpoints."""
        return {k: getattr(self, k) for k in self.TABLES}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        load_tables(self.state_dict(), state)
