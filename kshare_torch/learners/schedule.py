"""The decaying step size (`--alpha-schedule visits`, trainers.config.TrainConfig.alpha_schedule).

alpha_n(s, a) = min(alpha, n^-omega), n the updates of that row's Q(s, a) so far, this one
included. The step sizes and their complements come from one float32 table indexed by
min(n, TABLE_SIZE - 1), made here once in float64 and rounded, so the torch engine and the
fused kernel multiply by the same numbers and stay bitwise equal. Past the table's end the
step size stays at its last entry (2^-16 for omega = 1).

A tabular learner's step size is a part of it (`QTable.step_size`): `VisitsStepSize` takes
the place of the constant one, on both engines (`write`, and the compiled `step_size` piece
for `VisitsStep` tables).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from kshare_torch.compiled import numpy_view, piece
from kshare_torch.learners.base import step_size

TABLE_SIZE = 1 << 16
"""Entries of the step-size table (n = 1 .. TABLE_SIZE - 1; entry 0 is never read)."""


def alpha_tables(alpha: float, power: float) -> tuple[np.ndarray, np.ndarray]:
    """(alpha_n, 1 - alpha_n) as float32 arrays of TABLE_SIZE entries, index n."""
    n = np.arange(TABLE_SIZE, dtype=np.float64)
    n[0] = 1.0
    step = np.minimum(alpha, n**-power)
    return step.astype(np.float32), (1.0 - step).astype(np.float32)


class VisitsStepSize:
    """The update counts n(s, a) of every row's Q entries and the step-size tables.

    Args: alpha, power (omega), size (Q entries: N * S * 4), device.
    """

    def __init__(self, alpha: float, power: float, size: int, device):
        step, one_minus = alpha_tables(alpha, power)
        self.alpha = torch.from_numpy(step).to(device)
        self.one_minus = torch.from_numpy(one_minus).to(device)
        # int64 counts, one per Q entry plus a dummy for the rows that do not update.
        self.count = torch.zeros(size + 1, dtype=torch.long, device=device)

    def write(self, q, idx, target, valid) -> None:
        """`q_write` with each row's step size alpha_n: (1 - alpha_n) * Q + alpha_n * target,
        each product rounded to float32 (compiled twin: `_visits_step`)."""
        cell = torch.where(valid, idx, self.count.shape[0] - 1)
        n = self.count.index_select(0, cell) + 1
        self.count.index_copy_(0, cell, n)
        k = n.clamp(max=TABLE_SIZE - 1)
        step, keep = self.alpha.index_select(0, k), self.one_minus.index_select(0, k)
        flat = q.view(-1)
        old = flat.index_select(0, idx)
        flat.index_copy_(0, idx, torch.where(valid, keep * old + step * target, old))

    def kernel_tables(self) -> VisitsStep:
        return VisitsStep(
            numpy_view(self.count), numpy_view(self.alpha), numpy_view(self.one_minus)
        )

    def state_dict(self) -> dict:
        return {"alpha_count": self.count}


class VisitsStep(NamedTuple):
    """`VisitsStepSize`'s tables."""

    count: np.ndarray
    alpha: np.ndarray
    one_minus: np.ndarray


@step_size.register(VisitsStep)
@piece
def _visits_step(step, qi):
    """`VisitsStepSize.write`'s step size of entry qi, its count moved here."""
    n = step.count[qi] + 1
    step.count[qi] = n
    k = min(n, step.alpha.shape[0] - 1)
    return step.one_minus[k], step.alpha[k]
