"""Baseline A of the benchmark: the plain per-agent loop a researcher would write.

NumPy arrays per agent, a Python loop over ticks and agents, numpy's `default_rng` for every
draw, and a dense model: counts[S, 4, S] and one R_hat[S, 4, S] per reward kind. It runs the
same algorithms with the same hyperparameters as `trainers.engine.Batch` (SPEC 3-4):

- epsilon-greedy with ties among the maxima broken at random;
- Q-learning (eq. 1/15), no bootstrap from a terminal s';
- Dyna-Q: n planning updates per real step on visited pairs, last s' and r seen;
- the proposed method in step mode: a real step w.p. p, else one step of an imaginary
  rollout from the real state (ends at a known own goal, an unobserved pair or after H
  steps); counts and the puddle R_hat shared by a group (one array object per group, so a
  member's update is every member's), the goal R_hat per agent.

The world rules are read once from `envs.world.World`'s tensors (next_state,
moved_direction, slip_probs, is_puddle) and PUDDLE_REWARDS / PUDDLE_PROBS / GOAL_REWARD. It
does not reproduce the library's random streams, only its work: `tests/test_bench.py` checks
that its learning curves agree statistically with the library's.

Agents act one after another inside a tick, so a group member sees the transitions of the
members before it in the same tick (the library's batch sees them from the next tick on);
this changes nothing in distribution that the tests can see.
"""

from __future__ import annotations

import time

import numpy as np

from envs.world import GOAL_REWARD, PUDDLE_PROBS, PUDDLE_REWARDS


class _Agent:
    __slots__ = (
        "start",
        "goal",
        "s",
        "q",
        "im_s",
        "im_len",
        "steps",
        "ret",
        "trials",
        "known_goal",
        "r_goal",
        "group",
        "last_next",
        "last_r",
        "last_term",
        "seen",
        "visited",
        "budget",
    )


class PlainLoop:
    """R runs of A agents, looped over in Python.

    Args:
        world: an envs.World (read once into numpy).
        agents: ((sx, sy), (gx, gy)) per agent.
        groups: the 0-based sharing group of each agent (kshare only).
        learner: "q", "dyna" or "kshare".
        runs: independent runs (each with its own agents and group models).
        trials: real trials per agent; an agent that has them stops acting.
        Others: the hyperparameters of trainers.config.TrainConfig, same defaults.
    """

    def __init__(
        self,
        world,
        agents,
        groups,
        learner: str,
        runs: int = 1,
        trials: int = 100,
        seed: int = 0,
        alpha: float = 0.5,
        gamma: float = 0.95,
        eta: float = 0.9,
        epsilon: float = 0.1,
        p: float = 1 / 11,
        horizon: int = 50,
        step_cap: int = 5000,
        planning_steps: int = 10,
    ):
        self.learner = learner
        self.alpha, self.gamma, self.eta, self.epsilon = alpha, gamma, eta, epsilon
        self.p, self.horizon, self.step_cap, self.n_plan = p, horizon, step_cap, planning_steps
        self.rng = np.random.default_rng(seed)
        self.next_state = world.next_state.cpu().numpy()
        self.moved = world.moved_direction.cpu().numpy()
        self.slip_cum = np.cumsum(world.slip_probs())
        self.is_puddle = world.is_puddle.cpu().numpy()
        self.puddle_rewards = np.array(PUDDLE_REWARDS)
        self.puddle_cum = np.cumsum(PUDDLE_PROBS)
        S = self.S = world.n_states
        self.agents: list[_Agent] = []
        # Per group: (counts [S, 4, S], puddle R_hat [S, 4, S]) -- one object per group.
        self.group_models: list[tuple[np.ndarray, np.ndarray]] = []
        n_local = max(groups) + 1
        for _ in range(runs):
            models = []
            if learner == "kshare":
                models = [
                    (np.zeros((S, 4, S), dtype=np.int64), np.zeros((S, 4, S)))
                    for _ in range(n_local)
                ]
                self.group_models += models
            for (start, goal), g in zip(agents, groups, strict=True):
                ag = _Agent()
                ag.start = start[1] * world.width + start[0]
                ag.goal = goal[1] * world.width + goal[0]
                ag.s = ag.im_s = ag.start
                ag.q = np.zeros((S, 4))
                ag.im_len = ag.steps = 0
                ag.ret = 0.0
                ag.trials = []  # (steps, return) per real trial
                ag.budget = trials
                if learner == "kshare":
                    ag.group = models[g]
                    ag.r_goal = np.zeros((S, 4, S))
                    ag.known_goal = np.zeros(S, dtype=bool)
                if learner == "dyna":
                    ag.last_next = np.zeros((S, 4), dtype=np.int64)
                    ag.last_r = np.zeros((S, 4))
                    ag.last_term = np.zeros((S, 4), dtype=bool)
                    ag.seen = np.zeros((S, 4), dtype=bool)
                    ag.visited = []
                self.agents.append(ag)
        self.n_real = 0
        self.n_imag = 0

    # --- pieces ----------------------------------------------------------------------------

    def act(self, q_s: np.ndarray) -> int:
        rng = self.rng
        if rng.random() < self.epsilon:
            return int(rng.integers(4))
        ties = np.flatnonzero(q_s == q_s.max())
        return int(ties[rng.integers(len(ties))]) if len(ties) > 1 else int(ties[0])

    def update(self, q: np.ndarray, s: int, a: int, r: float, s2: int, stop: bool) -> None:
        target = r if stop else r + self.gamma * q[s2].max()
        q[s, a] += self.alpha * (target - q[s, a])

    def world_step(self, s: int, a: int, goal: int) -> tuple[int, float, float, bool]:
        """(s', goal reward, puddle reward, terminated) of one real move."""
        u = self.rng.random()
        branch = 0 if u < self.slip_cum[0] else (1 if u < self.slip_cum[1] else 2)
        s2 = int(self.next_state[s, self.moved[a, branch]])
        term = s2 == goal
        r_puddle = 0.0
        if self.is_puddle[s2]:
            v = self.rng.random()
            level = 0 if v < self.puddle_cum[0] else (1 if v < self.puddle_cum[1] else 2)
            r_puddle = float(self.puddle_rewards[level])
        return s2, (GOAL_REWARD if term else 0.0), r_puddle, term

    # --- one tick --------------------------------------------------------------------------

    def step(self) -> None:
        """Every agent that has trials left takes one step, real or imaginary."""
        kshare, dyna = self.learner == "kshare", self.learner == "dyna"
        for ag in self.agents:
            if len(ag.trials) >= ag.budget:
                continue
            if kshare and self.rng.random() >= self.p:
                self.imaginary_step(ag)
                continue
            s = ag.s
            a = self.act(ag.q[s])
            s2, r_goal, r_puddle, term = self.world_step(s, a, ag.goal)
            r = r_goal + r_puddle
            self.update(ag.q, s, a, r, s2, term)
            self.n_real += 1
            if kshare:
                counts, r_common = ag.group
                counts[s, a, s2] += 1
                r_common[s, a, s2] = self.eta * r_common[s, a, s2] + (1 - self.eta) * r_puddle
                ag.r_goal[s, a, s2] = self.eta * ag.r_goal[s, a, s2] + (1 - self.eta) * r_goal
                if term:
                    ag.known_goal[s2] = True
            elif dyna:
                self.plan(ag, s, a, s2, r, term)
            ag.steps += 1
            ag.ret += r
            if term or ag.steps >= self.step_cap:
                ag.trials.append((ag.steps, ag.ret))
                ag.s, ag.steps, ag.ret = ag.start, 0, 0.0
            else:
                ag.s = s2

    def imaginary_step(self, ag: _Agent) -> None:
        """One step of the agent's imaginary rollout in its group's model (eq. 16)."""
        if ag.im_len == 0:
            ag.im_s = ag.s
        s = ag.im_s
        a = self.act(ag.q[s])
        counts, r_common = ag.group
        row = counts[s, a]
        total = row.sum()
        if total == 0:  # an unobserved pair: nothing to imagine, the rollout ends
            ag.im_len = 0
            return
        s2 = int(np.searchsorted(np.cumsum(row), self.rng.random() * total, side="right"))
        r = r_common[s, a, s2] + ag.r_goal[s, a, s2]
        stop = bool(ag.known_goal[s2])
        self.update(ag.q, s, a, r, s2, stop)
        self.n_imag += 1
        ag.im_s = s2
        ag.im_len += 1
        if stop or ag.im_len >= self.horizon:
            ag.im_len = 0

    def plan(self, ag: _Agent, s: int, a: int, s2: int, r: float, term: bool) -> None:
        """Dyna-Q: remember the last outcome of (s, a), then n planning updates."""
        if not ag.seen[s, a]:
            ag.seen[s, a] = True
            ag.visited.append((s, a))
        ag.last_next[s, a], ag.last_r[s, a], ag.last_term[s, a] = s2, r, term
        n = len(ag.visited)
        for _ in range(self.n_plan):
            ps, pa = ag.visited[self.rng.integers(n)]
            self.update(ag.q, ps, pa, ag.last_r[ps, pa], ag.last_next[ps, pa], ag.last_term[ps, pa])
        self.n_imag += self.n_plan

    # --- driving and results ---------------------------------------------------------------

    def done(self) -> bool:
        return all(len(ag.trials) >= ag.budget for ag in self.agents)

    def run(self, max_ticks: int = 10**9) -> None:
        for _ in range(max_ticks):
            if self.done():
                break
            self.step()

    def gains(self) -> np.ndarray:
        """[runs * agents, T] gain (return / steps) of each completed real trial (T: the
        fewest trials any agent completed)."""
        t = min(len(ag.trials) for ag in self.agents)
        return np.array([[ret / steps for steps, ret in ag.trials[:t]] for ag in self.agents])

    def steps_per_trial(self) -> np.ndarray:
        t = min(len(ag.trials) for ag in self.agents)
        return np.array([[steps for steps, _ in ag.trials[:t]] for ag in self.agents])

    def model_bytes(self) -> int:
        """Bytes of every model array (group counts and R_hat, per-agent R_hat or Dyna-Q)."""
        total = sum(c.nbytes + r.nbytes for c, r in self.group_models)
        for ag in self.agents:
            if self.learner == "kshare":
                total += ag.r_goal.nbytes + ag.known_goal.nbytes
            if self.learner == "dyna":
                total += (
                    ag.last_next.nbytes + ag.last_r.nbytes + ag.last_term.nbytes + ag.seen.nbytes
                )
        return total

    def q_bytes(self) -> int:
        return sum(ag.q.nbytes for ag in self.agents)


def time_plain(loop: PlainLoop, ticks: int, warmup: int) -> dict:
    """Updates per second over `ticks` ticks after `warmup` ticks (real + imaginary)."""
    for _ in range(warmup):
        loop.step()
    n0 = loop.n_real + loop.n_imag
    t0 = time.perf_counter()
    for _ in range(ticks):
        loop.step()
    seconds = time.perf_counter() - t0
    updates = loop.n_real + loop.n_imag - n0
    return {"updates": updates, "seconds": seconds, "ups": updates / seconds}
