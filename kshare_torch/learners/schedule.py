"""The decaying step size (`--alpha-schedule visits`, trainers.config.TrainConfig.alpha_schedule).

alpha_n(s, a) = min(alpha, n^-omega), n the updates of that row's Q(s, a) so far, this one
included. The step sizes and their complements come from one float32 table indexed by
min(n, TABLE_SIZE - 1), made here once in float64 and rounded, so the torch engine and the
fused kernel (trainers/fused/) multiply by the same numbers and stay bitwise equal. Past
the table's end the step size stays at its last entry (2^-16 for omega = 1).
"""

from __future__ import annotations

import numpy as np
import torch

TABLE_SIZE = 1 << 16
"""Entries of the step-size table (n = 1 .. TABLE_SIZE - 1; entry 0 is never read)."""


def alpha_tables(alpha: float, power: float) -> tuple[np.ndarray, np.ndarray]:
    """(alpha_n, 1 - alpha_n) as float32 arrays of TABLE_SIZE entries, index n."""
    n = np.arange(TABLE_SIZE, dtype=np.float64)
    n[0] = 1.0
    step = np.minimum(alpha, n**-power)
    return step.astype(np.float32), (1.0 - step).astype(np.float32)


class Schedule:
    """The update counts n(s, a) of every row and the tables (torch tensors on `device`)."""

    def __init__(self, cfg, size: int, device):
        alpha, one_minus = alpha_tables(cfg.alpha, cfg.alpha_power)
        self.alpha = torch.from_numpy(alpha).to(device)
        self.one_minus = torch.from_numpy(one_minus).to(device)
        # int64 counts, one per Q entry plus a dummy for the rows that do not update.
        self.count = torch.zeros(size + 1, dtype=torch.long, device=device)

    def update(self, q, idx, reward, rs_next, stop, valid, gamma) -> None:
        """`kshare_torch.learners.base.q_update_flat` with each row's step size alpha_n: the same
        arithmetic, (1 - alpha_n) * Q + alpha_n * (r + gamma * max Q(s')), each product
        rounded to float32."""
        cell = torch.where(valid, idx, self.count.shape[0] - 1)
        n = self.count.index_select(0, cell) + 1
        self.count.index_copy_(0, cell, n)
        k = n.clamp(max=TABLE_SIZE - 1)
        step, keep = self.alpha.index_select(0, k), self.one_minus.index_select(0, k)
        flat = q.view(-1)
        best_next = q.view(-1, 4).index_select(0, rs_next).amax(1)
        target = reward + gamma * torch.where(stop, 0.0, best_next)
        old = flat.index_select(0, idx)
        flat.index_copy_(0, idx, torch.where(valid, keep * old + step * target, old))
