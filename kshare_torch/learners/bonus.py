"""The proposed method with Dyna-Q+'s exploration bonus on its planning reward (`--learner
kshare --kappa K`, K > 0): an imaginary step's reward is eq. 16's sum_k R_hat_k(s, a, s')
plus kappa * sqrt(tau), where tau counts the agent's real steps since it last tried (s, a)
for real (since the run's start for a pair it never tried), as in Sutton & Barto 8.3.

tau is each agent's own, also in a sharing group: the group shares the model, and each agent
is drawn back to the pairs it has not tried itself for a long time. At the agent's t-th real
step from (s, a), last_tried(s, a) becomes t; an imaginary step when the agent has made t
real steps uses tau = t - last_tried(s, a). The bonus is float32 on both engines:
float32(kappa) * sqrt(tau), added to the model's reward, the square root taken in float64 and
rounded once to float32 (torch's float32 sqrt is not always the correctly rounded one that
numba's is: sqrt(57) differs in the last bit).

Both engines: `BonusKShare` (torch) and the compiled pieces for `BonusTables` below. With
kappa = 0 the registry names the proposed method itself (`registry.name_of`), whose results
this module never touches.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from kshare_torch.compiled import numpy_view, piece
from kshare_torch.learners import base
from kshare_torch.learners.base import QTables
from kshare_torch.learners.kshare import (
    KShare,
    KShareTables,
    group_model_imagine,
    group_model_observe,
)


class BonusKShare(KShare):
    def __init__(self, batch):
        super().__init__(batch)
        self.kappa = float(batch.cfg.kappa)
        dev = batch.device
        self.n_real = torch.zeros(batch.n_rows, dtype=torch.long, device=dev)
        """[N] real steps each row has made (tau's clock)."""
        self.last_tried = torch.zeros(batch.n_rows * batch.n_states * 4 + 1, dtype=torch.long,
                                      device=dev)  # fmt: skip
        """[N * S * 4 + 1] the row's real-step count when it last tried each pair (0: never;
        the last entry is a dummy the other rows write to)."""

    def imagine(self, state, qi, u):
        """The proposed method's imaginary step, its reward plus the bonus (compiled twin:
        `_imagine`)."""
        sample, pair = super().imagine(state, qi, u)
        tau = self.n_real.index_select(0, state["row"]) - self.last_tried.index_select(0, qi)
        bonus = self.kappa * torch.sqrt(tau.double()).float()
        return sample._replace(reward=sample.reward + bonus), pair

    def observe(self, state, step) -> None:
        """The model's update, then tau's clock: the real rows' counts and their pairs'
        last tries (compiled twin: `_observe`)."""
        super().observe(state, step)
        rows, real = state["row"], step.real_act
        n_real = self.n_real.index_select(0, rows) + real
        self.n_real.index_copy_(0, rows, n_real)
        dummy = self.last_tried.shape[0] - 1
        self.last_tried[torch.where(real, step.qi, dummy)] = n_real

    def row_tables(self) -> dict[str, torch.Tensor]:
        return {**super().row_tables(), "n_real": self.n_real}

    def state_dict(self) -> dict:
        return {**super().state_dict(), "n_real": self.n_real, "last_tried": self.last_tried}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self.n_real.copy_(state["n_real"])
        self.last_tried.copy_(state["last_tried"])

    def kernel_tables(self, state, tick: int) -> BonusTables:
        return BonusTables(
            self.q_tables(),
            self.model_tables(state, tick),
            numpy_view(state["uses_model"]),
            np.float32(self.kappa),
            numpy_view(self.n_real),
            numpy_view(self.last_tried),
        )


# --- the compiled pieces (the fused engine's kernel, trainers/fused/kernel.py) ---------------


class BonusTables(NamedTuple):
    """`BonusKShare.kernel_tables()`: the proposed method's tables and tau's clock."""

    q: QTables
    model: NamedTuple
    uses_model: np.ndarray
    kappa: np.float32
    n_real: np.ndarray
    last_tried: np.ndarray
    PIECES_FROM = KShareTables  # every piece but `imagine` and `observe` (below)


@base.imagine.register(BonusTables)
@piece
def _imagine(L, W, n, tick, x, a, qi, u):
    """`BonusKShare.imagine` of row n."""
    observed, s_next, reward = group_model_imagine(L, W, n, tick, x, a, qi, u)
    root = np.float32(np.sqrt(np.float64(L.n_real[n] - L.last_tried[qi])))
    return observed, s_next, reward + L.kappa * root


@base.observe.register(BonusTables)
@piece
def _observe(L, W, n, tick, x, a, qi, s_next, rewards):
    """`BonusKShare.observe` of row n (a real step)."""
    group_model_observe(L, W, n, tick, x, a, qi, s_next, rewards)
    L.n_real[n] += 1
    L.last_tried[qi] = L.n_real[n]
