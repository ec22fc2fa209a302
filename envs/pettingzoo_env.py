"""The puddle world as a PettingZoo `ParallelEnv`: one run of many agents, one dict per step.

Needs the optional extra: ``pip install -e .[pettingzoo]``. The dynamics are
`envs.world.transition`, the one kernel of the world's rules; this file only converts
between PettingZoo's per-agent dicts and the kernel's tensors.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

try:
    from pettingzoo import ParallelEnv
except ImportError as err:  # the extra is optional: say how to get it, in one line
    raise ImportError("envs.pettingzoo_env needs PettingZoo: pip install -e .[pettingzoo]") from err

import numpy as np
import torch
from gymnasium import spaces

from envs.agents import TABLE1
from envs.maps import agent_tensors, load_map, validate_agents
from envs.world import N_ACTIONS, N_DRAWS, REWARD_KINDS, World, transition


class PuddleParallelEnv(ParallelEnv):
    """One run of A agents in one puddle world, stepped by `envs.world.transition`.

    Agents are named ``agent_1`` .. ``agent_A`` in the order of `agents` (default Table 1's
    eight agents on ``puddle25``). Every live agent acts at every step, each in its own trial.

    Spaces and dicts, per agent:
        observation: Discrete(S), the state index s = y * width + x.
        action: Discrete(4): 0 up, 1 down, 2 left, 3 right.
        reward: float, the sum of the reward kinds.
        termination: the agent entered its own goal.
        truncation: `step_cap` steps passed without termination.
        info: ``position`` (x, y) and ``step_count``; after a step also ``reward_kinds``,
            a dict {kind: float} over REWARD_KINDS.

    An agent that terminates or truncates leaves `agents` (PettingZoo's parallel semantics);
    `reset` brings all of them back. `reset(seed=...)` seeds the torch generator that draws
    the kernel's uniforms, so a seed and a sequence of actions fix the trajectories.

    Examples:
        >>> env = PuddleParallelEnv()
        >>> obs, infos = env.reset(seed=0)
        >>> obs["agent_1"], infos["agent_1"]["position"]
        (52, (2, 2))
        >>> obs, rewards, terms, truncs, infos = env.step({a: 0 for a in env.agents})
    """

    metadata = {"name": "puddle_world_v0", "render_modes": [], "is_parallelizable": True}

    def __init__(
        self,
        world: World | None = None,
        agents: Sequence[tuple[tuple[int, int], tuple[int, int]]] | None = None,
        step_cap: int = 5000,
        render_mode: str | None = None,
    ):
        if render_mode is not None:
            raise ValueError(f"render_mode {render_mode!r}: this env does not render")
        world = load_map("puddle25") if world is None else world
        specs = TABLE1 if agents is None else tuple(agents)
        validate_agents(world, specs)
        if step_cap < 1:
            raise ValueError(f"step_cap must be >= 1, got {step_cap}")
        # One run steps a handful of agents from Python: the CPU beats any transfer.
        self.world = world.to("cpu")
        self.agent_specs = specs
        self.step_cap = int(step_cap)
        self.render_mode = None
        self.possible_agents = [f"agent_{i}" for i in range(1, len(specs) + 1)]
        self.agents: list[str] = []
        self._index = {name: i for i, name in enumerate(self.possible_agents)}
        self.start, self.goal = agent_tensors(self.world, specs)  # [A] each
        self.s = self.start.clone()  # [A], frozen at the last state once an agent is done
        self.step_count = 0
        # Spaces are made once: the API test wants the same object on every call, and
        # seeding a space only works if it is not rebuilt.
        S = self.world.n_states
        self._observation_spaces = {a: spaces.Discrete(S) for a in self.possible_agents}
        self._action_spaces = {a: spaces.Discrete(N_ACTIONS) for a in self.possible_agents}
        self.state_space = spaces.MultiDiscrete(np.full(len(specs), S, dtype=np.int64))
        self.rng = torch.Generator()
        self.rng.seed()  # unseeded resets draw from fresh entropy, as gymnasium's do

    def observation_space(self, agent: str) -> spaces.Discrete:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self._action_spaces[agent]

    def state(self) -> np.ndarray:
        """[A] int64: every agent's state index, a finished agent's last one included."""
        return self.s.numpy().copy()

    def _info(self, i: int) -> dict[str, Any]:
        return {"position": self.world.xy(int(self.s[i])), "step_count": self.step_count}

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, int], dict[str, dict[str, Any]]]:
        """Start a new trial for every agent; `seed` reseeds the kernel's draws."""
        if seed is not None:
            self.rng.manual_seed(int(seed))
        self.agents = list(self.possible_agents)
        self.s = self.start.clone()
        self.step_count = 0
        obs = {a: int(self.s[i]) for i, a in enumerate(self.agents)}
        return obs, {a: self._info(i) for i, a in enumerate(self.agents)}

    def step(self, actions: dict[str, int], uniforms: torch.Tensor | None = None) -> tuple:
        """Move every live agent one step; `actions` must name exactly the live agents.

        Args:
            actions: {agent: action in 0..3} for every agent in `agents`.
            uniforms: optional [A, N_DRAWS] kernel draws, one row per possible agent (rows
                of finished agents are unused); without them the seeded generator draws.

        Returns (observations, rewards, terminations, truncations, infos), each keyed by the
        agents that were live before this step.
        """
        live = self.agents
        if set(actions) != set(live):
            missing, extra = set(live) - set(actions), set(actions) - set(live)
            raise ValueError(
                f"actions must name exactly the live agents; missing "
                f"{sorted(missing)}, not live {sorted(extra)}"
            )
        if uniforms is None:
            # Rows for all A agents every step, so an agent's draws sit at a fixed place in
            # the stream whoever else is still live.
            u = torch.rand((len(self.possible_agents), N_DRAWS), generator=self.rng)
        else:
            u = torch.as_tensor(uniforms, dtype=torch.float32)
            if u.shape != (len(self.possible_agents), N_DRAWS):
                raise ValueError(
                    f"uniforms must have shape [{len(self.possible_agents)}, "
                    f"{N_DRAWS}], got {list(u.shape)}"
                )
        idx = torch.tensor([self._index[a] for a in live], dtype=torch.long)
        acts = []
        for agent in live:
            a = int(actions[agent])
            if not 0 <= a < N_ACTIONS:
                raise ValueError(f"{agent}: action {actions[agent]!r} is not in 0..3")
            acts.append(a)
        s_next, rewards, terminated = transition(
            self.world, self.s[idx], torch.tensor(acts, dtype=torch.long), self.goal[idx], u[idx]
        )
        self.s[idx] = s_next
        self.step_count += 1
        truncated = self.step_count >= self.step_cap
        obs, rew, terms, truncs, infos = {}, {}, {}, {}, {}
        for k, agent in enumerate(live):
            i = self._index[agent]
            obs[agent] = int(s_next[k])
            rew[agent] = float(rewards[k].sum())
            terms[agent] = bool(terminated[k])
            truncs[agent] = truncated and not terms[agent]
            infos[agent] = self._info(i)
            infos[agent]["reward_kinds"] = dict(zip(REWARD_KINDS, rewards[k].tolist(), strict=True))
        self.agents = [a for a in live if not (terms[a] or truncs[a])]
        return obs, rew, terms, truncs, infos


def parallel_env(**kwargs) -> PuddleParallelEnv:
    """PettingZoo's usual constructor name; `kwargs` go to `PuddleParallelEnv`."""
    return PuddleParallelEnv(**kwargs)
