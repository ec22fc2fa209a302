"""ModelEnv: a group's learned model as a TorchRL env, against the run's own tables."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from kshare_torch import load_run
from kshare_torch.model.env import ModelEnv
from trainers.config import TrainConfig
from trainers.engine import Batch
from trainers.fused import FusedEngine
from trainers.run import train

CFG = TrainConfig(
    map="maze9", agents="0,0:8,8;8,8:0,0", groups="all", runs=2, trials=3, step_cap=300
)
N = 20000  # samples of one pair: 4 standard errors of a share are <= 0.014


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return train(CFG, tmp_path_factory.mktemp("model_env") / "run", progress=False)


@pytest.fixture(scope="module")
def batch():
    b = Batch([CFG.resolved()])
    FusedEngine(b).run()  # a live batch, bit for bit the torch engine's
    return b


def _tables(folder, agent=0):
    """The folder's raw tables of run 0, group 0: successor, count, R_hat per slot."""
    m = load_run(folder).final["model"]
    succ, count = m["successor"][0, 0].long(), m["count"][0, 0].long()  # [S, 4, w]
    reward = m["common_reward"][0, 0].sum(-1) + m["task_reward"][0, agent].sum(-1)
    return succ, count, reward


def _pair_with_successors(count):
    """The observed (s, a) with >= 2 successors whose rarest successor is most frequent."""
    total = count.sum(-1)
    rarest = torch.where(count > 0, count, total.max() + 1).min(-1).values.float() / total.clamp(
        min=1
    )
    rarest = torch.where((count > 0).sum(-1) >= 2, rarest, -1.0)
    s, a = divmod(int(rarest.argmax()), 4)
    assert rarest[s, a] > 0, "the tiny run has no pair with two successors"
    return s, a


def _step_from(env, s, a):
    B = env.batch_size[0]
    td = env.reset(TensorDict(start=torch.full((B,), s), batch_size=[B]))
    return env.step(td.set("action", torch.full((B,), a)))["next"]


@pytest.mark.parametrize("batch_size", [1, 5])
def test_check_env_specs_passes_from_a_folder_and_from_a_batch(folder, batch, batch_size):
    check_env_specs(ModelEnv.from_run(folder, batch_size=batch_size, seed=0))
    check_env_specs(ModelEnv.from_batch(batch, batch_size=batch_size, seed=0))


def test_p_hat_and_r_hat_are_the_folder_tables(folder):
    succ, count, reward = _tables(folder, agent=1)
    env = ModelEnv.from_run(folder, agent=1)
    S = succ.shape[0]
    dense = torch.zeros(S, 4, S, dtype=torch.long)
    dense.scatter_add_(2, succ.clamp(min=0), torch.where(succ >= 0, count, 0))
    assert torch.equal(env.counts(), dense)
    total = dense.sum(-1, keepdim=True)
    assert torch.allclose(env.p_hat(), dense.float() / total.clamp(min=1))
    r = torch.zeros(S, 4, S).scatter_add_(2, succ.clamp(min=0), torch.where(count > 0, reward, 0))
    assert torch.equal(env.r_hat(), r)


def test_transition_frequencies_match_p_hat_within_four_standard_errors(folder):
    succ, count, _ = _tables(folder)
    s, a = _pair_with_successors(count)
    env = ModelEnv.from_run(folder, batch_size=N, horizon=10, seed=1)
    nxt = _step_from(env, s, a)
    assert not nxt["unobserved"].any()
    freq = torch.bincount(nxt["observation"], minlength=env.n_states).double() / N
    p = env.p_hat()[s, a].double()
    assert (p > 0).sum() >= 2
    se = (p * (1 - p) / N).sqrt()
    assert ((freq - p).abs() <= 4 * se).all(), (freq[p > 0], p[p > 0])
    assert (freq[p == 0] == 0).all()  # never a successor the model has not seen


def test_rewards_are_r_hat_of_the_sampled_successor(folder):
    succ, count, reward = _tables(folder, agent=1)
    s, a = _pair_with_successors(count)
    env = ModelEnv.from_run(folder, agent=1, batch_size=2000, seed=2)
    nxt = _step_from(env, s, a)
    s_next = nxt["observation"]
    slot = (succ[s, a][None, :] == s_next[:, None]).long().argmax(1)
    assert (succ[s, a][slot] == s_next).all()
    assert nxt["reward"].dtype == torch.float32 and nxt["reward"].shape == (2000, 1)
    assert torch.equal(nxt["reward"][:, 0], reward[s, a][slot])


def test_an_unobserved_pair_ends_the_rollout_with_the_flag(folder):
    env = ModelEnv.from_run(folder, batch_size=3, seed=0)
    total = env.counts().sum(-1)
    s, a = (int(i) for i in (total == 0).nonzero()[0])
    nxt = _step_from(env, s, a)
    assert nxt["unobserved"].all() and nxt["done"].all() and nxt["truncated"].all()
    assert not nxt["terminated"].any()
    assert (nxt["reward"] == 0).all() and (nxt["observation"] == s).all()


def test_folder_and_live_batch_give_the_same_model(folder, batch):
    for run, agent in ((0, 0), (0, 1), (1, 1)):  # run 1: the batch's offsets of a later run
        a = ModelEnv.from_run(folder, run=run, agent=agent)
        b = ModelEnv.from_batch(batch, run=run, agent=agent)
        assert torch.equal(a.p_hat(), b.p_hat())
        assert torch.equal(a.r_hat(), b.r_hat())
        assert (a.start, a.goal) == (b.start, b.goal)
    assert not torch.equal(
        ModelEnv.from_run(folder, run=1).counts(), ModelEnv.from_run(folder, run=0).counts()
    )


def test_a_step_is_the_trainers_imaginary_draw_for_the_same_uniforms(batch):
    B = 512
    env = ModelEnv.from_batch(batch, agent=1, batch_size=B, seed=7)
    observed = (env.counts().sum(-1) > 0).nonzero()
    pick = observed[torch.arange(B) % observed.shape[0]]
    td = env.reset(TensorDict(start=pick[:, 0], batch_size=[B]))
    nxt = env.step(td.set("action", pick[:, 1]))["next"]
    u = torch.rand(B, generator=torch.Generator().manual_seed(7))
    sa = pick[:, 0] * 4 + pick[:, 1]
    s_next, reward, ok = batch.learner.model.sample_pairs(
        env.pair_base + sa, env.agent_base + sa, u
    )[:3]
    assert ok.all()
    assert torch.equal(nxt["observation"], s_next)
    assert torch.equal(nxt["reward"][:, 0], reward)


def test_rollouts_start_at_the_agents_start_and_end_by_goal_or_horizon(folder):
    cfg = load_run(folder).config
    env = ModelEnv.from_run(folder, agent=1, batch_size=64, horizon=6, seed=3)
    sx, sy, gx, gy = cfg["agents"][1]
    assert (env.start, env.goal) == (sy * 9 + sx, gy * 9 + gx)
    td = env.rollout(6, break_when_any_done=False)
    assert (td["observation"][:, 0] == env.start).all()
    nxt = td["next"]
    assert torch.equal(
        nxt["terminated"][..., 0], (nxt["observation"] == env.goal) & ~nxt["unobserved"][..., 0]
    )
    assert torch.equal(nxt["done"], nxt["terminated"] | nxt["truncated"])
    at_horizon = nxt["step_count"][..., 0] == 6
    assert (nxt["done"][..., 0] | ~at_horizon).all()
    assert not (nxt["truncated"] & ~nxt["unobserved"])[..., 0][~at_horizon].any()


def test_seeding_repeats_the_rollout_and_partial_reset_keeps_the_rest(folder):
    def policy(td):  # fixed actions: only the env's own draws vary
        return td.set("action", (td["observation"] + td["step_count"][:, 0]) % 4)

    a, b = (
        ModelEnv.from_run(folder, batch_size=16, seed=5).rollout(
            20, policy, break_when_any_done=False
        )
        for _ in range(2)
    )
    assert torch.equal(a["next", "observation"], b["next", "observation"])
    c = ModelEnv.from_run(folder, batch_size=16, seed=6).rollout(
        20, policy, break_when_any_done=False
    )
    assert not torch.equal(a["next", "observation"], c["next", "observation"])
    env = ModelEnv.from_run(folder, batch_size=4, seed=0)
    td = env.reset()
    for _ in range(3):
        td = env.rand_step(td)["next"]
    mask = torch.tensor([[True], [False], [False], [True]])
    out = env.reset(td.clone().set("_reset", mask))
    assert (out["observation"][mask[:, 0]] == env.start).all()
    assert torch.equal(out["observation"][~mask[:, 0]], td["observation"][~mask[:, 0]])
    assert torch.equal(out["step_count"][~mask[:, 0]], td["step_count"][~mask[:, 0]])


def test_a_bad_group_or_agent_is_refused(folder, batch):
    with pytest.raises(ValueError, match="group 1"):
        ModelEnv.from_run(folder, group=1)
    with pytest.raises(ValueError, match="agent 2"):
        ModelEnv.from_batch(batch, agent=2)
