"""The PettingZoo adapter: PettingZoo's own API and seed tests, the kernel, agent removal."""

import importlib
import sys

import pytest
import torch

pytest.importorskip("pettingzoo", reason="optional extra: pip install -e .[pettingzoo]")

from pettingzoo.test import parallel_api_test, parallel_seed_test  # noqa: E402

from envs.agents import TABLE1  # noqa: E402
from envs.maps import agent_tensors, load_map  # noqa: E402
from envs.pettingzoo_env import PuddleParallelEnv, parallel_env  # noqa: E402
from envs.world import N_DRAWS, REWARD_KINDS, transition  # noqa: E402

UP, DOWN, LEFT, RIGHT = range(4)
# maze9, deterministic: agent_1 starts one move left of its goal, agent_2 far from its own.
NEAR_GOAL = (((7, 8), (8, 8)), ((0, 0), (0, 8)))


def random_trajectory(env, seed, steps):
    """Observations, rewards and dones of `steps` steps with actions from a seeded space."""
    obs, _ = env.reset(seed=seed)
    for i, agent in enumerate(env.agents):
        env.action_space(agent).seed(seed + i)
    out = [obs]
    for _ in range(steps):
        if not env.agents:
            break
        actions = {a: int(env.action_space(a).sample()) for a in env.agents}
        out.append(env.step(actions)[:4])
    return out


def test_parallel_api_test_passes():
    # A short cap so that the test also sees every agent truncate and leave.
    parallel_api_test(PuddleParallelEnv(step_cap=60), num_cycles=100)


def test_parallel_api_test_passes_with_terminations():
    env = PuddleParallelEnv(load_map("maze9", slip=0.0), NEAR_GOAL, step_cap=30)
    parallel_api_test(env, num_cycles=50)


def test_pettingzoo_seed_test_passes():
    parallel_seed_test(lambda: PuddleParallelEnv(step_cap=200), num_cycles=50)


def test_same_seed_same_trajectories_other_seed_differs():
    a = random_trajectory(PuddleParallelEnv(), seed=3, steps=200)
    b = random_trajectory(PuddleParallelEnv(), seed=3, steps=200)
    c = random_trajectory(PuddleParallelEnv(), seed=4, steps=200)
    assert a == b
    assert a != c


def test_reset_with_the_same_seed_replays_on_the_same_env():
    env = PuddleParallelEnv()
    assert random_trajectory(env, seed=7, steps=100) == random_trajectory(env, 7, 100)


def test_one_step_equals_the_kernel_for_given_uniforms():
    world = load_map("puddle25", slip=0.2)
    env = PuddleParallelEnv(world)
    obs, _ = env.reset(seed=0)
    gen = torch.Generator().manual_seed(11)
    start, goal = agent_tensors(world, TABLE1)
    s = start
    for _ in range(5):
        a = torch.randint(0, 4, (len(TABLE1),), generator=gen)
        u = torch.rand(len(TABLE1), N_DRAWS, generator=gen)
        s_next, rewards, term = transition(world, s, a, goal, u)
        obs, rew, terms, truncs, infos = env.step(
            {f"agent_{i + 1}": int(a[i]) for i in range(len(TABLE1))}, uniforms=u
        )
        for i in range(len(TABLE1)):
            name = f"agent_{i + 1}"
            assert obs[name] == int(s_next[i])
            assert rew[name] == float(rewards[i].sum())
            assert terms[name] == bool(term[i])
            assert infos[name]["reward_kinds"] == dict(
                zip(REWARD_KINDS, rewards[i].tolist(), strict=True)
            )
            assert infos[name]["position"] == world.xy(int(s_next[i]))
        s = s_next


def test_seeded_draws_are_the_generators_stream():
    # reset(seed) seeds a torch generator; each step draws [A, N_DRAWS] from it.
    world = load_map("puddle25", slip=0.2)
    env = PuddleParallelEnv(world)
    env.reset(seed=5)
    gen = torch.Generator().manual_seed(5)
    start, goal = agent_tensors(world, TABLE1)
    a = torch.tensor([UP, DOWN, LEFT, RIGHT] * 2)
    u = torch.rand(len(TABLE1), N_DRAWS, generator=gen)
    s_next, _, _ = transition(world, start, a, goal, u)
    obs = env.step({f"agent_{i + 1}": int(a[i]) for i in range(len(TABLE1))})[0]
    assert list(obs.values()) == s_next.tolist()


def test_agent_leaves_after_reaching_its_goal_and_comes_back_on_reset():
    env = parallel_env(world=load_map("maze9", slip=0.0), agents=NEAR_GOAL)
    obs, _ = env.reset(seed=0)
    assert env.agents == ["agent_1", "agent_2"]
    obs, rew, terms, truncs, infos = env.step({"agent_1": RIGHT, "agent_2": UP})
    assert terms == {"agent_1": True, "agent_2": False}
    assert truncs == {"agent_1": False, "agent_2": False}
    assert rew["agent_1"] == 200.0
    assert infos["agent_1"]["position"] == (8, 8)
    assert env.agents == ["agent_2"]
    obs, rew, terms, truncs, infos = env.step({"agent_2": UP})
    assert set(obs) == {"agent_2"}
    with pytest.raises(ValueError, match="live agents"):
        env.step({"agent_1": UP, "agent_2": UP})
    env.reset()
    assert env.agents == ["agent_1", "agent_2"]


def test_step_cap_truncates_every_live_agent():
    env = PuddleParallelEnv(load_map("maze9", slip=0.0), NEAR_GOAL, step_cap=3)
    env.reset(seed=0)
    for t in range(3):
        _, _, terms, truncs, _ = env.step({a: LEFT for a in env.agents})
        assert not any(terms.values())
        assert all(truncs.values()) == (t == 2)
    assert env.agents == []


def test_bad_actions_are_refused():
    env = PuddleParallelEnv()
    env.reset(seed=0)
    actions = {a: UP for a in env.agents}
    with pytest.raises(ValueError, match="not in 0..3"):
        env.step({**actions, "agent_1": 4})
    with pytest.raises(ValueError, match="missing"):
        env.step({"agent_1": UP})


def test_missing_pettingzoo_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pettingzoo", None)  # makes `import pettingzoo` fail
    monkeypatch.delitem(sys.modules, "envs.pettingzoo_env")
    with pytest.raises(ImportError, match=r"pip install -e \.\[pettingzoo\]"):
        importlib.import_module("envs.pettingzoo_env")
