"""The share-delay study: its folders and configs, its verdict on synthetic tables, its
figure, and `kshare share-delay` end to end on a tiny budget."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from kshare_torch import report
from kshare_torch.analysis.share_delay import share_delay_stop
from kshare_torch.report.figures import share_delay_figure
from kshare_torch.report.share_delay import SHARE_DELAY_HEADING, share_delay_reading
from trainers.cli import main
from trainers.config import ConfigError
from trainers.studies.reproduce import ReproduceConfig
from trainers.studies.share_delay import SHARE_DELAY_PERIODS, share_delay_configs


def test_the_study_has_one_folder_per_case_and_arm_sized_by_its_own_fields():
    cfg = ReproduceConfig(runs=4, trials=500, share_delay_runs=16, share_delay_trials=30)
    folders = share_delay_configs(cfg)
    assert list(folders) == [
        f"case{c}/{arm}"
        for c in (6, 5)
        for arm in (*(f"K{k}" for k in SHARE_DELAY_PERIODS), "never")
    ]
    for name, c in folders.items():
        assert (c.runs, c.trials) == (4, 30)  # runs capped by --runs, trials its own
        assert c.learner == "kshare"
        if name.endswith("never"):
            assert c.groups == "none" and len(set(c.group_ids)) == 8 and c.share_every == 1
        else:
            assert c.share_every == int(name.rpartition("K")[2])
    assert len(set(folders["case6/K10"].group_ids)) == 1
    assert len(set(folders["case5/K10"].group_ids)) == 2
    quick = ReproduceConfig(quick=True).sized()
    assert (quick.share_delay_runs, quick.share_delay_trials) == (2, 20)
    assert set(share_delay_configs(cfg, cases=(6,), periods=(1, 100))) == {
        "case6/K1",
        "case6/K100",
        "case6/never",
    }
    with pytest.raises(ConfigError, match="including 1"):
        share_delay_configs(cfg, periods=(10, 100))


def _table(lift: dict[str, float], runs: int = 12) -> pd.DataFrame:
    """A share_delay.csv of case6: each arm's early gain is never's plus `lift[arm]`, the
    run-to-run noise shared by the arms (paired runs) plus a little of each arm's own."""
    rng = np.random.default_rng(0)
    common = rng.normal(0.0, 1.0, runs)
    rows = []
    for arm in ["1", "10", "100", "1000", "never"]:
        own = rng.normal(0.0, 0.05, runs)
        for r in range(runs):
            early = -5.0 + lift.get(arm, 0.0) + common[r] + own[r]
            rows.append(
                {
                    "case": "case6",
                    "arm": arm,
                    "K": float("nan") if arm == "never" else float(arm),
                    "run": r,
                    "early_gain": early,
                    "final_gain": 2.0 + 0.1 * early,
                    "trials_to_plateau": 800 - 40 * lift.get(arm, 0.0) + 5 * own[r],
                    "plateau_censored": 0,
                    "steps_to_plateau": 1e5 - 1e4 * lift.get(arm, 0.0),
                }
            )
    return pd.DataFrame(rows)


def test_the_verdict_says_sharing_pays_at_every_k_when_every_k_beats_never():
    table = _table({"1": 2.0, "10": 1.8, "100": 1.2, "1000": 0.8})
    assert share_delay_stop(table) is None
    lines = share_delay_reading(table)
    assert "- case6: sharing pays at every K tried (up to 1000)." in lines
    assert any(line.startswith("- case6, K = 1000 minus never: early gain 0.") for line in lines)
    cost = next(line for line in lines if "cost of delay" in line)
    assert cost.startswith("- case6: cost of delay, early gain at K = 1000 minus at K = 1: -1.")
    assert cost.endswith("(separated).")


def test_the_verdict_names_the_smallest_k_whose_early_gain_is_not_above_never():
    table = _table({"1": 2.0, "10": 1.5, "100": 0.0, "1000": 0.5})
    assert share_delay_stop(table) == 100
    lines = share_delay_reading(table)
    assert any(line.startswith("- case6: sharing stops paying at K = 100 ") for line in lines)
    assert not any("pays at every K" in line for line in lines)
    assert share_delay_stop(_table({"1": 0.0, "10": 1.0})) == 1


def test_the_figure_draws_three_panels_against_k_with_never_to_the_right():
    fig = share_delay_figure(_table({"1": 2.0, "10": 1.8, "100": 1.2, "1000": 0.8}))
    assert len(fig.axes) == 3
    for ax in fig.axes:
        assert ax.get_xscale() == "log"
        assert [t.get_text() for t in ax.get_xticklabels()] == ["1", "10", "100", "1000", "never"]
        assert list(ax.get_xticks())[-1] == 10_000


def test_kshare_share_delay_writes_the_table_figure_and_section_end_to_end(tmp_path, capsys):
    out = tmp_path / "results"
    argv = ["share-delay", "--out", str(out), "--runs", "2", "--trials", "3"]
    main([*argv, "--step-cap", "100", "--no-progress", "--cases", "6", "--periods", "1", "10"])
    printed = capsys.readouterr().out
    root = out / "share_delay"
    table = pd.read_csv(root / "share_delay.csv", dtype={"arm": str})
    assert list(table.columns) == [
        "case",
        "arm",
        "K",
        "run",
        "early_gain",
        "final_gain",
        "trials_to_plateau",
        "plateau_censored",
        "steps_to_plateau",
    ]
    assert list(table["arm"]) == ["1", "1", "10", "10", "never", "never"]
    assert table.loc[table["arm"] == "never", "K"].isna().all()
    assert (root / "share_delay.png").stat().st_size > 5_000
    text = (root / "SHARE_DELAY.md").read_text()
    assert text.startswith(
        "## Knowledge that arrives late: sharing every K ticks (the share-delay study)"
    )
    assert "![sharing every K ticks](./share_delay.png)" in text
    verdict = [line for line in printed.splitlines() if line.startswith("- case6: sharing ")]
    assert len(verdict) == 1 and verdict[0] in text
    # The report of the same folder shows the study, its figure and the same verdict.
    page = report.render_report(out, optimality=False).read_text()
    assert SHARE_DELAY_HEADING in page and verdict[0] in page
    assert (out / "figures" / "share_delay.png").stat().st_size > 5_000
    # A second call keeps the complete folders.
    stamp = (root / "case6" / "K10" / "trials.csv").stat().st_mtime_ns
    main([*argv, "--step-cap", "100", "--no-progress", "--cases", "6", "--periods", "1", "10"])
    assert (root / "case6" / "K10" / "trials.csv").stat().st_mtime_ns == stamp
