"""Figures, the optimality table and REPORT.md from synthetic runs."""

from __future__ import annotations

import importlib
import json
import sys
import types
from pathlib import Path

import matplotlib
import numpy as np
import pandas as pd
import pytest
import torch
from matplotlib.figure import Figure

from envs.world import World
from kshare_torch import report
from kshare_torch.analysis.claims import evaluate_claims
from kshare_torch.analysis.optimality import optimality_table
from kshare_torch.report import figures
from kshare_torch.report.cases import mode_reading
from kshare_torch.report.sensitivity import sensitivity_reading
from tests.fixtures import SyntheticRun, make_synthetic_run

# The tests of this module share a module fixture that trains or draws for seconds: one
# worker runs them all (`pytest -n 2 --dist loadgroup`), so it is built once.
pytestmark = pytest.mark.xdist_group("test_report")

W, H = 6, 5


def _tiny_runs() -> dict:
    def run(seed, n_agents=8):
        return make_synthetic_run(
            n_runs=3,
            n_agents=n_agents,
            n_trials=60,
            width=W,
            height=H,
            seed=seed,
            name=f"case{seed}",
        )

    runs = {f"case{i}": run(i) for i in range(1, 7)}
    runs.update(
        case7=run(7, 2), case8=run(8, 2), case9=run(9, 4), case3_trial=run(13), case6_trial=run(16)
    )
    return runs


@pytest.fixture(scope="module")
def tiny_runs():
    return _tiny_runs()


def _open_world(config) -> World:
    return World.from_cells(
        np.zeros((config["height"], config["width"]), dtype=np.int8), slip=config["slip"]
    )


MAP_FIGURES = {"fig2_map", "fig9_11_starts_goals"}
"""Figures that draw the run's map (the synthetic runs name no shipped map)."""


@pytest.mark.parametrize("name", [n for n in figures.FIGURES if n not in MAP_FIGURES])
def test_every_figure_function_draws_a_figure_from_tiny_synthetic_runs(tiny_runs, name):
    fig = figures.FIGURES[name](tiny_runs)
    assert isinstance(fig, Figure)
    assert fig.axes
    matplotlib.pyplot.close(fig)


def test_the_map_figure_draws_the_world_of_the_runs_through_plot_map(tiny_runs):
    pytest.importorskip("kshare_torch.report.plots")
    fig = figures.fig2_map(tiny_runs, world_loader=_open_world)
    assert isinstance(fig, Figure)
    matplotlib.pyplot.close(fig)


def test_figures_whose_cases_are_missing_are_skipped_not_raised(tiny_runs):
    assert all(fn({}) is None for fn in figures.FIGURES.values())
    only1 = {"case1": tiny_runs["case1"]}
    assert figures.fig5_gain_cases_3_6(only1) is None
    assert figures.fig12_cases_7_9(only1) is None
    assert figures.fig_step_vs_trial({"case3": tiny_runs["case3"]}) is None
    # Fig. 8 needs case 1 for its levels.
    assert figures.fig8_trials_to_plateau({"case3": tiny_runs["case3"]}) is None


def test_visits_heatmap_puts_row_y_up_from_the_flat_state_index(tiny_runs):
    run = tiny_runs["case3"]
    run = SyntheticRun(run.path, run.config, run.trials, dict(run.final), run.summary)
    visits = torch.zeros_like(run.final["visits"])
    visits[:, 0, 1 * W + 4] = 7  # cell (x=4, y=1)
    run.final["visits"] = visits
    fig = figures.fig7_visits_agent1_case3({"case3": run})
    img = fig.axes[0].images[0]
    assert img.origin == "lower"
    data = np.asarray(img.get_array())
    assert data.shape == (H, W) and data[1, 4] == 7 * 3 and data.sum() == 7 * 3
    matplotlib.pyplot.close(fig)


def test_save_all_writes_one_png_per_drawn_figure(tiny_runs, tmp_path):
    paths = figures.save_all(tiny_runs, tmp_path)
    assert set(paths) >= set(figures.FIGURES) - MAP_FIGURES
    for p in paths.values():
        assert p.is_file() and p.read_bytes()[:4] == b"\x89PNG"


# ----------------------------------------------------------------------------- report

SECTIONS = [
    "# Reproduction report",
    "## Configuration",
    "## Time per part",
    "## Figures and the numbers behind them",
    "### Fig. 4",
    "### Fig. 5",
    "### Fig. 6",
    "### Fig. 7",
    "### Fig. 8",
    "### Fig. 12",
    "### Fig. 13",
    "### Step mode vs trial mode",
    "## Claims of the paper",
    "## Optimality of the learned policies",
]


def _fake_optimality(runs) -> pd.DataFrame:
    rows = [
        {
            "case": c,
            "run": r,
            "agent": a,
            "v_pi": 9.0,
            "v_star": 10.0,
            "value_ratio": 0.9,
            "gain_pi": 1.0,
            "gain_pi_se": 0.1,
            "gain_opt": 1.1,
            "gain_opt_se": 0.1,
            "gain_ratio": 1 / 1.1,
        }
        for c in ("case1", "case3")
        for r in range(3)
        for a in range(8)
    ]
    return pd.DataFrame(rows)


@pytest.fixture(scope="module")
def written_twice(tiny_runs, tmp_path_factory) -> tuple[Path, Path]:
    """REPORT.md of the tiny runs and the fake optimality table, written to two folders (its
    figures make it the slow part: the tests that only read it share it)."""
    out, opt = tmp_path_factory.mktemp("report"), _fake_optimality(tiny_runs)
    return tuple(
        report.write_report(out / name, tiny_runs, {"optimality": 2.5}, opt) for name in "ab"
    )


def test_write_report_has_every_section_and_is_identical_when_written_twice(written_twice):
    p1, p2 = written_twice
    text = p1.read_text()
    assert text == p2.read_text()
    for s in SECTIONS:
        assert s in text, s
    for label in ["1a", "1c", "2b", "3f", "4d", "5a", "5b"]:
        assert f"| {label} |" in text
    assert "figures/fig4_gain_cases_1_3.png" in text
    assert (p1.parent / "figures" / "fig4_gain_cases_1_3.png").is_file()
    assert "censored agent-runs" in text and "V_pi/V*" in text
    assert "non-inferiority" in text
    # The fake table's ratio 0.9 is below the 0.95 rule: claim 5 is computed, contradicted.
    assert "| 5 | contradicted |" in text


def test_write_report_marks_claims_of_missing_cases_as_not_evaluated(tiny_runs, tmp_path):
    runs = {"case1": tiny_runs["case1"], "case3": tiny_runs["case3"]}
    text = report.write_report(tmp_path, runs, None, None).read_text()
    assert "| 3 | not evaluated |" in text and "| 5 | not evaluated |" in text
    assert "Not computed" in text
    assert "## Claims of the paper" in text
    assert report.write_report(tmp_path / "empty", {}, None, None).is_file()


# ----------------------------------------------------------------------------- optimality


def _optimal_and_random_run(world: World, seed: int = 0):
    from envs import mdp

    run = make_synthetic_run(n_runs=2, n_agents=2, n_trials=30, width=W, height=H, seed=seed)
    run.config["step_cap"] = 300
    q = run.final["q"].clone()
    for a, (_sx, _sy, gx, gy) in enumerate(run.config["agents"]):
        m = mdp.build_mdp(world, gy * W + gx)
        q[0, a] = torch.as_tensor(mdp.value_iteration(m, 0.95))  # run 0: the optimum
    run.final["q"] = q
    return run


def test_optimality_table_scores_the_optimal_q_one_and_a_random_q_lower():
    pytest.importorskip("envs.mdp")
    world = _open_world({"height": H, "width": W, "slip": 0.2})
    run = _optimal_and_random_run(world)
    table = optimality_table({"case3": run}, _open_world, episodes=200)
    assert list(table.columns[:3]) == ["case", "run", "agent"] and len(table) == 4
    best = table[table["run"] == 0]
    np.testing.assert_allclose(best["value_ratio"], 1.0, atol=1e-9)
    # The optimal policy itself, so only Monte Carlo noise (200 trials each) is left.
    assert (abs(best["gain_ratio"] - 1.0) < 0.15).all()
    assert (table[table["run"] == 1]["value_ratio"] < 0.999).all()
    claims = {c.label: c for c in evaluate_claims({"case3": run}, table)}
    assert claims["5a"].holds is False  # one of two runs is a random policy


def test_optimality_table_gives_the_numbers_of_the_one_policy_at_a_time_tools():
    from envs import mdp

    world = _open_world({"height": H, "width": W, "slip": 0.2})
    runs = {
        "case1": _optimal_and_random_run(world, seed=1),
        "case3": _optimal_and_random_run(world, seed=3),
    }
    runs["case3"].config["step_cap"] = 40  # another cap: its own optimum Monte Carlo
    table = optimality_table(runs, _open_world, episodes=50, seed=5)
    for row in table.itertuples():
        cfg = runs[row.case].config
        sx, sy, gx, gy = cfg["agents"][row.agent]
        start, goal, cap = sy * W + sx, gy * W + gx, cfg["step_cap"]
        m = mdp.build_mdp(world, goal)
        q_star = mdp.value_iteration(m, 0.95)
        q = runs[row.case].final["q"][row.run, row.agent].numpy().astype(np.float64)
        v_pi = mdp.evaluate_policy(m, mdp.greedy_policy(q), 0.95)[start]
        gain = mdp.monte_carlo_gain(
            world, mdp.epsilon_greedy_policy(q, 0.1), start, goal, 50, cap, 5 + 1 + row.run
        )
        opt = mdp.monte_carlo_gain(
            world, mdp.epsilon_greedy_policy(q_star, 0.1), start, goal, 50, cap, 5
        )
        assert row.v_star == q_star[start].max()
        assert row.v_pi == pytest.approx(v_pi, rel=1e-10, abs=1e-9)
        # Batched Monte Carlo draws what one policy at a time draws: equal, not close.
        assert (row.gain_pi, row.gain_pi_se, row.gain_opt, row.gain_opt_se) == gain + opt


# ----------------------------------------------------------------------------- render_report


def _write_run_folder(run, path: Path) -> None:
    """A run folder as docs/run_folder.md describes it."""
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps(run.config))
    run.trials.to_csv(path / "trials.csv", index=False)
    torch.save(run.final, path / "final.pt")
    (path / "summary.json").write_text(json.dumps(run.summary))


def _fake_load_run(path):
    path = Path(path)
    return SyntheticRun(
        path,
        json.loads((path / "config.json").read_text()),
        pd.read_csv(path / "trials.csv"),
        torch.load(path / "final.pt"),
        json.loads((path / "summary.json").read_text()),
    )


def test_render_report_loads_every_case_folder_and_rewrites_the_same_report(
    tiny_runs, tmp_path, monkeypatch
):
    try:
        importlib.import_module("kshare_torch.runs")
    except ImportError:
        # The trainer's loader is not there yet: stand in with a reader of the same files.
        fake = types.ModuleType("kshare_torch.runs")
        fake.load_run = _fake_load_run
        monkeypatch.setitem(sys.modules, "kshare_torch.runs", fake)
    for name in ("case1", "case3", "case7", "case8", "case9"):
        _write_run_folder(tiny_runs[name], tmp_path / name)
    (tmp_path / "timings.json").write_text(json.dumps({"reproduce": 12.0}))
    p = report.render_report(tmp_path, optimality=False)
    first = p.read_text()
    assert report.render_report(tmp_path, optimality=False).read_text() == first
    assert "Cases loaded: case1, case3, case7, case8, case9." in first
    assert "| reproduce | 12.0 |" in first
    assert (tmp_path / "figures" / "fig12_cases_7_9.png").is_file()


# ------------------------------------------- learning curves, claim links, the studies' sections


def test_learning_curves_show_every_trial_on_a_log_axis_and_a_visible_band_per_case(tiny_runs):
    fig = figures.fig5_gain_cases_3_6(tiny_runs)
    every, late = fig.axes[:2]
    assert every.get_xscale() == "log" and late.get_xscale() == "linear"
    for ax in (every, late):
        bands = ax.collections  # one fill_between per case
        assert len(bands) == 4
        assert all(b.get_alpha() >= 0.25 for b in bands)
    # The late view starts after the early window and fits its y axis to that part.
    x = late.lines[0].get_xdata()
    assert x[0] == figures.late_start(60) + 1 and x[-1] == 60
    matplotlib.pyplot.close(fig)


def test_the_claims_table_links_the_figure_that_shows_each_part(written_twice):
    text = written_twice[0].read_text()  # the claims read the runs and the optimality only
    rows = {line.split(" | ")[0][2:]: line for line in text.splitlines() if line.startswith("| ")}
    assert "[Fig. 8](figures/fig8_trials_to_plateau.png), left" in rows["1a"]
    assert "[Fig. 4](figures/fig4_gain_cases_1_3.png), left, trials 1-50" in rows["1b"]
    assert "[Fig. 5](figures/fig5_gain_cases_3_6.png)" in rows["3d"]
    assert "[Fig. 8](figures/fig8_trials_to_plateau.png), right" in rows["3k"]
    assert "[Fig. 12](figures/fig12_cases_7_9.png), bottom left" in rows["4f"]
    assert "optimality table" in rows["5a"]


def _sensitivity_table(best: float) -> pd.DataFrame:
    """A sensitivity.csv of one case and field whose early gain peaks at `best`, clearly."""
    rng = np.random.default_rng(0)
    rows = []
    for v in (0.05, 1 / 11, 0.2, 0.5):
        for r in range(8):
            rows.append(
                {
                    "case": "case6",
                    "field": "p",
                    "value": v,
                    "default": v == 1 / 11,
                    "run": r,
                    "early_gain": (2.0 if v == best else 1.0) + 0.01 * rng.standard_normal(),
                    "final_gain": 3.0 + 0.01 * rng.standard_normal(),
                    "trials_to_plateau": 100.0 + r,
                    "plateau_censored": 0,
                    "steps_to_plateau": 1000.0,
                }
            )
    return pd.DataFrame(rows)


SENS_SETTINGS = {"defaults": {"p": 1 / 11}, "runs": 8, "trials": 60, "step_cap": 500}


@pytest.mark.parametrize("best", [0.2, 0.05])
def test_the_sensitivity_reading_is_computed_from_the_table(best):
    line = sensitivity_reading(_sensitivity_table(best), "p")
    assert line.startswith("case6, p: early gain highest at p=" + f"{best:.4g}")
    assert "separated from the default p=0.09091" in line
    assert "not separated from the default" in line.split(";")[1]  # final gain: all equal


def test_the_sensitivity_reading_names_the_default_when_it_is_best():
    line = sensitivity_reading(_sensitivity_table(1 / 11), "p")
    assert "early gain highest at p=0.09091 (the default), ahead of the next best" in line
    assert "(separated:" in line


def test_write_report_has_a_sensitivity_section_with_its_table_figures_and_readings(
    tiny_runs, tmp_path
):
    table = _sensitivity_table(0.2)
    table = pd.concat([table, table.assign(case="case3")], ignore_index=True)
    text = report.write_report(
        tmp_path, tiny_runs, None, None, sensitivity=(table, SENS_SETTINGS)
    ).read_text()
    assert "## Sensitivity to p, eta and H (case6, case3)" in text
    assert "| case6 | p | 0.09091 (default) | 8 |" in text
    assert "![sensitivity to p](figures/sensitivity_p.png)" in text
    assert (tmp_path / "figures" / "sensitivity_p.png").stat().st_size > 5_000
    assert "- case3, p: early gain highest at p=0.2" in text


def _shifted(run, gain: float):
    trials = run.trials.assign(gain=run.trials["gain"] + gain)
    return SyntheticRun(run.path, run.config, trials, run.final, run.summary)


@pytest.mark.parametrize(
    ("shift", "head"),
    [
        (0.5, "Why trial mode learns slightly better here"),
        (-0.5, "Step against trial mode (trial mode does not end higher in every case here)"),
    ],
)
def test_the_step_against_trial_line_is_measured_from_the_runs(tiny_runs, shift, head):
    step = tiny_runs["case3"]
    line = mode_reading({"case3": step, "case3_trial": _shifted(step, shift)})
    assert line.startswith(head + ", measured over the last 20% of the trials")
    for words in ("real steps per trial", "imaginary steps per real step", "coverage"):
        assert words in line
    # The same steps and planning in both modes: the line reads them, nothing is typed in.
    assert "not shorter in every case" in line and "plans about as much per real step" in line
    assert ("not bought with more planning" in line) == (shift > 0)
    assert mode_reading({"case3": step}) == ""


READ_SETTINGS = {
    "readings": {"alpha0.5": "Table 3", "expected": "the expected backup"},
    "cases": ["case3"],
    "runs": 4,
    "trials": 100,
    "step_cap": 5000,
    "snapshot_trials": [1, 10, 100],
    "engines": {"alpha0.5/case3": "fused"},
}


def _readings_table() -> pd.DataFrame:
    """readings.csv of case3: alpha0.5 stays at 0.6, expected reaches 0.97-0.99 at trial 10."""
    rows = []
    for reading, values in (("alpha0.5", (0.1, 0.5, 0.6)), ("expected", (0.2, 0.97, 0.98))):
        for run in range(4):
            for trial, v in zip((1, 10, 100), values, strict=True):
                v = v + 0.01 * run * (trial > 1)
                rows.append(dict(reading=reading, case="case3", run=run, agent=0, trial=trial,
                                 v_pi=v, v_star=1.0, value_ratio=v))  # fmt: skip
    return pd.DataFrame(rows)


def test_write_report_has_the_readings_section_and_says_where_optimal_holds(tiny_runs, tmp_path):
    text = report.write_report(
        tmp_path, tiny_runs, None, None, readings=(_readings_table(), READ_SETTINGS)
    ).read_text()
    section = text[text.index("## Claim 5 under the open readings of the update") :]
    assert "![claim 5 under the readings](figures/readings_value_ratio.png)" in section
    assert (tmp_path / "figures" / "readings_value_ratio.png").stat().st_size > 5_000
    assert "- `alpha0.5`: case3 0.615 [" in section and "below 0.95 at every snapshot" in section
    assert "- `expected`: case3 0.995 [" in section
    assert "reaches 0.95 (lower 95% bound) at trial 10 (4/4 runs stay" in section
    assert (
        '"Optimal" (claim 5: at least 0.95 of the optimum) holds only under the readings '
        "that reach it: `expected` (case3, from trial 10)" in section
    )
    assert "| `expected` | case3 | 4 | 0.995 [" in section
    assert "Claim 5's verdict above is the paper's own setting" in section
