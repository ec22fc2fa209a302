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


def value_iteration(
    mdp: TrueMDP, gamma: float = 0.95, tol: float = 1e-10, max_iter: int = 100_000
) -> np.ndarray:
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


def world_key(world: World) -> tuple:
    """What makes two World objects the same MDP (each case of a job loads its own copy)."""
    return (
        world.width,
        world.height,
        float(world.slip),
        str(world.device),
        world.cells.cpu().numpy().tobytes(),
        world.next_state.cpu().numpy().tobytes(),
    )


_OPTIMAL_Q: dict[tuple, np.ndarray] = {}
_OPTIMAL_Q_SIZE = 64


def optimal_q(world: World, goal: int, gamma: float = 0.95) -> np.ndarray:
    """`value_iteration(build_mdp(world, goal), gamma)`, remembered per (world, goal, gamma).

    The Fig. 2 routes and the report's optimality table need the same few optima (one per
    agent); each costs about 0.1 s. Returns a fresh copy [S, 4].
    """
    key = (world_key(world), int(goal), float(gamma))
    if key not in _OPTIMAL_Q:
        if len(_OPTIMAL_Q) >= _OPTIMAL_Q_SIZE:
            _OPTIMAL_Q.clear()
        _OPTIMAL_Q[key] = value_iteration(build_mdp(world, goal), gamma)
    return _OPTIMAL_Q[key].copy()


def greedy_policy(q: np.ndarray, atol: float = 1e-9) -> np.ndarray:
    """[..., S, 4] probabilities: uniform over the actions within `atol` of max q (ties split)."""
    best = q >= q.max(axis=-1, keepdims=True) - atol
    return best / best.sum(axis=-1, keepdims=True)


def epsilon_greedy_policy(q: np.ndarray, epsilon: float) -> np.ndarray:
    """[..., S, 4]: random action w.p. epsilon, else greedy (ties split evenly)."""
    return epsilon / N_ACTIONS + (1.0 - epsilon) * greedy_policy(q)


def greedy_route(
    world: World, q: np.ndarray, start: int, goal: int, max_steps: int | None = None
) -> list[int]:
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


def evaluate_policies(
    mdp: TrueMDP, policies: np.ndarray, gamma: float = 0.95, block: int | None = None
) -> np.ndarray:
    """Exact V [N, S] of N policies [N, S, 4], V(terminal) = 0: `evaluate_policy` in a batch.

    With `block` (the map's width), a grid move changes y by at most 1, so I - gamma P_pi is
    block tridiagonal in rows of `block` states and a block Thomas elimination solves it in
    O(S * block^2) per policy instead of a dense O(S^3) LU; the matrix is strictly
    diagonally dominant by rows (gamma < 1, rows of P sum to 1), so elimination without
    pivoting between blocks is stable. The values agree with `evaluate_policy` to round-off
    (~1e-12), not bit for bit. Without `block`, or when P is not block tridiagonal, each
    policy gets the dense solve.
    """
    pol = np.asarray(policies, dtype=np.float64)
    n, S = pol.shape[0], pol.shape[1]
    if not (block and S % block == 0 and _block_tridiagonal(mdp.P, block)):
        return np.stack([evaluate_policy(mdp, p, gamma) for p in pol]) if n else np.zeros((0, S))
    B, K = block, S // block
    live = ~mdp.terminal
    R_pi = (pol * mdp.R).sum(axis=-1) * live  # [N, S]

    def coupling(k: int, j: int) -> np.ndarray:
        """[N, B, B]: gamma P_pi from the states of row k to those of row j (terminal rows 0)."""
        rows, cols = slice(k * B, (k + 1) * B), slice(j * B, (j + 1) * B)
        # Per state s of the row: pol[:, s] [N, 4] @ P[s, :, cols] [4, B].
        p = np.matmul(pol[:, rows].transpose(1, 0, 2), mdp.P[rows, :, cols])  # [B, N, B]
        return gamma * p.transpose(1, 0, 2) * live[rows, None]

    eye = np.eye(B)
    # Forward sweep: D'_k = D_k - L_k D'_{k-1}^-1 U_{k-1}, b'_k likewise; keep D'^-1 [U b'].
    solved = []  # per row k: (D'_k^-1 U_k [N, B, B] or None, D'_k^-1 b'_k [N, B])
    prev = None
    for k in range(K):
        d = eye - coupling(k, k)
        b = R_pi[:, k * B : (k + 1) * B]
        if prev is not None:
            low = -coupling(k, k - 1)
            d = d - low @ prev[0]
            b = b - (low @ prev[1][..., None])[..., 0]
        if k + 1 < K:
            rhs = np.concatenate([-coupling(k, k + 1), b[..., None]], axis=-1)
            x = np.linalg.solve(d, rhs)
            prev = (x[..., :B], x[..., B])
        else:
            prev = (None, np.linalg.solve(d, b[..., None])[..., 0])
        solved.append(prev)
    # Back substitution: x_k = D'_k^-1 b'_k - D'_k^-1 U_k x_{k+1}.
    v = np.empty((n, S))
    nxt = None
    for k in range(K - 1, -1, -1):
        du, db = solved[k]
        x = db if nxt is None else db - (du @ nxt[..., None])[..., 0]
        v[:, k * B : (k + 1) * B] = x
        nxt = x
    return v


def _block_tridiagonal(P: np.ndarray, block: int) -> bool:
    """Whether P [S, 4, S] moves only between rows of `block` states at most 1 apart."""
    row = np.arange(P.shape[0]) // block
    far = np.abs(row[:, None] - row[None, :]) > 1  # [S, S]
    return not P.any(axis=1)[far].any()


def simulate(
    world: World,
    policy: np.ndarray | torch.Tensor,
    start: int,
    goal: int,
    episodes: int,
    step_cap: int,
    seed: int,
    gamma: float = 1.0,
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


def monte_carlo_gain(
    world: World,
    policy: np.ndarray | torch.Tensor,
    start: int,
    goal: int,
    episodes: int = 1000,
    step_cap: int = 5000,
    seed: int = 0,
) -> tuple[float, float]:
    """(mean gain, its standard error) over `episodes` trials; gain = reward sum / steps."""
    total, steps, _ = simulate(world, policy, start, goal, episodes, step_cap, seed)
    gain = total / steps
    return float(gain.mean()), float(gain.std() / episodes**0.5)


def simulate_many(
    world: World,
    policies: np.ndarray | torch.Tensor,
    starts,
    goals,
    episodes: int,
    step_caps,
    seeds,
) -> tuple[torch.Tensor, torch.Tensor]:
    """`simulate` for N (policy, start, goal, step cap, seed) at once, with the same numbers.

    Args:
        policies: [N, S, 4]; starts, goals, step_caps, seeds: [N] ints.
    Returns:
        (reward sums [N, E], steps [N, E]) float64 on world.device, row i equal to the first
        two outputs of `simulate(world, policies[i], starts[i], goals[i], episodes,
        step_caps[i], seeds[i])`.

    `simulate` draws the same two tensors from its generator at every step until all its
    episodes end, so the draws of step k depend only on the seed: one generator per distinct
    seed serves every simulation with that seed (the report's runs share seeds across
    agents and cases). An episode's sums are taken when it ends (goal or cap); the ended
    rows are dropped from the batch only once they are a quarter of it (they add nothing in
    `simulate` either, and dropping rows costs as much as a step).
    """
    threads = torch.get_num_threads()
    # Each step is a few dozen element-wise ops on <= 1M rows: a second thread gains little,
    # and on a busy 2-core machine every op then waits for it (measured 2-8x slower).
    torch.set_num_threads(1)
    try:
        return _simulate_many(world, policies, starts, goals, episodes, step_caps, seeds)
    finally:
        torch.set_num_threads(threads)


def _simulate_many(
    world: World, policies, starts, goals, episodes: int, step_caps, seeds
) -> tuple[torch.Tensor, torch.Tensor]:
    dev = world.device
    n, E = len(seeds), int(episodes)
    S = world.n_states
    cdf = torch.as_tensor(np.asarray(policies), dtype=torch.float64, device=dev).cumsum(-1)
    cdf[..., -1] = 1.0  # guards searchsorted against round-off below 1, as in simulate
    cdf = cdf.reshape(n * S, N_ACTIONS)
    uniq, seed_of = np.unique(np.asarray(seeds, dtype=np.int64), return_inverse=True)
    gens = [torch.Generator(device=dev).manual_seed(int(x)) for x in uniq]
    caps = np.asarray(step_caps, dtype=np.int64).reshape(n)
    cap_ends = set(caps.tolist())

    def per_episode(x):
        return torch.as_tensor(np.asarray(x), dtype=torch.long, device=dev).repeat_interleave(E)

    total = torch.zeros(n * E, dtype=torch.float64, device=dev)
    steps = torch.zeros_like(total)
    # One row per running episode: its place in the outputs, the offset of its policy in
    # cdf, the offset of its draws in the per-seed buffers, and its state.
    row = torch.arange(n * E, device=dev)
    base = per_episode(np.arange(n) * S)
    sd = per_episode(seed_of)
    at = sd * E + row % E
    s, goal, cap = per_episode(starts), per_episode(goals), per_episode(caps)
    acc = torch.zeros_like(total)  # reward sums so far
    alive = cap > 0  # a cap of 0 runs no step: sums 0 over 0 steps, as in simulate
    u_act = torch.zeros(len(uniq) * E, 1, dtype=torch.float64, device=dev)
    u_all = torch.zeros(len(uniq) * E, N_DRAWS, device=dev)
    # Seeds with a row in the batch (a seed whose rows all ended is never needed again).
    live = np.unique(seed_of[caps > 0]).tolist()
    k = 0
    while alive.any():
        if alive.sum() < 0.75 * alive.numel():
            row, base, sd, at, s, goal, cap, acc = (
                x[alive] for x in (row, base, sd, at, s, goal, cap, acc)
            )
            alive = torch.ones_like(row, dtype=torch.bool)
            live = torch.bincount(sd, minlength=len(uniq)).nonzero().flatten().tolist()
        # Per seed, simulate's two draws of a step, in its order (actions, then the kernel).
        for j in live:
            u_act[j * E : (j + 1) * E] = torch.rand(
                E, 1, dtype=torch.float64, generator=gens[j], device=dev
            )
            u_all[j * E : (j + 1) * E] = torch.rand(E, N_DRAWS, generator=gens[j], device=dev)
        a = torch.searchsorted(cdf.index_select(0, base + s), u_act.index_select(0, at))
        a = a.squeeze(1).clamp_max(N_ACTIONS - 1)
        s, rewards, terminated = transition(world, s, a, goal, u_all.index_select(0, at))
        acc += rewards.sum(-1).double()
        k += 1
        ended = terminated & alive
        if k in cap_ends:
            ended |= (cap == k) & alive
        if ended.any():
            idx = ended.nonzero().flatten()
            total[row[idx]], steps[row[idx]] = acc[idx], float(k)
            alive &= ~ended
    return total.view(n, E), steps.view(n, E)


def monte_carlo_gains(
    world: World,
    policies: np.ndarray | torch.Tensor,
    starts,
    goals,
    episodes: int,
    step_caps,
    seeds,
    max_rows: int = 1 << 20,
) -> tuple[np.ndarray, np.ndarray]:
    """`monte_carlo_gain` for N simulations at once (see `simulate_many`): mean [N], se [N].

    At most `max_rows` episodes run side by side (memory); a chunk of simulations gets the
    same numbers as the whole batch, since every seed restarts its generator.
    """
    n = len(seeds)
    mean, se = np.empty(n), np.empty(n)
    chunk = max(1, max_rows // max(1, int(episodes)))
    for lo in range(0, n, chunk):
        part = slice(lo, min(n, lo + chunk))
        total, steps = simulate_many(
            world,
            policies[part],
            np.asarray(starts)[part],
            np.asarray(goals)[part],
            episodes,
            np.asarray(step_caps)[part],
            np.asarray(seeds)[part],
        )
        # Row by row: each row reduces exactly as monte_carlo_gain's [E] tensor does.
        for i, g in enumerate(total / steps, start=lo):
            mean[i], se[i] = float(g.mean()), float(g.std() / episodes**0.5)
    return mean, se


def monte_carlo_return(
    world: World,
    policy: np.ndarray | torch.Tensor,
    start: int,
    goal: int,
    gamma: float = 0.95,
    episodes: int = 1000,
    step_cap: int = 5000,
    seed: int = 0,
) -> tuple[float, float]:
    """(mean discounted return, its standard error) over `episodes` trials from `start`."""
    _, _, disc = simulate(world, policy, start, goal, episodes, step_cap, seed, gamma)
    return float(disc.mean()), float(disc.std() / episodes**0.5)


def optimal_routes(world: World, agents, gamma: float = 0.95) -> list[tuple[list[int], np.ndarray]]:
    """Per agent ((sx, sy), (gx, gy)): its greedy route under Q* and Q* itself [S, 4]."""
    out = []
    for start, goal in agents:
        g = world.state(*goal)
        q = optimal_q(world, g, gamma)
        out.append((greedy_route(world, q, world.state(*start), g), q))
    return out
