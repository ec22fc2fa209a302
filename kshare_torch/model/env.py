"""A group's learned model (eqs. 2-14) as a batched TorchRL environment.

`ModelEnv` steps B imaginary rollouts in one sharing group's model: s' ~ P_hat(s, a, .) and
reward = sum_k R_hat_k(s, a, s') (the group's common kinds plus one member agent's task kinds),
drawn by the engine's own `SlotModel.sample_pairs` / `DenseModel.sample_pairs`, so an env
step is exactly an imaginary step of the trainer for the same uniform. Any TorchRL agent
can then roll out in the learned shared model.

Two sources:
- `ModelEnv.from_run(folder, run, group, agent)`: a run folder (its final.pt `model` tables,
  docs/run_folder.md), rebuilt into a one-group model.
- `ModelEnv.from_batch(batch, member, run, group, agent)`: a live `trainers.engine.Batch`,
  reading its model in place (the env sees the model as training goes on).

Examples:
    >>> env = ModelEnv.from_run("results/case6", run=0, agent=0, batch_size=256)  # doctest: +SKIP
    >>> td = env.rollout(50, break_when_any_done=False)                          # doctest: +SKIP
    >>> td["next", "unobserved"].shape                                            # doctest: +SKIP
    torch.Size([256, 50, 1])
"""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from envs import agent_tensors
from kshare_torch.model.counts import N_ACTIONS, DenseModel, SlotModel
from kshare_torch.runs import Run, load_run


def _member_of(groups: list[int], group: int | None, agent: int | None) -> tuple[int, int]:
    """(group, agent) from either or both; the agent must belong to the group."""
    if agent is None:
        if group is None:
            group = 0
        members = [i for i, g in enumerate(groups) if g == group]
        if not members:
            raise ValueError(f"group {group}: no agent is in it (groups {groups})")
        agent = members[0]
    if not 0 <= agent < len(groups):
        raise ValueError(f"agent {agent}: out of range (the run has {len(groups)} agents)")
    if group is None:
        group = groups[agent]
    if groups[agent] != group:
        raise ValueError(
            f"agent {agent} is in group {groups[agent]}, not {group}: the task "
            "reward must come from a member of the group"
        )
    return group, agent


class ModelEnv(EnvBase):
    """B parallel imaginary rollouts in one group's learned model.

    Keys (shapes with B = batch_size):
        observation [B] long: the state index s = y * width + x.
        step_count [B, 1] long: steps taken in the current rollout.
        unobserved [B, 1] bool: the step's (s, a) pair has no observation in the model, so
            there is nothing to imagine. That step keeps s' = s, pays reward 0 and ends the
            rollout (done and truncated True, terminated False). Declared in the
            observation spec (where TorchRL keeps extra step outputs); False after a reset.
        action [B] long: 0 up, 1 down, 2 left, 3 right.
        reward [B, 1] float32: sum_k R_hat_k(s, a, s'), as `SlotModel.sample` gives it.
        done / terminated / truncated [B, 1] bool: terminated when s' is the agent's goal;
            truncated when step_count reaches `horizon` or at an unobserved pair.

    A ``"_reset"`` mask [B, 1] given to `reset` resets only the masked entries; a ``"start"``
    [B] long entry in the tensordict given to `reset` starts those rollouts there instead
    of at `start`. The uniforms of the draws come from the env's own generator (`set_seed`).

    Args:
        model: a SlotModel or DenseModel.  n_states: S.
        pair_base: the group's first pair index in the model ((g * S) * 4).
        agent_base: the agent's first agent-pair index ((row * S) * 4), for the task kinds.
        start, goal: state indices of the rollouts' start and of the agent's goal.
        horizon: steps after which a rollout is truncated.
        batch_size: B.  seed: seeds the generator (None: a random seed).
    """

    def __init__(
        self,
        model: SlotModel | DenseModel,
        n_states: int,
        pair_base: int,
        agent_base: int,
        start: int,
        goal: int,
        horizon: int = 50,
        batch_size: int = 1,
        seed: int | None = None,
    ):
        device = model.count.device
        super().__init__(device=device, batch_size=torch.Size([batch_size]))
        if horizon < 1:
            raise ValueError(f"horizon {horizon}: must be >= 1")
        self.model = model
        self.n_states = n_states
        self.pair_base = int(pair_base)
        self.agent_base = int(agent_base)
        self.start = int(start)
        self.goal = int(goal)
        self.horizon = int(horizon)
        self.rng = torch.Generator(device=device)
        shape = self.batch_size
        self.observation_spec = Composite(
            observation=Categorical(n_states, shape=shape, dtype=torch.long),
            step_count=Bounded(0, self.horizon, shape=(*shape, 1), dtype=torch.long),
            unobserved=Categorical(2, shape=(*shape, 1), dtype=torch.bool),
            shape=shape,
        )
        self.action_spec = Categorical(N_ACTIONS, shape=shape, dtype=torch.long)
        self.reward_spec = Unbounded(shape=(*shape, 1), dtype=torch.float32)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*shape, 1), dtype=torch.bool),
            terminated=Categorical(2, shape=(*shape, 1), dtype=torch.bool),
            truncated=Categorical(2, shape=(*shape, 1), dtype=torch.bool),
            shape=shape,
        )
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_())
        self.set_seed(seed)

    # --- sources ---------------------------------------------------------------------------

    @classmethod
    def from_run(
        cls,
        folder: str | Path | Run,
        run: int = 0,
        group: int | None = None,
        agent: int | None = None,
        start: int | None = None,
        horizon: int | None = None,
        batch_size: int = 1,
        device: str | torch.device = "cpu",
        seed: int | None = None,
    ) -> ModelEnv:
        """The env of group `group` of run `run` of a run folder (or a loaded `Run`).

        agent: the member whose task rewards (and start and goal) the env uses; default the
        group's first member (group defaults to the agent's group, or 0). start: the reset
        state (default the agent's start). horizon: default the run's config `horizon`.
        """
        run_ = folder if isinstance(folder, Run) else load_run(folder)
        cfg, tables = run_.config, run_.final["model"]
        if "count" not in tables:
            raise ValueError(
                f"{run_.path}: the {cfg.get('learner')} learner keeps no shared "
                "model; a model env needs a kshare run"
            )
        R, G, S, _, w = tables["count"].shape
        if not 0 <= run < R:
            raise ValueError(f"run {run}: out of range (the folder has {R} runs)")
        group, agent = _member_of(tables["group"][run].tolist(), group, agent)
        count = tables["count"][run, group].reshape(S * N_ACTIONS, w).to(device, torch.long)
        common = tables["common_reward"][run, group]
        task = tables["task_reward"][run, agent]
        args = (
            torch.zeros(1, dtype=torch.long, device=device),
            S,
            S * N_ACTIONS,  # valid_pairs: only coverage() reads it, which the env never calls
            float(cfg["eta"]),
            common.shape[-1],
            task.shape[-1],
        )
        # One group holding one agent: pair index = agent pair index = s * 4 + a.
        if "successor" in tables:
            model = SlotModel(*args, slots=w)
            model.successor[:-1] = tables["successor"][run, group].reshape(S * N_ACTIONS, w)
        else:
            model = DenseModel(*args)
        model.count[:-1] = count.reshape(-1)
        model.common[:-1] = common.reshape(S * N_ACTIONS * w, -1)
        model.task[:-1] = task.reshape(S * N_ACTIONS * w, -1)
        # What observe() would have left: the per-pair totals (the count summed over slots).
        model.pair_count[:-1] = count.sum(1)
        model.pairs_seen[0] = (count.sum(1) > 0).sum()
        sx, sy, gx, gy = cfg["agents"][agent]
        width = cfg["width"]
        return cls(
            model,
            S,
            0,
            0,
            sy * width + sx if start is None else start,
            gy * width + gx,
            cfg["horizon"] if horizon is None else horizon,
            batch_size,
            seed,
        )

    @classmethod
    def from_batch(
        cls,
        batch,
        member: int = 0,
        run: int = 0,
        group: int | None = None,
        agent: int | None = None,
        start: int | None = None,
        horizon: int | None = None,
        batch_size: int = 1,
        seed: int | None = None,
    ) -> ModelEnv:
        """The env of a group of a live `trainers.engine.Batch`, on its device.

        member: the config (batch.members index); run: 0-based within that config. The other
        arguments as `from_run`. The env reads the batch's model in place, not a copy.
        """
        model = batch.learner.model
        if model is None:
            raise ValueError("the batch keeps no shared model; a model env needs kshare")
        m = batch.members[member]
        if not m.imagines:
            raise ValueError(f"member {member}: the {m.cfg.learner} learner keeps no model")
        if not 0 <= run < m.cfg.runs:
            raise ValueError(f"run {run}: out of range (member {member} has {m.cfg.runs})")
        # The config, not the batch's per-row vectors: those may be compacted mid-run.
        group, agent = _member_of(list(m.cfg.group_ids), group, agent)
        S = batch.n_states
        s0, goal = agent_tensors(batch.world, m.cfg.specs, "cpu")
        pair_base = (m.group_offset + run * m.n_groups + group) * S * N_ACTIONS
        agent_base = (m.start + run * m.n_agents + agent) * S * N_ACTIONS
        return cls(
            model,
            S,
            pair_base,
            agent_base,
            int(s0[agent]) if start is None else start,
            int(goal[agent]),
            m.cfg.horizon if horizon is None else horizon,
            batch_size,
            seed,
        )

    # --- the model's tables for this group and agent ------------------------------------------

    def _cells(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """successor [S*4, w] (-1: empty), count [S*4, w], reward [S*4, w] of the group."""
        md, S, w = self.model, self.n_states, self.model.n_successors
        n = S * N_ACTIONS
        cells = torch.arange(n * w, device=self.device)
        count = md.count[self.pair_base * w + cells].view(n, w)
        reward = (
            md.common[self.pair_base * w + cells].sum(1)
            + md.task[self.agent_base * w + cells].sum(1)
        ).view(n, w)
        if isinstance(md, SlotModel):
            succ = md.successor[self.pair_base : self.pair_base + n]
        else:
            succ = torch.arange(S, device=self.device).expand(n, S)
        return succ, count, reward

    def counts(self) -> torch.Tensor:
        """[S, 4, S] long: N(s, a, s') of the group."""
        succ, count, _ = self._cells()
        dense = torch.zeros(succ.shape[0], self.n_states, dtype=torch.long, device=self.device)
        dense.scatter_add_(1, succ.clamp(min=0), torch.where(succ >= 0, count, 0))
        return dense.view(self.n_states, N_ACTIONS, self.n_states)

    def p_hat(self) -> torch.Tensor:
        """[S, 4, S] float32: P_hat(s, a, s') = N(s, a, s') / N(s, a); 0 rows where unobserved."""
        n = self.counts().float()
        return n / n.sum(-1, keepdim=True).clamp(min=1)

    def r_hat(self) -> torch.Tensor:
        """[S, 4, S] float32: sum_k R_hat_k(s, a, s') for the agent; 0 where unobserved."""
        succ, count, reward = self._cells()
        dense = torch.zeros(succ.shape[0], self.n_states, device=self.device)
        dense.scatter_add_(1, succ.clamp(min=0), torch.where(count > 0, reward, 0.0))
        return dense.view(self.n_states, N_ACTIONS, self.n_states)

    # --- EnvBase -----------------------------------------------------------------------------

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        shape = self.batch_size
        s = torch.full(shape, self.start, dtype=torch.long, device=self.device)
        if tensordict is not None and "start" in tensordict.keys():
            s = tensordict["start"].to(self.device).reshape(shape).long()
        steps = torch.zeros((*shape, 1), dtype=torch.long, device=self.device)
        false = torch.zeros((*shape, 1), dtype=torch.bool, device=self.device)
        unobserved = false.clone()
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is not None and "observation" in tensordict.keys():
            # Entries outside the mask keep their rollout: state, step count, flag.
            keep = ~mask.to(self.device).reshape(shape)
            s = torch.where(keep, tensordict["observation"], s)
            if "step_count" in tensordict.keys():
                steps = torch.where(keep[:, None], tensordict["step_count"], steps)
            if "unobserved" in tensordict.keys():
                unobserved = torch.where(keep[:, None], tensordict["unobserved"], unobserved)
        return TensorDict(
            observation=s,
            step_count=steps,
            unobserved=unobserved,
            done=false,
            terminated=false.clone(),
            truncated=false.clone(),
            batch_size=shape,
            device=self.device,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = self.batch_size
        s = tensordict["observation"]
        sa = s * N_ACTIONS + tensordict["action"]
        u = torch.rand(shape, generator=self.rng, device=self.device)
        # The engine's own draw (not a copy): the trainer's imaginary step for this u.
        s_next, reward, observed, _ = self.model.sample_pairs(
            self.pair_base + sa, self.agent_base + sa, u
        )
        s_next = torch.where(observed, s_next, s)
        reward = torch.where(observed, reward, 0.0).float()[:, None]
        unobserved = ~observed[:, None]
        steps = tensordict["step_count"] + 1
        terminated = (s_next == self.goal)[:, None] & ~unobserved
        truncated = ((steps >= self.horizon) | unobserved) & ~terminated
        # Clamped: stepping on past a truncation (no reset) stays inside the spec's bounds.
        return TensorDict(
            observation=s_next,
            step_count=steps.clamp(max=self.horizon),
            unobserved=unobserved,
            reward=reward,
            done=terminated | truncated,
            terminated=terminated,
            truncated=truncated,
            batch_size=shape,
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self.rng.manual_seed(int(seed))
