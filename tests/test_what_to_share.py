"""The what-to-share study: its arms and configs, its reading on hand-made tables, and
`kshare what-to-share` end to end on a tiny budget."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from kshare_torch import report
from kshare_torch.analysis.what_to_share import winner
from kshare_torch.report.what_to_share import (
    NO_MODEL_LINE,
    PLANNING_LINE,
    WHAT_TO_SHARE_HEADING,
    what_to_share_reading,
)
from trainers.cli import main
from trainers.studies.reproduce import ReproduceConfig
from trainers.studies.what_to_share import what_to_share_arms, what_to_share_configs

A_ARMS = ("q-experience", "kshare-experience", "kshare-model")
B_ARMS = (
    "q-none",
    "q-experience",
    "q-q-K1",
    "q-q-K100",
    "q-q-K10000",
    "kshare-none",
    "kshare-model",
    "kshare-experience",
    "kshare-q-K1",
)


def test_the_two_set_ups_have_the_arms_learners_modes_and_agents_of_the_study():
    cfg = ReproduceConfig(runs=4, trials=500, what_to_share_runs=16, what_to_share_trials=30)
    folders = what_to_share_configs(cfg)
    assert list(folders) == [
        "a/q-none",
        "a/kshare-none",
        *(f"a/case{c}/{arm}" for c in (4, 5, 6) for arm in A_ARMS),
        *(f"b/{arm}" for arm in B_ARMS),
    ]
    arms = {a.folder: a for a in what_to_share_arms()}
    groups = {4: "1,2;3,4;5,6;7,8", 5: "1,2,3,4;5,6,7,8", 6: "all"}
    for name, c in folders.items():
        arm = arms[name]
        assert (c.runs, c.trials) == (4, 30)  # runs capped by --runs, trials its own
        assert c.learner == arm.learner == name.rpartition("/")[2].split("-")[0]
        # mode none runs as the paper's model mode with each agent alone: nothing passes
        assert c.share == ("model" if arm.mode == "none" else arm.mode)
        assert c.share_every == (int(arm.K) if arm.mode == "q" else 1)
        assert math.isnan(arm.K) == (arm.mode == "none")
        if arm.mode == "none":
            assert c.groups == "none" and len(set(c.group_ids)) == len(c.group_ids)
        if name.startswith("a/"):
            assert c.agents == "table1" and len(c.group_ids) == 8
            if arm.partition:
                assert c.groups == groups[int(arm.partition.removeprefix("case"))]
        else:
            assert c.agents == "one_task4" and len(c.group_ids) == 4 and not arm.partition
            if arm.mode != "none":
                assert c.groups == "all" and set(c.group_ids) == {0}
    assert folders["a/q-none"].case == 1 and folders["a/kshare-none"].case == 3
    assert [folders[f"b/q-q-K{k}"].share_every for k in (1, 100, 10000)] == [1, 100, 10000]
    quick = ReproduceConfig(quick=True).sized()
    assert (quick.what_to_share_runs, quick.what_to_share_trials) == (2, 20)


def _table(early: dict[str, float], runs: int = 12) -> pd.DataFrame:
    """A what_to_share.csv of set-up b: each arm's early gain is 1 plus `early[arm]`, with
    run-to-run noise shared by the arms (paired runs) and a little of each arm's own; the
    other measures follow the early gain."""
    rng = np.random.default_rng(0)
    common = rng.normal(0.0, 1.0, runs)
    arms = {
        "q-none": ("q", "none", math.nan),
        "q-experience": ("q", "experience", 1.0),
        "kshare-none": ("kshare", "none", math.nan),
        "kshare-model": ("kshare", "model", 1.0),
        "kshare-experience": ("kshare", "experience", 1.0),
    }
    rows = []
    for arm, (learner, mode, k) in arms.items():
        own = rng.normal(0.0, 0.05, runs)
        for r in range(runs):
            gain = 1.0 + early.get(arm, 0.0) + common[r] + own[r]
            rows.append(
                {
                    "setup": "b",
                    "partition": "",
                    "arm": arm,
                    "learner": learner,
                    "mode": mode,
                    "K": k,
                    "run": r,
                    "early_gain": gain,
                    "final_gain": 2.0 + 0.1 * gain,
                    "trials_to_plateau": 400 - 40 * (early.get(arm, 0.0) + own[r]),
                    "plateau_censored": 0,
                    "steps_to_plateau": 1e5 - 1e4 * (early.get(arm, 0.0) + own[r]),
                    "communication_per_real_step": 0.0 if mode == "none" else 3.0,
                }
            )
    return pd.DataFrame(rows)


def test_the_reading_names_a_clear_winner_and_the_planning_when_the_model_is_ahead():
    table = _table({"q-experience": 0.5, "kshare-none": 0.6, "kshare-model": 2.0,
                    "kshare-experience": 1.0})  # fmt: skip
    best = winner(table, "early_gain")
    assert (best.best, best.runner_up, best.clear) == ("kshare-model", "kshare-experience", True)
    lines = what_to_share_reading(table)
    assert lines[0] == NO_MODEL_LINE
    early = next(line for line in lines if line.startswith("- b, early gain: "))
    assert "with Q-learning experience wins (q-experience minus the runner-up q-none: 0.5" in early
    assert "with the proposed method model wins (kshare-model minus the runner-up" in early
    assert "over every arm kshare-model wins" in early
    assert "(3.00 and 3.00 transitions sent per real step)" in "\n".join(lines)
    assert f"- b: {PLANNING_LINE}: with the same transitions the model arm is ahead in " in (
        "\n".join(lines)
    )
    added = next(line for line in lines if "direct updates" in line)
    assert added.endswith("behind in early gain, final gain, trials to plateau, real steps to "
                          "plateau.")  # fmt: skip


def test_overlapping_intervals_give_no_clear_winner_and_no_planning_claim():
    # The arms differ by a hair against run noise of 0.05 each: every interval holds 0.
    table = _table({"q-experience": 0.01, "kshare-model": 0.01, "kshare-experience": 0.0})
    lines = what_to_share_reading(table)
    early = next(line for line in lines if line.startswith("- b, early gain: "))
    assert early.count("no clear winner") == 3
    assert not any(PLANNING_LINE in line for line in lines)
    assert (
        "- b: the shared model and experience sharing are not separated in any measure: the data "
        "shows no advantage of the planning on the shared model over the same transitions."
    ) in lines
    # The model behind the same transitions is said so, not called the planning's win.
    behind = what_to_share_reading(_table({"q-experience": 2.0}))
    assert any("Q-learning is ahead of the shared model in early gain" in x for x in behind)


def test_kshare_what_to_share_writes_the_table_figure_and_section_end_to_end(tmp_path, capsys):
    out = tmp_path / "results"
    main(["what-to-share", "--out", str(out), "--runs", "2", "--trials", "6", "--step-cap",
          "100", "--no-progress"])  # fmt: skip
    printed = capsys.readouterr().out
    root = out / "what_to_share"
    table = pd.read_csv(root / "what_to_share.csv", dtype={"partition": str})
    assert list(table.columns) == [
        "setup", "partition", "arm", "learner", "mode", "K", "run", "early_gain", "final_gain",
        "trials_to_plateau", "plateau_censored", "steps_to_plateau",
        "communication_per_real_step",
    ]  # fmt: skip
    table["partition"] = table["partition"].fillna("")
    for c in (4, 5, 6):
        part = table[table["partition"] == f"case{c}"]
        assert list(dict.fromkeys(part["arm"])) == ["q-none", "kshare-none", *A_ARMS]
    b = table[table["setup"] == "b"]
    assert list(dict.fromkeys(b["arm"])) == list(B_ARMS) and (b["partition"] == "").all()
    assert len(table) == 2 * (3 * 5 + len(B_ARMS))
    assert (table.loc[table["mode"] == "none", "communication_per_real_step"] == 0).all()
    shared = table[table["mode"].isin(["experience", "model"])]
    group = shared["partition"].map({"case4": 1, "case5": 3, "case6": 7, "": 3})
    assert np.allclose(shared["communication_per_real_step"], group)  # to each other member
    assert (root / "what_to_share.png").stat().st_size > 5_000
    text = (root / "WHAT_TO_SHARE.md").read_text()
    assert text.startswith(WHAT_TO_SHARE_HEADING)
    assert "![what to share](./what_to_share.png)" in text
    reading = [line for line in printed.splitlines() if line.startswith("- ")]
    assert reading[0] == NO_MODEL_LINE and len(reading) == 1 + 4 * (4 + 4)
    assert all(line in text for line in reading)
    page = report.render_report(out, optimality=False).read_text()
    assert WHAT_TO_SHARE_HEADING in page and reading[-1] in page
    assert (out / "figures" / "what_to_share.png").stat().st_size > 5_000
