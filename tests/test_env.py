"""PuddleWorldEnv: specs, batched shapes, resets, seeding and agreement with the kernel."""

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from envs import TABLE1, PuddleWorldEnv, load_map, transition
from envs.maps import MAZE9_AGENTS

A = len(TABLE1)


@pytest.mark.parametrize("runs", [1, 4])
def test_check_env_specs_passes_for_runs_by_eight_agents(runs):
    env = PuddleWorldEnv(runs=runs, seed=0)
    assert env.batch_size == (runs, A)
    check_env_specs(env)


@pytest.mark.parametrize("runs", [1, 4])
def test_batched_rollout_has_exactly_the_asserted_shapes(runs):
    env = PuddleWorldEnv(runs=runs, seed=0)
    T = 7
    td = env.rollout(T, break_when_any_done=False)
    assert td.batch_size == (runs, A, T)
    assert td["action"].shape == (runs, A, T)
    assert td["observation"].shape == (runs, A, T)
    assert td["position"].shape == (runs, A, T, 2)
    nxt = td["next"]
    assert nxt["reward"].shape == (runs, A, T, 1) and nxt["reward"].dtype == torch.float32
    assert nxt["reward_kinds"].shape == (runs, A, T, 2)
    for key in ("done", "terminated", "truncated"):
        assert nxt[key].shape == (runs, A, T, 1) and nxt[key].dtype == torch.bool
    assert nxt["step_count"].shape == (runs, A, T, 1)
    assert torch.equal(nxt["reward"], nxt["reward_kinds"].sum(-1, keepdim=True))
    assert torch.equal(nxt["step_count"][..., 0], torch.arange(1, T + 1).expand(runs, A, T))


def test_default_env_starts_table1_agents_at_their_starts():
    env = PuddleWorldEnv()
    td = env.reset()
    assert td["position"][0].tolist() == [list(s) for s, _ in TABLE1]
    assert not td["done"].any()


def test_scripted_route_in_the_env_reaches_the_goal_terminates_and_pays_200():
    env = PuddleWorldEnv(load_map("puddle25", slip=0.0), agents=TABLE1[:1])
    td = env.reset()
    total = 0.0
    for a in [0] * 20 + [3] * 20:  # up, then right
        td["action"] = torch.tensor([[a]])
        td = env.step(td)
        total += td["next", "reward"].item()
        done = td["next", "terminated"].item()
        td = td["next"]
    assert done and total == 200.0
    assert td["position"][0, 0].tolist() == [22, 22]


def test_truncated_when_the_step_count_reaches_the_cap():
    env = PuddleWorldEnv(agents=TABLE1[:2], runs=3, step_cap=5, seed=1)
    td = env.reset()
    flags = []
    for _ in range(5):
        td = env.step(td.set("action", torch.full((3, 2), 1)))["next"]  # down: never the goal
        flags.append(td["truncated"][..., 0])
    trunc = torch.stack(flags, dim=-1)
    assert not trunc[..., :4].any() and trunc[..., 4].all()


def test_partial_reset_resets_only_masked_entries():
    env = PuddleWorldEnv(runs=2, seed=3)
    td = env.reset()
    for _ in range(5):
        td = env.rand_step(td)["next"]
    mask = torch.zeros(2, A, 1, dtype=torch.bool)
    mask[0, 1] = mask[1, 5] = True
    before = td.clone()
    td["_reset"] = mask
    out = env.reset(td)
    m = mask[..., 0]
    assert torch.equal(out["observation"][m], env.start[m])
    assert torch.equal(out["observation"][~m], before["observation"][~m])
    assert (out["step_count"][m] == 0).all()
    assert torch.equal(out["step_count"][~m], before["step_count"][~m])


def test_same_seed_same_trajectory_and_different_seeds_differ():
    def run(seed):
        env = PuddleWorldEnv(runs=2, seed=seed)
        torch.manual_seed(0)  # the random policy draws from torch's global generator
        return env.rollout(30, break_when_any_done=False)["next", "observation"]

    assert torch.equal(run(5), run(5))
    assert not torch.equal(run(5), run(6))


def test_kernel_and_env_step_agree_for_the_same_noise():
    env = PuddleWorldEnv(runs=3, seed=0)
    world = env.world
    gen = torch.Generator().manual_seed(9)
    td = env.reset()
    for _ in range(20):
        a = torch.randint(4, (3, A), generator=gen)
        u = torch.rand(3, A, 2, generator=gen)
        s = td["observation"]
        s_ref, r_ref, term_ref = transition(world, s, a, env.goal, u)
        out = env.step(td.set("action", a).set("noise", u))["next"]
        assert torch.equal(out["observation"], s_ref)
        assert torch.equal(out["reward_kinds"], r_ref)
        assert torch.equal(out["terminated"][..., 0], term_ref)
        td = out.exclude("noise")


def test_env_works_on_a_maze_with_walls():
    env = PuddleWorldEnv(load_map("maze9"), agents=MAZE9_AGENTS, runs=2, seed=0)
    check_env_specs(env)
    obs = env.rollout(50, break_when_any_done=False)["next", "observation"]
    assert not env.world.is_wall[obs].any()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_env_on_cuda_passes_specs_and_matches_cpu_for_the_same_noise():
    cpu, gpu = PuddleWorldEnv(runs=2, seed=0), PuddleWorldEnv(runs=2, seed=0, device="cuda")
    check_env_specs(gpu)
    td_c, td_g = cpu.reset(), gpu.reset()
    gen = torch.Generator().manual_seed(1)
    for _ in range(10):
        a, u = torch.randint(4, (2, A), generator=gen), torch.rand(2, A, 2, generator=gen)
        td_c = cpu.step(td_c.set("action", a).set("noise", u))["next"].exclude("noise")
        td_g = gpu.step(td_g.set("action", a.cuda()).set("noise", u.cuda()))["next"]
        td_g = td_g.exclude("noise")
        assert torch.equal(td_c["observation"], td_g["observation"].cpu())
        assert torch.equal(td_c["reward"], td_g["reward"].cpu())
