"""The DQN learner (issue #7): batched networks, the shared model, the run folder."""

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from envs import load_map
from envs.mdp import build_mdp, greedy_route, value_iteration
from kshare_torch import load_run
from kshare_torch.model.counts import SlotModel
from kshare_torch.nets.qnet import BatchedQNet, DQNLearner
from trainers import checkpoint
from trainers.cli import main
from trainers.config import ConfigError, config_dict, dqn_config
from trainers.engine import Batch
from trainers.run import train_dqn

CHECKPOINT_NAME = "checkpoint-0.pt"


def DQNBatch(cfg) -> Batch:
    """The engine's batch of one DQN config."""
    return Batch([cfg])


def greedy_q(batch: Batch) -> torch.Tensor:
    """[R, A, S, 4] final.pt's q of the batch's one config."""
    return batch.member_results(batch.members[0])[1]["q"]


TINY_MAP = """\
.....
.~~~.
.....
"""


@pytest.fixture
def tiny_map(tmp_path: Path) -> str:
    path = tmp_path / "tiny.txt"
    path.write_text(TINY_MAP)
    return str(path)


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


def test_dqn_reaches_the_optimal_greedy_route_on_a_small_map_within_60_trials(tiny_map):
    # Deterministic 5 x 3 world, agent (0,0) -> (4,0) under a puddle row: the optimal route
    # runs along the bottom. Budget: 60 trials, 2 runs, p = 1, under 20 s on one CPU thread.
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
    batch = DQNBatch(cfg)
    batch.run()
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
    batch = DQNBatch(cfg)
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
    batch = DQNBatch(cfg)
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


def test_a_tiny_dqn_run_writes_a_run_folder_that_load_run_reads(tiny_map, tmp_path):
    cfg = dqn_config(
        map=tiny_map,
        agents="0,0:4,0;4,2:0,2",
        groups="all",
        runs=2,
        trials=3,
        step_cap=20,
        p=0.5,
        hidden=(8,),
    )
    run = load_run(train_dqn(cfg, tmp_path / "run"))
    assert run.shape == (2, 2, 3)
    assert run.final["q"].shape == (2, 2, 15, 4)
    assert run.final["weights"]["w0"].shape == (4, 15, 8)
    assert run.final["visits"].shape == (2, 2, 15)
    assert run.final["visits_at"].shape == (2, 2, len(run.final["snapshot_trials"]), 15)
    assert run.final["model"]["count"].shape[:2] == (2, 1)
    assert run.config["learner"] == "dqn" and run.summary["complete"]
    assert (run.trials["imaginary_steps"] > 0).any()
    assert np.isfinite(run.trials["gain"]).all()


def test_the_same_seed_gives_the_same_trials(tiny_map, tmp_path):
    cfg = dqn_config(
        map=tiny_map, agents="0,0:4,0", runs=1, trials=3, step_cap=20, p=0.5, hidden=(8,)
    )
    a = load_run(train_dqn(cfg, tmp_path / "a")).trials
    b = load_run(train_dqn(cfg, tmp_path / "b")).trials
    assert a.equals(b)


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


# --- kshare run --learner dqn -------------------------------------------------------------

MAZE = [
    "--map",
    "maze9",
    "--agents",
    "0,0:8,8;8,8:0,0;0,8:8,0",
    "--dqn.hidden",
    "8",
    "--no-progress",
]


def test_kshare_run_case_6_with_the_dqn_learner_writes_a_folder_load_run_reads(tmp_path):
    out = tmp_path / "c6"
    main(
        [
            "run",
            "--case",
            "6",
            "--learner",
            "dqn",
            "--runs",
            "2",
            "--trials",
            "2",
            *MAZE,
            "--step-cap",
            "60",
            "--dqn.train-every",
            "2",
            "--out",
            str(out),
        ]
    )
    run = load_run(out)
    assert run.shape == (2, 3, 2)
    assert run.final["q"].shape == (2, 3, 81, 4) and run.final["q"].dtype == torch.float32
    assert torch.isfinite(run.final["q"]).all()
    assert run.final["weights"]["w0"].shape == (6, 81, 8)
    assert run.final["model"]["count"].shape[:2] == (2, 1)  # case 6: one group per run
    assert int(run.final["visits"].sum()) == int(run.trials.steps.sum())
    cfg = run.config
    assert (cfg["learner"], cfg["case"], cfg["groups"]) == ("dqn", 6, [0, 0, 0])
    assert cfg["dqn"]["train_every"] == 2 and cfg["dqn"]["hidden"] == [8]
    # One gradient step every 2 ticks while any agent acts (the run ends at a sync point).
    assert (
        run.summary["complete"] and 0 < run.summary["gradient_steps"] <= run.summary["ticks"] // 2
    )
    assert (run.trials["imaginary_steps"] > 0).any()
    assert not (out / "checkpoint-0.pt").exists()
    # The optimality check reads the folder as it reads a tabular one.
    from kshare_torch.analysis.optimality import optimality_table

    table = optimality_table({"case6": run}, episodes=3)
    assert len(table) == 2 * 3 and table["v_star"].notna().all()


def test_case_1_with_the_dqn_learner_is_neural_q_learning_without_a_model(tmp_path):
    out = tmp_path / "c1"
    main(
        [
            "dqn",
            "--case",
            "1",
            "--runs",
            "1",
            "--trials",
            "2",
            *MAZE,
            "--step-cap",
            "60",
            "--out",
            str(out),
        ]
    )
    run = load_run(out)
    assert run.config["learner"] == "dqn" and run.config["p"] == 1.0
    assert run.final["model"] == {}
    assert (run.trials["imaginary_steps"] == 0).all() and (run.trials["coverage"] == 0).all()


def test_case_2_with_the_dqn_learner_is_refused_with_the_fix(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(
            [
                "run",
                "--case",
                "2",
                "--learner",
                "dqn",
                "--out",
                str(tmp_path / "o"),
                "--no-progress",
            ]
        )
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "Traceback" not in err
    assert "--case 2 --learner dqn" in err and "--case 1" in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("optimizer", ["adam", "lazy-adam"])
def test_an_interrupted_dqn_run_resumes_to_the_same_files(tmp_path, optimizer):
    # An interruption is simulated by the state a checkpoint at tick 256 would hold: the
    # folder of `kshare run` (config.json) plus checkpoint-0.pt, then kshare run --resume.
    cfg = dqn_config(
        map="maze9",
        agents="0,0:8,8;8,8:0,0;0,8:8,0",
        groups="all",
        runs=2,
        trials=4,
        step_cap=60,
        p=0.5,
        hidden=(8,),
        optimizer=optimizer,
    )
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    train_dqn(cfg, whole)
    cut.mkdir()
    (cut / "config.json").write_text(json.dumps(config_dict(cfg), indent=2, sort_keys=True))
    batch = DQNBatch(cfg)
    for _ in range(256):
        batch.step()
    assert 0 < int(batch.state["trials_done"].sum()) < batch.n_rows * cfg.trials
    checkpoint.save(batch, cut / CHECKPOINT_NAME, {"outs": [str(cut)], "elapsed": 0.0})
    main(["run", "--resume", str(cut), "--no-progress"])
    assert (cut / "trials.csv").read_bytes() == (whole / "trials.csv").read_bytes()
    assert (cut / "config.json").read_bytes() == (whole / "config.json").read_bytes()
    a, b = torch.load(cut / "final.pt"), torch.load(whole / "final.pt")
    assert torch.equal(a["q"], b["q"])
    assert all(torch.equal(a["weights"][k], b["weights"][k]) for k in a["weights"])
    assert not (cut / CHECKPOINT_NAME).exists()


def test_a_dqn_run_writes_checkpoints_while_it_trains(tmp_path, monkeypatch):
    saved = []
    real_save = checkpoint.save
    monkeypatch.setattr(
        checkpoint,
        "save",
        lambda b, path, extra: (saved.append(b.tick), real_save(b, path, extra)),
    )
    out = tmp_path / "ck"
    main(
        [
            "run",
            "--learner",
            "dqn",
            "--runs",
            "1",
            "--trials",
            "4",
            *MAZE,
            "--groups",
            "all",
            "--p",
            "0.5",
            "--step-cap",
            "60",
            "--checkpoint-trials",
            "1",
            "--checkpoint-minutes",
            "0",
            "--out",
            str(out),
        ]
    )
    assert saved and all(t % 256 == 0 for t in saved)  # at sync points only
    assert load_run(out).summary["complete"] and not (out / CHECKPOINT_NAME).exists()


def test_resume_of_a_complete_dqn_run_is_refused(tmp_path, capsys):
    out = tmp_path / "done"
    main(
        [
            "run",
            "--learner",
            "dqn",
            "--runs",
            "1",
            "--trials",
            "1",
            *MAZE,
            "--p",
            "1",
            "--step-cap",
            "30",
            "--out",
            str(out),
        ]
    )
    with pytest.raises(SystemExit) as exit_info:
        main(["run", "--resume", str(out)])
    assert exit_info.value.code == 2 and "already complete" in capsys.readouterr().err


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_the_same_code_runs_on_cuda(tiny_map):
    batch = DQNBatch(
        dqn_config(map=tiny_map, agents="0,0:4,0", runs=2, trials=2, step_cap=50, device="cuda")
    )
    batch.run()
    assert greedy_q(batch).shape == (2, 1, 15, 4)


def test_the_sharing_verdicts_follow_the_intervals():
    from kshare_torch.report.dqn_experiment import sharing_section

    runs = np.arange(8.0)
    base = {"early_gain": runs, "plateau_sum": 100 + runs, "steps": 1000 + runs}
    measures = {
        "dqn_q": base,
        "dqn_model": {k: v + (0.1 * (-1) ** runs) for k, v in base.items()},  # no difference
        "dqn_shared": {"early_gain": runs + 2, "plateau_sum": 90 + runs, "steps": 1000 + runs},
    }
    text = "\n".join(sharing_section(measures))
    assert "**dqn_shared learns faster than dqn_model** (2 of 3 measures significant)" in text
    assert "**no significant difference** between dqn_model and dqn_q" in text
    row = next(x for x in text.splitlines() if x.startswith("| dqn_shared vs dqn_q | early"))
    assert "+2.000 [+2.000, +2.000]" in row and "| faster |" in row
    slower = {**measures, "dqn_shared": {k: v + 5 for k, v in base.items()}}
    text = "\n".join(sharing_section(slower))
    assert "**mixed**: dqn_shared is faster on 1 and slower on 2 of 3 measures" in text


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
    alone = DQNBatch(dqn_config(agents="0,0:1,0", **kw))
    alone.run()
    both = DQNBatch(dqn_config(agents="0,0:1,0;0,2:4,0", **kw))
    both.run()
    a, b = (x.member_results(x.members[0]) for x in (alone, both))
    assert torch.equal(a[0]["steps"][0], b[0]["steps"][0])
    assert both.learner.dqn.steps > alone.learner.dqn.steps  # it trained on after agent 1
    torch.testing.assert_close(b[1]["q"][0, 0], a[1]["q"][0, 0])
    torch.testing.assert_close(b[1]["weights"]["w1"][0], a[1]["weights"]["w1"][0])
    # Agent 1 finished first: it trained no more (two networks: keep_layout keeps both
    # in the stack, agent 1's as padding; its final q is the frozen one).
    assert bool(both.learner.done[0])


def _train(learner: DQNLearner, n: int, steps: int, gen: torch.Generator, keep=None):
    """`steps` updates of `learner` on random minibatches for n networks (rows `keep` of
    each minibatch when the learner holds only those)."""
    for _ in range(steps):
        s = torch.randint(0, 15, (n, 8), generator=gen)
        a = torch.randint(0, 4, (n, 8), generator=gen)
        r = torch.randn(n, 8, generator=gen)
        s2 = torch.randint(0, 15, (n, 8), generator=gen)
        stop = torch.rand(n, 8, generator=gen) < 0.2
        w = torch.rand(n, 8, generator=gen) < 0.8
        batch = (s, a, r, s2, stop, w)
        learner.update(*(batch if keep is None else [x[keep] for x in batch]))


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
    _train(whole, n, 10, g1)
    _train(part, n, 10, g2)
    want = torch.ones(n, dtype=torch.bool)
    want[:4] = False
    keep = keep_layout(want, part.layout_sizes())
    assert keep.shape[0] < n and bool(torch.isin(want.nonzero()[:, 0], keep).all())
    part.keep(keep)
    _train(whole, n, 30, g1)
    _train(part, n, 30, g2, keep)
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
        batch = DQNBatch(dqn_config(**kw))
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
    cut = DQNBatch(dqn_config(**kw))
    while cut.learner.held.numel() == cut.n_rows:
        cut.step()
    resumed = DQNBatch(dqn_config(**kw))
    resumed.load_state_dict(cut.state_dict())
    assert resumed.learner.held.tolist() == cut.learner.held.tolist()
    resumed.run(sync_every=16)
    c = resumed.member_results(resumed.members[0])
    for k in a[0]:
        assert torch.equal(a[0][k], c[0][k]), k
    assert torch.equal(a[1]["q"], c[1]["q"])


def test_the_experiment_writes_dqn_md_with_the_sharing_verdicts_and_a_figure(tmp_path):
    from kshare_torch.report.dqn_experiment import dqn_report
    from trainers.studies.dqn_experiment import dqn_experiment

    report = dqn_experiment(runs=2, trials=3, out=tmp_path, step_cap=20, hidden=(8,))
    text = report.read_text()
    assert "### Sharing" in text and "dqn_shared vs dqn_model" in text
    assert "95% paired bootstrap" in text and "![learning curves](dqn_gain.png)" in text
    assert (tmp_path / "dqn_gain.png").stat().st_size > 10_000
    assert dqn_report(tmp_path).read_text() == text  # the report is rebuilt from the folders


def test_explore_trials_lowers_epsilon_from_1_to_epsilon_per_agent(tiny_map, monkeypatch):
    import trainers.engine as engine

    seen = []
    real = engine.epsilon_greedy
    monkeypatch.setattr(
        engine,
        "epsilon_greedy",
        lambda q, ue, ua, ut, eps: (seen.append(eps), real(q, ue, ua, ut, eps))[1],
    )
    batch = DQNBatch(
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
    )
    batch.run()
    eps = torch.stack(seen)  # [ticks, 2]
    assert torch.equal(eps[0], torch.ones(2))
    assert eps.min() == pytest.approx(0.1) and torch.all(eps[1:] <= eps[:-1] + 1e-7)
    # One agent's epsilon follows its own trials only: 1 - 0.9 * trials_done / 4, floor 0.1.
    done = batch.metrics[0, :6, 0].cumsum(0)  # steps at the end of each trial of agent 1
    assert eps[int(done[0]), 0] == pytest.approx(1 - 0.9 / 4)


def test_the_experiment_runs_on_puddle25_with_table1_or_refuses_an_unknown_world(tmp_path):
    from kshare_torch.report.dqn_experiment import CASES
    from trainers.studies.dqn_experiment import EXPERIMENT_CASES, experiment_configs

    cfgs = experiment_configs(runs=2, trials=40, out=tmp_path, world="puddle25")
    assert tuple(cfgs) == tuple(EXPERIMENT_CASES) == CASES  # the cases the report reads
    for cfg in cfgs.values():
        assert (cfg.map, cfg.step_cap, cfg.runs, cfg.trials) == ("puddle25", 5000, 2, 40)
        assert len(cfg.agent_specs()) == 8 and cfg.learner == "dqn"
    assert cfgs["dqn_q"].p == 1.0 and cfgs["dqn_shared"].group_index() == [0] * 8
    assert not (tmp_path / "small11.txt").exists()
    with pytest.raises(ConfigError, match="--world 'maze9'"):
        experiment_configs(out=tmp_path, world="maze9")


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
    _train(ours, 7, 6, g1)
    _train(torchrl, 7, 6, g2)
    want = torch.ones(7, dtype=torch.bool)
    want[:3] = False
    keep = keep_layout(want, ours.layout_sizes())
    for x in (ours, torchrl):
        x.keep(keep)
    _train(ours, 7, 6, g1, keep)
    _train(torchrl, 7, 6, g2, keep)
    saved = copy.deepcopy((ours.loss.state_dict(), ours.optim.state_dict()))
    _train(ours, 7, 3, torch.Generator().manual_seed(9), keep)  # undone by the load
    ours.loss.load_state_dict(saved[0])  # as the plug-in's load_state_dict
    ours.optim.load_state_dict(saved[1])
    _train(ours, 7, 6, g1, keep)
    _train(torchrl, 7, 6, g2, keep)
    for k, v in ours.target_net().items():
        assert torch.equal(v, torchrl.target_net()[k]), k
    assert not torch.equal(ours.target_net()["w0"], ours.net.w0)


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
