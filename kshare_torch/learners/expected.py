"""The expected-backup reading of eq. 16 (`--backup expected`; SPEC 3 leaves it open).

An imaginary step updates Q(s, a) with the expectation over the model instead of one sample:

    Q(s,a) <- Q(s,a) + alpha * (sum_s' P_hat(s'|s,a) (R_hat(s,a,s') + gamma max_a' Q(s',a'))
                                - Q(s,a))

with no bootstrap from a successor that is a known own goal, as in the sampled update. The
rollout's next state is still sampled, so rollouts, counts and the model are those of the
sampled reading; real steps update as before. Only the target rule differs from the
proposed method's: `ExpectedKShare.target` and its compiled twin `_expected_target`, which
sums over the slot model's successors (the fused engine runs it with the slot model; the
torch engine with either). When every observed pair has one successor, the expectation is
that successor's term and the two readings agree exactly (a test).
"""

from __future__ import annotations

import numpy as np
import torch

from kshare_torch.compiled import piece
from kshare_torch.learners import base
from kshare_torch.learners.kshare import KShare, KShareTables, pair_of


def expected_target(learner, row_base, pair, agent_pair, succ) -> torch.Tensor:
    """[n] sum_k P_hat_k (R_hat_k + gamma V(s'_k)) over the successor cells of each row's
    pair in the learner's model, no bootstrap at a known own goal (compiled twin:
    `_expected_target`). row_base [n]: row * S; pair, agent_pair, succ as in
    `_ModelBase.successors`; the learner's `model`, `state_value` and `known_goal`."""
    succ, prob, r = learner.model.successors(pair, agent_pair, succ)  # [n, K]
    rs = row_base[:, None] + succ
    best = learner.state_value(rs.view(-1)).view_as(prob)
    at_goal = learner.known_goal.index_select(0, rs.view(-1)).view_as(prob)
    return (prob * (r + learner.cfg.gamma * torch.where(at_goal, 0.0, best))).sum(1)


class ExpectedKShare(KShare):
    def __init__(self, batch):
        super().__init__(batch)
        self.known_goal = batch.known_goal  # [N * S + 1] the engine's table, read only

    def target(self, state, reward, s_next, stop, step):
        sampled = super().target(state, reward, s_next, stop, step)
        if step.dream is None:
            return sampled
        sample, pair = step.dream
        expected = expected_target(self, state["row_base"], pair, step.qi, sample.succ)
        # Real rows: the sampled rule (eq. 1). Imaginary rows: the expectation.
        return torch.where(step.real, sampled, expected)

    @staticmethod
    def fused_reason(cfg) -> str | None:
        if cfg.model != "slot":
            return "the fused engine runs the expected backup with the slot model"
        return None

    def kernel_tables(self, state, tick: int) -> ExpectedTables:
        return ExpectedTables(*super().kernel_tables(state, tick))


class ExpectedTables(KShareTables):
    """`ExpectedKShare.kernel_tables()`: the proposed method's tables, with its own target."""


@base.target.register(ExpectedTables)
@piece
def _expected_target(L, n, real, x, a, qi, reward, s_next, stop, known_goal):
    """`ExpectedKShare.target`: on imaginary steps sum_k P_hat_k (R_hat_k + gamma V(s'_k)),
    summed over the slots in slot order as torch's sum does."""
    if real:
        return base.tabular_target(L, n, real, x, a, qi, reward, s_next, stop, known_goal)
    M = L.model
    pair, S = pair_of(L, n, x, a), L.q.n_states
    width = M.successor.shape[1]
    total = 0
    for k in range(width):
        total += M.count[pair * width + k]
    denominator = np.float32(max(total, 1))
    out = np.float32(0.0)
    for k in range(width):
        sk = max(M.successor[pair, k], 0)
        prob = np.float32(M.count[pair * width + k]) / denominator
        r = M.common[pair * width + k, 0] + M.task[qi * width + k, 0]
        best = np.float32(0.0)
        if not known_goal[n * S + sk]:
            best = base.state_value(L, n, sk)
        out = out + prob * (r + L.q.gamma * best)
    return out
