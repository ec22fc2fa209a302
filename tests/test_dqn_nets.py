"""The DQN learner's networks and their parts: BatchedQNet (one network per run and agent),
the update through TorchRL, lazy Adam, the soft target update and the replay rings'
n-step transitions."""

import copy

import pytest
import torch

from kshare_torch.nets.qnet import BatchedQNet, DQNLearner
from tests.fixtures import random_updates
from trainers.config import dqn_config


def test_networks_are_batched_over_runs_and_agents_with_the_stated_shapes():
    net = BatchedQNet(n_nets=6, n_states=15, width=5, hidden=(8, 8))
    s = torch.randint(0, 15, (6, 7))
    assert net(s).shape == (6, 7, 4)
    assert net.all_states().shape == (6, 15, 4)
    assert net.w0.shape == (6, 15, 8) and net.w2.shape == (6, 8, 4)
    xy = BatchedQNet(6, 15, 5, (8,), encoding="xy")
    assert xy(s).shape == (6, 7, 4) and xy.w0.shape == (6, 2, 8)


def test_the_onehot_layer_equals_a_one_hot_matmul():
    net = BatchedQNet(3, 15, 5, (8,))
    s = torch.randint(0, 15, (3, 4))
    onehot = torch.nn.functional.one_hot(s, 15).float()
    h = torch.relu(torch.bmm(onehot, net.w0) + net.b0)
    expected = torch.baddbmm(net.b1, h, net.w1)
    torch.testing.assert_close(net(s), expected)


@pytest.mark.parametrize("encoding", ["onehot", "xy"])
def test_perturbing_one_agents_loss_changes_only_that_agents_gradients(encoding):
    # R = 2 runs x A = 3 agents = 6 networks; agent (run 1, agent 2) is row 5.
    torch.manual_seed(0)
    net = BatchedQNet(6, 15, 5, (16,), encoding=encoding)
    s = torch.randint(0, 15, (6, 8))
    a = torch.randint(0, 4, (6, 8))
    target = torch.randn(6, 8)

    def grads(perturb: float) -> dict[str, torch.Tensor]:
        net.zero_grad()
        q = net(s).gather(-1, a[..., None])[..., 0]
        err = (q - target) ** 2
        err = err + perturb * torch.zeros(6, 1).index_fill(0, torch.tensor([5]), 1.0) * q
        err.mean(1).sum().backward()
        return {k: p.grad.clone() for k, p in net.named_parameters()}

    base, bumped = grads(0.0), grads(3.0)
    for name in base:
        diff = (bumped[name] - base[name]).flatten(1).abs().sum(1)  # [6]
        assert diff[5] > 0, name
        assert torch.all(diff[:5] == 0), name
    # And a loss on one agent alone gives zero gradients to every other network.
    net.zero_grad()
    net(s)[5].sum().backward()
    for name, p in net.named_parameters():
        assert torch.all(p.grad[:5] == 0), name


def test_a_dqn_update_through_torchrl_moves_only_the_networks_with_samples():
    net = BatchedQNet(6, 15, 5, (8,))
    before = {k: v.clone() for k, v in net.state_dict().items()}
    learner = DQNLearner(net, gamma=0.9, lr=1e-2)
    s = torch.randint(0, 15, (6, 4))
    weight = torch.zeros(6, 4, dtype=torch.bool)
    weight[2] = True
    learner.update(
        s,
        torch.randint(0, 4, (6, 4)),
        torch.ones(6, 4),
        s,
        torch.zeros(6, 4, dtype=torch.bool),
        weight,
    )
    for k, v in net.state_dict().items():
        if k == "xy":
            continue
        moved = (v - before[k]).flatten(1).abs().sum(1)
        assert moved[2] > 0 and torch.all(moved[[0, 1, 3, 4, 5]] == 0), k


# --- lazy Adam (--dqn.optimizer lazy-adam) ------------------------------------------------


def test_lazy_adam_without_a_one_hot_layer_is_adam():
    learner = DQNLearner(
        BatchedQNet(2, 9, 3, (8,), encoding="xy"), gamma=0.9, optimizer="lazy-adam"
    )
    assert isinstance(learner.optim, torch.optim.Adam) and not learner.lazy
    assert dqn_config(agents="0,0:4,0", encoding="xy").dqn.optimizer == "lazy-adam"


def test_the_sparse_row_lookup_gives_the_same_q_and_the_dense_gradient_on_its_rows():
    from kshare_torch.nets.lazy_adam import online_q

    torch.manual_seed(0)
    net = BatchedQNet(5, 15, 5, (16,))
    s = torch.randint(0, 15, (5, 40))  # repeated states: rows summed over their samples
    g = torch.randn(5, 40, 4)
    assert torch.equal(online_q(net, s), net(s))
    (net(s) * g).sum().backward()
    dense = net.w0.grad.clone()
    net.zero_grad(set_to_none=True)
    (online_q(net, s) * g).sum().backward()
    sparse = net.w0.grad
    assert sparse.is_sparse and sparse.sparse_dim() == 2
    assert torch.equal(sparse.coalesce().indices(), sparse._indices())  # unique, ascending
    assert torch.equal(sparse.to_dense(), dense)
    hit = torch.zeros(5, 15, dtype=torch.bool)
    hit[torch.arange(5)[:, None], s] = True
    assert sparse._nnz() == int(hit.sum())


def test_a_lazy_adam_step_is_a_hand_written_lazy_adam_and_rows_not_sampled_stay():
    # The reference: plain torch.optim.Adam on every parameter but w0, and on w0 Adam's
    # update applied to the rows looked up in the step only (moments and weights), with the
    # global step count for the bias correction (TensorFlow's LazyAdam, SparseAdam).
    n, S, lr, b1, b2, eps = 4, 15, 1e-2, 0.9, 0.999, 1e-8

    def learner(optimizer):
        torch.manual_seed(0)
        net = BatchedQNet(n, S, 5, (16,))
        return DQNLearner(net, gamma=0.9, lr=lr, target="none", optimizer=optimizer)

    lazy, ref = learner("lazy-adam"), learner("sgd")  # ref: its optimiser is not used
    w0 = ref.net.w0
    others = [p for k, p in ref.net.named_parameters() if k != "w0"]
    adam = torch.optim.Adam(others, lr=lr, foreach=False)
    m, v = torch.zeros_like(w0), torch.zeros_like(w0)
    start = w0.detach().clone()
    gen = torch.Generator().manual_seed(3)
    ever = torch.zeros(n, S, dtype=torch.bool)
    for t in range(1, 6):
        s = torch.randint(0, S // 2, (n, 6), generator=gen)  # states >= 7 never sampled
        batch = (
            s,
            torch.randint(0, 4, (n, 6), generator=gen),
            torch.randn(n, 6, generator=gen),
            torch.randint(0, S, (n, 6), generator=gen),
            torch.rand(n, 6, generator=gen) < 0.2,
            torch.rand(n, 6, generator=gen) < 0.8,
        )
        lazy.update(*batch)
        adam.zero_grad(set_to_none=True)
        w0.grad = None
        ref._loss_fn(*batch, None).backward()
        adam.step()
        hit = torch.zeros(n, S, dtype=torch.bool)
        hit[torch.arange(n)[:, None], s] = True
        ever |= hit
        with torch.no_grad():
            g = w0.grad[hit]
            m[hit] = b1 * m[hit] + (1 - b1) * g
            v[hit] = b2 * v[hit] + (1 - b2) * g * g
            step = lr * (1 - b2**t) ** 0.5 / (1 - b1**t)
            w0[hit] -= step * m[hit] / (v[hit].sqrt() + eps)
        for (k, p), q in zip(lazy.net.named_parameters(), ref.net.parameters(), strict=True):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6, msg=k)
        state = lazy.optim.state[lazy.net.w0]
        torch.testing.assert_close(state["exp_avg"], m, rtol=1e-5, atol=1e-8)
        torch.testing.assert_close(state["exp_avg_sq"], v, rtol=1e-5, atol=1e-10)
    assert not bool(ever[:, S // 2 :].any())
    assert torch.equal(lazy.net.w0[~ever], start[~ever])  # never sampled: never moved
    assert bool((lazy.net.w0[ever] != start[ever]).any())


def test_the_row_step_is_torchs_sparse_adam_bit_for_bit():
    from kshare_torch.nets.lazy_adam import RowLookup, RowSparseAdam

    torch.manual_seed(0)
    n, S, H = 6, 20, 8
    start = torch.randn(n, S, H) * 0.1
    params = [torch.nn.Parameter(start.clone()) for _ in range(2)]
    ours = RowSparseAdam([params[0]], lr=3e-2)
    torchs = torch.optim.SparseAdam([params[1]], lr=3e-2)
    gen = torch.Generator().manual_seed(5)
    for _ in range(8):
        rows = torch.arange(n)[:, None] * S + torch.randint(0, 12, (n, 10), generator=gen)
        g = torch.randn(n * 10, H, generator=gen)
        for p in params:
            p.grad = None
            (RowLookup.apply(p, rows.reshape(-1)) * g).sum().backward()
        ours.step()
        torchs.step()
        assert torch.equal(params[0], params[1])
        for k in ("exp_avg", "exp_avg_sq"):
            assert torch.equal(ours.state[params[0]][k], torchs.state[params[1]][k]), k
    # A gradient not coalesced (repeated, unordered rows) is coalesced first, as SparseAdam's.
    idx = torch.tensor([[3, 0, 3, 5], [7, 2, 7, 1]])
    g = torch.sparse_coo_tensor(
        idx, torch.randn(4, H, generator=gen), (n, S, H), check_invariants=True
    )
    for p in params:
        p.grad = g.clone()
    ours.step()
    torchs.step()
    assert torch.equal(params[0], params[1])
    assert ours.state[params[0]]["step"] == torchs.state[params[1]]["step"] == 9
    assert torch.equal(params[0][:, 12:], start[:, 12:])  # rows never looked up
    torchs.load_state_dict(ours.state_dict())  # the same state format


# --- the soft target update ---------------------------------------------------------------


@pytest.mark.parametrize("optimizer", ["adam", "lazy-adam"])
def test_the_soft_update_is_torchrls_soft_update_bit_for_bit(optimizer):
    # DQNLearner.update_target lerps the tensors SoftUpdate does, by one _foreach_lerp_:
    # against SoftUpdate.step itself, through steps, a `keep` and a load of the loss.
    from kshare_torch.nets.qnet import keep_layout

    def learner():
        torch.manual_seed(0)
        net = BatchedQNet(7, 15, 5, (16,))
        return DQNLearner(net, gamma=0.9, lr=1e-2, tau=0.05, optimizer=optimizer)

    ours, torchrl = learner(), learner()
    torchrl.update_target = torchrl.updater.step  # TorchRL's own soft update
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    random_updates(ours, 7, 6, g1)
    random_updates(torchrl, 7, 6, g2)
    want = torch.ones(7, dtype=torch.bool)
    want[:3] = False
    keep = keep_layout(want, ours.layout_sizes())
    for x in (ours, torchrl):
        x.keep(keep)
    random_updates(ours, 7, 6, g1, keep)
    random_updates(torchrl, 7, 6, g2, keep)
    saved = copy.deepcopy((ours.loss.state_dict(), ours.optim.state_dict()))
    random_updates(ours, 7, 3, torch.Generator().manual_seed(9), keep)  # undone by the load
    ours.loss.load_state_dict(saved[0])  # as the plug-in's load_state_dict
    ours.optim.load_state_dict(saved[1])
    random_updates(ours, 7, 6, g1, keep)
    random_updates(torchrl, 7, 6, g2, keep)
    for k, v in ours.target_net().items():
        assert torch.equal(v, torchrl.target_net()[k]), k
    assert not torch.equal(ours.target_net()["w0"], ours.net.w0)


# --- the replay rings ---------------------------------------------------------------------


def test_n_step_transitions_sum_the_rewards_of_the_entries_that_continue_each_other():
    from kshare_torch.nets.qnet import AgentRing

    ring = AgentRing(2, 4, "cpu")
    one = torch.ones(2, dtype=torch.bool)
    # row 0: five steps that continue each other (the fifth overwrites the first, slot 0);
    # row 1: a goal at its second step, then a trial from another state.
    steps = [
        ((0, 10), (1, 11), False, False, 1.0),
        ((1, 11), (2, 12), False, True, 2.0),
        ((2, 20), (3, 21), False, False, 3.0),
        ((3, 21), (4, 22), False, False, 4.0),
        ((4, 22), (5, 23), False, False, 5.0),
    ]
    for (s0, s1), (n0, n1), stop0, stop1, r in steps:
        ring.add(torch.tensor([s0, s1]), torch.zeros(2, dtype=torch.long),
                 torch.tensor([r, 10 * r]), torch.tensor([n0, n1]),
                 torch.tensor([stop0, stop1]), one)  # fmt: skip
    gamma = torch.tensor(0.5)
    idx = ring.base[:, None] + torch.tensor([[1, 3, 0], [0, 1, 2]])
    s, a, r, s_next, stop, disc = ring.n_step(idx, 3, gamma)
    # row 0, slots 1, 3, 0 hold steps 2, 4, 5 (5 is the newest: nothing follows it)
    assert r[0].tolist() == [2 + 0.5 * 3 + 0.25 * 4, 4 + 0.5 * 5, 5.0]
    assert s_next[0].tolist() == [4, 5, 5] and disc[0].tolist() == [0.125, 0.25, 0.5]
    # row 1, slot 0 is step 5 (newest); slot 1 is the goal step; slot 2 starts a new trial
    assert r[1].tolist() == [50.0, 20.0, 30 + 0.5 * 40 + 0.25 * 50]
    assert stop[1].tolist() == [False, True, False] and disc[1].tolist() == [0.5, 0.5, 0.125]
    assert s[1].tolist() == [22, 11, 20]
    one_step = ring.n_step(idx, 1, gamma)
    assert torch.equal(one_step[2], ring.r[idx]) and bool((one_step[5] == 0.5).all())
