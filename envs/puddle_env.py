"""The puddle world as a batched TorchRL environment."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from envs.agents import TABLE1
from envs.maps import agent_tensors, load_map, validate_agents
from envs.world import N_ACTIONS, N_DRAWS, REWARD_KINDS, World, transition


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

    Examples:
        >>> env = PuddleWorldEnv(runs=4, seed=0)
        >>> env.batch_size
        torch.Size([4, 8])
        >>> td = env.rollout(10, break_when_any_done=False)
        >>> td["next", "reward_kinds"].shape
        torch.Size([4, 8, 10, 2])
    """

    def __init__(self, world: World | None = None,
                 agents: Sequence[tuple[tuple[int, int], tuple[int, int]]] | None = None,
                 runs: int = 1, step_cap: int = 5000, device: str | torch.device = "cpu",
                 seed: int | None = None):
        world = load_map("puddle25") if world is None else world
        agents = TABLE1 if agents is None else tuple(agents)
        validate_agents(world, agents)
        super().__init__(device=device, batch_size=torch.Size([runs, len(agents)]))
        self.world = world.to(self.device)
        self.agents = agents
        self.step_cap = int(step_cap)
        start, goal = agent_tensors(self.world, agents, self.device)
        self.start = start.expand(runs, -1).clone()  # [R, A]
        self.goal = goal.expand(runs, -1).clone()  # [R, A]
        self.rng = torch.Generator(device=self.device)
        shape = self.batch_size
        S = self.world.n_states
        self.observation_spec = Composite(
            observation=Categorical(S, shape=shape, dtype=torch.long),
            position=Bounded(0, max(self.world.width, self.world.height) - 1,
                             shape=(*shape, 2), dtype=torch.long),
            step_count=Bounded(0, self.step_cap, shape=(*shape, 1), dtype=torch.long),
            reward_kinds=Unbounded(shape=(*shape, len(REWARD_KINDS)), dtype=torch.float32),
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

    def _position(self, s: torch.Tensor) -> torch.Tensor:
        return torch.stack([s % self.world.width, s // self.world.width], dim=-1)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        shape = self.batch_size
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
            observation=s, position=self._position(s), step_count=steps, reward_kinds=kinds,
            done=false, terminated=false.clone(), truncated=false.clone(),
            batch_size=shape, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = self.batch_size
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
            observation=s_next, position=self._position(s_next), step_count=steps,
            reward_kinds=rewards, reward=rewards.sum(-1, keepdim=True),
            done=terminated | truncated, terminated=terminated, truncated=truncated,
            batch_size=shape, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self.rng.manual_seed(int(seed))
