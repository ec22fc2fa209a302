"""Dyna-Q+ (kshare_torch/learners/dyna_plus.py): the bonus r + kappa sqrt(tau) on the planning
reward, the book's footnote (untried actions of a visited state as self-loops of reward 0),
a known route learnt, both engines byte-identical, checkpoints, and the CLI's answers."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from envs.mdp import build_mdp, greedy_route, value_iteration
from envs.world import WALL, World
from kshare_torch.learners.base import Step
from kshare_torch.learners.dyna_plus import sqrt_f32
from trainers.cli import main
from trainers.config import TrainConfig
from trainers.engine import Batch
from trainers.fused import FusedEngine
from trainers.run import train_many

UP, DOWN, LEFT, RIGHT = range(4)
MAZE = dict(map="maze9", agents="0,0:8,8;8,8:0,0;0,8:8,0;8,0:0,8", runs=2, trials=2,
            step_cap=300, seed=4)  # fmt: skip
f32 = np.float32


def corridor_learner(kappa: float):
    """A Dyna-Q+ learner (one agent, one planning update per step) on a 1 x 5 corridor."""
    world = World.from_cells(np.zeros((1, 5), dtype=np.int8), slip=0.0)
    cfg = TrainConfig(learner="dyna-plus", agents="0,0:4,0", runs=1, planning_steps=1,
                      kappa=kappa, engine="torch").resolved()  # fmt: skip
    return Batch([cfg], world=world)


def real_step(batch, x: int, a: int, u_plan: float) -> None:
    """Feed the learner one real step (x, a) -> the world's successor, reward 0, with the
    planning draw u_plan, as `Batch.step` would."""
    s_next = int(batch.world.next_state[x, a])
    one = lambda v: torch.tensor([v])  # noqa: E731
    step = Step(one(x), one(a), one(x * 4 + a), None, one(True), one(s_next),
                torch.zeros(1, 2), one(0.0), one(False), torch.tensor([[u_plan]]))  # fmt: skip
    batch.learner.learn(batch.state, step)


def test_the_torch_bonus_is_numpys_float32_arithmetic():
    # r + kappa * sqrt(tau) in float32 with the correctly rounded root, as the compiled twin
    # computes it (torch's own float32 sqrt is one ulp off for some tau).
    rng = np.random.default_rng(0)
    tau = np.concatenate([np.arange(2**20), rng.integers(2**20, 2**24, 2**18)])
    r = rng.choice(np.array([0.0, -1.0, -50.0, 200.0], dtype=f32), tau.shape[0])
    k = f32(0.05)
    expected = r + k * np.sqrt(tau.astype(f32))
    tau_f = torch.from_numpy(tau).float()
    got = torch.from_numpy(r) + torch.tensor(k) * sqrt_f32(tau_f)
    np.testing.assert_array_equal(got.numpy(), expected)


@pytest.mark.parametrize("kappa", [0.1, 0.0])
def test_the_planning_reward_is_r_plus_kappa_sqrt_tau(kappa):
    batch = corridor_learner(kappa)
    learner, q = batch.learner, batch.learner.q.view(5, 4)
    gamma, k = f32(batch.cfg.gamma), f32(kappa)

    def pick(index, n_candidates):  # the u whose draw is candidate `index`
        return (index + 0.5) / n_candidates

    # t = 1..3: right from cells 0, 1, 2 (each cell's four pairs join the candidates).
    for t, x in enumerate((0, 1, 2), start=1):
        real_step(batch, x, RIGHT, pick(0, 4 * t))
    # t = 4: left from cell 3; the draw is (0, up), never tried: tau = 4 - 0.
    before = q.clone()
    real_step(batch, 3, LEFT, pick(UP, 16))
    target = (f32(0.0) + k * np.sqrt(f32(4))) + gamma * before[0].max().numpy()
    assert q[0, UP].numpy() == f32(0.5) * before[0, UP].numpy() + f32(0.5) * target
    # t = 5: left from cell 2; the draw is (2, right), last tried at t = 3: tau = 2.
    before = q.clone()
    real_step(batch, 2, LEFT, pick(8 + RIGHT, 16))
    target = (f32(0.0) + k * np.sqrt(f32(2))) + gamma * before[3].max().numpy()
    assert q[2, RIGHT].numpy() == f32(0.5) * before[2, RIGHT].numpy() + f32(0.5) * target
    last = learner.model.last_tried.view(5, 4)
    assert last[:, RIGHT].tolist() == [1, 2, 3, 0, 0] and last[:, LEFT].tolist() == [0, 0, 5, 4, 0]
    assert learner.model.steps.tolist() == [5]


def test_without_planning_it_is_dyna_q_byte_for_byte(tmp_path):
    # The bonus and the footnote act on planning only; coverage counts the pairs tried.
    common = dict(MAZE, planning_steps=0, engine="torch", trials=1, step_cap=250)
    cfgs = [TrainConfig(learner="dyna", **common).resolved(),
            TrainConfig(learner="dyna-plus", kappa=0.5, **common).resolved()]  # fmt: skip
    outs = [tmp_path / "dyna", tmp_path / "plus"]
    train_many(cfgs, outs, progress=False)
    assert (outs[0] / "trials.csv").read_bytes() == (outs[1] / "trials.csv").read_bytes()
    a, b = (torch.load(o / "final.pt") for o in outs)
    assert torch.equal(a["q"], b["q"])


def test_the_first_step_from_a_state_puts_its_untried_actions_in_the_model_as_self_loops():
    cfg = TrainConfig(learner="dyna-plus", agents="0,0:4,2;4,2:0,0", runs=1, slip=0.0,
                      engine="torch").resolved()  # fmt: skip
    batch = Batch([cfg], world=World.from_cells(np.zeros((3, 5), dtype=np.int8), slip=0.0))
    start = batch.state["s"].clone()
    batch.step()
    m, S4 = batch.learner.model, batch.n_states * 4
    for n in range(2):
        s, s_next = int(start[n]), int(batch.state["s"][n])
        tried = [a for a in range(4) if m.tried[n * S4 + s * 4 + a]]
        assert len(tried) == 1 and int(m.n_tried[n]) == 1
        # The candidates: s's four pairs in action order; coverage counts the one tried.
        assert m.visited[n, :4].tolist() == [s * 4 + a for a in range(4)]
        assert int(m.n_visited[n]) == 4
        for a in range(4):
            i = n * S4 + s * 4 + a
            expected = s_next if a in tried else s
            assert (int(m.next_state[i]), float(m.reward[i]), bool(m.terminal[i])) == (
                expected, 0.0, False)  # fmt: skip
        assert batch.learner.coverage(batch.state)[n] == 1 / batch.valid_pairs
    # Planning drew them: an untried pair's Q moved (its bonus on a reward of 0).
    q = batch.learner.q.view(2, -1, 4)
    untried = [(n, int(start[n]), a) for n in range(2) for a in range(4)
               if not m.tried[n * S4 + int(start[n]) * 4 + a]]  # fmt: skip
    assert any(float(q[n, s, a]) > 0 for n, s, a in untried)


def test_it_learns_the_shortest_route_around_a_wall():
    cells = np.zeros((3, 5), dtype=np.int8)
    cells[0:2, 2] = WALL  # from (0, 0) to (4, 0) over the top row: 8 moves
    world = World.from_cells(cells, slip=0.0)
    cfg = TrainConfig(learner="dyna-plus", agents="0,0:4,0", runs=2, trials=12, step_cap=200,
                      seed=3, engine="torch").resolved()  # fmt: skip
    batch = Batch([cfg], world=world)
    batch.run(sync_every=64)
    start, goal = world.state(0, 0), world.state(4, 0)
    q_star = value_iteration(build_mdp(world, goal), gamma=cfg.gamma)
    best = greedy_route(world, q_star, start, goal)
    assert len(best) == 9
    q = batch.learner.q.view(cfg.runs, world.n_states, 4).numpy()
    for r in range(cfg.runs):
        route = greedy_route(world, q[r], start, goal)
        assert route[-1] == goal and len(route) == len(best)


def test_it_writes_byte_identical_files_on_both_engines(tmp_path):
    # Alone in step mode; with groups in trial mode and Q snapshots (Dyna-style learners
    # neither imagine nor share a model, so neither changes the trials, as for Dyna-Q); the
    # blocking maze of Sutton & Barto's Figure 8.4, changed after 120 of 250 real steps.
    names = ("step", "trial_groups", "blocking")
    base = {
        "step": TrainConfig(learner="dyna-plus", kappa=0.05, **MAZE),
        "trial_groups": TrainConfig(learner="dyna-plus", kappa=0.05, groups="1,3;2,4",
                                    mode="trial", q_snapshot_trials=(1,), **MAZE),
        "blocking": TrainConfig(learner="dyna-plus", kappa=0.02, map="blocking_before",
                                agents="blocking", slip=0.0, runs=2, real_steps=250,
                                world_change=("120:blocking_after",), seed=1),
    }  # fmt: skip
    for engine in ("torch", "fused"):
        cfgs = [dataclasses.replace(base[n], engine=engine).resolved() for n in names]
        train_many(cfgs, [tmp_path / engine / n for n in names], progress=False)
    for n in names:
        for file in ("trials.csv", "final.pt"):
            torch_file, fused_file = tmp_path / "torch" / n / file, tmp_path / "fused" / n / file
            assert torch_file.read_bytes() == fused_file.read_bytes(), f"{n}/{file}"
    step, trial = (tmp_path / "fused" / n / "trials.csv" for n in names[:2])
    assert step.read_bytes() == trial.read_bytes()
    final = torch.load(tmp_path / "fused" / "step" / "final.pt")
    assert (final["model"]["n_visited"] > final["model"]["n_tried"]).all()


def test_a_torch_checkpoint_resumes_on_the_fused_engine_to_the_same_tables():
    cfgs = [TrainConfig(learner="dyna-plus", kappa=0.05, **MAZE).resolved()]
    whole = Batch(cfgs)
    FusedEngine(whole).run()
    part = Batch(cfgs)
    for _ in range(256):
        part.step()
    state = part.state_dict()
    assert {"last_tried", "steps", "tried", "n_tried"} <= set(state["learner_state"]["model"])
    resumed = Batch(cfgs)
    resumed.load_state_dict(state)
    FusedEngine(resumed).run()
    got = resumed.learner.state_dict()["model"]
    for key, value in whole.learner.state_dict()["model"].items():
        if key == "visited":  # its last column is the spare one rows that add none write
            value, got[key] = value[:, :-1], got[key][:, :-1]
        assert torch.equal(got[key], value), key
    assert torch.equal(resumed.learner.q, whole.learner.q)
    assert torch.equal(resumed.metrics[:, :-1], whole.metrics[:, :-1])  # less the dummy trial


@pytest.mark.parametrize(
    "args, message",
    [
        (["--learner", "dyna-plus", "--kappa", "-1"], "--kappa -1.0: must be a finite number"),
        (["--learner", "dyna-plus", "--kappa", "nan"], "--kappa nan: must be a finite number"),
        (["--learner", "q", "--kappa", "0.1"], "--kappa 0.1 --learner q: the exploration"),
    ],
)
def test_a_bad_kappa_ends_with_a_one_line_message_and_exit_status_2(tmp_path, capsys, args,
                                                                    message):  # fmt: skip
    out = tmp_path / "o"
    with pytest.raises(SystemExit) as exit_info:
        main(["run", "--trials", "1", "--runs", "1", "--out", str(out), "--no-progress", *args])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2, err
    assert message in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()
