"""True-MDP tools: the exact model of a World for one goal, value iteration, exact policy
evaluation and Monte Carlo checks through the kernel.

All rules come from `envs.world` (next_state, slip_probs, moved_direction, GOAL_REWARD, the
expected puddle reward); this file only rearranges them into matrices. Arrays are numpy
float64; S = world.n_states, 4 actions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from envs.world import GOAL_REWARD, N_ACTIONS, N_DRAWS, World, transition


@dataclass(frozen=True)
class TrueMDP:
    """The exact MDP of one agent's task.

    Attributes:
        P: [S, 4, S] transition probabilities.
        R: [S, 4] expected immediate reward: GOAL_REWARD * P(enter goal) + expected puddle
            reward * P(enter a puddle).
        terminal: [S] bool, the goal (absorbing, no bootstrap from it).
        goal: the goal state index.
    """

    P: np.ndarray
    R: np.ndarray
    terminal: np.ndarray
    goal: int


def build_mdp(world: World, goal_state: int) -> TrueMDP:
    """The true MDP of `world` for an agent whose goal is `goal_state`.

    Walls and the goal are absorbing with zero reward (a wall is never entered anyway).
    """
    S = world.n_states
    nxt = world.next_state.cpu().numpy()  # [S, 4]
    moved = world.moved_direction.cpu().numpy()  # [4, 3]
    probs = world.slip_probs()
    is_puddle = world.is_puddle.cpu().numpy()
    P = np.zeros((S, N_ACTIONS, S))
    rows = np.arange(S)
    for a in range(N_ACTIONS):
        for branch, p in enumerate(probs):
            np.add.at(P[:, a, :], (rows, nxt[:, moved[a, branch]]), p)
    entry_reward = world.expected_puddle_reward() * is_puddle.astype(float)
    entry_reward[goal_state] += GOAL_REWARD
    R = P @ entry_reward
    absorbing = world.is_wall.cpu().numpy().copy()
    absorbing[goal_state] = True
    P[absorbing] = 0.0
    P[absorbing, :, absorbing.nonzero()[0]] = 1.0
    R[absorbing] = 0.0
    terminal = np.zeros(S, dtype=bool)
    terminal[goal_state] = True
    return TrueMDP(P, R, terminal, int(goal_state))


def value_iteration(mdp: TrueMDP, gamma: float = 0.95, tol: float = 1e-10,
                    max_iter: int = 100_000) -> np.ndarray:
    """Optimal q [S, 4]: iterate q = R + gamma P max_a q, V(terminal) = 0, to sup-change < tol."""
    q = np.zeros_like(mdp.R)
    for _ in range(max_iter):
        v = q.max(axis=1)
        v[mdp.terminal] = 0.0
        q_new = mdp.R + gamma * (mdp.P @ v)
        if np.abs(q_new - q).max() < tol:
            return q_new
        q = q_new
    raise RuntimeError(f"value iteration did not converge to {tol} in {max_iter} sweeps")


def greedy_policy(q: np.ndarray, atol: float = 1e-9) -> np.ndarray:
    """[S, 4] probabilities: uniform over the actions within `atol` of max q (ties split)."""
    best = q >= q.max(axis=1, keepdims=True) - atol
    return best / best.sum(axis=1, keepdims=True)


def epsilon_greedy_policy(q: np.ndarray, epsilon: float) -> np.ndarray:
    """[S, 4]: random action w.p. epsilon, else greedy (ties split evenly)."""
    return epsilon / N_ACTIONS + (1.0 - epsilon) * greedy_policy(q)


def greedy_route(world: World, q: np.ndarray, start: int, goal: int,
                 max_steps: int | None = None) -> list[int]:
    """States visited following argmax q with intended moves (no slip), start included.

    Stops at the goal, after `max_steps` moves (default S) or when a state repeats.
    """
    nxt = world.next_state.cpu().numpy()
    max_steps = world.n_states if max_steps is None else max_steps
    route, seen = [int(start)], {int(start)}
    for _ in range(max_steps):
        s = route[-1]
        if s == goal:
            break
        t = int(nxt[s, int(np.argmax(q[s]))])
        route.append(t)
        if t in seen:
            break
        seen.add(t)
    return route


def evaluate_policy(mdp: TrueMDP, policy: np.ndarray, gamma: float = 0.95) -> np.ndarray:
    """Exact V [S] of `policy` [S, 4] by a linear solve, V(terminal) = 0."""
    P_pi = np.einsum("sa,sat->st", policy, mdp.P)
    R_pi = (policy * mdp.R).sum(axis=1)
    P_pi[mdp.terminal] = 0.0
    R_pi[mdp.terminal] = 0.0
    return np.linalg.solve(np.eye(len(R_pi)) - gamma * P_pi, R_pi)


def simulate(world: World, policy: np.ndarray | torch.Tensor, start: int, goal: int,
             episodes: int, step_cap: int, seed: int, gamma: float = 1.0
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Run `episodes` trials at once through the kernel.

    Returns (reward sums [E], steps [E], discounted returns [E]), float64 on world.device.
    """
    dev = world.device
    gen = torch.Generator(device=dev).manual_seed(seed)
    cdf = torch.as_tensor(np.asarray(policy), dtype=torch.float64, device=dev).cumsum(1)
    cdf[:, -1] = 1.0  # guards searchsorted against round-off below 1
    s = torch.full((episodes,), int(start), dtype=torch.long, device=dev)
    goal_t = torch.full_like(s, int(goal))
    active = torch.ones(episodes, dtype=torch.bool, device=dev)
    total = torch.zeros(episodes, dtype=torch.float64, device=dev)
    disc = torch.zeros_like(total)
    steps = torch.zeros_like(total)
    discount = torch.ones_like(total)
    for _ in range(step_cap):
        u_act = torch.rand(episodes, 1, dtype=torch.float64, generator=gen, device=dev)
        a = torch.searchsorted(cdf[s], u_act).squeeze(1).clamp_max(N_ACTIONS - 1)
        u = torch.rand(episodes, N_DRAWS, generator=gen, device=dev)
        s_next, rewards, terminated = transition(world, s, a, goal_t, u)
        r = rewards.sum(-1).double() * active
        total += r
        disc += discount * r
        discount *= gamma
        steps += active
        s = torch.where(active, s_next, s)
        active &= ~terminated
        if not active.any():
            break
    return total, steps, disc


def monte_carlo_gain(world: World, policy: np.ndarray | torch.Tensor, start: int, goal: int,
                     episodes: int = 1000, step_cap: int = 5000, seed: int = 0
                     ) -> tuple[float, float]:
    """(mean gain, its standard error) over `episodes` trials; gain = reward sum / steps."""
    total, steps, _ = simulate(world, policy, start, goal, episodes, step_cap, seed)
    gain = total / steps
    return float(gain.mean()), float(gain.std() / episodes**0.5)


def monte_carlo_return(world: World, policy: np.ndarray | torch.Tensor, start: int, goal: int,
                       gamma: float = 0.95, episodes: int = 1000, step_cap: int = 5000,
                       seed: int = 0) -> tuple[float, float]:
    """(mean discounted return, its standard error) over `episodes` trials from `start`."""
    _, _, disc = simulate(world, policy, start, goal, episodes, step_cap, seed, gamma)
    return float(disc.mean()), float(disc.std() / episodes**0.5)


def optimal_routes(world: World, agents, gamma: float = 0.95
                   ) -> list[tuple[list[int], np.ndarray]]:
    """Per agent ((sx, sy), (gx, gy)): its greedy route under Q* and Q* itself [S, 4]."""
    out = []
    for start, goal in agents:
        g = world.state(*goal)
        q = value_iteration(build_mdp(world, g), gamma)
        out.append((greedy_route(world, q, world.state(*start), g), q))
    return out
