"""Claim 5's open readings: Q snapshots at chosen trials, the visits step size, the value
ratios of the snapshots and the readings' summary."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest
import torch

from kshare_torch.analysis.optimality import optimality_table, snapshot_value_ratios
from kshare_torch.analysis.readings import reading_summary
from kshare_torch.learners.schedule import TABLE_SIZE, VisitsStepSize, alpha_tables
from kshare_torch.runs import load_run
from trainers.cli import main
from trainers.config import ConfigError, TrainConfig, config_dict, config_from_dict
from trainers.engine import Batch
from trainers.fused import FusedEngine
from trainers.run import train

SMALL = dict(runs=2, trials=4, step_cap=120, seed=3)


def _final(cfg, engine="fused"):
    batch = Batch([dataclasses.replace(cfg, engine=engine).resolved()])
    FusedEngine(batch).run() if engine == "fused" else batch.run()
    return batch.member_results(batch.members[0])[1]


# The proposed method in step mode at p = 0.5: two ticks per real step, not eleven (1024
# ticks, not 5888, for the torch engine's three runs of each).
@pytest.mark.parametrize("engine", ["torch", "fused"])
@pytest.mark.parametrize(
    "kw",
    [dict(case=1), dict(case=3, p=0.5), dict(case=3, mode="trial"), dict(case=2),
     dict(case=3, backup="expected", alpha_schedule="visits", p=0.5)],
)  # fmt: skip
def test_a_q_snapshot_is_the_table_of_a_run_that_stops_at_that_trial(engine, kw):
    """The streams are counter based, so without sharing a run with budget t is the longer
    run up to trial t: its final q is the longer run's snapshot at trial t. (With sharing an
    agent's model also holds its partners' later steps, so only the last snapshot is the
    final q: below.)"""
    snaps = (1, 2, 4)
    final = _final(TrainConfig(**kw, **SMALL, q_snapshot_trials=snaps).resolved(), engine)
    assert final["q_at"].shape == (2, 8, 3, 625, 4) and final["q_snapshot_trials"] == [1, 2, 4]
    assert torch.equal(final["q_at"][:, :, -1], final["q"])  # the last trial is the budget
    for j, t in enumerate(snaps[:-1]):
        short = _final(TrainConfig(**kw, **{**SMALL, "trials": t}).resolved(), engine)
        assert "q_at" not in short
        assert torch.equal(final["q_at"][:, :, j], short["q"]), t
    assert not torch.equal(final["q_at"][:, :, 0], final["q"])


@pytest.mark.parametrize("kw", [dict(), dict(backup="expected", alpha_schedule="visits")])
def test_a_shared_model_snapshot_at_the_budget_is_the_final_q(kw):
    final = _final(TrainConfig(case=6, **kw, **SMALL, q_snapshot_trials=(1, 4)).resolved())
    assert torch.equal(final["q_at"][:, :, 1], final["q"])
    assert not torch.equal(final["q_at"][:, :, 0], final["q"])


def test_configs_without_snapshots_in_a_batch_with_them_keep_their_final_pt():
    plain = TrainConfig(case=6, **SMALL).resolved()
    with_q = TrainConfig(case=1, q_snapshot_trials=(2,), **SMALL).resolved()
    batch = Batch([with_q, plain])
    FusedEngine(batch).run()
    alone = _final(plain)
    mixed = batch.member_results(batch.members[1])[1]
    assert list(mixed) == list(alone)
    for k, v in alone.items():
        if isinstance(v, dict):
            assert all(torch.equal(mixed[k][j], w) for j, w in v.items()), k
        else:
            assert torch.equal(mixed[k], v) if isinstance(v, torch.Tensor) else mixed[k] == v


def test_the_step_size_table_is_min_alpha_and_n_to_the_minus_omega():
    alpha, keep = alpha_tables(0.5, 1.0)
    assert alpha.dtype == np.float32 and alpha.shape == (TABLE_SIZE,)
    assert alpha[1] == alpha[2] == np.float32(0.5) and alpha[4] == np.float32(0.25)
    assert keep[4] == np.float32(0.75) and alpha[-1] == np.float32(1 / (TABLE_SIZE - 1))
    alpha, _ = alpha_tables(1.0, 0.7)
    assert alpha[10] == np.float32(10**-0.7)


def test_the_visits_step_size_with_alpha_1_averages_the_targets():
    cfg = TrainConfig(case=1, alpha=1.0, alpha_schedule="visits").resolved()
    q = torch.zeros(1, 3, 4)
    sched = VisitsStepSize(cfg.alpha, cfg.alpha_power, q.numel(), "cpu")
    rewards = [1.0, 2.0, 6.0, -3.0]
    for r in rewards:  # targets without a bootstrap (each step ends at a goal)
        sched.write(q, torch.tensor([5]), torch.tensor([r]), torch.ones(1, dtype=torch.bool))
    assert float(q.view(-1)[5]) == pytest.approx(np.mean(rewards), rel=1e-6)
    assert int(sched.count[5]) == 4 and int(sched.count.sum()) == 4


def test_the_readings_change_the_results_and_constant_is_the_default():
    base = TrainConfig(case=3, **SMALL).resolved()
    assert base.alpha_schedule == "constant" and base.q_snapshot_trials == ()
    q = _final(base)["q"]
    assert not torch.equal(q, _final(dataclasses.replace(base, alpha_schedule="visits"))["q"])
    assert not torch.equal(q, _final(dataclasses.replace(base, backup="expected"))["q"])


@pytest.mark.parametrize(
    "kw, words",
    [
        (dict(alpha_schedule="decay"), "--alpha-schedule 'decay'"),
        (dict(alpha_schedule="visits", case=2), "--alpha-schedule visits --learner dyna"),
        (dict(alpha_power=1.5), "--alpha-power 1.5"),
        (dict(alpha_power=0.0), "--alpha-power 0.0"),
        (dict(q_snapshot_trials=(0, 3)), "--q-snapshot-trials"),
        (dict(q_snapshot_trials=(101,)), r"each must be in 1\.\.100"),
        (dict(q_snapshot_trials=(3,), learner="dqn"), "--q-snapshot-trials"),
    ],
)
def test_bad_reading_choices_are_refused_with_the_reason(kw, words):
    with pytest.raises(ConfigError, match=words):
        TrainConfig(**{"case": 6, **kw}).resolved()


def test_snapshot_trials_are_sorted_and_survive_config_json():
    cfg = TrainConfig(case=3, q_snapshot_trials=(50, 1, 10, 10)).resolved()
    assert cfg.q_snapshot_trials == (1, 10, 50)
    data = config_dict(cfg)
    assert data["q_snapshot_trials"] == [1, 10, 50] and data["alpha_schedule"] == "constant"
    assert config_from_dict(data).resolved() == cfg


def test_the_cli_takes_the_readings_and_writes_q_at(tmp_path):
    out = tmp_path / "r"
    main(["run", "--case", "3", "--runs", "1", "--trials", "3", "--step-cap", "30",
          "--alpha-schedule", "visits", "--alpha-power", "0.7", "--backup", "expected",
          "--q-snapshot-trials", "3", "1", "--out", str(out), "--no-progress"])  # fmt: skip
    run = load_run(out)
    assert run.config["q_snapshot_trials"] == [1, 3] and run.config["alpha_power"] == 0.7
    assert run.final["q_at"].shape == (1, 8, 2, 625, 4)
    assert torch.equal(run.final["q_at"][:, :, 1], run.final["q"])


def test_the_value_ratio_of_the_last_snapshot_is_the_optimality_tables(tmp_path):
    cfg = TrainConfig(case=3, runs=2, trials=5, step_cap=300, q_snapshot_trials=(2, 5))
    run = load_run(train(cfg.resolved(), tmp_path / "r", progress=False))
    ratios = snapshot_value_ratios(run)
    assert list(ratios.columns) == ["run", "agent", "trial", "v_pi", "v_star", "value_ratio"]
    assert len(ratios) == 2 * 8 * 2 and set(ratios["trial"]) == {2, 5}
    last = ratios[ratios["trial"] == 5].sort_values(["agent", "run"])
    table = optimality_table({"case3": run}, episodes=2).sort_values(["agent", "run"])
    np.testing.assert_allclose(last["value_ratio"], table["value_ratio"], rtol=1e-9)
    with pytest.raises(ValueError, match="no q_at"):
        snapshot_value_ratios(load_run(train(TrainConfig(case=1, runs=1, trials=1,
                                                         step_cap=20).resolved(),
                                             tmp_path / "plain", progress=False)))  # fmt: skip


def _readings_table(levels: dict[str, list[list[float]]]) -> pd.DataFrame:
    """readings.csv of case3 with per-run ratios at trials 1, 10, 100 (one agent)."""
    rows = []
    for reading, per_run in levels.items():
        for run, values in enumerate(per_run):
            for trial, v in zip((1, 10, 100), values, strict=True):
                rows.append(dict(reading=reading, case="case3", run=run, agent=0, trial=trial,
                                 v_pi=v, v_star=1.0, value_ratio=v))  # fmt: skip
    return pd.DataFrame(rows)


def test_the_summary_says_which_reading_reaches_0_95_and_when():
    table = _readings_table(
        {
            "low": [[0.1, 0.5, 0.6]] * 4,
            "high": [[0.1, 0.97, 0.98], [0.1, 0.96, 0.99], [0.96, 0.2, 0.97], [0.2, 0.97, 0.96]],
        }
    )
    s = reading_summary(table).set_index("reading")
    assert s.loc["low", "reached"] == -1 and not s.loc["low", "holds"]
    assert s.loc["low", "runs_reaching"] == 0 and np.isnan(s.loc["low", "trials_to_level"])
    assert s.loc["high", "holds"] and s.loc["high", "reached"] == 100
    # Runs stay at 0.95 from trials 10, 10, 100 (it dipped at 10) and 10.
    assert s.loc["high", "runs_reaching"] == 4
    assert s.loc["high", "trials_to_level"] == pytest.approx((10 + 10 + 100 + 10) / 4)
    assert s.loc["high", "ratio"] == pytest.approx(np.mean([0.98, 0.99, 0.97, 0.96]))
