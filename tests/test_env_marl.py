"""PuddleWorldEnv(layout="marl"): TorchRL's multi-agent layout of the same world."""

import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch.distributions import Categorical
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs, check_marl_grouping
from torchrl.modules import MultiAgentMLP, ProbabilisticActor

from envs import TABLE1, PuddleWorldEnv

A = len(TABLE1)
GROUPS = [[0, 2, 5], [1, 3, 4, 6, 7]]  # not contiguous, so the regathering is exercised
# Agents one cell from their goal end their trials at random times under a random policy;
# the far ones run into the step cap: their episodes drift apart.
NEAR = (((2, 2), (3, 2)), ((22, 22), (22, 21)), ((2, 22), (2, 21)), ((12, 2), (12, 3)))
MIXED = NEAR + TABLE1[:4]


@pytest.mark.parametrize("groups", [None, GROUPS, {"left": [0, 1, 2, 3], "right": [4, 5, 6, 7]}])
def test_marl_layout_passes_check_env_specs(groups):
    env = PuddleWorldEnv(runs=3, seed=0, layout="marl", groups=groups)
    assert env.batch_size == (3,)
    check_env_specs(env)


def test_group_map_is_the_partition_and_passes_torchrl_grouping_check():
    env = PuddleWorldEnv(runs=2, seed=0, layout="marl", groups=GROUPS)
    assert env.group_map == {
        "group_0": ["agent_1", "agent_3", "agent_6"],
        "group_1": ["agent_2", "agent_4", "agent_5", "agent_7", "agent_8"],
    }
    check_marl_grouping(env.group_map, env.agent_names)
    default = PuddleWorldEnv(runs=2, seed=0, layout="marl")
    assert default.group_map == {"agents": [f"agent_{i + 1}" for i in range(A)]}
    assert sorted(env.reset_keys) == [("group_0", "_reset"), ("group_1", "_reset")]
    for bad in ([[0, 1], [1, 2, 3, 4, 5, 6, 7]], [[0, 1, 2]], [[0, 1, 2, 3, 4, 5, 6, 8]]):
        with pytest.raises(ValueError):
            PuddleWorldEnv(layout="marl", groups=bad)
    with pytest.raises(ValueError):
        PuddleWorldEnv(groups=GROUPS)  # groups only make sense in the marl layout
    with pytest.raises(AttributeError):
        _ = PuddleWorldEnv().group_map


def test_marl_rollout_nests_every_key_under_its_group_with_an_agent_dimension():
    R, T = 2, 6
    env = PuddleWorldEnv(runs=R, seed=0, layout="marl", groups=GROUPS)
    td = env.rollout(T, break_when_any_done=False)
    assert td.batch_size == (R, T)
    assert set(td.keys()) == {"group_0", "group_1", "next"}  # no root done: see the docstring
    for g, idx in zip(("group_0", "group_1"), GROUPS, strict=True):
        n = len(idx)
        assert td[g].batch_size == (R, T, n)
        assert td[g, "action"].shape == (R, T, n) and td[g, "observation"].shape == (R, T, n)
        assert td[g, "position"].shape == (R, T, n, 2)
        nxt = td["next", g]
        assert nxt["reward"].shape == (R, T, n, 1) and nxt["reward"].dtype == torch.float32
        assert nxt["reward_kinds"].shape == (R, T, n, 2)
        for key in ("done", "terminated", "truncated"):
            assert nxt[key].shape == (R, T, n, 1) and nxt[key].dtype == torch.bool
        assert td[g, "position"][0, 0].tolist() == [list(TABLE1[i][0]) for i in idx]
        counts = torch.arange(1, T + 1)[:, None].expand(R, T, n)
        assert torch.equal(nxt["step_count"][..., 0], counts)


def _agent_order(env, td, key):
    """The group entries `key` [R, ..., n, *] regathered as [R, ..., A, *] in agent order."""
    cat = torch.cat([td[g, key] for g in env.groups], dim=td.ndim)
    return cat.index_select(td.ndim, env._flat_index)


@pytest.mark.parametrize("explicit_noise", [False, True])
def test_marl_trajectories_equal_the_default_layout_for_the_same_seed(explicit_noise):
    R, steps = 3, 40
    flat = PuddleWorldEnv(runs=R, seed=7, step_cap=6)
    marl = PuddleWorldEnv(runs=R, seed=7, step_cap=6, layout="marl", groups=GROUPS)
    gen = torch.Generator().manual_seed(2)
    td_f, td_m = flat.reset(), marl.reset()
    resets = 0
    for _ in range(steps):
        a = torch.randint(4, (R, A), generator=gen)
        td_f["action"] = a
        for g, idx in marl.groups.items():
            td_m[g, "action"] = a[:, idx]
        if explicit_noise:
            u = torch.rand(R, A, 2, generator=gen)
            td_f["noise"] = u
            for g, idx in marl.groups.items():
                td_m[g, "noise"] = u[:, idx]
        out_f, td_f = flat.step_and_maybe_reset(td_f)
        out_m, td_m = marl.step_and_maybe_reset(td_m)
        for key in (
            "observation",
            "step_count",
            "reward",
            "reward_kinds",
            "terminated",
            "truncated",
            "done",
        ):
            assert torch.equal(_agent_order(marl, out_m["next"], key), out_f["next", key]), key
        for key in ("observation", "step_count"):
            assert torch.equal(_agent_order(marl, td_m, key), td_f[key]), key
        resets += int(out_f["next", "done"].sum())
        td_f, td_m = td_f.exclude("noise"), td_m.exclude(*[(g, "noise") for g in marl.groups])
    assert resets > 0  # the per-agent resets were exercised


def test_a_group_reset_mask_resets_only_the_masked_agents():
    env = PuddleWorldEnv(runs=2, seed=3, layout="marl", groups=GROUPS)
    td = env.reset()
    for _ in range(5):
        td = env.rand_step(td)["next"]
    before = td.clone()
    mask = torch.zeros(2, 3, 1, dtype=torch.bool)
    mask[0, 1] = mask[1, 2] = True
    td["group_0", "_reset"] = mask
    td["group_1", "_reset"] = torch.zeros(2, 5, 1, dtype=torch.bool)
    out = env.reset(td)
    m = mask[..., 0]
    start = env.start[:, GROUPS[0]]
    assert torch.equal(out["group_0", "observation"][m], start[m])
    assert (out["group_0", "step_count"][m] == 0).all()
    assert torch.equal(out["group_0", "observation"][~m], before["group_0", "observation"][~m])
    assert torch.equal(out["group_0", "step_count"][~m], before["group_0", "step_count"][~m])
    assert (out["group_1"].exclude("_reset") == before["group_1"]).all()


def _policy(env):
    """Per group: one-hot state -> MultiAgentMLP logits -> a sampled categorical action."""
    S = env.world.n_states
    modules = []
    for g, idx in env.groups.items():
        onehot = TensorDictModule(
            lambda s: torch.nn.functional.one_hot(s, S).float(),
            in_keys=[(g, "observation")],
            out_keys=[(g, "features")],
        )
        mlp = MultiAgentMLP(
            n_agent_inputs=S,
            n_agent_outputs=4,
            n_agents=len(idx),
            centralized=False,
            share_params=True,
            depth=1,
            num_cells=16,
        )
        logits = TensorDictModule(mlp, in_keys=[(g, "features")], out_keys=[(g, "logits")])
        actor = ProbabilisticActor(
            TensorDictSequential(onehot, logits),
            in_keys={"logits": (g, "logits")},
            out_keys=[(g, "action")],
            distribution_class=Categorical,
            spec=env.full_action_spec[g, "action"],
        )
        modules.append(actor)
    return TensorDictSequential(*modules)


def test_collector_with_a_multiagent_mlp_policy_resets_episodes_per_agent():
    torch.manual_seed(0)
    R, cap, T = 4, 8, 60
    groups = [[0, 4, 5], [1, 2, 3, 6, 7]]
    env = PuddleWorldEnv(agents=MIXED, runs=R, seed=0, step_cap=cap, layout="marl", groups=groups)
    collector = Collector(
        env,
        _policy(env),
        frames_per_batch=R * T,
        total_frames=2 * R * T,
        auto_register_policy_transforms=False,
    )
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    data = torch.cat(batches, dim=1)  # [R, 2T], the second batch carries on from the first
    assert data.batch_size == (R, 2 * T)
    desynced = False
    for g, idx in zip(env.groups, groups, strict=True):
        n = len(idx)
        assert data[g, "action"].shape == (R, 2 * T, n)
        assert data[g, "logits"].shape == (R, 2 * T, n, 4)
        assert data["next", g, "reward"].shape == (R, 2 * T, n, 1)
        count, nxt = data[g, "step_count"][..., 0], data["next", g]
        done = nxt["done"][..., 0]
        assert torch.equal(done, (nxt["terminated"] | nxt["truncated"])[..., 0])
        assert torch.equal(nxt["step_count"][..., 0], count + 1)  # a step adds one
        assert (count < cap).all()
        # After a done, that agent alone starts over from its start cell; the others go on.
        assert torch.equal(count[:, 1:], torch.where(done[:, :-1], 0, count[:, :-1] + 1))
        restarted = done[:, :-1]
        assert torch.equal(
            data[g, "observation"][:, 1:][restarted],
            env.start[:, idx][:, None].expand(R, 2 * T - 1, n)[restarted],
        )
        assert nxt["terminated"].any() and nxt["truncated"].any()
        desynced |= bool((restarted.any(-1) & ~restarted.all(-1)).any())
    assert desynced  # some agents restarted while others of the same run did not
