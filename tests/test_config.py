"""The resolved config: presets filled, fields checked, agents and groups parsed once."""

from __future__ import annotations

import dataclasses
import json
import pickle

import pytest

from envs.agents import TABLE1
from trainers.config import (
    ConfigError,
    DQNSettings,
    ResolvedConfig,
    TrainConfig,
    config_dict,
    config_from_dict,
)
from trainers.engine import Batch


def test_resolving_fills_the_preset_and_parses_the_agents_and_groups_once():
    cfg = TrainConfig(case=4, runs=2, trials=40).resolved()
    assert isinstance(cfg, ResolvedConfig) and isinstance(cfg, TrainConfig)
    assert (cfg.learner, cfg.agents, cfg.groups) == ("kshare", "table1", "1,2;3,4;5,6;7,8")
    assert cfg.engine == "fused" and cfg.snapshot_trials == (2, 8, 40)
    assert cfg.specs == TABLE1 and cfg.n_agents == 8
    assert cfg.group_ids == (0, 0, 1, 1, 2, 2, 3, 3)
    assert cfg.agent_specs() is cfg.specs and cfg.group_index() == list(cfg.group_ids)


def test_resolving_a_resolved_config_returns_it():
    cfg = TrainConfig(learner="q", map="maze9", agents="0,0:8,8;8,8:0,0").resolved()
    assert cfg.resolved() is cfg
    assert cfg.specs == (((0, 0), (8, 8)), ((8, 8), (0, 0))) and cfg.group_ids == (0, 1)


def test_the_parsed_fields_stay_out_of_config_dict_repr_and_equality():
    cfg = TrainConfig(case=6, runs=2, trials=5).resolved()
    data = config_dict(cfg)
    assert "specs" not in data and "group_ids" not in data
    # Every field, except the DQN learner's settings and the options that are off.
    off = {"dqn", "kappa", "theta", "world_change", "real_steps", "share"}
    assert list(data) == [f.name for f in dataclasses.fields(TrainConfig) if f.name not in off]
    changed = TrainConfig(case=6, kappa=0.2, world_change=("9:puddle25",), real_steps=50)
    data = config_dict(changed.resolved())
    assert (data["kappa"], data["world_change"], data["real_steps"]) == (0.2, ["9:puddle25"], 50)
    assert config_from_dict(json.loads(json.dumps(data))).resolved() == changed.resolved()
    data = config_dict(cfg)
    assert "specs=" not in repr(cfg)
    back = config_from_dict(json.loads(json.dumps(data))).resolved()
    assert back == cfg and hash(back) == hash(cfg) and back.group_ids == cfg.group_ids
    copy = pickle.loads(pickle.dumps(cfg))  # lanes send configs to worker processes
    assert copy == cfg and copy.specs == cfg.specs


def test_replace_checks_and_parses_again():
    cfg = TrainConfig(case=6, runs=1, trials=5).resolved()
    alone = dataclasses.replace(cfg, groups="none")
    assert isinstance(alone, ResolvedConfig) and alone.group_ids == tuple(range(8))
    assert dataclasses.replace(cfg, engine="auto").engine == "fused"
    with pytest.raises(ConfigError, match="--groups '1,9'"):
        dataclasses.replace(cfg, groups="1,9")
    with pytest.raises(ConfigError, match="--alpha 0"):
        dataclasses.replace(cfg, alpha=0.0)


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"agents": "nowhere"}, "--agents"),
        ({"groups": "1,2"}, "are in no group"),
        ({"case": 2, "learner": "dqn"}, "Dyna-Q has no DQN variant"),
        (
            {"learner": "dqn", "engine": "fused", "dqn": DQNSettings(encoding="xy")},
            "--engine fused --learner dqn",
        ),
    ],
)
def test_a_bad_field_fails_when_resolving(fields, message):
    with pytest.raises(ConfigError, match=message):
        TrainConfig(**fields).resolved()


def test_the_batches_take_resolved_configs_only():
    with pytest.raises(TypeError, match="resolved"):
        Batch([TrainConfig(case=3, runs=1, trials=2)])
