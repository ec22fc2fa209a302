"""The bridge from the network to the table: configured as a table, the DQN learner computes
what the tabular learner computes.

One-hot input, one linear layer (hidden ()) without bias and with zero initial weights, plain
SGD with step size alpha on 0.5 (target - Q)^2 summed over agents, one gradient step per tick
on that tick's own transition (real, or imaginary when the row imagined), no target network,
no replay, reward scale 1 and no epsilon schedule: the network's weight w0[n, s, a] is then
Q(s, a) of agent n, and its SGD step Q + alpha (target - Q) is the tabular update
(1 - alpha) Q + alpha target up to float rounding. Any later change to the DQN code must keep
these tests passing.
"""

import pytest
import torch

from kshare_torch.nets.qnet import BatchedQNet, DQNLearner
from trainers.config import TrainConfig, dqn_config
from trainers.engine import Batch
from trainers.studies.dqn_experiment import SMALL_MAP

AGENTS = "1,1:4,1;9,9:9,6;1,9:9,1;9,1:1,9"
"""Two short routes (goals reached early and often) and two across the puddle block."""
TICKS = 400
BRIDGE = dict(
    encoding="onehot",
    hidden=(),
    bias=False,
    init="zeros",
    optimizer="sgd",
    loss="half_l2",
    train="online",
    target="none",
    reward_scale=1.0,
    explore_trials=0,
)
"""The DQNSettings that make each agent's network its Q-table (lr is set to alpha)."""


@pytest.fixture
def small_map(tmp_path) -> str:
    path = tmp_path / "small11.txt"
    path.write_text(SMALL_MAP)
    return str(path)


def _pair(small_map: str, learner: str, dqn_overrides: dict | None = None):
    """A tabular batch of `learner` and the bridged DQN batch of the same world and budget."""
    common = dict(
        map=small_map,
        agents=AGENTS,
        runs=2,
        trials=50,
        step_cap=60,
        seed=3,
        alpha=0.5,
        gamma=0.95,
        epsilon=0.1,
    )
    if learner == "q":
        tab_cfg = TrainConfig(learner="q", groups="none", **common).resolved()
        dqn_cfg = dqn_config(p=1.0, groups="none", **common, **BRIDGE, lr=0.5)
    else:
        tab_cfg = TrainConfig(learner="kshare", groups="all", p=0.3, **common).resolved()
        dqn_cfg = dqn_config(p=0.3, groups="all", **common, **BRIDGE, lr=0.5)
    if dqn_overrides:
        dqn_cfg = dqn_config(
            **{
                **common,
                "p": dqn_cfg.p,
                "groups": "all" if learner == "kshare" else "none",
                **BRIDGE,
                "lr": 0.5,
                **dqn_overrides,
            }
        )
    return Batch([tab_cfg]), Batch([dqn_cfg])


def _table(batch: Batch) -> torch.Tensor:
    """[N, S, 4] the DQN batch's Q on every state."""
    with torch.no_grad():
        return batch.learner.dqn.net.all_states()


def _run_both(tab: Batch, dqn: Batch, ticks: int = TICKS) -> float:
    """Step both batches together, checking every tick that they agree; returns max |dQ|."""
    worst = 0.0
    for t in range(ticks):
        tab.step()
        dqn.step()
        # The same actions: the same states, step counts and trial counts every tick.
        assert torch.equal(tab.state["s"], dqn.state["s"]), f"tick {t}: the agents' states differ"
        assert torch.equal(tab.state["trials_done"], dqn.state["trials_done"]), f"tick {t}"
        q = _table(dqn)
        torch.testing.assert_close(q, tab.learner.q, atol=1e-5, rtol=1e-6, msg=f"tick {t}")
        worst = max(worst, float((q - tab.learner.q).abs().max()))
    return worst


@pytest.mark.parametrize("learner", ["q", "kshare"])
def test_the_dqn_learner_configured_as_a_table_equals_the_tabular_learner(small_map, learner):
    tab, dqn = _pair(small_map, learner)
    _run_both(tab, dqn)
    # The updates did happen: rewards reached the tables (a goal or a puddle).
    assert float(tab.learner.q.abs().max()) > 0
    # The trial records agree: steps (the actions chosen), returns, goals reached.
    T = int(tab.state["trials_done"].min())
    assert T >= 1
    m_tab, m_dqn = tab.metrics[:, :T], dqn.metrics[:, :T]
    assert torch.equal(m_tab[..., 0], m_dqn[..., 0])  # steps per trial
    torch.testing.assert_close(m_dqn[..., :4], m_tab[..., :4])
    if learner == "kshare":
        assert int(dqn.n_imag) > 0 and int(dqn.n_imag) == int(tab.n_imag)
        # imaginary steps per trial, the same: the rollouts followed the same actions.
        assert torch.equal(m_tab[..., 4], m_dqn[..., 4])


@pytest.mark.parametrize(
    "override",
    [dict(init="uniform"), dict(bias=True, init="uniform"), dict(target="soft")],
    ids=["random-init", "bias", "target-net"],
)
def test_the_bridge_test_fails_when_the_network_is_not_the_table(small_map, override):
    # The check above is a real check: a network that differs from the table breaks it.
    tab, dqn = _pair(small_map, "kshare", override)
    with pytest.raises(AssertionError):
        _run_both(tab, dqn)


# --- the direct loss is TorchRL's DQNLoss, bit for bit ------------------------------------


@pytest.mark.parametrize(
    "kw",
    [
        dict(loss="smooth_l1", target="soft"),
        dict(loss="l2", target="hard", target_interval=2),
        dict(loss="half_l2", target="none", optimizer="sgd"),
        dict(loss="smooth_l1", target="soft", double=True),
    ],
    ids=["huber-soft-adam", "l2-hard-adam", "half_l2-none-sgd", "double-dqn"],
)
@pytest.mark.parametrize("hidden", [(16,), ()])
def test_the_direct_update_equals_the_update_through_torchrl_bitwise(kw, hidden):
    def learner():
        torch.manual_seed(0)
        return DQNLearner(BatchedQNet(6, 15, 5, hidden), gamma=0.9, lr=1e-2, **kw)

    fast, ref = learner(), learner()
    gen = torch.Generator().manual_seed(1)
    for _ in range(5):
        s = torch.randint(0, 15, (6, 8), generator=gen)
        a = torch.randint(0, 4, (6, 8), generator=gen)
        r = torch.randn(6, 8, generator=gen)
        s2 = torch.randint(0, 15, (6, 8), generator=gen)
        stop = torch.rand(6, 8, generator=gen) < 0.2
        w = torch.rand(6, 8, generator=gen) < 0.7
        lf = fast.update(s, a, r, s2, stop, w)
        lr = ref.update_torchrl(s, a, r, s2, stop, w)
        assert torch.equal(lf, lr)
        for (k, p), q in zip(fast.net.named_parameters(), ref.net.parameters(), strict=True):
            assert torch.equal(p, q), k
        for k, v in fast.target_net().items():
            assert torch.equal(v, ref.target_net()[k]), k


def test_the_onehot_row_lookup_equals_a_one_hot_matmul_and_its_gradient():
    net = BatchedQNet(3, 15, 5, (), bias=False)
    s = torch.randint(0, 15, (3, 6))
    onehot = torch.nn.functional.one_hot(s, 15).float()
    torch.testing.assert_close(net(s), torch.bmm(onehot, net.w0), atol=0, rtol=0)
    g = torch.randn(3, 6, 4)
    net(s).backward(g)
    expected = torch.bmm(onehot.transpose(1, 2), g)  # the matmul's weight gradient
    torch.testing.assert_close(net.w0.grad, expected)
