"""The puddle world as a batched TorchRL environment."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import check_marl_grouping

from envs.agents import TABLE1
from envs.maps import agent_tensors, load_map, validate_agents
from envs.world import N_ACTIONS, N_DRAWS, REWARD_KINDS, World, transition

LAYOUTS = ("default", "marl")
# Per-agent entries the marl layout moves between the flat [R, A] batch and the groups.
_AGENT_KEYS = (
    "observation",
    "position",
    "step_count",
    "reward_kinds",
    "action",
    "noise",
    "reward",
    "done",
    "terminated",
    "truncated",
    "_reset",
)


class PuddleWorldEnv(EnvBase):
    """Many runs of many agents in one puddle world, stepped by `envs.world.transition`.

    The batch layout is ``[runs, agents]``: entry ``[r, i]`` is agent ``i`` of independent
    run ``r``; every agent acts at every step, each in its own trial.

    Keys (shapes with R runs, A agents):
        observation [R, A] long: the state index s = y * width + x.
        position [R, A, 2] long: (x, y).
        step_count [R, A, 1] long: steps taken in the current trial.
        action [R, A] long: 0 up, 1 down, 2 left, 3 right.
        reward [R, A, 1] float32: the sum of the reward kinds.
        reward_kinds [R, A, 2] float32: one column per REWARD_KINDS entry (goal, puddle);
            declared in the observation spec, where TorchRL keeps extra step outputs.
        done / terminated / truncated [R, A, 1] bool: terminated on entering the own goal,
            truncated when step_count reaches `step_cap`.
        noise [R, A, 2] (optional input): the kernel's uniforms; without it the env draws
            them from its own generator (seeded by `set_seed`).

    A ``"_reset"`` mask [R, A, 1] given to `reset` resets only the masked entries. Rollouts
    put time last: ``env.rollout(T)`` has batch size [R, A, T].

    ``layout="marl"`` gives TorchRL's multi-agent layout of the same state (see
    `group_map`): batch size [R], and every key above moves under its group with an agent
    dimension, ``(group, key)`` [R, n, ...] for the group's n agents, ``(group, "_reset")``
    [R, n, 1] included. Each agent's trial is its own episode, so the done keys live only
    under the groups: TorchRL lets a root done key overrule the nested ones and a root
    ``"_reset"`` restart everything below it, which would end all agents of a run together.
    The step is the default layout's step on the regathered [R, A] batch, so both layouts
    draw the same noise and give the same trajectories for the same seed and actions.

    Examples:
        >>> env = PuddleWorldEnv(runs=4, seed=0)
        >>> env.batch_size
        torch.Size([4, 8])
        >>> td = env.rollout(10, break_when_any_done=False)
        >>> td["next", "reward_kinds"].shape
        torch.Size([4, 8, 10, 2])
        >>> env = PuddleWorldEnv(runs=4, seed=0, layout="marl", groups=[[0, 1], [2, 3, 4]],
        ...                      agents=TABLE1[:5])
        >>> env.group_map
        {'group_0': ['agent_1', 'agent_2'], 'group_1': ['agent_3', 'agent_4', 'agent_5']}
        >>> env.rollout(10, break_when_any_done=False)["next", "group_1", "reward"].shape
        torch.Size([4, 10, 3, 1])
    """

    def __init__(
        self,
        world: World | None = None,
        agents: Sequence[tuple[tuple[int, int], tuple[int, int]]] | None = None,
        runs: int = 1,
        step_cap: int = 5000,
        device: str | torch.device = "cpu",
        seed: int | None = None,
        layout: str = "default",
        groups: Mapping[str, Sequence[int]] | Sequence[Sequence[int]] | None = None,
    ):
        world = load_map("puddle25") if world is None else world
        agents = TABLE1 if agents is None else tuple(agents)
        validate_agents(world, agents)
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
        if groups is not None and layout != "marl":
            raise ValueError("groups needs layout='marl'")
        self.layout = layout
        self._flat_shape = torch.Size([runs, len(agents)])
        batch = self._flat_shape if layout == "default" else self._flat_shape[:1]
        super().__init__(device=device, batch_size=batch)
        self.world = world.to(self.device)
        self.agents = agents
        self.step_cap = int(step_cap)
        start, goal = agent_tensors(self.world, agents, self.device)
        self.start = start.expand(runs, -1).clone()  # [R, A]
        self.goal = goal.expand(runs, -1).clone()  # [R, A]
        self.rng = torch.Generator(device=self.device)
        if layout == "marl":
            self._make_groups(groups)
        self._make_specs()
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_())
        self.set_seed(seed)

    @property
    def agent_names(self) -> list[str]:
        """``agent_k`` for the k-th entry of `agents`, 1-based like the paper's agents (and
        the PettingZoo adapter's names)."""
        return [f"agent_{i + 1}" for i in range(len(self.agents))]

    @property
    def group_map(self) -> dict[str, list[str]]:
        """Group name -> agent names; marl layout only.

        Each sharing group is one TorchRL group: `groups` partitions the agent indices,
        either as a dict name -> indices or as a list of index lists (named ``group_k``);
        by default all agents form one group ``"agents"``.
        """
        if self.layout != "marl":
            raise AttributeError("group_map exists only with layout='marl'")
        names = self.agent_names
        return {g: [names[i] for i in idx] for g, idx in self.groups.items()}

    def _make_groups(self, groups) -> None:
        A = len(self.agents)
        if groups is None:
            groups = {"agents": range(A)}
        elif not isinstance(groups, Mapping):
            groups = {f"group_{k}": g for k, g in enumerate(groups)}
        self.groups = {str(g): [int(i) for i in idx] for g, idx in groups.items()}
        for g, idx in self.groups.items():
            if any(not 0 <= i < A for i in idx):
                raise ValueError(f"group {g!r}: agent indices must be in [0, {A}), got {idx}")
        check_marl_grouping(self.group_map, self.agent_names)  # a partition, or it raises
        # Group-major order -> agent order, to regather the flat [R, A] batch.
        order = torch.tensor([i for idx in self.groups.values() for i in idx])
        self._flat_index = torch.argsort(order).to(self.device)
        self._group_index = {
            g: torch.tensor(idx, device=self.device) for g, idx in self.groups.items()
        }

    def _make_specs(self) -> None:
        S = self.world.n_states
        side = max(self.world.width, self.world.height) - 1

        def agent_specs(shape):
            obs = Composite(
                observation=Categorical(S, shape=shape, dtype=torch.long),
                position=Bounded(0, side, shape=(*shape, 2), dtype=torch.long),
                step_count=Bounded(0, self.step_cap, shape=(*shape, 1), dtype=torch.long),
                reward_kinds=Unbounded(shape=(*shape, len(REWARD_KINDS)), dtype=torch.float32),
                shape=shape,
            )
            action = Composite(
                action=Categorical(N_ACTIONS, shape=shape, dtype=torch.long), shape=shape
            )
            reward = Composite(
                reward=Unbounded(shape=(*shape, 1), dtype=torch.float32), shape=shape
            )
            done = Composite(
                {
                    k: Categorical(2, shape=(*shape, 1), dtype=torch.bool)
                    for k in ("done", "terminated", "truncated")
                },
                shape=shape,
            )
            return obs, action, reward, done

        if self.layout == "default":
            specs = agent_specs(self._flat_shape)
        else:
            R = self._flat_shape[0]
            per_group = {
                g: agent_specs(torch.Size([R, len(idx)])) for g, idx in self.groups.items()
            }
            specs = [
                Composite({g: s[k] for g, s in per_group.items()}, shape=(R,)) for k in range(4)
            ]
        (
            self.full_observation_spec,
            self.full_action_spec,
            self.full_reward_spec,
            self.full_done_spec,
        ) = specs

    def _position(self, s: torch.Tensor) -> torch.Tensor:
        return torch.stack([s % self.world.width, s // self.world.width], dim=-1)

    def _to_flat(self, tensordict: TensorDictBase) -> TensorDict:
        """The marl layout's groups regathered into the [R, A] batch, agents in order."""
        out = TensorDict(batch_size=self._flat_shape, device=self.device)
        for key in _AGENT_KEYS:
            parts = [tensordict.get((g, key), None) for g in self.groups]
            if all(p is not None for p in parts):
                out[key] = torch.cat(parts, dim=1)[:, self._flat_index]
        return out

    def _from_flat(self, flat: TensorDictBase) -> TensorDict:
        """The [R, A] batch split into the marl layout's groups."""
        return TensorDict(
            {g: flat[:, idx] for g, idx in self._group_index.items()},
            batch_size=self.batch_size,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if self.layout == "marl":
            flat = None if tensordict is None else self._to_flat(tensordict)
            return self._from_flat(self._reset_flat(flat))
        return self._reset_flat(tensordict)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.layout == "marl":
            return self._from_flat(self._step_flat(self._to_flat(tensordict)))
        return self._step_flat(tensordict)

    def _reset_flat(self, tensordict: TensorDictBase | None) -> TensorDict:
        shape = self._flat_shape
        s = self.start.clone()
        steps = torch.zeros((*shape, 1), dtype=torch.long, device=self.device)
        kinds = torch.zeros((*shape, len(REWARD_KINDS)), device=self.device)
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is not None and "observation" in tensordict.keys():
            # Entries outside the mask keep their trial: state, step count, last rewards.
            keep = ~mask.to(self.device).reshape(shape)
            s = torch.where(keep, tensordict["observation"], s)
            if "step_count" in tensordict.keys():
                steps = torch.where(keep[..., None], tensordict["step_count"], steps)
            if "reward_kinds" in tensordict.keys():
                kinds = torch.where(keep[..., None], tensordict["reward_kinds"], kinds)
        false = torch.zeros((*shape, 1), dtype=torch.bool, device=self.device)
        return TensorDict(
            observation=s,
            position=self._position(s),
            step_count=steps,
            reward_kinds=kinds,
            done=false,
            terminated=false.clone(),
            truncated=false.clone(),
            batch_size=shape,
            device=self.device,
        )

    def _step_flat(self, tensordict: TensorDictBase) -> TensorDict:
        shape = self._flat_shape
        s = tensordict["observation"]
        a = tensordict["action"]
        u = tensordict.get("noise", None)
        if u is None:
            u = torch.rand((*shape, N_DRAWS), generator=self.rng, device=self.device)
        s_next, rewards, terminated = transition(self.world, s, a, self.goal, u)
        steps = tensordict["step_count"] + 1
        terminated = terminated.unsqueeze(-1)
        truncated = (steps >= self.step_cap) & ~terminated
        return TensorDict(
            observation=s_next,
            position=self._position(s_next),
            step_count=steps,
            reward_kinds=rewards,
            reward=rewards.sum(-1, keepdim=True),
            done=terminated | truncated,
            terminated=terminated,
            truncated=truncated,
            batch_size=shape,
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self.rng.manual_seed(int(seed))
