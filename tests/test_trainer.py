"""The trainer's behaviour: sharing groups, reproducibility and a learning check."""

import copy
from dataclasses import replace

import numpy as np
import pytest
import torch

from envs.mdp import build_mdp, greedy_route, value_iteration
from envs.world import PUDDLE, WALL, World
from kshare_torch.model.counts import SlotModel
from tests.side_by_side import ATOL, RTOL, model_tables, run_side_by_side
from tests.test_learners import AGENTS3, small_world
from trainers.config import TrainConfig
from trainers.engine import Batch
from trainers.fused import FusedEngine

KSHARE = dict(learner="kshare", agents=AGENTS3, p=0.3, horizon=6, step_cap=40)


def stepped(cfg: TrainConfig, world: World, ticks: int) -> Batch:
    batch = Batch([cfg.resolved()], world=world)
    for _ in range(ticks):
        batch.step()
    return batch


# --- sharing groups ------------------------------------------------------------------------


@pytest.mark.parametrize("groups", ["1;2;3", "2;3;1"])
def test_groups_of_one_give_the_same_results_as_no_sharing(groups):
    cfg = TrainConfig(**KSHARE, runs=2, trials=10, seed=11)
    alone = stepped(replace(cfg, groups="none"), small_world(), 300)
    ones = stepped(replace(cfg, groups=groups), small_world(), 300)
    assert torch.equal(alone.learner.q, ones.learner.q)
    assert torch.equal(alone.metrics, ones.metrics)
    assert torch.equal(alone.state["trials_done"], ones.state["trials_done"])
    # Each agent's model is the same object under either labelling of the groups.
    a_counts, a_common, a_task = model_tables(alone.learner.model)
    o_counts, o_common, o_task = model_tables(ones.learner.model)
    ga, go = alone.group.numpy(), ones.group.numpy()
    np.testing.assert_array_equal(a_counts[ga], o_counts[go])
    np.testing.assert_array_equal(a_common[ga], o_common[go])
    np.testing.assert_array_equal(a_task, o_task)


@pytest.mark.parametrize("groups", ["1,2;3", "all"])
def test_a_groups_counts_equal_the_sum_of_its_members_own_transitions(groups):
    cfg = TrainConfig(**KSHARE, groups=groups, runs=2, trials=10, seed=12)
    batch, ref = run_side_by_side(cfg, small_world(), ticks=250, exact=False)
    own = ref.own_counts()  # [N, S, 4, S], from each agent's own real steps
    counts = batch.learner.model.counts().numpy()
    group = batch.group.numpy()
    for g in range(counts.shape[0]):
        members = np.nonzero(group == g)[0]
        assert len(members) >= 1
        np.testing.assert_array_equal(counts[g], own[members].sum(0))
    # Sharing was real: a group of two or more holds transitions none of its members made alone.
    shared = [g for g in range(counts.shape[0]) if (group == g).sum() > 1]
    assert shared and all(counts[g].sum() > own[group == g].max(0).sum() for g in shared)


def test_an_agents_goal_reward_model_never_learns_from_another_agents_goal():
    # Agent 1 runs along y = 2 through agent 2's goal (3, 2); agent 2 passes agent 1's goal.
    world = small_world()
    cfg = TrainConfig(
        learner="kshare",
        agents="0,2:4,2;4,4:3,2",
        groups="all",
        runs=2,
        trials=15,
        p=0.3,
        step_cap=60,
        seed=13,
    ).resolved()
    batch = stepped(cfg, world, 800)
    counts, common, task = model_tables(batch.learner.model)
    goals = [world.state(4, 2), world.state(3, 2)]
    for n in range(batch.n_rows):
        own, other = goals[n % 2], goals[1 - n % 2]
        g = int(batch.group[n])
        # The group saw many steps into the other's goal (its own trials end there) ...
        assert counts[g, :, :, other].sum() >= 3
        # ... but this agent's goal model holds nothing there, and its own goal is learnt.
        assert task[n, :, :, other].max() == 0 and task[n, :, :, other].min() == 0
        assert task[n, :, :, own].max() > 0
        not_own = np.ones(world.n_states, dtype=bool)
        not_own[own] = False
        assert task[n][..., not_own].max() == 0
    assert common.max() <= 0  # the shared kind is the puddle; no goal reward leaks into it


def sequential_eq4(group, steps, eta=0.9, S=12):
    """Eq. 4 once per valid row in agent order: common [G, S, 4, S] and task [N, S, 4, S]."""
    common = np.zeros((int(max(group)) + 1, S, 4, S), dtype=np.float32)
    task = np.zeros((len(group), S, 4, S), dtype=np.float32)
    e, w = np.float32(eta), np.float32(1 - eta)
    for s, a, s_next, rc, rt, valid in steps:
        for n in range(len(group)):
            if valid[n]:
                c = (int(s[n]), int(a[n]), int(s_next[n]))
                common[(int(group[n]), *c)] = e * common[(int(group[n]), *c)] + w * rc[n, 0]
                task[(n, *c)] = e * task[(n, *c)] + w * rt[n, 0]
    return common, task


def test_shuffling_agents_inside_a_group_changes_only_the_order_of_eq4():
    """Counts equal exactly; each order's common R_hat equals eq. 4 applied in that order
    (rtol 1e-5, atol 1e-4), so the two differ only at cells that several members hit in one
    step; the goal R_hat follows its agent exactly."""
    group = torch.tensor([0, 0, 1, 0, 0, 1])
    perm = torch.tensor([3, 0, 2, 4, 1, 5])  # agents reordered, each keeps its group
    assert torch.equal(group[perm], group)
    S, gen = 12, torch.Generator().manual_seed(3)
    base = SlotModel(group, S, S * 4, 0.9, 1, 1)
    shuffled = SlotModel(group[perm], S, S * 4, 0.9, 1, 1)
    steps, steps_perm = [], []
    collided = np.zeros((2, S, 4, S), dtype=bool)
    for _ in range(40):
        s = torch.randint(0, 3, (6,), generator=gen)
        a = torch.randint(0, 2, (6,), generator=gen)
        s_next = (s * 5 + torch.randint(0, 3, (6,), generator=gen)) % S
        rc = -50.0 * torch.randint(0, 4, (6, 1), generator=gen).float()
        rt = 200.0 * torch.randint(0, 2, (6, 1), generator=gen).float()
        valid = torch.rand(6, generator=gen) < 0.9
        rows = (s, a, s_next, rc, rt, valid)
        steps.append(rows)
        steps_perm.append(tuple(x[perm] for x in rows))
        base.observe(*rows)
        shuffled.observe(*steps_perm[-1])
        hits = {}
        for n in np.nonzero(valid.numpy())[0]:
            key = (int(group[n]), int(s[n]), int(a[n]), int(s_next[n]))
            hits[key] = hits.get(key, 0) + 1
        for key, m in hits.items():
            collided[key] |= m > 1
    b_counts, b_common, b_task = model_tables(base)
    s_counts, s_common, s_task = model_tables(shuffled)
    np.testing.assert_array_equal(b_counts, s_counts)
    want_b, task_b = sequential_eq4(group.numpy(), steps)
    want_s, task_s = sequential_eq4(group.numpy(), steps_perm)
    np.testing.assert_allclose(b_common, want_b, rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(s_common, want_s, rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(b_common[~collided], s_common[~collided], rtol=RTOL, atol=ATOL)
    assert collided.sum() > 5
    np.testing.assert_array_equal(b_task, task_b)
    np.testing.assert_array_equal(b_task[perm.numpy()], s_task)
    assert torch.equal(base.coverage()[perm], shuffled.coverage())


# --- reproducibility -----------------------------------------------------------------------


def test_the_same_config_and_seed_give_identical_metrics():
    cfg = TrainConfig(**KSHARE, groups="1,2;3", runs=2, trials=3, seed=21).resolved()
    first = Batch([cfg], world=small_world())
    second = Batch([cfg], world=small_world())
    first.run(sync_every=64)
    second.run(sync_every=64)
    assert torch.equal(first.metrics, second.metrics)
    assert torch.equal(first.learner.q, second.learner.q)
    assert torch.equal(first.learner.model.counts(), second.learner.model.counts())


@pytest.mark.parametrize("learner", ["kshare", "dyna"])
def test_run_r_alone_equals_run_r_in_a_batch_of_four(learner):
    common = dict(KSHARE, learner=learner, groups="1,2;3", trials=3, seed=22)
    batch = Batch([TrainConfig(**common, runs=4).resolved()], world=small_world())
    batch.run(sync_every=64)
    for r in (0, 2):
        alone = Batch([TrainConfig(**common, runs=1, first_run=r).resolved()], world=small_world())
        alone.run(sync_every=64)
        rows = slice(3 * r, 3 * r + 3)
        assert torch.equal(alone.metrics, batch.metrics[rows])
        assert torch.equal(alone.learner.q, batch.learner.q[rows])
        cols, final = alone.member_results(alone.members[0])
        assert set(cols["run"].unique().tolist()) == {r}
        if learner == "kshare":
            assert torch.equal(
                alone.learner.model.counts(), batch.learner.model.counts()[2 * r : 2 * r + 2]
            )


def compaction_batch() -> Batch:
    """Rows that finish at very different ticks: budgets 2 to 6, three learners' modes."""
    world = small_world()
    cfgs = [
        TrainConfig(**KSHARE, groups="1,2;3", runs=2, trials=2, seed=23),
        TrainConfig(**KSHARE, groups="all", mode="trial", runs=2, trials=6, seed=23),
        TrainConfig(learner="q", agents=AGENTS3, step_cap=40, runs=1, trials=4, seed=23),
    ]
    return Batch([c.resolved() for c in cfgs], world=world)


def final_tables(batch: Batch) -> dict[str, torch.Tensor]:
    """What a run folder is made of (dummy entries, never read, left out)."""
    m = batch.learner.model
    return {
        "metrics": batch.metrics[:, :-1],
        "q": batch.learner.q,
        "visits": batch.visits[:-1],
        "known_goal": batch.known_goal[:-1],
        "counts": m.counts(),
        "common": m.common[:-1],
        "task": m.task[:-1],
        "trials_done": batch.state["trials_done"],
        "real_steps": batch.state["real_steps"],
        "imag_steps": batch.state["imag_steps"],
    }


def test_dropping_finished_rows_from_the_tick_changes_no_result():
    full, compacted = compaction_batch(), compaction_batch()
    sizes = []
    compacted.run(progress=lambda *_: sizes.append(compacted.state.batch_size[0]), sync_every=16)
    full.run(sync_every=16, compact=False)
    assert min(sizes) < compacted.n_rows  # the working set did shrink
    assert compacted.state.batch_size[0] == compacted.n_rows  # and every row is back at the end
    a, b = final_tables(full), final_tables(compacted)
    for name in a:
        assert torch.equal(a[name], b[name]), name
    assert int(full.n_real) == int(compacted.n_real) and int(full.n_imag) == int(compacted.n_imag)


def test_a_checkpoint_of_a_compacted_batch_resumes_to_the_same_result():

    reference, first = compaction_batch(), compaction_batch()
    reference.run(sync_every=16)
    saved = {}

    def save_when_compacted(*_):
        if not saved and first.state["row"].numel() < first.n_rows:
            saved["n_trials"] = int(first.n_trials)
            saved["state"] = copy.deepcopy(first.state_dict())

    first.run(progress=save_when_compacted, sync_every=16)
    assert saved, "the batch never compacted"
    resumed = compaction_batch()
    resumed.load_state_dict(saved["state"])
    assert int(resumed.n_trials) == saved["n_trials"]
    resumed.run(sync_every=16)
    a, b = final_tables(reference), final_tables(resumed)
    for name in a:
        assert torch.equal(a[name], b[name]), name


def test_different_seeds_give_different_metrics():
    a = Batch([TrainConfig(**KSHARE, runs=2, trials=3, seed=0).resolved()], world=small_world())
    b = Batch([TrainConfig(**KSHARE, runs=2, trials=3, seed=1).resolved()], world=small_world())
    a.run(sync_every=64)
    b.run(sync_every=64)
    assert not torch.equal(a.metrics, b.metrics)
    assert not torch.equal(a.learner.q, b.learner.q)


# --- learning ------------------------------------------------------------------------------


def detour_world() -> World:
    """7 x 3: the straight route along y = 0 crosses three puddles; the best route climbs to
    y = 2 behind a wall and comes back down (11 states, value iteration's greedy route)."""
    cells = np.zeros((3, 7), dtype=np.int8)
    cells[0, 2:5] = PUDDLE
    cells[1, 1:6] = WALL
    return World.from_cells(cells, slip=0.2)


def routes_found(learner: str, trials: int, **kw) -> tuple[int, list[int]]:
    world = detour_world()
    start, goal = world.state(0, 0), world.state(6, 0)
    best = greedy_route(world, value_iteration(build_mdp(world, goal), gamma=0.95), start, goal)
    assert len(best) == 11 and world.state(0, 2) in best
    cfg = TrainConfig(learner=learner, agents="0,0:6,0", runs=4, trials=trials, **kw)
    batch = Batch([cfg.resolved()], world=world)
    FusedEngine(batch).run()  # the Q-tables of the torch engine, bit for bit
    found = sum(
        greedy_route(world, batch.learner.q[r].numpy(), start, goal) == best for r in range(4)
    )
    return found, best


def test_q_learning_reaches_the_value_iteration_route_in_40_trials_in_3_of_4_runs():
    found, _ = routes_found("q", trials=40, seed=0)
    assert found >= 3


def test_proposed_method_reaches_the_value_iteration_route_in_15_trials_in_3_of_4_runs():
    # p = 0.25: fewer imaginary steps per real one; the default p is the test below.
    found, _ = routes_found("kshare", trials=15, p=0.25, seed=3)
    assert found >= 3


def test_proposed_method_with_the_default_p_reaches_the_route_in_20_trials_in_3_of_4_runs():
    found, _ = routes_found("kshare", trials=20, seed=1)
    assert found >= 3
