"""Building and training DQN configs (issue #7); the learner itself is the plug-in
trainers/plugins/dqn.py, run by the one engine (trainers/engine.py) and driver
(trainers/run.py), and the experiment is trainers/dqn_experiment.py.

The config is trainers.config.TrainConfig with learner "dqn" and its `dqn` settings
(trainers.config.DQNSettings); `dqn_config(**fields)` builds one.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from trainers.checkpoint import Checkpointing
from trainers.config import DQNSettings, ResolvedConfig, TrainConfig

DQN_FIELDS = frozenset(f.name for f in dataclasses.fields(DQNSettings))


def dqn_config(**fields) -> ResolvedConfig:
    """A resolved config for the DQN learner; DQNSettings fields may be given flat.

    The DQN learner has no config class of its own: it reads the TrainConfig fields every
    learner shares (world, budget, p, gamma, eta, epsilon, H, step cap, model slots) and its
    network settings from `cfg.dqn` (trainers.config.DQNSettings).

    Examples:
        >>> dqn_config(case=6, runs=2, hidden=(32,)).dqn.hidden
        (32,)
    """
    net = {k: fields.pop(k) for k in list(fields) if k in DQN_FIELDS}
    if net:
        fields["dqn"] = dataclasses.replace(fields.get("dqn", DQNSettings()), **net)
    return TrainConfig(**{"learner": "dqn", **fields}).resolved()


def train_dqn(
    cfg: ResolvedConfig,
    out: str | Path,
    progress: bool = False,
    checkpoints: Checkpointing | None = None,
) -> Path:
    """Train one DQN config and write its run folder (docs/run_folder.md); returns the folder.

    The one driver (`trainers.run.train_many`) with the DQN plug-in: a checkpoint in
    `checkpoints.folder` is written while training and resumed when it is there.

    Examples:
        >>> train_dqn(dqn_config(map="maze9", agents="0,0:8,8", runs=1, trials=2),
        ...           "/tmp/dqn")  # doctest: +SKIP
    """
    from trainers.run import make_folder, train_many

    out = Path(out)
    make_folder(out)
    train_many([cfg], [out], progress, desc=cfg.label(), checkpoints=checkpoints)
    return out
