"""The DQN learner's tick: epsilon-greedy acting on each agent's network, real and
imaginary replay (the shared model, as the proposed method's), learning on a small map, and
its config's checks."""

import pytest
import torch

from envs import load_map
from envs.mdp import build_mdp, greedy_route, value_iteration
from kshare_torch.model.counts import SlotModel
from trainers.config import ConfigError, dqn_config
from trainers.engine import Batch
from trainers.fused import FusedEngine


def greedy_q(batch: Batch) -> torch.Tensor:
    """[R, A, S, 4] final.pt's q of the batch's one config."""
    return batch.member_results(batch.members[0])[1]["q"]


def test_dqn_reaches_the_optimal_greedy_route_on_a_small_map_within_60_trials(tiny_map):
    # Deterministic 5 x 3 world, agent (0,0) -> (4,0) under a puddle row: the optimal route
    # runs along the bottom. Budget: 60 trials, 2 runs, p = 1.
    cfg = dqn_config(
        map=tiny_map,
        agents="0,0:4,0",
        slip=0.0,
        runs=2,
        trials=60,
        step_cap=200,
        p=1.0,
        epsilon=0.1,
    )
    batch = Batch([cfg])
    FusedEngine(batch).run()  # the torch engine's networks, bit for bit
    world = load_map(tiny_map, slip=0.0)
    start, goal = world.state(0, 0), world.state(4, 0)
    q_star = value_iteration(build_mdp(world, goal), gamma=cfg.gamma)
    best = greedy_route(world, q_star, start, goal)
    q = greedy_q(batch).numpy()
    for r in range(cfg.runs):
        assert greedy_route(world, q[r, 0], start, goal) == best


def test_imaginary_transitions_come_only_from_observed_pairs_and_successors(tiny_map):
    cfg = dqn_config(
        map=tiny_map,
        agents="0,0:4,0;4,0:0,0;0,2:4,2",
        groups="1,2;3",
        runs=2,
        trials=3,
        step_cap=40,
        p=0.3,
    )
    batch = Batch([cfg])
    batch.run()
    ring, model = batch.learner.imag_ring, batch.learner.model
    S = batch.n_states
    held = torch.arange(ring.capacity)[None, :] < ring.size[:, None]  # [N, C]
    rows = torch.arange(batch.n_rows)[:, None].expand_as(held)[held]
    idx = (ring.base[:, None] + torch.arange(ring.capacity)[None, :])[held]
    assert idx.numel() > 0
    s, a, s_next = ring.s[idx], ring.a[idx], ring.s_next[idx]
    counts = model.counts().view(-1, S, 4, S)  # [G, S, 4, S]
    g = batch.group[rows]
    assert torch.all(counts[g, s, a].sum(-1) > 0)  # the pair was observed in the group
    assert torch.all(counts[g, s, a, s_next] > 0)  # and so was the successor


def test_the_shared_model_counts_every_real_transition_of_the_group_as_the_tabular_does(tiny_map):
    cfg = dqn_config(
        map=tiny_map,
        agents="0,0:4,0;4,0:0,0;0,2:4,2",
        groups="1,2;3",
        runs=2,
        trials=3,
        step_cap=40,
        p=0.5,
    )
    batch = Batch([cfg])
    batch.run()
    ring, S = batch.learner.real_ring, batch.n_states
    assert int(ring.count.max()) <= ring.capacity
    # Feed the same real transitions, one tick at a time, to a fresh model with the tabular
    # learner's group layout; the counts must agree exactly.
    fresh = SlotModel(batch.group, S, batch.valid_pairs, cfg.eta, 1, 1, cfg.model_slots)
    n_steps = int(ring.count.max())
    for t in range(n_steps):
        idx = ring.base + t
        valid = ring.count > t
        fresh.observe(
            ring.s[idx],
            ring.a[idx],
            ring.s_next[idx],
            torch.zeros(batch.n_rows, 1),
            torch.zeros(batch.n_rows, 1),
            valid,
        )
    assert torch.equal(fresh.counts(), batch.learner.model.counts())
    # Groups (1,2) of each run share one model, agent 3 has its own; runs never share.
    counts = batch.learner.model.counts().sum((1, 2, 3))  # [G]
    per_agent = ring.count.view(cfg.runs, 3)
    expected = torch.stack([per_agent[:, :2].sum(1), per_agent[:, 2]], 1).reshape(-1)
    assert torch.equal(counts, expected)


def test_explore_trials_lowers_epsilon_from_1_to_epsilon_per_agent(tiny_map, monkeypatch):
    import trainers.engine as engine

    seen = []
    real = engine.epsilon_greedy
    monkeypatch.setattr(
        engine,
        "epsilon_greedy",
        lambda q, ue, ua, ut, eps: (seen.append(eps), real(q, ue, ua, ut, eps))[1],
    )
    batch = Batch(
        [
            dqn_config(
                map=tiny_map,
                agents="0,0:1,0;0,2:4,0",
                runs=1,
                trials=6,
                step_cap=30,
                p=1.0,
                hidden=(8,),
                explore_trials=4,
            )
        ]
    )
    batch.run()
    eps = torch.stack(seen)  # [ticks, 2]
    assert torch.equal(eps[0], torch.ones(2))
    assert eps.min() == pytest.approx(0.1) and torch.all(eps[1:] <= eps[:-1] + 1e-7)
    # One agent's epsilon follows its own trials only: 1 - 0.9 * trials_done / 4, floor 0.1.
    done = batch.metrics[0, :6, 0].cumsum(0)  # steps at the end of each trial of agent 1
    assert eps[int(done[0]), 0] == pytest.approx(1 - 0.9 / 4)


@pytest.mark.parametrize(
    "field, value, words",
    [
        ("p", 0.0, "--p"),
        ("lr", -1.0, "--dqn.lr"),
        ("encoding", "pixels", "--dqn.encoding"),
        ("hidden", (0,), "--dqn.hidden"),
        ("hidden", (8, 0), "--dqn.hidden"),
        ("target", "lazy", "--dqn.target"),
        ("optimizer", "lazy", "--dqn.optimizer"),
        ("groups", "1;1", "--groups"),
        ("batch_size", 0, "--dqn.batch-size"),
        ("tau", 0.0, "--dqn.tau"),
        ("loss", "l1", "--dqn.loss"),
        ("buffer_size", 0, "--dqn.buffer-size"),
        ("imag_buffer_size", 0, "--dqn.imag-buffer-size"),
        ("train_every", 0, "--dqn.train-every"),
        ("warmup", -1, "--dqn.warmup"),
        ("target_interval", 0, "--dqn.target-interval"),
        ("reward_scale", 0.0, "--dqn.reward-scale"),
        ("mode", "trial", "--mode trial"),
        ("explore_trials", -1, "--dqn.explore-trials"),
        ("updates", 0, "--dqn.updates"),
        ("model", "dense", "--model dense"),
    ],
)
def test_bad_config_values_raise_a_config_error_naming_the_flag(field, value, words):
    with pytest.raises(ConfigError, match=words):
        dqn_config(agents="0,0:4,0", **{field: value})


def test_double_dqn_without_a_target_network_is_refused():
    with pytest.raises(ConfigError, match="--dqn.double needs a target network"):
        dqn_config(agents="0,0:4,0", double=True, target="none")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_the_same_code_runs_on_cuda(tiny_map):
    batch = Batch(
        [dqn_config(map=tiny_map, agents="0,0:4,0", runs=2, trials=2, step_cap=50, device="cuda")]
    )
    batch.run()
    assert greedy_q(batch).shape == (2, 1, 15, 4)
