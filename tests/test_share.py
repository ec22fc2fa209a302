"""What a group shares (`--share`, kshare_torch/learners/teams.py): the experience mode's
update by hand, the q mode's average and its period, the refusals, groups of one, the
communication count, and both engines byte-identical on every mode."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from envs.world import GOAL_REWARD
from kshare_torch.learners.base import Step
from trainers.config import ConfigError, TrainConfig
from trainers.engine import Batch
from trainers.fused import FusedEngine
from trainers.run import train_many

PAIR = dict(agents="2,2:22,22;22,22:2,2", groups="all", runs=1, trials=2, step_cap=50)
"""Two agents with different goals in one group."""
ONE_TASK = dict(agents="one_task4", groups="1,2;3,4", runs=2, trials=3, step_cap=100, seed=3)
"""Four agents with one task, in two groups of two."""


def _step(x, a, s_next, goal_reward, common, real) -> Step:
    t = torch.tensor
    real = t(real)
    rewards = torch.stack([t(goal_reward), t(common)], 1).float()
    return Step(t(x), t(a), None, None, real, t(s_next), rewards, rewards.sum(1), None, None)


def test_experience_gives_each_member_the_others_transition_with_its_own_task_reward():
    cfg = TrainConfig(learner="q", share="experience", alpha=0.5, gamma=0.9, **PAIR).resolved()
    batch = Batch([cfg])
    S, q = batch.n_states, batch.learner.q
    # Agent 0 already knows state 7 as its goal; agent 1 bootstraps from its Q at state 9.
    batch.known_goal[0 * S + 7] = True
    q[1, 9] = torch.tensor([1.0, 4.0, 2.0, -3.0])
    q[0, 3, 2], q[1, 5, 1] = 10.0, 6.0
    # Agent 0 steps (5, 1) -> 9 with a puddle reward of -2; agent 1 steps (3, 2) -> 7 with -1.
    step = _step([5, 3], [1, 2], [9, 7], [0.0, 0.0], [-2.0, -1.0], [True, True])
    batch.teams.after_tick(batch.learner, batch.known_goal, batch.state, step, 1)
    # Agent 0 takes agent 1's step as its own: s' = 7 is its known goal, so its task reward
    # is the goal's and there is no bootstrap; the common reward is what agent 1 got.
    assert q[0, 3, 2] == 0.5 * 10.0 + 0.5 * (GOAL_REWARD - 1.0)
    # Agent 1 takes agent 0's: 9 is no goal of agent 1's, so the task part is 0.
    f32 = torch.tensor  # float32, as the tables compute
    assert q[1, 5, 1] == f32(0.5) * 6.0 + f32(0.5) * (f32(-2.0) + f32(0.9) * 4.0)
    # Nothing else moved: a member's own step is its own update (part 5), not sent to itself.
    assert int((q != 0).sum()) == 2 + 4  # the two entries and agent 1's row 9


def test_experience_takes_only_real_steps():
    cfg = TrainConfig(learner="q", share="experience", **PAIR).resolved()
    batch = Batch([cfg])
    before = batch.learner.q.clone()
    step = _step([5, 3], [1, 2], [9, 7], [0.0, 0.0], [-2.0, -1.0], [False, False])
    batch.teams.after_tick(batch.learner, batch.known_goal, batch.state, step, 1)
    assert torch.equal(batch.learner.q, before)


def _one_task_batch(every: int) -> Batch:
    return Batch([TrainConfig(learner="q", share="q", share_every=every, **ONE_TASK).resolved()])


def test_q_replaces_a_teams_tables_by_their_mean_every_k_ticks():
    batch = _one_task_batch(every=3)
    q, teams = batch.learner.q, batch.teams
    q[0, 4, 1], q[1, 4, 1] = 1.0, 2.0  # team 0 (rows 0, 1) differs at one entry
    q[0, 6, 0] = q[1, 6, 0] = 0.1  # ... and agrees at another
    q[2, 4, 1] = 5.0  # team 1 (rows 2, 3)
    every_row = batch.state
    for tick in (1, 2):  # not a multiple of K: nothing happens
        teams.after_tick(batch.learner, batch.known_goal, every_row, None, tick)
        assert q[0, 4, 1] == 1.0 and q[1, 4, 1] == 2.0
    teams.after_tick(batch.learner, batch.known_goal, every_row, None, 3)
    assert q[0, 4, 1] == q[1, 4, 1] == 1.5
    assert q[2, 4, 1] == q[3, 4, 1] == 2.5
    assert q[0, 6, 0] == q[1, 6, 0] == torch.tensor(0.1)  # an entry they agree on stays
    assert torch.equal(q[4], q[6]) and torch.equal(q[5], q[7])  # run 2: untouched zeros
    # The entries sent: one per member and average where the members differed.
    assert teams.entries.tolist() == [1, 1, 0, 0]


def test_q_averages_only_the_teams_with_a_member_that_acted():
    batch = _one_task_batch(every=1)
    q = batch.learner.q
    q[0, 4, 1], q[2, 4, 1] = 1.0, 5.0
    batch.state["active"][:2] = False  # team 0 has finished
    batch.teams.after_tick(batch.learner, batch.known_goal, batch.state, None, 1)
    assert q[0, 4, 1] == 1.0 and q[1, 4, 1] == 0.0
    assert q[2, 4, 1] == q[3, 4, 1] == 2.5


@pytest.mark.parametrize(
    "fields, message",
    [
        (dict(case=6, share="q"), "have different goals"),
        (dict(case=6, learner="dyna", share="experience"), "--learner q or kshare"),
        (dict(case=6, share="experience", share_every=5), "experience is shared every tick"),
        (dict(case=6, share="experience", backup="expected"), "--learner q or kshare"),
        (dict(agents="one_task4", groups="all", share="q", share_every=0), "must be >= 1"),
    ],
)
def test_modes_that_do_not_apply_are_refused_in_one_line(fields, message):
    with pytest.raises(ConfigError, match=message) as err:
        TrainConfig(**fields).resolved()
    assert "\n" not in str(err.value)


def test_q_is_allowed_for_groups_whose_members_share_a_goal():
    # Case 7: two agents with one task; Table 1's agents alone (groups none) share nothing.
    assert TrainConfig(case=7, share="q").resolved().share == "q"
    assert TrainConfig(case=3, share="q").resolved().share == "q"


def _files(cfgs, root, workers=1):
    names = [str(i) for i in range(len(cfgs))]
    train_many(cfgs, [root / n for n in names], progress=False, workers=workers)
    return [((root / n / "trials.csv").read_bytes(), (root / n / "final.pt").read_bytes())
            for n in names]  # fmt: skip


def test_groups_of_one_are_unchanged_by_every_mode(tmp_path):
    base = [TrainConfig(case=c, runs=2, trials=3, step_cap=100, seed=5, engine="fused")
            for c in (1, 3)]  # fmt: skip
    for mode in ("experience", "q"):
        cfgs = [dataclasses.replace(c, share=mode).resolved() for c in base]
        assert _files(cfgs, tmp_path / mode) == _files(
            [c.resolved() for c in base], tmp_path / f"{mode}-model"
        )


MODES = {
    "q-experience": dict(case=5, learner="q", share="experience"),
    "kshare-experience": dict(case=5, share="experience"),
    "q-q": dict(learner="q", share="q", share_every=3),
    "kshare-q": dict(share="q", share_every=2),
}


@pytest.mark.parametrize("name", list(MODES))
def test_both_engines_write_byte_identical_folders_on_every_mode(tmp_path, name):
    fields = dict(ONE_TASK, runs=1, trials=2, p=0.2) if "case" not in MODES[name] else {}
    cfg = TrainConfig(**{**dict(runs=1, trials=2, step_cap=100, seed=2, p=0.2), **fields},
                      **MODES[name])  # fmt: skip
    files = {e: _files([dataclasses.replace(cfg, engine=e).resolved()], tmp_path / e)
             for e in ("torch", "fused")}  # fmt: skip
    assert files["torch"] == files["fused"]


def test_the_communication_count_agrees_on_both_engines_and_with_the_real_steps():
    cfg = TrainConfig(share="q", share_every=2, **dict(ONE_TASK, runs=1, trials=2, p=0.2))
    summaries = {}
    for engine in ("torch", "fused"):
        batch = Batch([dataclasses.replace(cfg, engine=engine).resolved()])
        FusedEngine(batch, threads=1).run() if engine == "fused" else batch.run()
        cols, _ = batch.member_results(batch.members[0])
        summaries[engine] = batch.summary(batch.members[0], cols, 0.0)["communication"]
    assert summaries["torch"] == summaries["fused"]
    q_mode = summaries["fused"]
    assert q_mode["unit"] == "table entries" and q_mode["sent"] == q_mode["received"]
    assert sum(q_mode["sent"][0]) > 0
    # The model: each real transition goes to every other member of the group.
    batch = Batch([TrainConfig(case=5, runs=1, trials=2, step_cap=60, p=0.5).resolved()])
    FusedEngine(batch, threads=1).run()
    cols, _ = batch.member_results(batch.members[0])
    model = batch.summary(batch.members[0], cols, 0.0)["communication"]
    steps = cols["steps"].sum(1).long().tolist()  # [A] real steps (one run)
    assert model["sent"][0] == [s * 3 for s in steps]  # two groups of four
    groups = batch.members[0].cfg.group_ids
    assert model["received"][0] == [
        sum(steps[b] for b in range(8) if groups[b] == groups[a] and b != a) for a in range(8)
    ]
    assert model["sent_per_real_step"] == 3.0
