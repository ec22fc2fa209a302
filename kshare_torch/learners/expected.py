"""The expected-backup reading of eq. 16 (`--backup expected`; SPEC 3 leaves it open).

An imaginary step updates Q(s, a) with the expectation over the model instead of one sample:

    Q(s,a) <- Q(s,a) + alpha * (sum_s' P_hat(s'|s,a) (R_hat(s,a,s') + gamma max_a' Q(s',a'))
                                - Q(s,a))

with no bootstrap from a successor that is a known own goal, as in the sampled update. The
rollout's next state is still sampled, so rollouts, counts and the model are those of the
sampled reading; real steps update as before. The fused engine runs it too, for the slot
model (trainers/fused/, bitwise equal). When every observed pair has one successor,
the expectation is that successor's term and the two readings agree exactly (a test).
"""

from __future__ import annotations

import torch

from kshare_torch.learners.base import Step
from kshare_torch.learners.kshare import KShare


class ExpectedKShare(KShare):
    def __init__(self, batch):
        super().__init__(batch)
        self.known_goal = batch.known_goal  # [N * S + 1] the engine's table, read only

    def learn(self, state, step: Step):
        if step.dream is None:
            return super().learn(state, step)
        cfg = self.cfg
        sample, pair = step.dream
        row_base = state["row_base"]
        succ, prob, reward = self.model.successors(pair, step.qi, sample.succ)  # [n, K]
        rs = row_base[:, None] + succ
        best = self.q.view(-1, 4).index_select(0, rs.view(-1)).amax(1).view_as(prob)
        stop = self.known_goal.index_select(0, rs.view(-1)).view_as(prob)
        expected = (prob * (reward + cfg.gamma * torch.where(stop, 0.0, best))).sum(1)
        # Real rows: the sampled update (eq. 1). Imaginary rows: the expectation, written as
        # an update with target `expected` and no further bootstrap.
        real = step.real
        self._update(
            step.qi,
            torch.where(real, step.r_real, expected),
            row_base + step.s_real,
            real & step.term | ~real,
            step.real_act | step.imag_ok,
        )
        return None
