"""The proposed method with an exploration bonus on its planning reward (`--kappa`)."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from kshare_torch.learners.registry import name_of
from trainers.config import TrainConfig
from trainers.engine import Batch
from trainers.run import train_many

MAZE = dict(map="maze9", agents="0,0:8,8;8,8:0,0;0,8:8,0", runs=2, trials=3, step_cap=300,
            seed=5, p=0.5)  # fmt: skip


def test_kappa_zero_is_the_proposed_method_and_kappa_above_it_the_bonus_reading():
    assert name_of(TrainConfig(case=6).resolved()) == "kshare"
    assert name_of(TrainConfig(case=6, kappa=0.0).resolved()) == "kshare"
    assert name_of(TrainConfig(case=6, kappa=0.1).resolved()) == "kshare-bonus"


def test_an_imaginary_reward_is_the_models_plus_kappa_sqrt_tau():
    cfg = TrainConfig(kappa=0.3, groups="all", **MAZE).resolved()
    batch = Batch([cfg])
    for _ in range(40):
        batch.step()
    learner, st = batch.learner, batch.state
    # Every row imagines from (x, a) = its state's action 0: compare with the model alone.
    qi = st["row4"] + st["s"] * 4
    u = torch.full((batch.n_rows,), 0.5)
    sample, _ = learner.imagine(st, qi, u)
    plain, _ = super(type(learner), learner).imagine(st, qi, u)
    tau = (learner.n_real[st["row"]] - learner.last_tried[qi]).numpy()
    assert (learner.n_real == st["real_steps"]).all()  # tau's clock is the real steps
    root = np.sqrt(tau.astype(np.float64)).astype(np.float32)  # correctly rounded
    expected = plain.reward + torch.from_numpy(np.float32(0.3) * root)
    assert torch.equal(sample.reward, expected)
    assert (tau > 0).any() and torch.equal(sample.s_next, plain.s_next)


def test_it_writes_byte_identical_files_on_both_engines(tmp_path):
    base = {
        "group_step": TrainConfig(kappa=0.5, groups="all", **MAZE),
        "alone_trial_every7": TrainConfig(
            kappa=0.5, groups="1;2,3", mode="trial", share_every=7, **MAZE
        ),  # fmt: skip
    }
    for engine in ("torch", "fused"):
        cfgs = [dataclasses.replace(c, engine=engine).resolved() for c in base.values()]
        assert all(name_of(c) == "kshare-bonus" for c in cfgs)
        train_many(cfgs, [tmp_path / engine / n for n in base], progress=False)
    for n in base:
        for file in ("trials.csv", "final.pt"):
            a, b = (tmp_path / e / n / file for e in ("torch", "fused"))
            assert a.read_bytes() == b.read_bytes(), f"{n}/{file}"
