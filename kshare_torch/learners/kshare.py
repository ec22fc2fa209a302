"""The proposed method (SPEC 3), and Q-learning as its rows without a model.

Q-values: one table [N, S, 4]. Real rows update it with the real reward (eq. 1); imaginary
rows with a sample of their group's model (eq. 16: s' ~ P_hat, reward sum_k R_hat_k). The
model (kshare_torch.model.counts) is shared by the members of a group and learns from real
steps only. A batch may mix Q-learning configs in: their rows have p = 1 (always real) and
never write the model. The step size is alpha, or alpha_n(s, a) under `--alpha-schedule
visits` (kshare_torch/learners/schedule.py).

Both engines: the torch methods of `KShare`, and the compiled pieces registered for
`KShareTables` below (the fused engine's kernel calls them at the same parts of the tick).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from numba import njit

from envs.world import COMMON_KINDS
from kshare_torch.compiled import numpy_view, piece
from kshare_torch.learners import base, teams
from kshare_torch.learners.base import QTable, QTables, Step
from kshare_torch.learners.schedule import VisitsStepSize
from kshare_torch.model.counts import (
    DenseModel,
    NoModel,
    SlotModel,
    count_tables,
    has_model,
    load_tables,
    model_apply,
    model_coverage,
    model_record,
    model_sample,
    model_scratch,
    pair_index,
)
from kshare_torch.model.delay import CatchUp, Pending, delayed_tables
from kshare_torch.model.ranks import RankSharing, whole_alone


def reward_kinds(device) -> tuple[torch.Tensor, torch.Tensor]:
    """The columns of the world's rewards the group model shares, and the task's own."""
    common = [i for i, c in enumerate(COMMON_KINDS) if c]
    task = [i for i, c in enumerate(COMMON_KINDS) if not c]
    return torch.tensor(common, device=device), torch.tensor(task, device=device)


class KShare(QTable):
    def __init__(self, batch):
        super().__init__(batch)
        self._init_model(batch, batch.any_uses_model)
        cfg = batch.cfg
        if cfg.alpha_schedule == "visits":
            self.step_size = VisitsStepSize(
                cfg.alpha, cfg.alpha_power, self.q.numel(), batch.device
            )

    def _init_model(self, batch, wanted: bool) -> None:
        """The group model (when `wanted`), the reward kinds it splits, and `imagines`."""
        cfg = batch.cfg
        self._common_idx, self._task_idx = reward_kinds(batch.device)
        self.group = batch.group  # [N] every row's group, for row_state and export
        self.model = None
        if wanted:
            args = (
                self.group,
                batch.n_states,
                batch.valid_pairs,
                cfg.eta,
                len(self._common_idx),
                len(self._task_idx),
            )
            self.model = (
                SlotModel(*args, slots=cfg.model_slots)
                if cfg.model == "slot"
                else DenseModel(*args)
            )
        self.imagines = self.model is not None
        self.pending = None  # sharing every K > 1 ticks: each agent's rows since the exchange
        self.catch_up = None  # the fused engine's exchanges for groups that have finished
        self.ranks = None  # the fused engine's exchanges when the rows live in several processes
        self.cur = 0
        """Entries each agent has pending (the ticks since the last exchange)."""
        if self.model is not None and cfg.share_every > 1 and cfg.share == "model":
            self.pending = Pending(cfg.share_every, self.model)

    def row_state(self) -> dict[str, torch.Tensor]:
        if self.model is None:
            return {}
        out = {"pair_base": self.model.pair_base(self.group)}
        if self.pending is not None:  # agents alone in their group share with no one
            out["alone"] = torch.bincount(self.group).index_select(0, self.group) == 1
        return out

    def imagine(self, state, qi, u):
        """The rows' imaginary steps from their group's model, or their own view of it when
        it is shared every K ticks (compiled twin: `group_model_imagine`)."""
        # qi - row4 = s * 4 + a; the model's pair index of the row's group.
        pair = state["pair_base"] + (qi - state["row4"])
        if self.cur:  # the agent's view: the last exchange's model and its own rows since
            return self.pending.sample(self.model, self.cur, state["row"], pair, qi, u), pair
        return self.model.sample_pairs(pair, qi, u), pair

    def learn(self, state, step: Step):
        """Eq. 1 on real rows, eq. 16 on imaginary ones (the model's sample), both by the
        target rule (`target`) and the step size (compiled twin: `_learn`)."""
        if step.dream is None:  # no model: every acting row is real
            reward, s_next, stop, valid = step.r_real, step.s_real, step.term, step.real_act
        else:
            sample, real = step.dream[0], step.real
            reward = torch.where(real, step.r_real, sample.reward)
            s_next = torch.where(real, step.s_real, sample.s_next)
            stop = torch.where(real, step.term, step.stop_im)
            valid = step.real_act | step.imag_ok
        self.update(step.qi, self.target(state, reward, s_next, stop, step), valid)
        return None

    def observe(self, state, step: Step) -> None:
        """The real rows' transitions into the group model, or its pending rows (compiled
        twin: `group_model_observe`, with the model's `tick_end`)."""
        if self.model is None:
            return
        sample, pair = step.dream
        r_common = step.rewards.index_select(1, self._common_idx)
        r_task = step.rewards.index_select(1, self._task_idx)
        valid = step.real_act & state["uses_model"]
        if self.pending is None:
            self._apply(state, pair, step.qi, step.s_real, r_common, r_task, valid, sample.succ)
            return
        # Sharing every K ticks: rows of agents alone in their group enter the model now,
        # the others' wait in `pending` for the exchange after the K-th tick.
        alone = state["alone"]
        self._apply(state, pair, step.qi, step.s_real, r_common, r_task, valid & alone, None)
        self.pending.record(self.cur, self.model, state["row"], pair, step.qi, step.s_real,
                            r_common, r_task, valid & ~alone)  # fmt: skip
        self.cur += 1
        if self.cur == self.pending.K:
            if self.exchange.distributed:
                self.pending.gather(self.exchange)
            self.pending.flush(self.model)
            self.cur = 0

    def _apply(self, state, pair, agent_pair, s_next, r_common, r_task, valid, succ) -> None:
        """The model update from this tick's rows (succ: the sample's, to save a lookup)."""
        if not self.exchange.distributed:
            self.model.observe_pairs(pair, agent_pair, s_next, r_common, r_task, valid, succ=succ)
            return
        # Rows in several processes: every process applies every row's transition of this
        # tick, in batch-row order, to its replica of the models (the same order as one
        # process), so the replicas agree bit for bit.
        mine = torch.cat(
            [
                torch.stack([pair, agent_pair, s_next, valid], 1).double(),
                r_common.double(),
                r_task.double(),
            ],
            1,
        )
        every = self.exchange.observed(state["row"], mine)
        kc = r_common.shape[1]
        self.model.observe_pairs(
            every[:, 0].long(),
            every[:, 1].long(),
            every[:, 2].long(),
            every[:, 4 : 4 + kc].float(),
            every[:, 4 + kc :].float(),
            every[:, 3] != 0,
        )

    def coverage(self, state):
        """[n] the share of pairs each row's model has seen (compiled twin:
        `group_model_coverage`)."""
        if self.model is None:
            return 0.0
        if self.cur:
            return self.pending.coverage(self.model, self.cur, state["row"], state["group"])
        return self.model.coverage(state["group"])

    def gather_replicas(self, owner: torch.Tensor) -> None:
        if self.ranks is not None:
            whole_alone(self.model, self.ranks.alone, owner, self.exchange)

    def check(self) -> None:
        if self.model is not None and hasattr(self.model, "check"):
            self.model.check()

    def export(self, m, state) -> dict:
        # Q-learning configs batched with the proposed method's have rows, not a model.
        model = self._member_model(m) if m.imagines else {}
        return {"q": self.member_q(m), **self.member_snapshots(m), "model": model}

    def _member_model(self, m) -> dict[str, torch.Tensor]:
        md = self.model
        if md is None:
            return {}
        R, A, S = m.cfg.runs, m.n_agents, self.n_states
        G = m.n_groups
        g0, g1 = m.group_offset * S * 4, (m.group_offset + R * G) * S * 4
        a0, a1 = m.start * S * 4, m.stop * S * 4
        w = md.n_successors
        # clone: a view would save the whole batch's table (every member and the dummy row
        # the torch engine writes to) into this member's final.pt.
        out = {
            "common_reward": md.common[g0 * w : g1 * w].view(R, G, S, 4, w, -1).cpu().clone(),
            "task_reward": md.task[a0 * w : a1 * w].view(R, A, S, 4, w, -1).cpu().clone(),
            "group": self.group[m.start : m.stop].view(R, A).cpu()
            - m.group_offset
            - torch.arange(R)[:, None] * G,
        }
        if isinstance(md, SlotModel):
            out["successor"] = md.successor[g0:g1].view(R, G, S, 4, w).to(torch.int32).cpu()
        out["count"] = md.count[g0 * w : g1 * w].view(R, G, S, 4, w).to(torch.int32).cpu()
        return out

    def state_dict(self) -> dict:
        out = self.table_state()
        if self.model is not None:
            out["model"] = self.model.state_dict()
        if self.pending is not None:
            out["pending"] = {**self.pending.state_dict(), "cur": torch.tensor(self.cur)}
        return out

    def load_state_dict(self, state: dict) -> None:
        self.load_q(state)
        if self.model is not None:
            self.model.load_state_dict(state["model"])
        if self.pending is not None:
            load_tables(self.pending.state_dict(), state["pending"])
            self.cur = int(state["pending"]["cur"])
            self.pending.rebuild(self.model, self.cur)

    # --- the fused engine --------------------------------------------------------------

    def model_tables(self, state, tick: int):
        """The kernel's view of the group model: none, the slot or dense tables, the slot
        model shared every K ticks (its pending rows), or a rank's replica of it."""
        if self.model is None:
            return NoModel(np.float32(0.0))
        if self.exchange.distributed:
            if self.ranks is None:  # K = 1 too: the other ranks' rows arrive at the exchange
                pending = self.pending or Pending(1, self.model)
                alone = torch.bincount(self.group).index_select(0, self.group) == 1
                self.ranks = RankSharing(pending, self.model, alone, self.exchange)
            return self.ranks.kernel_tables(tick)
        if self.pending is not None:
            return delayed_tables(self.pending, self.model, state["alone"])
        return count_tables(self.model)

    def kernel_tables(self, state, tick: int) -> KShareTables:
        return KShareTables(
            self.q_tables(), self.model_tables(state, tick), numpy_view(state["uses_model"])
        )

    def kernel_blocks(self) -> np.ndarray:
        if self.model is None:
            return np.arange(self.n_rows)
        return self.group.numpy()  # a group's rows share its model: one block

    def kernel_ticks(self, tick: int, n_ticks: int) -> int:
        if self.ranks is not None:  # up to the period's end: the exchange is the host's
            return min(n_ticks, self.ranks.K - tick % self.ranks.K)
        return n_ticks

    def after_kernel(self, state, call) -> bool:
        if self.ranks is not None:
            # Every rank exchanges every row at every period's end, finished groups too (so
            # there is nothing to catch up).
            if call.tick % self.ranks.K == 0:
                self.ranks.exchange_at(call.tick, call.order, call.blocks, call.coverage,
                                       call.trials_done)  # fmt: skip
            self.cur = call.tick % self.ranks.K if self.pending is not None else 0
            return False
        if self.pending is not None:
            if self.catch_up is None:
                self.catch_up = CatchUp(self.pending, call.block_rows, call.tick0)
            self.cur = self.catch_up(self.model, state["active"], call)
        return False


# --- the compiled pieces (the fused engine's kernel, trainers/fused/kernel.py) ---------------

COMMON_KIND = COMMON_KINDS.index(True)
TASK_KIND = COMMON_KINDS.index(False)
"""The world's reward kinds (envs.world.REWARD_KINDS order) the group model shares, and the
task's own (one of each: `reward_kinds` has the torch engine's columns)."""


class KShareTables(NamedTuple):
    """`KShare.kernel_tables()`."""

    q: QTables
    model: NamedTuple
    """NoModel, SlotTables, DenseTables or DelayedTables (kshare_torch.model)."""
    uses_model: np.ndarray
    """[N] bool: the row writes its group's model (Q-learning rows in the batch do not)."""


@piece
def pair_of(L, n, x, a):
    """Row n's pair index (x, a) in its group's model (`KShare.imagine`'s `pair`)."""
    return pair_index(L.model, n, x, a)


base.values.register(KShareTables)(base.tabular_values)
base.learn.register(KShareTables)(base.tabular_learn)
base.target.register(KShareTables)(base.tabular_target)
base.state_value.register(KShareTables)(base.tabular_state_value)
base.trial_end.register(KShareTables)(base.tabular_trial_end)
teams.average_team.register(KShareTables)(teams.tabular_average)


# The group model's parts, for any tables with `model` and `uses_model` fields (the DQN
# learner's too).


@piece
def group_model_imagine(L, W, n, tick, x, a, qi, u):
    """`KShare.imagine` of row n."""
    return model_sample(L.model, W, n, tick, pair_of(L, n, x, a), qi, u)


@piece
def group_model_observe(L, W, n, tick, x, a, qi, s_next, rewards):
    """`KShare.observe` of row n (the model's part waits for the tick's end)."""
    if has_model(L.model) and L.uses_model[n]:
        pair = pair_of(L, n, x, a)
        r_common, r_task = rewards[COMMON_KIND], rewards[TASK_KIND]
        model_record(L.model, W, n, tick, pair, qi, s_next, r_common, r_task)


@piece
def group_model_tick_end(L, W, rows, tick):
    model_apply(L.model, W, rows, tick)


@piece
def group_model_coverage(L, W, n, tick):
    """`KShare.coverage` of row n."""
    return model_coverage(L.model, W, n, tick)


@njit
def group_model_scratch(L, n_rows):
    return model_scratch(L.model, n_rows)


@piece
def group_model_imagines(L):
    return has_model(L.model)


base.imagines.register(KShareTables)(group_model_imagines)
base.imagine.register(KShareTables)(group_model_imagine)
base.observe.register(KShareTables)(group_model_observe)
base.tick_end.register(KShareTables)(group_model_tick_end)
base.coverage.register(KShareTables)(group_model_coverage)
base.scratch.register(KShareTables)(group_model_scratch)
