"""Measures and intervals of kshare_torch.analysis.stats; claim verdicts of
kshare_torch.analysis.claims."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from kshare_torch.analysis import stats
from kshare_torch.analysis.claims import (
    Claim,
    claim_verdicts,
    compare_runs,
    decide,
    evaluate_claims,
)
from tests.fixtures import make_synthetic_run


def _long(g: np.ndarray) -> pd.DataFrame:
    r, a, t = np.meshgrid(*(np.arange(n) for n in g.shape), indexing="ij")
    return pd.DataFrame(
        {"run": r.ravel(), "agent": a.ravel(), "trial": t.ravel(), "gain": g.ravel()}
    )


def test_gain_matrix_puts_a_shuffled_long_table_into_runs_agents_trials_order():
    g = np.random.default_rng(0).standard_normal((3, 2, 7))
    shuffled = _long(g).sample(frac=1.0, random_state=1)
    np.testing.assert_array_equal(stats.gain_matrix(shuffled), g)


def test_gain_matrix_rejects_a_table_with_missing_trials():
    df = _long(np.zeros((2, 2, 5))).iloc[:-1]
    with pytest.raises(ValueError, match="rectangular"):
        stats.gain_matrix(df)


def test_final_gain_averages_the_last_fifth_and_early_gain_the_first_fifty_trials():
    g = np.arange(100, dtype=float)[None, None, :]
    assert stats.final_gain(g)[0, 0] == pytest.approx(np.mean(np.arange(80, 100)))
    assert stats.early_gain(g)[0, 0] == pytest.approx(np.mean(np.arange(50)))
    assert stats.early_gain(g[..., :10])[0, 0] == pytest.approx(4.5)


def test_moving_average_is_trailing_and_matches_a_naive_loop():
    g = np.random.default_rng(1).standard_normal((2, 3, 30))
    ma = stats.moving_average(g, 5)
    naive = np.stack([g[..., max(0, t - 4) : t + 1].mean(-1) for t in range(30)], -1)
    np.testing.assert_allclose(ma, naive)
    full = stats.moving_average(g, 5, full_only=True)
    assert np.isnan(full[..., :4]).all()
    np.testing.assert_allclose(full[..., 4:], naive[..., 4:])


def test_trials_to_plateau_counts_the_first_trial_whose_trailing_average_reaches_the_level():
    # 30 trials at 0, then 1: the 20-trial average is (t - 29) / 20 at 0-based trial t.
    g = np.concatenate([np.zeros(30), np.ones(70)])[None, None, :].repeat(2, axis=1)
    n, cens = stats.trials_to_plateau(g, np.array([1.0, 0.5]))
    assert n.tolist() == [[50, 40]]
    assert not cens.any()


def test_trials_to_plateau_censors_an_agent_that_never_reaches_its_level_at_T():
    g = np.stack([np.full(60, 2.0), np.full(60, 0.9)])[None]  # [1, 2, 60]
    n, cens = stats.trials_to_plateau(g, np.array([1.0, 1.0]))
    assert n.tolist() == [[20, 60]]
    assert cens.tolist() == [[False, True]]


def test_trials_to_plateau_ignores_a_lucky_trial_before_the_first_full_window():
    g = np.zeros((1, 1, 50))
    g[0, 0, 0] = 100.0  # one lucky first trial: its average over the first 20 is 5
    n, cens = stats.trials_to_plateau(g, np.array([10.0]))
    assert cens.all() and n[0, 0] == 50


def test_plateau_levels_are_ninety_percent_of_case1_final_gain_averaged_over_runs():
    g = np.ones((2, 3, 10)) * np.array([1.0, 3.0])[:, None, None]  # run means 1 and 3
    np.testing.assert_allclose(stats.plateau_levels(g), [1.8, 1.8, 1.8])


def test_bootstrap_interval_of_a_normal_mean_covers_the_true_mean_at_about_95_percent():
    rng = np.random.default_rng(123)
    reps, n, mu = 400, 30, 2.0
    covered = 0
    for i in range(reps):
        x = rng.normal(mu, 1.5, n)
        est, low, high = stats.bootstrap_ci(x, n_boot=2000, seed=i)
        assert low <= est <= high
        covered += low <= mu <= high
    # Percentile intervals run a little short at n = 30 (about 0.93-0.94).
    assert 0.91 <= covered / reps <= 0.99


def test_bootstrap_ci_takes_any_statistic_with_or_without_an_axis_argument():
    x = np.arange(11.0)
    est, low, high = stats.bootstrap_ci(x, stat=np.median)
    assert est == 5.0 and low <= 5.0 <= high
    est2, low2, high2 = stats.bootstrap_ci(x, stat=lambda v: float(np.max(v)))
    assert est2 == 10.0 and high2 == 10.0


def test_paired_difference_interval_is_narrower_when_runs_share_their_noise():
    rng = np.random.default_rng(0)
    common = rng.normal(0, 5, 20)  # per-run noise both cases share (common random numbers)
    a = common + 1.0 + rng.normal(0, 0.1, 20)
    b = common + rng.normal(0, 0.1, 20)
    est_p, lo_p, hi_p = stats.bootstrap_diff_ci(a, b)  # paired by default (equal runs)
    est_i, lo_i, hi_i = stats.bootstrap_diff_ci(a, b, paired=False)
    assert est_p == pytest.approx(est_i)
    assert lo_p > 0.5 and hi_p < 1.5
    assert lo_i < 0 < hi_i  # independent resampling cannot see through the shared noise
    assert hi_p - lo_p < (hi_i - lo_i) / 5


def test_difference_of_cases_with_unequal_runs_resamples_each_case_independently():
    est, low, high = stats.bootstrap_diff_ci(np.full(5, 3.0) + np.arange(5), np.zeros(8))
    assert est == pytest.approx(5.0) and low < 5.0 < high
    with pytest.raises(ValueError, match="equal run counts"):
        stats.bootstrap_diff_ci(np.zeros(5), np.zeros(8), paired=True)


def test_bootstrap_band_brackets_the_mean_curve_and_matches_the_pointwise_interval():
    rng = np.random.default_rng(2)
    curves = rng.normal(0, 1, (25, 40)) + np.linspace(0, 3, 40)
    mean, low, high = stats.bootstrap_band(curves, n_boot=4000)
    np.testing.assert_allclose(mean, curves.mean(0))
    assert (low <= mean).all() and (mean <= high).all()
    _, lo0, hi0 = stats.bootstrap_ci(curves[:, 0], n_boot=4000)
    assert high[0] - low[0] == pytest.approx(hi0 - lo0, rel=0.15)


# ----------------------------------------------------------------------------- claims

N_RUNS = 10
N_TRIALS = 200


PAIRS, FOURS, ONE_GROUP = [0, 0, 1, 1, 2, 2, 3, 3], [0] * 4 + [1] * 4, [0] * 8
"""The groups of cases 4, 5 and 6 (config.json's per-agent group index)."""


def _table1(seed, **kw):
    return make_synthetic_run(n_runs=N_RUNS, n_agents=8, n_trials=N_TRIALS, seed=seed, **kw)


def _corner(seed, n_agents, **kw):
    return make_synthetic_run(n_runs=N_RUNS, n_agents=n_agents, n_trials=N_TRIALS, seed=seed, **kw)


def _optimality(ratio: float, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    r, a = np.meshgrid(np.arange(N_RUNS), np.arange(8), indexing="ij")
    vr = np.clip(ratio + 0.005 * rng.standard_normal(r.size), None, 1.0)
    return pd.DataFrame(
        {"case": "case3", "run": r.ravel(), "agent": a.ravel(), "value_ratio": vr, "gain_ratio": vr}
    )


def _paper_like_runs():
    """Curves shaped the way the paper says they are."""
    return {
        "case1": _table1(1, tau=30.0),
        "case2": _table1(2, tau=8.0, final=3.0),  # fast but settles lower
        "case3": _table1(3, tau=15.0),
        "case4": _table1(4, groups=PAIRS, tau=11.0),
        "case5": _table1(5, groups=FOURS, tau=8.0),
        "case6": _table1(6, groups=ONE_GROUP, tau=5.0),
        "case7": _corner(7, 2, tau=20.0, coverage_tau=20.0),
        "case8": _corner(8, 2, tau=12.0, coverage_tau=10.0),
        "case9": _corner(9, 4, tau=6.0, coverage_tau=5.0),
        "case10": _corner(10, 4, tau=12.0, coverage_tau=12.0),  # four agents, one side
    }


def _contrary_runs():
    """Curves that contradict every claim."""
    return {
        "case1": _table1(1, tau=10.0),
        "case2": _table1(2, tau=30.0, final=4.5),  # slow, and settles higher
        "case3": _table1(3, tau=30.0, final=3.0),
        "case4": _table1(4, groups=PAIRS, tau=40.0, final=3.0),
        "case5": _table1(5, groups=FOURS, tau=50.0, final=3.0),
        "case6": _table1(6, groups=ONE_GROUP, tau=60.0, final=3.0),
        "case7": _corner(7, 2, tau=6.0, coverage_tau=5.0),
        "case8": _corner(8, 2, tau=12.0, coverage_tau=10.0),
        "case9": _corner(9, 4, tau=20.0, coverage_tau=20.0),
        "case10": _corner(10, 4, tau=6.0, coverage_tau=5.0),
    }


def test_every_claim_holds_on_curves_shaped_as_the_paper_describes():
    claims = evaluate_claims(_paper_like_runs(), _optimality(0.99))
    failed = [(c.label, c.detail, c.low, c.high) for c in claims if c.holds is not True]
    assert not failed
    assert claim_verdicts(claims) == {n: "holds" for n in range(1, 6)}


def test_every_claim_is_contradicted_on_curves_that_go_the_other_way():
    claims = evaluate_claims(_contrary_runs(), _optimality(0.7))
    primary = [(c.label, c.verdict, c.estimate) for c in claims if not c.supporting]
    # Every agent of cases 3-6 is censored at the last trial there, so case 6 against case 3
    # in trials to plateau (3a, 3c) has no difference to show; every other part points the
    # other way.
    assert all(v == "contradicted" or (label in ("3a", "3c") and est == 0)
               for label, v, est in primary), primary  # fmt: skip
    assert set(claim_verdicts(claims).values()) == {"contradicted"}


def _noise_runs(effect: float, n_runs: int = 12, seed: int = 0):
    """Paired runs whose differences have mean `effect` and standard deviation 0.5 exactly."""
    rng = np.random.default_rng(seed)
    b = 10.0 + rng.standard_normal(n_runs)
    z = rng.standard_normal(n_runs)
    return b + effect + 0.5 * (z - z.mean()) / z.std(ddof=1), b


@pytest.mark.parametrize(
    "effect, verdict", [(2.0, "holds"), (-2.0, "contradicted"), (0.1, "not shown")]
)
def test_a_part_holds_is_contradicted_or_is_not_shown_by_its_one_sided_bounds(effect, verdict):
    a, b = _noise_runs(effect)
    est, low, high, got, runs = compare_runs(a, b, "above")
    assert got == verdict, (est, low, high)
    if verdict == "not shown":
        # The observed effect is on the claimed side: more runs would show it at 80% power,
        # and that takes more than the 12 there are.
        assert low < 0 < high and runs == math.ceil((2.4865 * 0.5 / 0.1) ** 2)
    else:
        assert math.isnan(runs)
    # The same effect read against the opposite claim swaps holds and contradicted.
    flipped = compare_runs(a, b, "below")[3]
    assert flipped == {"holds": "contradicted", "contradicted": "holds"}.get(verdict, verdict)


def test_a_not_shown_part_whose_effect_points_away_needs_no_finite_number_of_runs():
    a, b = _noise_runs(-0.1)
    assert compare_runs(a, b, "above")[3:] == ("not shown", math.inf)


def test_the_runs_for_80_percent_power_follow_the_normal_approximation():
    # A one-sided paired test of effect d with spread sd has 80% power at
    # ((1.645 + 0.842) sd / d)^2 runs.
    assert decide(0.1, -0.05, 0.25, 1, 1.0) == ("not shown", math.ceil((2.4865 / 0.1) ** 2))


def test_claim_labels_follow_the_spec_order():
    labels = [c.label for c in evaluate_claims(_paper_like_runs())]
    assert labels == [
        "1a",
        "1b",
        "1c",
        "2a",
        "2b",
        "2c",
        "3a",
        "3b",
        "3c",
        "3d",
        "3e",
        "3f",
        "3g",
        "3h",
        "3i",
        "3j",
        "3k",
        "3l",
        "3m",
        "4a",
        "4b",
        "4c",
        "4d",
        "4e",
        "4f",
        "4g",
        "4h",
        "4i",
        "5a",
        "5b",
    ]


@pytest.mark.parametrize("shortfall, holds", [(0.02, True), (0.15, False)])
def test_final_gain_of_case3_is_non_inferior_only_within_five_percent_of_case1(shortfall, holds):
    runs = {
        "case1": _table1(1, noise=0.1),
        "case3": _table1(3, final=4.0 * (1 - shortfall), noise=0.1),
    }
    (c1c,) = [c for c in evaluate_claims(runs) if c.label == "1c"]
    assert c1c.holds is holds
    assert c1c.estimate < 0


def test_missing_cases_leave_their_claims_not_evaluated_without_raising():
    claims = evaluate_claims({"case1": _table1(1), "case3": _table1(3, tau=15.0)})
    by = {c.label: c for c in claims}
    assert by["1a"].holds is True and by["1b"].holds is True
    for label in ("2a", "2b", "2c", "3a", "3f", "4a", "4d", "5a", "5b"):
        assert by[label].holds is None and "not evaluated" in by[label].detail
        assert np.isnan(by[label].estimate)
    verdicts = claim_verdicts(claims)
    assert verdicts[1] == "holds" and verdicts[2] == verdicts[5] == "not evaluated"
    assert all(c.holds is None for c in evaluate_claims({}))


def test_a_claim_is_contradicted_when_one_part_is_even_if_another_is_missing():
    claims = [
        Claim(1, "", 0, 0, 0, "holds", "", "a"),
        Claim(1, "", 0, 0, 0, "not evaluated", "", "b"),
        Claim(2, "", 0, 0, 0, "contradicted", "", "a"),
        Claim(2, "", 0, 0, 0, "not evaluated", "", "b"),
        Claim(3, "", 0, 0, 0, "holds", "", "a"),
        Claim(3, "", 0, 0, 0, "not shown", "", "b"),
    ]
    assert claim_verdicts(claims) == {1: "not evaluated", 2: "contradicted", 3: "not shown"}


def test_compare_runs_applies_each_direction_to_the_bootstrap_interval_of_the_difference():
    rng = np.random.default_rng(0)
    b = 10.0 + rng.standard_normal(12)
    est, low, high = stats.bootstrap_diff_ci(b + 1.0, b)
    assert compare_runs(b + 1.0, b, "above")[:4] == (est, low, high, "holds")
    assert compare_runs(b + 1.0, b, "below")[3] == "contradicted"
    assert compare_runs(b - 1.0, b, "below")[3] == "holds"
    # Non-inferiority: 0.3 below b is within 5% of |mean(b)| ~ 0.5, 1.0 below is beyond it.
    assert compare_runs(b - 0.3, b, "noninf")[3] == "holds"
    assert compare_runs(b - 1.0, b, "noninf")[3] == "contradicted"
    with pytest.raises(ValueError, match="direction"):
        compare_runs(b, b, "sideways")


def test_synthetic_run_follows_the_run_folder_shapes():
    run = make_synthetic_run(n_runs=2, n_agents=3, n_trials=12, width=4, height=3)
    assert len(run.trials) == 2 * 3 * 12
    assert tuple(run.final["q"].shape) == (2, 3, 12, 4)
    assert tuple(run.final["visits"].shape) == (2, 3, 12)
    k = len(run.final["snapshot_trials"])
    assert tuple(run.final["visits_at"].shape) == (2, 3, k, 12)
    assert len(run.config["agents"]) == 3 and run.config["width"] * run.config["height"] == 12
