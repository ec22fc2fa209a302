"""The DQN gradient step by hand (kshare_torch/nets/hand_step.py) is autograd's step bit for
bit: the same weights, Adam moments and target network after every step, for several stack
sizes and settings, and the same run."""

import pytest
import torch

from kshare_torch.nets.hand_step import HandStep, orders_hold
from kshare_torch.nets.qnet import BatchedQNet, DQNLearner
from trainers.config import dqn_config
from trainers.engine import Batch


def bits(x: torch.Tensor) -> torch.Tensor:
    return x.view(torch.int32) if x.dtype == torch.float32 else x


def learner(n: int, S: int, H: int, target: str, hand: bool) -> DQNLearner:
    torch.manual_seed(0)
    net = BatchedQNet(n, S, 5, (H,))
    out = DQNLearner(net, 0.95, 3e-3, target=target, target_interval=3, optimizer="lazy-adam")
    if not hand:
        out.hand = None
    return out


def same_state(a: DQNLearner, b: DQNLearner) -> None:
    for (k, p), q in zip(a.net.named_parameters(), b.net.parameters(), strict=True):
        assert torch.equal(bits(p.detach()), bits(q.detach())), k
    for p, q in zip(a.net.parameters(), b.net.parameters(), strict=True):
        for k, v in a.optim.state[p].items():
            assert torch.equal(bits(torch.as_tensor(v)), bits(torch.as_tensor(b.optim.state[q][k])))
    for k, v in (a.target_params() or {}).items():
        assert torch.equal(bits(v), bits(b.target_params()[k])), k


@pytest.mark.parametrize(
    "n, B, H, S, n_step, target",
    [
        (32, 32, 64, 625, True, "hard"),
        (7, 32, 64, 121, False, "soft"),
        (13, 8, 16, 15, True, "none"),
    ],
)
def test_the_hand_step_is_autograds_step_bit_for_bit(n, B, H, S, n_step, target):
    if not orders_hold(n, B, H):
        pytest.skip("this BLAS sums the matmuls in another order: the learner takes autograd's")
    hand, ref = learner(n, S, H, target, True), learner(n, S, H, target, False)
    gen = torch.Generator().manual_seed(1)
    ran = 0
    for _ in range(8):
        batch = (
            torch.randint(0, S, (n, B), generator=gen),
            torch.randint(0, 4, (n, B), generator=gen),
            torch.randn(n, B, generator=gen) * 2,  # TD errors on both sides of the Huber kink
            torch.randint(0, S, (n, B), generator=gen),
            torch.rand(n, B, generator=gen) < 0.2,
            torch.rand(n, B, generator=gen) < 0.8,
        )
        batch[5][0] = False  # a network without samples: Adam still moves it
        discount = torch.rand(n, B, generator=gen) * 0.9 + 0.05 if n_step else None
        ran += hand.update(*batch, discount) is None  # None: it ran by hand
        ref.update(*batch, discount)
        same_state(hand, ref)
    assert ran == 7  # the first step makes the optimiser's state: autograd's


def test_the_hand_step_covers_the_default_network_only():
    net = BatchedQNet(2, 9, 3, (8,))
    assert DQNLearner(net, 0.9, optimizer="lazy-adam").hand is not None
    for kw in (dict(optimizer="adam"), dict(optimizer="lazy-adam", double=True),
               dict(optimizer="lazy-adam", loss="l2")):  # fmt: skip
        assert DQNLearner(BatchedQNet(2, 9, 3, (8,)), 0.9, **kw).hand is None, kw
    assert not HandStep.covers(DQNLearner(BatchedQNet(2, 9, 3, (8, 8)), 0.9, optimizer="lazy-adam"))
    assert DQNLearner(BatchedQNet(2, 9, 3, (8,), encoding="xy"), 0.9).hand is None


def test_a_run_with_the_hand_step_is_the_run_with_autograds(tiny_map):
    cfg = dqn_config(map=tiny_map, agents="0,0:4,0;4,2:0,2", groups="all", runs=2, trials=3,
                     step_cap=40, p=0.5, train_every=1, hidden=(16,))  # fmt: skip
    hand, ref = Batch([cfg]), Batch([cfg])
    ref.learner.dqn.hand = None
    hand.run()
    ref.run()
    a, b = (x.member_results(x.members[0]) for x in (hand, ref))
    for k in a[0]:
        assert torch.equal(a[0][k], b[0][k]), k
    assert torch.equal(bits(a[1]["q"]), bits(b[1]["q"]))
    for k, v in a[1]["weights"].items():
        assert torch.equal(bits(v), bits(b[1]["weights"][k])), k
    assert hand.learner.dqn.steps == ref.learner.dqn.steps > 0
