"""The environment model of the proposed method, Dyna-Q's model and the sharing arithmetic."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from kshare_torch.model.counts import DenseModel, PairSample, SlotModel
from kshare_torch.model.sharing import apply_ema, combine_rows
from kshare_torch.reference import Reference
from tests.side_by_side import ATOL, RTOL, model_tables
from tests.test_learners import AGENTS3, small_world
from trainers.config import TrainConfig
from trainers.engine import METRICS, Batch

S = 12


def random_rows(gen: torch.Generator, n: int, n_states: int = S):
    """One step's rows with many duplicates: few states, two actions, three successors."""
    s = torch.randint(0, 3, (n,), generator=gen)
    a = torch.randint(0, 2, (n,), generator=gen)
    s_next = (s * 5 + torch.randint(0, 3, (n,), generator=gen)) % n_states
    r_common = -50.0 * torch.randint(0, 4, (n, 1), generator=gen).float()
    r_task = 200.0 * torch.randint(0, 2, (n, 1), generator=gen).float()
    valid = torch.rand(n, generator=gen) < 0.8
    return s, a, s_next, r_common, r_task, valid


def make_models(group):
    args = (torch.tensor(group), S, S * 4, 0.9, 1, 1)
    return SlotModel(*args, slots=4), DenseModel(*args)


def test_slot_model_equals_dense_model_exactly_on_random_rows_with_duplicates():
    group = [0, 0, 1, 0, 1, 2]
    slot, dense = make_models(group)
    gen = torch.Generator().manual_seed(0)
    n_sampled = 0
    for _ in range(40):
        rows = random_rows(gen, len(group))
        slot.observe(*rows)
        dense.observe(*rows)
        for got, want in zip(model_tables(slot), model_tables(dense), strict=True):
            np.testing.assert_array_equal(got, want)
        assert torch.equal(slot.coverage(), dense.coverage())
        for s in range(3):
            for a in range(4):
                u = torch.rand(len(group), generator=gen)
                s_t, a_t = torch.full((len(group),), s), torch.full((len(group),), a)
                s1, r1, ok1 = slot.sample(s_t, a_t, u)
                s2, r2, ok2 = dense.sample(s_t, a_t, u)
                # s' and reward of an unobserved pair are unspecified (nothing is imagined).
                assert torch.equal(ok1, ok2)
                assert torch.equal(s1[ok1], s2[ok2]) and torch.equal(r1[ok1], r2[ok2])
                n_sampled += int(ok1.sum())
    assert n_sampled > 500
    slot.check()


@pytest.mark.parametrize("storage", [0, 1], ids=["slot", "dense"])
def test_both_storages_share_the_pair_interface_and_its_successor_rows(storage):
    """sample_pairs returns a PairSample in both storages, its succ names the drawn s', and
    observe_pairs(..., succ=) gives bitwise the model that observe gives."""
    group = [0, 0, 1, 0, 1, 2]
    by_pairs, plain = make_models(group)[storage], make_models(group)[storage]
    gen = torch.Generator().manual_seed(3)
    for _ in range(30):
        s, a, s_next, r_common, r_task, valid = random_rows(gen, len(group))
        pair, agent_pair = by_pairs.pair_index(s, a), by_pairs.agent_pair_index(s, a)
        drawn = by_pairs.sample_pairs(pair, agent_pair, torch.rand(len(group), generator=gen))
        assert isinstance(drawn, PairSample)
        assert drawn.succ.shape == (len(group), by_pairs.n_successors)
        ok = drawn.observed
        assert (drawn.succ[ok] == drawn.s_next[ok, None]).any(1).all()
        by_pairs.observe_pairs(pair, agent_pair, s_next, r_common, r_task, valid, succ=drawn.succ)
        plain.observe(s, a, s_next, r_common, r_task, valid)
    for got, want in zip(model_tables(by_pairs), model_tables(plain), strict=True):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("storage", ["slot", "dense"])
def test_the_fast_paths_give_bitwise_the_same_model_as_the_general_steps(storage, monkeypatch):
    import kshare_torch.model.counts as models

    seen = []
    repeats = models._repeats
    monkeypatch.setattr(models, "_repeats", lambda *a: seen.append(repeats(*a)) or seen[-1])
    group = [0, 0, 1, 0, 1, 2]
    fast, general = (make_models(group)[storage == "dense"] for _ in range(2))
    general.fast_paths = False
    assert fast.fast_paths  # the CPU default
    gen = torch.Generator().manual_seed(3)
    for step in range(60):
        s, a, s_next, r_common, r_task, valid = random_rows(gen, len(group))
        valid &= torch.rand(len(group), generator=gen) < (0.2 if step % 2 else 1.0)
        for model in (fast, general):
            model.observe(s, a, s_next, r_common, r_task, valid)
    assert True in seen and False in seen  # both branches of the pair check ran
    for name in ("pair_count", "pairs_seen", "count", "common", "task"):
        assert torch.equal(getattr(fast, name)[:-1], getattr(general, name)[:-1]), name
    if storage == "slot":
        assert torch.equal(fast.successor, general.successor)
        assert torch.equal(fast.used, general.used)


def test_models_equal_sequential_eq4_over_rows_in_agent_order():
    group = [0, 0, 1, 0, 1, 2]
    gen = torch.Generator().manual_seed(1)
    for model in make_models(group):
        counts = np.zeros((3, S, 4, S), dtype=np.int64)
        common = np.zeros((3, S, 4, S), dtype=np.float32)
        task = np.zeros((len(group), S, 4, S), dtype=np.float32)
        for _ in range(30):
            s, a, s_next, rc, rt, valid = random_rows(gen, len(group))
            model.observe(s, a, s_next, rc, rt, valid)
            for n in range(len(group)):
                if valid[n]:
                    cell = (int(s[n]), int(a[n]), int(s_next[n]))
                    counts[(group[n], *cell)] += 1
                    common[(group[n], *cell)] = np.float32(0.9) * common[
                        (group[n], *cell)
                    ] + np.float32(0.1) * np.float32(rc[n, 0])
                    task[(n, *cell)] = np.float32(0.9) * task[(n, *cell)] + np.float32(
                        0.1
                    ) * np.float32(rt[n, 0])
        got_counts, got_common, got_task = model_tables(model)
        np.testing.assert_array_equal(got_counts, counts)
        np.testing.assert_allclose(got_common, common, rtol=RTOL, atol=ATOL)
        np.testing.assert_array_equal(got_task, task)


def test_p_hat_rows_sum_to_one_where_observed_and_are_empty_elsewhere():
    cfg = TrainConfig(
        learner="kshare",
        agents=AGENTS3,
        groups="1,2;3",
        runs=2,
        trials=4,
        p=0.3,
        step_cap=40,
        seed=2,
    ).resolved()
    batch = Batch([cfg], world=small_world())
    for _ in range(300):
        batch.step()
    counts = batch.learner.model.counts().double()
    total = counts.sum(-1, keepdim=True)
    observed = total[..., 0] > 0
    p_hat = counts / total.clamp(min=1)
    assert observed.sum() > 20
    torch.testing.assert_close(
        p_hat.sum(-1)[observed], torch.ones(int(observed.sum()), dtype=torch.float64)
    )
    assert counts[~observed].sum() == 0
    ones = torch.ones(batch.n_rows, dtype=torch.long)
    for s in range(batch.n_states):
        for a in range(4):
            want = observed[batch.group, s, a]
            assert torch.equal(batch.learner.model.observed(ones * s, ones * a), want)


def test_an_imaginary_step_never_starts_from_an_unobserved_pair():
    cfg = TrainConfig(
        learner="kshare",
        agents=AGENTS3,
        groups="1,2;3",
        runs=2,
        trials=4,
        p=0.2,
        horizon=8,
        step_cap=40,
        seed=7,
    ).resolved()
    batch = Batch([cfg], world=small_world())
    imagined = 0
    for _ in range(300):
        q_before, s_before = batch.learner.q.clone(), batch.state["s"].clone()
        observed_before = batch.learner.model.counts().sum(-1) > 0  # [G, S, 4]
        im_before = int(batch.n_imag)
        batch.step()
        observed_after = batch.learner.model.counts().sum(-1) > 0
        for row, s, a in (batch.learner.q != q_before).nonzero().tolist():
            g = int(batch.group[row])
            if not observed_before[g, s, a]:
                # Only a real step from the agent's real state may touch a new pair.
                assert s == int(s_before[row]) and observed_after[g, s, a]
        imagined += int(batch.n_imag) - im_before
    assert imagined > 500
    # The per-agent loop, which agrees with the batch tick by tick (test_learners), imagines
    # only from pairs its group had observed before the tick.
    world = small_world()
    ref = Reference(cfg, world, Batch([cfg], world=world).streams)
    for _ in range(300):
        seen = [set(gm.counts) for gm in ref.groups]
        start = len(ref.imagined_from)
        ref.step()
        for n, s, a in ref.imagined_from[start:]:
            assert (s, a) in seen[ref.agents[n].group]
    assert len(ref.imagined_from) > 500
    empty = make_models([0, 1])[0]
    _, _, observed = empty.sample(torch.tensor([0, 1]), torch.tensor([2, 3]), torch.rand(2))
    assert not observed.any()


def test_dyna_q_model_is_the_last_observation_of_each_pair():
    cfg = TrainConfig(
        learner="dyna", agents=AGENTS3, runs=1, trials=6, step_cap=40, seed=8
    ).resolved()
    batch = Batch([cfg], world=small_world())
    last: dict[tuple, tuple] = {}
    S4 = batch.n_states * 4
    for _ in range(150):
        s_before = batch.state["s"].clone()
        batch.step()
        # After each tick, every pair whose record changed holds this tick's transition.
        d = batch.learner.model
        for n in range(batch.n_rows):
            for pair in d.visited[n, : int(d.n_visited[n])].tolist():
                rec = (
                    int(d.next_state[n * S4 + pair]),
                    float(d.reward[n * S4 + pair]),
                    bool(d.terminal[n * S4 + pair]),
                )
                key = (n, pair)
                if key in last and last[key] != rec:
                    assert pair // 4 == int(s_before[n])
                last[key] = rec
    # The full check against the per-agent loop's dict of last observations:
    from tests.side_by_side import run_side_by_side

    run_side_by_side(cfg, small_world(), ticks=80, exact=True)


def test_p_equal_one_gives_exactly_plain_q_learning():
    world = small_world()
    common = dict(agents=AGENTS3, runs=2, trials=6, step_cap=40, seed=9)
    q = Batch([TrainConfig(learner="q", **common).resolved()], world=world)
    k = Batch(
        [TrainConfig(learner="kshare", groups="all", p=1.0, **common).resolved()], world=world
    )
    q.run(sync_every=64)
    k.run(sync_every=64)
    assert torch.equal(q.learner.q, k.learner.q)
    assert torch.equal(q.state["trials_done"], k.state["trials_done"])
    keep = [i for i, m in enumerate(METRICS) if m != "coverage"]
    assert torch.equal(q.metrics[..., keep], k.metrics[..., keep])
    assert int(k.n_imag) == 0


def test_slot_model_overflow_raises_a_clear_error_through_check():
    cfg = TrainConfig(
        learner="kshare", agents=AGENTS3, runs=1, trials=50, step_cap=40, model_slots=1, seed=0
    ).resolved()
    batch = Batch([cfg], world=small_world(slip=0.2))
    with pytest.raises(RuntimeError, match=r"model overflow.*more than 1 distinct successor"):
        batch.run(sync_every=64)
    with pytest.raises(RuntimeError, match="--model-slots"):
        batch.learner.model.check()


@settings(max_examples=60, deadline=None)
@given(
    st.integers(1, 10).flatmap(
        lambda n: st.tuples(
            st.lists(st.integers(0, 3), min_size=n, max_size=n),
            st.lists(st.floats(-150, 200, width=32), min_size=n, max_size=n),
            st.lists(st.booleans(), min_size=n, max_size=n),
            st.lists(st.floats(-150, 200, width=32), min_size=5, max_size=5),
            st.sampled_from([0.5, 0.9, 0.99]),
        )
    )
)
def test_combine_rows_and_apply_ema_equal_sequential_eq4_in_agent_order(case):
    """Tolerance: rtol 1e-5, atol 1e-4 on values of magnitude <= 200 (float32 closed form)."""
    cells, values, valid, table0, eta = case
    n, dummy = len(cells), 4
    cell = torch.tensor([c if v else dummy for c, v in zip(cells, valid, strict=True)])
    pair = cell.clone()
    vals = torch.tensor(values, dtype=torch.float32)[:, None]
    powers = [torch.tensor(1.0)]
    for _ in range(n):
        powers.append(powers[-1] * torch.tensor(eta, dtype=torch.float32))
    table = torch.tensor(table0, dtype=torch.float32)[:, None].clone()
    rows = combine_rows(cell, pair, vals, torch.tensor(valid), torch.stack(powers), eta)
    apply_ema(table, rows)
    want = np.array(table0, dtype=np.float64)
    for c, v, ok in zip(cells, values, valid, strict=True):
        if ok:
            want[c] = eta * want[c] + (1 - eta) * v
    np.testing.assert_allclose(table[:dummy, 0].numpy(), want[:dummy], rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize(
    "kw",
    [dict(learner="expected-sarsa"), dict(backup="expected"), dict(alpha_schedule="visits"),
     dict(share_every=5)],
)  # fmt: skip
def test_the_reference_refuses_a_config_it_does_not_state(kw):
    cfg = TrainConfig(**{"learner": "kshare", "agents": AGENTS3, "runs": 1, **kw}).resolved()
    world = small_world()
    with pytest.raises(ValueError, match="the reference runs"):
        Reference(cfg, world, Batch([cfg], world=world).streams)
