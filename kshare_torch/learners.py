"""Tabular learners as batched tensor updates: rows are agents (flat over runs and agents).

Q-tables are [N, S, 4]. Every function works on all N rows at once and changes state in
place; a row that should not change is masked with `valid`, never skipped by Python.
"""

from __future__ import annotations

import torch

from kshare_torch.models import load_tables

N_ACTIONS = 4


def epsilon_greedy(
    q_rows: torch.Tensor,
    u_explore: torch.Tensor,
    u_action: torch.Tensor,
    u_tie: torch.Tensor,
    epsilon: float,
) -> torch.Tensor:
    """Epsilon-greedy actions with ties among the maxima broken uniformly at random.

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


def q_update_flat(
    q: torch.Tensor,
    idx: torch.Tensor,
    reward: torch.Tensor,
    rs_next: torch.Tensor,
    stop: torch.Tensor,
    valid: torch.Tensor,
    alpha: float,
    gamma: float,
) -> None:
    """`q_update` on precomputed indices (the trainer's hot path; same arithmetic).

    Args:
        idx: [N] long, the flat index of Q(s, a) in q.view(-1): (row * S + s) * 4 + a.
        rs_next: [N] long, row * S + s', the row of Q(s', .) in q.view(-1, 4).
        Others as in `q_update`.
    """
    flat = q.view(-1)
    best_next = q.view(-1, N_ACTIONS).index_select(0, rs_next).amax(1)
    target = reward + gamma * torch.where(stop, 0.0, best_next)
    old = flat.index_select(0, idx)
    # Rows are distinct, so the indices are too: index_copy_ needs no accumulation.
    flat.index_copy_(0, idx, torch.where(valid, (1 - alpha) * old + alpha * target, old))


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
