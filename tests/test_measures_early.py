"""The early measures: coverage at early trials, trials and real steps until a coverage share
and until plateau, claim 3's parts in real steps, Figs. 6, 8, 9-11 and 13, checked against
values computed here independently (plain loops over the trials table)."""

from __future__ import annotations

import matplotlib
import numpy as np
import pytest
from matplotlib.figure import Figure

from envs.world import World
from kshare_torch import report
from kshare_torch.analysis import stats
from kshare_torch.analysis.claims import Claim, case1_levels, claim_verdicts, evaluate_claims
from kshare_torch.report import figures, markdown
from tests.fixtures import make_synthetic_run

# The tests of this module share a module fixture that trains or draws for seconds: one
# worker runs them all (`pytest -n 2 --dist loadgroup`), so it is built once.
pytestmark = pytest.mark.xdist_group("test_measures_early")

W, H = 6, 5


def _with_random_coverage(run, seed=0):
    """The run with a different, rising coverage curve per (run, agent)."""
    rng = np.random.default_rng(seed)
    trials = run.trials.copy()
    for (_, _), idx in trials.groupby(["run", "agent"]).groups.items():
        inc = rng.uniform(0.0, 0.15, size=len(idx))
        trials.loc[idx, "coverage"] = np.minimum(1.0, np.cumsum(inc))
    run.trials = trials
    return run


def _rows(trials, r, a):
    """One (run, agent)'s trials, in trial order."""
    return trials[(trials.run == r) & (trials.agent == a)].sort_values("trial")


def _first(rows, pred):
    """1-based index of the first row (sorted by trial) where pred holds, else None."""
    for i, (_, r) in enumerate(rows.iterrows()):
        if pred(r):
            return i + 1
    return None


@pytest.fixture(scope="module")
def run():
    return _with_random_coverage(make_synthetic_run(n_runs=3, n_agents=2, n_trials=30, seed=4))


def test_coverage_at_early_trials_is_the_coverage_column_of_those_trials(run):
    m = stats.run_measures(run)
    for t in stats.COVERAGE_TRIALS:
        want = [_rows(run.trials, r, 0).coverage.iloc[t - 1] for r in range(3)]
        np.testing.assert_allclose(m[f"agent1_coverage_at{t}"], want)
    # Trials beyond the run are left out.
    short = make_synthetic_run(n_runs=2, n_agents=1, n_trials=4)
    assert "agent1_coverage_at5" not in stats.run_measures(short)
    assert "agent1_coverage_at3" in stats.run_measures(short)


@pytest.mark.parametrize("share", stats.COVERAGE_LEVELS)
def test_trials_and_real_steps_to_coverage_match_a_loop_over_the_trials(run, share):
    m = stats.run_measures(run)
    key = stats.level_key(share)
    for r in range(3):
        rows = _rows(run.trials, r, 0)
        n = _first(rows, lambda x: x.coverage >= share)
        censored = n is None
        n = len(rows) if censored else n
        assert m[f"agent1_trials_to_cov{key}"][r] == n
        assert m[f"agent1_steps_to_cov{key}"][r] == rows.steps.iloc[:n].sum()
        assert m[f"agent1_cov{key}_censored"][r] == int(censored)


def test_trials_to_coverage_on_a_hand_made_curve():
    cov = np.array([[[0.5, 0.91, 0.95, 0.995], [0.1, 0.2, 0.3, 0.4]]])
    steps = np.array([[[10, 20, 30, 40], [1, 2, 3, 4]]])
    n, cens = stats.trials_to_coverage(cov, 0.9)
    assert n.tolist() == [[2, 4]] and cens.tolist() == [[False, True]]
    s, _ = stats.steps_to_coverage(cov, steps, 0.99)
    assert s.tolist() == [[100.0, 10.0]]
    assert set(stats.coverage_at(cov, (1, 3, 5))) == {1, 3}


def test_real_steps_to_plateau_sum_the_steps_of_the_trials_to_plateau():
    case1 = make_synthetic_run(n_runs=3, n_agents=2, n_trials=60, seed=1)
    case4 = make_synthetic_run(n_runs=3, n_agents=2, n_trials=60, seed=2, tau=5.0)
    levels = case1_levels({"case1": case1})
    m = stats.run_measures(case4, levels)
    for r in range(3):
        total = 0
        for a in range(2):
            rows = _rows(case4.trials, r, a)
            ma = rows.gain.rolling(stats.PLATEAU_WINDOW).mean().to_numpy()
            hit = np.flatnonzero(ma >= levels[a] - 1e-12)
            n = len(rows) if hit.size == 0 else hit[0] + 1
            total += rows.steps.iloc[:n].sum()
        assert m["steps_plateau_sum"][r] == pytest.approx(total)
    table = {r["case"]: r for r in figures.plateau_table({"case1": case1, "case4": case4})}
    est, low, high = stats.bootstrap_ci(m["steps_plateau_sum"])
    assert (table["case4"]["steps_mean"], table["case4"]["steps_low"]) == (est, low)
    assert table["case4"]["steps_high"] == high


def _cases(taus):
    return {
        c: make_synthetic_run(n_runs=6, n_agents=2, n_trials=80, seed=i, tau=tau, noise=0.1)
        for i, (c, tau) in enumerate(taus.items())
    }


def test_claim_3_in_real_steps_are_supporting_parts_outside_the_verdict():
    faster = _cases({"case1": 30.0, "case3": 30.0, "case4": 20.0, "case5": 12.0, "case6": 6.0})
    claims = evaluate_claims(faster)
    by = {c.label: c for c in claims}
    for label in ("3k", "3l", "3m"):
        assert by[label].supporting and by[label].holds is True
        assert "steps_plateau_sum" in by[label].detail
    # Claim 3's adjacent steps and real steps, claim 4's steps from case 7 to 8 to 9.
    supporting = {f"3{p}" for p in "efghijklm"} | {f"4{p}" for p in "fghi"}
    assert {c.label for c in claims if c.supporting} == supporting
    # A contradicted supporting part leaves the verdict to the primary parts.
    fake = [
        Claim(3, "", 0, 0, 0, "holds", "", "a"),
        Claim(3, "", 0, 0, 0, "contradicted", "", "g", supporting=True),
    ]
    assert claim_verdicts(fake) == {3: "holds"}


def test_fig13_prefers_the_early_snapshots_and_falls_back_to_spread_ones():
    assert figures.snapshot_indices([1, 3, 10, 25, 100, 500]) == [0, 1, 2]
    assert figures.snapshot_indices([25, 100, 500]) == [0, 1, 2]
    assert figures.snapshot_indices([1, 6, 30, 100, 500]) == [0, 2, 4]
    snaps = [1, 3, 10, 25, 100, 500]
    runs = {
        c: make_synthetic_run(
            n_runs=2, n_agents=n, n_trials=500, seed=i, snapshot_trials=snaps, width=W, height=H
        )
        for i, (c, n) in enumerate([("case7", 2), ("case8", 2), ("case9", 4)])
    }
    fig = figures.fig13_visits_cases_7_9(runs)
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert [t.split("after ")[1].split(" trials")[0] for t in titles[:3]] == ["1", "3", "10"]
    matplotlib.pyplot.close(fig)


def _open_world(config) -> World:
    return World.from_cells(
        np.zeros((config["height"], config["width"]), dtype=np.int8), slip=config["slip"]
    )


def test_figs_9_11_draw_one_panel_per_case_with_its_agents():
    runs = {
        c: make_synthetic_run(n_runs=2, n_agents=n, n_trials=20, seed=i, width=W, height=H)
        for i, (c, n) in enumerate([("case7", 2), ("case8", 2), ("case9", 4)])
    }
    fig = figures.fig9_11_starts_goals(runs, world_loader=_open_world)
    assert isinstance(fig, Figure) and len(fig.axes) == 3
    matplotlib.pyplot.close(fig)
    assert figures.fig9_11_starts_goals({}) is None


def test_the_report_shows_the_new_measures(tmp_path):
    runs = _cases({"case1": 30.0, "case3": 30.0, "case4": 20.0, "case5": 12.0, "case6": 6.0})
    more = {
        "case7": make_synthetic_run(n_runs=3, n_agents=2, n_trials=40, seed=7),
        "case8": make_synthetic_run(n_runs=3, n_agents=2, n_trials=40, seed=8),
        "case9": make_synthetic_run(n_runs=3, n_agents=4, n_trials=40, seed=9),
        "case3_trial": make_synthetic_run(n_runs=6, n_agents=2, n_trials=80, seed=13),
    }
    runs.update(more)
    text = report.write_report(tmp_path, runs, draw_figures=False).read_text()
    assert "summed real steps to plateau" in text
    assert "| trial 1 | trial 2 | trial 3 | trial 5 | trial 10 |" in text
    assert "real steps to 99%" in text
    assert "Which measure supports which part of claim 3" in text
    assert "drawn from the trial-mode runs (case3_trial)" in text
    assert "| 3g |" in text and "(supporting)" in text
    assert "### Figs. 9-11" in text
    # The coverage at trial 5 of case 9 is the one computed by run_measures.
    want = markdown.boot(stats.run_measures(more["case9"])["agent1_coverage_at5"])
    row = next(line for line in text.splitlines() if line.startswith("| case9 | 0."))
    assert row.split(" | ")[4] == want
