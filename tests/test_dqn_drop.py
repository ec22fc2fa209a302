"""Finished agents leave the DQN learner's training: each agent's final network is the one
it finished with, the kept networks train bit for bit as in the whole stack
(`keep_layout`), and dropping them changes no result, through a checkpoint too."""

import pytest
import torch

from kshare_torch.nets.qnet import BatchedQNet, DQNLearner
from tests.fixtures import random_updates
from trainers.config import dqn_config
from trainers.engine import Batch


def test_final_q_is_each_agents_network_when_it_finished_whatever_the_others_do(tiny_map):
    # Agent 1 alone, and agent 1 batched with a second agent that needs many more steps:
    # final.pt's q and weights of agent 1 are its network at the end of its own last trial.
    # Constant epsilon (explore_trials 0) keeps the slow agent slow, so the batch trains on.
    kw = dict(
        map=tiny_map,
        slip=0.0,
        runs=1,
        trials=4,
        step_cap=30,
        p=1.0,
        hidden=(8,),
        train_every=1,
        explore_trials=0,
    )
    alone = Batch([dqn_config(agents="0,0:1,0", **kw)])
    alone.run()
    both = Batch([dqn_config(agents="0,0:1,0;0,2:4,0", **kw)])
    both.run()
    a, b = (x.member_results(x.members[0]) for x in (alone, both))
    assert torch.equal(a[0]["steps"][0], b[0]["steps"][0])
    assert both.learner.dqn.steps > alone.learner.dqn.steps  # it trained on after agent 1
    torch.testing.assert_close(b[1]["q"][0, 0], a[1]["q"][0, 0])
    torch.testing.assert_close(b[1]["weights"]["w1"][0], a[1]["weights"]["w1"][0])
    # Agent 1 finished first: it trained no more (two networks: keep_layout keeps both
    # in the stack, agent 1's as padding; its final q is the frozen one).
    assert bool(both.learner.done[0])


@pytest.mark.parametrize("optimizer", ["adam", "lazy-adam"])
@pytest.mark.parametrize("n", [7, 8, 13])
def test_networks_kept_by_keep_layout_train_bit_for_bit_as_in_the_whole_stack(n, optimizer):
    # Fused Adam's last numel % 16 elements of a parameter round differently (its scalar
    # path): b1 [n, 1, 4] of 7 or 13 networks has such a tail. keep_layout keeps it in place.
    from kshare_torch.nets.qnet import keep_layout

    def learner():
        torch.manual_seed(0)
        return DQNLearner(BatchedQNet(n, 15, 5, (16,)), gamma=0.9, lr=1e-2, optimizer=optimizer)

    whole, part = learner(), learner()
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    random_updates(whole, n, 10, g1)
    random_updates(part, n, 10, g2)
    want = torch.ones(n, dtype=torch.bool)
    want[:4] = False
    keep = keep_layout(want, part.layout_sizes())
    assert keep.shape[0] < n and bool(torch.isin(want.nonzero()[:, 0], keep).all())
    part.keep(keep)
    random_updates(whole, n, 30, g1)
    random_updates(part, n, 30, g2, keep)
    full = dict(whole.net.named_parameters())
    for k, v in part.net.named_parameters():
        assert torch.equal(v, full[k][keep]), k
    for k, v in part.target_net().items():
        if k != "xy":  # the state encoding buffer, not per network
            assert torch.equal(v, whole.target_net()[k][keep]), k
    whole_state = [whole.optim.state[p] for p in whole.net.parameters()]
    for (k, p), ws in zip(part.net.named_parameters(), whole_state, strict=True):
        for m in ("exp_avg", "exp_avg_sq"):
            assert torch.equal(part.optim.state[p][m], ws[m][keep]), (k, m)


@pytest.mark.parametrize("optimizer", ["adam", "lazy-adam"])
def test_dropping_finished_agents_changes_no_result(tiny_map, optimizer):
    # Agents that finish at different times: the engine compacts and the plug-in drops the
    # finished networks; the trials and final.pt equal training every network to the end.
    kw = dict(map=tiny_map, slip=0.0, runs=2, trials=5, step_cap=40, p=0.5, hidden=(16,),
              train_every=1, agents="0,0:1,0;0,2:4,0;4,2:0,0", optimizer=optimizer)  # fmt: skip

    def run(drop: bool):
        batch = Batch([dqn_config(**kw)])
        if not drop:
            batch.learner._drop = lambda rows: None
        batch.run(sync_every=16, compact=drop)
        return batch, batch.member_results(batch.members[0])

    (kept, a), (dropped, b) = run(False), run(True)
    assert dropped.learner.held.numel() < kept.learner.held.numel()
    for k in a[0]:
        assert torch.equal(a[0][k], b[0][k]), k
    assert torch.equal(a[1]["q"], b[1]["q"])
    for k in a[1]["weights"]:
        assert torch.equal(a[1]["weights"][k], b[1]["weights"][k]), k
    assert kept.learner.dqn.steps == dropped.learner.dqn.steps

    # A checkpoint taken after some networks were dropped resumes to the same results.
    cut = Batch([dqn_config(**kw)])
    while cut.learner.held.numel() == cut.n_rows:
        cut.step()
    resumed = Batch([dqn_config(**kw)])
    resumed.load_state_dict(cut.state_dict())
    assert resumed.learner.held.tolist() == cut.learner.held.tolist()
    resumed.run(sync_every=16)
    c = resumed.member_results(resumed.members[0])
    for k in a[0]:
        assert torch.equal(a[0][k], c[0][k]), k
    assert torch.equal(a[1]["q"], c[1]["q"])
