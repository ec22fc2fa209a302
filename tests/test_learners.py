"""The batched learners against a plain per-agent loop (kshare_torch/reference.py), tick by tick."""

import numpy as np
import pytest
import torch

from envs.world import PUDDLE, WALL, World
from kshare_torch.learners.base import epsilon_greedy, q_update
from tests.side_by_side import run_side_by_side
from trainers.config import TrainConfig

AGENTS3 = "0,0:4,4;4,4:0,0;0,4:4,0"


def small_world(slip: float = 0.2) -> World:
    """5 x 5, two puddles and one wall (row index = y)."""
    cells = np.zeros((5, 5), dtype=np.int8)
    cells[2, 2] = PUDDLE
    cells[3, 1] = PUDDLE
    cells[1, 3] = WALL
    return World.from_cells(cells, slip=slip)


def test_epsilon_greedy_takes_the_u_tie_th_of_the_tied_maxima_and_explores_with_u_action():
    q = torch.tensor([[1.0, 3.0, 3.0, 3.0]] * 4)
    u_tie = torch.tensor([0.0, 0.34, 0.67, 0.99])
    greedy = epsilon_greedy(q, torch.ones(4), torch.zeros(4), u_tie, epsilon=0.1)
    assert greedy.tolist() == [1, 2, 3, 3]
    explore = epsilon_greedy(
        q, torch.zeros(4), torch.tensor([0.0, 0.3, 0.6, 0.99]), u_tie, epsilon=0.1
    )
    assert explore.tolist() == [0, 1, 2, 3]


def test_q_update_bootstraps_from_the_best_next_value_except_at_a_terminal_state():
    q = torch.zeros(2, 3, 4)
    q[:, 2] = torch.tensor([1.0, 4.0, 2.0, 0.0])
    s, a, s_next = torch.tensor([0, 0]), torch.tensor([1, 1]), torch.tensor([2, 2])
    q_update(
        q,
        s,
        a,
        torch.tensor([10.0, 10.0]),
        s_next,
        torch.tensor([False, True]),
        torch.tensor([True, True]),
        alpha=0.5,
        gamma=0.95,
    )
    assert q[0, 0, 1].item() == pytest.approx(0.5 * (10 + 0.95 * 4))
    assert q[1, 0, 1].item() == pytest.approx(0.5 * 10)
    assert q[:, 0, [0, 2, 3]].abs().sum() == 0


def test_q_learning_batch_equals_the_naive_loop_tick_by_tick():
    cfg = TrainConfig(learner="q", agents=AGENTS3, runs=2, trials=8, step_cap=60, seed=3)
    batch, ref = run_side_by_side(cfg, small_world(), ticks=300, exact=True)
    assert min(ref.trials_done()) >= 2


def test_dyna_q_batch_equals_the_naive_loop_tick_by_tick():
    cfg = TrainConfig(learner="dyna", agents=AGENTS3, runs=2, trials=8, step_cap=60, seed=4)
    batch, ref = run_side_by_side(cfg, small_world(), ticks=200, exact=True)
    assert min(ref.trials_done()) >= 2


@pytest.mark.parametrize("mode", ["step", "trial"])
@pytest.mark.parametrize("groups", ["none", "1,2;3", "all"])
def test_proposed_method_batch_equals_the_naive_loop_tick_by_tick(groups, mode):
    cfg = TrainConfig(
        learner="kshare",
        agents=AGENTS3,
        groups=groups,
        mode=mode,
        runs=2,
        trials=10,
        p=0.3,
        horizon=6,
        step_cap=40,
        seed=5,
    )
    batch, ref = run_side_by_side(cfg, small_world(), ticks=400, exact=groups == "none")
    assert min(ref.trials_done()) >= 1
    assert len(ref.imagined_from) > 100  # the imaginary path was exercised


@pytest.mark.parametrize("mode", ["step", "trial"])
def test_proposed_method_equals_the_naive_loop_when_members_hit_one_cell_in_one_tick(mode):
    # Case 7 style: members start together, so their first steps update the same EMA cells.
    cfg = TrainConfig(
        learner="kshare",
        agents=";".join(["0,0:4,4"] * 5),
        groups="all",
        mode=mode,
        runs=2,
        trials=10,
        p=0.5,
        horizon=6,
        step_cap=40,
        seed=6,
    )
    batch, ref = run_side_by_side(cfg, small_world(), ticks=300, exact=False)
    assert ref.ema_collisions >= 20


def test_proposed_method_with_the_default_p_equals_the_naive_loop_on_maze9():
    from envs import load_map

    world = load_map("maze9", slip=0.2)
    cfg = TrainConfig(
        learner="kshare",
        map="maze9",
        agents="0,0:8,0;8,0:0,0",
        groups="all",
        runs=1,
        trials=5,
        seed=6,
    )
    run_side_by_side(cfg, world, ticks=400, exact=False)
