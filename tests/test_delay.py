"""Sharing every K ticks (`share_every`, kshare_torch/model/delay.py): an agent's own rows
enter its view at once, the other members' at the next exchange."""

import copy
import dataclasses

import pytest
import torch

from kshare_torch.model.counts import SlotModel
from kshare_torch.model.delay import Pending
from trainers.config import ConfigError, TrainConfig
from trainers.engine import Batch
from trainers.fused import FusedEngine

SMALL = dict(case=6, runs=1, trials=4, step_cap=100, seed=1, engine="torch", p=0.5)
"""p = 0.5: two ticks per real step, not eleven (896 ticks, not 4672), and the agents still
finish at different syncs."""


def _run(**kw) -> Batch:
    batch = Batch([TrainConfig(**{**SMALL, **kw}).resolved()])
    batch.run(sync_every=64)
    return batch


def test_k_1_is_the_every_tick_sharing_and_larger_k_changes_what_agents_see():
    # The torch engine here; tests/test_fused.py finds the fused one equal to it for K > 1.
    base, one, ten = _run(), _run(share_every=1), _run(share_every=10)
    assert torch.equal(base.metrics, one.metrics) and torch.equal(base.learner.q, one.learner.q)
    assert not torch.equal(base.metrics, ten.metrics)


def test_agents_alone_in_their_group_are_unaffected_by_k():
    alone, late = _run(groups="none"), _run(groups="none", share_every=25)
    assert torch.equal(alone.metrics, late.metrics)
    assert torch.equal(alone.learner.q, late.learner.q)
    # and in the fused engine, over more trials at the default p
    more = dict(groups="none", trials=30, step_cap=1000, engine="fused", p=TrainConfig.p)
    alone, late = _run_fused(**more), _run_fused(share_every=25, **more)
    assert torch.equal(alone.metrics, late.metrics)
    assert torch.equal(alone.learner.q, late.learner.q)


def _run_fused(**kw) -> Batch:
    batch = Batch([TrainConfig(**{**SMALL, **kw}).resolved()])
    FusedEngine(batch).run()
    return batch


def test_an_agents_view_is_the_base_model_plus_its_own_pending_rows_in_order():
    # Two agents of one group; agent 0 has 3 pending rows on one pair (two successors).
    S, eta = 6, 0.9
    group = torch.tensor([0, 0])
    base = SlotModel(group, S, S * 4, eta, 1, 1)
    both = torch.tensor([True, True])
    base.observe(torch.tensor([1, 1]), torch.tensor([2, 2]), torch.tensor([2, 3]),
                 torch.tensor([[-1.0], [-2.0]]), torch.tensor([[0.5], [0.0]]), both)  # fmt: skip
    pending = Pending(4, base)
    rows = torch.tensor([0, 1])
    pair, agent_pair = base.pair_index(torch.tensor([1, 1]), torch.tensor([2, 2])), None
    agent_pair = base.agent_pair_index(torch.tensor([1, 1]), torch.tensor([2, 2]))
    own = [(3, -5.0, 1.0), (4, -3.0, 0.0), (3, -7.0, 2.0)]  # agent 0's successors and rewards
    view = copy.deepcopy(base)  # agent 0's view applied one row at a time, as reference
    for j, (s2, rc, rt) in enumerate(own):
        mask = torch.tensor([True, False])
        args = (torch.tensor([s2, 0]), torch.tensor([[rc], [0.0]]), torch.tensor([[rt], [0.0]]))
        pending.record(j, base, rows, pair, agent_pair, *args, mask)
        view.observe_pairs(pair, agent_pair, *args, mask)
    for u in torch.linspace(0.0, 0.99, 23):
        got = pending.sample(base, 3, rows, pair, agent_pair, u.expand(2))
        want = view.sample_pairs(pair, agent_pair, u.expand(2))
        plain = base.sample_pairs(pair, agent_pair, u.expand(2))
        assert got.s_next[0] == want.s_next[0]  # agent 0 sees its own rows
        # exactly: the view's averages are the base cells' with the own rows applied in order
        assert got.reward[0] == want.reward[0]
        assert got.s_next[1] == plain.s_next[1] and got.reward[1] == plain.reward[1]  # agent 1 not
    cov = pending.coverage(base, 3, rows, group)
    assert torch.equal(cov, base.coverage(group))  # the pair was seen already: no new pair


def test_a_flush_after_k_ticks_is_the_every_tick_sharing_in_tick_and_agent_order():
    # Two agents of one group record 3 ticks of rows (both on one cell in a tick, new
    # successors, an idle row), then the exchange; the reference shares every tick at once.
    S, eta, K = 6, 0.9, 3
    group = torch.tensor([0, 0])
    model = SlotModel(group, S, S * 4, eta, 1, 1)
    model.observe(torch.tensor([0, 1]), torch.tensor([1, 1]), torch.tensor([1, 2]),
                  torch.tensor([[-1.0], [-1.5]]), torch.tensor([[0.0], [0.0]]),
                  torch.tensor([True, True]))  # fmt: skip
    reference = copy.deepcopy(model)
    pending = Pending(K, model)
    rows = torch.tensor([0, 1])
    ticks = [  # per tick: states, actions, successors, common and task rewards, acting
        ([1, 1], [2, 2], [3, 3], [-5.0, -3.0], [1.0, 0.0], [True, True]),
        ([1, 2], [2, 0], [3, 5], [-7.0, 0.0], [2.0, 9.0], [True, False]),
        ([0, 1], [1, 2], [2, 3], [-2.0, -4.0], [0.0, 0.5], [True, True]),
    ]
    for j, (s, a, s2, rc, rt, act) in enumerate(ticks):
        s, a = torch.tensor(s), torch.tensor(a)
        pair, agent_pair = model.pair_index(s, a), model.agent_pair_index(s, a)
        args = (torch.tensor(s2), torch.tensor(rc)[:, None], torch.tensor(rt)[:, None],
                torch.tensor(act))  # fmt: skip
        pending.record(j, model, rows, pair, agent_pair, *args)
        reference.observe_pairs(pair, agent_pair, *args)
    pending.flush(model)
    assert int(model.pair_count[:-1].sum()) == 2 + 5  # every acting row entered
    # Every table but the dummy entry that rows which do not act write to (never read).
    for name, table in reference.state_dict().items():
        got = model.state_dict()[name]
        assert torch.equal(got[:-1], table[:-1]) if table.dim() else torch.equal(got, table), name


def test_the_views_reward_is_the_one_of_the_views_successor():
    # Base successors 2 and 3 (one count each); agent 0's two own rows go to a new s' = 5.
    # At u = 0.3 the view draws s' = 3 (target 1 of 4) where the base alone draws s' = 2.
    S, eta = 6, 0.9
    group = torch.tensor([0, 0])
    base = SlotModel(group, S, S * 4, eta, 1, 1)
    both = torch.tensor([True, True])
    base.observe(torch.tensor([1, 1]), torch.tensor([2, 2]), torch.tensor([2, 3]),
                 torch.tensor([[-1.0], [-2.0]]), torch.tensor([[0.5], [0.25]]), both)  # fmt: skip
    pending = Pending(4, base)
    rows = torch.tensor([0, 1])
    pair = base.pair_index(torch.tensor([1, 1]), torch.tensor([2, 2]))
    agent_pair = base.agent_pair_index(torch.tensor([1, 1]), torch.tensor([2, 2]))
    mask = torch.tensor([True, False])
    r_common, r_task = torch.tensor([[-4.0], [0.0]]), torch.tensor([[1.0], [0.0]])
    for j in range(2):
        s_next = torch.tensor([5, 0])
        pending.record(j, base, rows, pair, agent_pair, s_next, r_common, r_task, mask)
    u = torch.tensor([0.3, 0.3])
    got = pending.sample(base, 2, rows, pair, agent_pair, u)
    plain = base.sample_pairs(pair, agent_pair, u)
    assert int(plain.s_next[0]) == 2 and int(got.s_next[0]) == 3
    # R_hat(1, 2 -> 3) of agent 0's view: the common average (agent 1's -2.0, eta-weighted
    # from 0) and agent 0's task average of that cell (0: agent 0 never saw s' = 3).
    assert float(got.reward[0]) == float(base.common[pair[0] * base.slots + 1, 0])


def test_a_checkpoint_in_the_middle_of_a_period_resumes_to_the_same_result():
    whole = _run(share_every=7)
    part = Batch([TrainConfig(**SMALL, share_every=7).resolved()])
    for _ in range(600):  # 600 = 85 periods and 5 ticks: rows are pending
        part.step()
    assert part.learner.cur == 600 % 7
    state = copy.deepcopy(part.state_dict())
    resumed = Batch([TrainConfig(**SMALL, share_every=7).resolved()])
    resumed.load_state_dict(state)
    resumed.run(sync_every=64)
    part.run(sync_every=64)
    for b in (resumed, part):
        assert torch.equal(b.metrics[:, :-1], whole.metrics[:, :-1])
        assert torch.equal(b.learner.q, whole.learner.q)


@pytest.mark.parametrize(
    "kw, words",
    [
        (dict(share_every=0), "must be >= 1"),
        (dict(share_every=5, learner="q"), "--learner q"),
        (dict(share_every=5, model="dense"), "--model slot"),
    ],
)
def test_bad_sharing_periods_are_refused_with_the_reason(kw, words):
    with pytest.raises(ConfigError, match=words.replace("-", r"\-")):
        TrainConfig(case=6, **kw).resolved()


def test_auto_picks_the_fused_engine_for_k_above_1_too():
    assert TrainConfig(case=6, share_every=10).resolved().engine == "fused"
    assert TrainConfig(case=6, share_every=10, engine="torch").resolved().engine == "torch"


def test_a_period_that_ends_after_the_last_sync_is_exchanged_by_neither_engine():
    # The run stops at the first sync after its last agent finished (tick 512 here), and its
    # last period ends after it (tick 600): the rows of that period stay pending on both
    # engines, though the fused engine's last call ran past both.
    cfg = TrainConfig(
        case=5, share_every=300, runs=1, trials=2, step_cap=100, seed=6, p=0.5, map="maze9",
        agents="0,0:8,8;8,8:0,0;0,8:8,0;8,0:0,8", groups="1,2;3,4",
    ).resolved()  # fmt: skip
    torch_batch = Batch([cfg])
    torch_batch.run()
    fused_batch = Batch([dataclasses.replace(cfg, engine="fused")])
    FusedEngine(fused_batch).run()
    assert torch_batch.tick == fused_batch.tick == 512
    counts = [int(b.learner.model.count.sum()) for b in (torch_batch, fused_batch)]
    assert counts[0] == counts[1] < int(torch_batch.n_real)  # 569 of 800 real steps
    assert torch.equal(torch_batch.learner.q, fused_batch.learner.q)
