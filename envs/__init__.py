"""The puddle world: its rules (`world`), maps, agent sets and the TorchRL env."""

from envs.agents import AGENT_SETS, TABLE1, parse_agents
from envs.maps import MAP_NAMES, MapError, agent_tensors, load_map, validate_agents
from envs.puddle_env import PuddleWorldEnv
from envs.world import COMMON_KINDS, REWARD_KINDS, World, transition

__all__ = [
    "AGENT_SETS",
    "COMMON_KINDS",
    "MAP_NAMES",
    "MapError",
    "PuddleWorldEnv",
    "REWARD_KINDS",
    "TABLE1",
    "World",
    "agent_tensors",
    "load_map",
    "parse_agents",
    "transition",
    "validate_agents",
]
