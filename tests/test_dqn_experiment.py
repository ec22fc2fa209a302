"""The DQN experiment (`trainers.studies.dqn_experiment`) and its report
(`kshare_torch.report.dqn_experiment`): the sharing verdicts, DQN.md and its figure, the
puddle25 configs."""

import numpy as np
import pytest

from trainers.config import ConfigError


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


def test_the_experiment_writes_dqn_md_with_the_sharing_verdicts_and_a_figure(tmp_path):
    from kshare_torch.report.dqn_experiment import dqn_report
    from trainers.studies.dqn_experiment import dqn_experiment

    report = dqn_experiment(runs=2, trials=3, out=tmp_path, step_cap=20, hidden=(8,))
    text = report.read_text()
    assert "### Sharing" in text and "dqn_shared vs dqn_model" in text
    assert "95% paired bootstrap" in text and "![learning curves](dqn_gain.png)" in text
    assert (tmp_path / "dqn_gain.png").stat().st_size > 10_000
    assert dqn_report(tmp_path).read_text() == text  # the report is rebuilt from the folders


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
