"""Expected SARSA with the proposed method's model (`--learner expected-sarsa`; H. van Seijen,
H. van Hasselt, S. Whiteson and M. Wiering, "A theoretical and empirical analysis of
Expected Sarsa", ADPRL 2009).

Everything is the proposed method's (the shared model, the rollouts, the step size) except
the target rule: a target bootstraps from the expected value of the agents' own
epsilon-greedy policy instead of the greedy one,

    V(s') = (1 - epsilon) max_a Q(s', a) + (epsilon / 4) sum_a Q(s', a),

so the agents learn the values of the policy they follow, which near a puddle is the safer
route. With epsilon = 0 it is the proposed method, byte for byte (a test). One module on both
engines: `ExpectedSarsa.state_value` and its compiled twin `_expected_value`, the value of
its rule's tables (`PolicyRule`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from kshare_torch.compiled import max4, piece
from kshare_torch.learners import base
from kshare_torch.learners.base import N_ACTIONS
from kshare_torch.learners.kshare import KShare


def policy_weights(epsilon: float) -> tuple[np.float32, np.float32]:
    """(1 - epsilon, epsilon / 4) in float32: the weights of max and of the sum in V."""
    return np.float32(1 - epsilon), np.float32(epsilon / N_ACTIONS)


class ExpectedSarsa(KShare):
    def __init__(self, batch):
        super().__init__(batch)
        greedy, spread = policy_weights(batch.cfg.epsilon)
        # 0-dim float32 tensors: the products round exactly as the compiled twin's.
        self.greedy = torch.tensor(greedy, device=batch.device)
        self.spread = torch.tensor(spread, device=batch.device)

    def state_value(self, rs: torch.Tensor) -> torch.Tensor:
        """[n] V(s) of the epsilon-greedy policy at rows rs = row * S + s (compiled twin:
        `_expected_value`); the sum runs left to right, as the twin's."""
        rows = self.q.view(-1, N_ACTIONS).index_select(0, rs)
        total = ((rows[:, 0] + rows[:, 1]) + rows[:, 2]) + rows[:, 3]
        return self.greedy * rows.amax(1) + self.spread * total

    def rule_tables(self) -> PolicyRule:
        return PolicyRule(*policy_weights(self.cfg.epsilon))


class PolicyRule(NamedTuple):
    """The weights of `ExpectedSarsa.state_value` (`policy_weights`)."""

    greedy: np.float32
    spread: np.float32


@base.rule_value.register(PolicyRule)
@piece
def _expected_value(rule, Q, n, s):
    """`ExpectedSarsa.state_value` of row n at s."""
    q, j = Q.q, (n * Q.n_states + s) * 4
    total = ((q[j] + q[j + 1]) + q[j + 2]) + q[j + 3]
    return rule.greedy * max4(q, j) + rule.spread * total
