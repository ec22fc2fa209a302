"""READ THIS FIRST: the plainest statement of the tabular algorithms, which the engine is
tested against.

This file is the spec in code. `trainers.engine.Batch` (the torch engine) runs every
agent of many configs as rows of a few tensors, with flat indices, dummy rows, compaction and
two model storages; none of that is here. `Reference` is one config, a Python loop over agents
and ticks, dicts for the models, and the rules of SPEC 3-4 written out literally. To learn what
the engine computes, read this file; to learn how it computes it fast, read `trainers/`.

How the engine is held to it: `run_side_by_side` steps a `Batch` and a `Reference`
together and, after every tick, `assert_same_state` compares Q, the trials done, every trial
record, the model (counts and both R_hat, in the dense layout via `model_tables`, for either
storage) and Dyna-Q's last observations. The comparison is bitwise; the one exception is
`exact=False`, where two members of a group update one R_hat cell in the same tick (the
batch's closed form of eq. 4 against the sequential updates here, within RTOL / ATOL). The
users are tests/test_learners.py (Q-learning, Dyna-Q, the proposed method in step and trial
mode, groups), tests/test_trainer.py and tests/test_models.py. The fused CPU engine
(trainers/fused/) is held to the torch engine bit for bit by tests/test_fused.py, so it
meets this spec through it.

What makes the comparison bitwise: it reads the same uniforms as the batch
(`streams.uniforms(tick)`, the columns named by `trainers.engine`), the world's one kernel
(`envs.world.transition`) for a real move, and numpy float32 scalars wherever the rounding must
match (Q, R_hat, the products u * n that pick an index). The rules, SPEC 3-4:

- epsilon-greedy: explore if u_explore < epsilon with action floor(4 u_action), else the
  floor(u_tie * n_ties)-th of the tied maxima in action order;
- Q-learning: Q <- (1 - alpha) Q + alpha (r + gamma max Q(s')), no bootstrap at a terminal s';
- Dyna-Q: after a real step, n planning updates on a visited pair, floor(u * n_visited) in
  first-visit order, with the last s', r and ending seen there;
- the proposed method: group counts N(s, a, s'), the common kinds' R_hat shared in the group
  and updated by eq. 4 once per row in agent order, the goal kind's R_hat own-only, known own
  goals from own real steps; an imaginary step walks the successors in increasing s' and
  takes the first whose cumulative count exceeds floor(u * total); nothing happens at an
  unobserved pair. Real or imaginary, rollouts and trials follow SPEC 4 as `Batch.step`
  does: every model sample of a tick sees the model as it was before that tick's real steps.

How it differs from benchmarks/plain_loop.py, and why both exist. Both are per-agent Python
loops over the same algorithms; they answer different questions.

- This file checks correctness, exactly. It shares the engine's random streams and its float32
  rounding, so any difference in one bit is a bug. Its cost is of no interest (it calls the
  torch kernel once per agent and step) and it is never timed.
- `benchmarks/plain_loop.py` (the bench's baseline A) is the loop a researcher would write
  without this library: float64 numpy arrays, numpy's `default_rng` drawn as needed, ties
  broken at random, a dense model, step mode only, and a group member sees the transitions of
  the members before it in the same tick (one shared array per group). It exists to be timed
  (benchmarks/bench.py) and to show that the library does the same work, which
  tests/test_bench.py checks statistically (learning curves within a few standard errors),
  since it cannot be compared draw by draw.

So a change to an algorithm goes here first (and the engine then must match it bit for bit);
plain_loop.py only has to keep learning like the library.
"""

from __future__ import annotations

import numpy as np
import torch

from envs.world import COMMON_KINDS, N_DRAWS, transition
from kshare_torch.rng import U_ACTION, U_CHOICE, U_EXPLORE, U_MODEL, U_PLAN, U_TIE, U_WORLD

F32 = np.float32

# Every tensor here is tiny: a second intra-op thread only adds contention (a [6, 4] max
# took milliseconds with two threads on a loaded two-core machine, microseconds with one).
torch.set_num_threads(1)


def epsilon_greedy(q_s: np.ndarray, u_explore, u_action, u_tie, epsilon: float) -> int:
    """The action for Q-values q_s [4] and this tick's uniforms (float32 scalars)."""
    if F32(u_explore) < F32(epsilon):
        return int(F32(u_action) * F32(4))
    best = q_s.max()
    tied = [a for a in range(4) if q_s[a] == best]
    k = int(F32(u_tie) * F32(len(tied)))
    return tied[k]


def q_learning_update(
    q: np.ndarray, s: int, a: int, r, s_next: int, stop: bool, alpha: float, gamma: float
) -> None:
    best = F32(0.0) if stop else q[s_next].max()
    target = F32(r) + F32(gamma) * best
    q[s, a] = F32(1 - alpha) * q[s, a] + F32(alpha) * target


def ema(old, r, eta: float):
    """Eq. 4 once: eta * old + (1 - eta) * r, in float32."""
    return F32(eta) * F32(old) + F32(1 - eta) * F32(r)


class GroupModel:
    """One group's shared model: counts and the common kinds' averages."""

    def __init__(self):
        self.counts: dict[tuple[int, int], dict[int, int]] = {}  # (s, a) -> {s': n}
        self.common: dict[tuple[int, int, int], np.float32] = {}  # (s, a, s') -> R_hat


class Agent:
    def __init__(self, start: int, goal: int, group: int, n_states: int):
        self.start, self.goal, self.group = start, goal, group
        self.q = np.zeros((n_states, 4), dtype=F32)
        self.s = start
        self.im_s = start
        self.im_len = 0
        self.in_imag_trial = False
        self.known_goals: set[int] = set()
        self.task: dict[tuple[int, int, int], np.float32] = {}  # own goal kind's R_hat
        self.own_counts: dict[tuple[int, int, int], int] = {}  # own real transitions
        self.steps = 0
        self.ret = 0.0
        self.puddles = 0
        self.im_count = 0
        self.trials: list[list[float]] = []
        # Dyna-Q: (s, a) -> (s', r, terminal), and the visited pairs in first-visit order.
        self.last: dict[tuple[int, int], tuple[int, np.float32, bool]] = {}
        self.visited: list[tuple[int, int]] = []


PAPER_LEARNERS = ("q", "dyna", "kshare")


class Reference:
    """The reference of one resolved config on `world`, reading `streams` (a batch's).

    Agents are listed run-major like the batch's rows: agent r * A + i is agent i of run r.
    """

    def __init__(self, cfg, world, streams):
        # The paper's three learners with its update, and nothing else: a config the spec
        # does not state is refused rather than run as something it is not.
        if cfg.learner not in PAPER_LEARNERS:
            raise ValueError(
                f"the reference runs the learners {PAPER_LEARNERS}, not {cfg.learner!r}"
            )
        if (cfg.backup, cfg.alpha_schedule, cfg.share_every) != ("sample", "constant", 1):
            raise ValueError(
                "the reference runs the sampled backup, a constant alpha and sharing every tick"
            )
        self.cfg = cfg
        self.world = world
        self.streams = streams
        self.n_states = world.n_states
        self.valid_pairs = int((~world.is_wall).sum()) * 4
        specs = cfg.agent_specs()
        local = cfg.group_index()
        n_local = max(local) + 1
        self.agents: list[Agent] = []
        for r in range(cfg.runs):
            for i, (start, goal) in enumerate(specs):
                self.agents.append(
                    Agent(
                        world.state(*start),
                        world.state(*goal),
                        r * n_local + local[i],
                        self.n_states,
                    )
                )
        self.groups = [GroupModel() for _ in range(cfg.runs * n_local)]
        self.kshare = cfg.learner == "kshare"
        self.p = F32(cfg.p) if self.kshare else F32(1.0)
        self.trial_mode = cfg.mode == "trial"
        self.horizon = cfg.step_cap if self.trial_mode else cfg.horizon
        self.common_kind = COMMON_KINDS.index(True)
        self.task_kind = COMMON_KINDS.index(False)
        self.tick = 0
        self.imagined_from: list[tuple[int, int, int]] = []  # (agent, s, a) of imagined steps
        self.ema_collisions = 0  # rows that hit a cell another member hit in the same tick

    # --- the model of the proposed method ------------------------------------------------

    def sample(self, agent: Agent, s: int, a: int, u) -> tuple[bool, int, np.float32]:
        """(observed, s', reward) of one imaginary step from (s, a)."""
        succ = self.groups[agent.group].counts.get((s, a), {})
        total = sum(succ.values())
        if total == 0:
            return False, -1, F32(0.0)
        target = min(int(F32(u) * F32(total)), total - 1)
        cumulative = 0
        for s_next in sorted(succ):
            cumulative += succ[s_next]
            if cumulative > target:
                break
        key = (s, a, s_next)
        reward = self.groups[agent.group].common.get(key, F32(0.0)) + agent.task.get(key, F32(0.0))
        return True, s_next, F32(reward)

    def observe(self, agent: Agent, s: int, a: int, s_next: int, rewards: list[float]) -> None:
        """One real transition into the agent's group model and its own goal model."""
        g = self.groups[agent.group]
        succ = g.counts.setdefault((s, a), {})
        succ[s_next] = succ.get(s_next, 0) + 1
        key = (s, a, s_next)
        g.common[key] = ema(g.common.get(key, F32(0.0)), rewards[self.common_kind], self.cfg.eta)
        agent.task[key] = ema(agent.task.get(key, F32(0.0)), rewards[self.task_kind], self.cfg.eta)
        agent.own_counts[key] = agent.own_counts.get(key, 0) + 1

    # --- one tick -------------------------------------------------------------------------

    def step(self) -> None:
        cfg = self.cfg
        u = self.streams.uniforms(self.tick).numpy()
        self.tick += 1
        to_observe = []
        ended = {}
        for n, ag in enumerate(self.agents):
            if len(ag.trials) >= cfg.trials:
                continue
            un = u[n]
            if self.trial_mode:
                real = not ag.in_imag_trial
            else:
                real = bool(un[U_CHOICE] < self.p)
            if not self.kshare:
                real = True
            if ag.im_len == 0:
                ag.im_s = ag.start if self.trial_mode else ag.s
            x = ag.s if real else ag.im_s
            a = epsilon_greedy(ag.q[x], un[U_EXPLORE], un[U_ACTION], un[U_TIE], cfg.epsilon)
            if real:
                s_next, rew, term = transition(
                    self.world,
                    torch.tensor(x),
                    torch.tensor(a),
                    torch.tensor(ag.goal),
                    torch.from_numpy(un[U_WORLD : U_WORLD + N_DRAWS].copy()),
                )
                s_next, term = int(s_next), bool(term)
                rewards = [F32(v) for v in rew.tolist()]
                r = F32(sum(rewards))
                q_learning_update(ag.q, x, a, r, s_next, term, cfg.alpha, cfg.gamma)
                if self.kshare:
                    to_observe.append((ag, x, a, s_next, rewards))
                if cfg.learner == "dyna":
                    self.plan(ag, x, a, s_next, r, term, un)
                if term:
                    ag.known_goals.add(s_next)
                ag.steps += 1
                ag.ret += float(r)
                ag.puddles += rewards[COMMON_KINDS.index(True)] != 0
                ag.s = s_next
                if term or ag.steps >= cfg.step_cap:
                    ended[n] = term
            else:
                observed, s_im, r_im = self.sample(ag, x, a, un[U_MODEL])
                stop = observed and s_im in ag.known_goals
                if observed:
                    self.imagined_from.append((n, x, a))
                    q_learning_update(ag.q, x, a, r_im, s_im, stop, cfg.alpha, cfg.gamma)
                    ag.im_s = s_im
                    ag.im_count += 1
                    ag.im_len += 1
                if not observed or stop or ag.im_len >= self.horizon:
                    ag.im_len = 0
                    if self.trial_mode:
                        ag.in_imag_trial = bool(un[U_CHOICE] >= self.p)
        # Every sample of this tick saw the model before its real steps; now add them in
        # agent order, which is eq. 4's order inside a group.
        cells = [(ag.group, x, a, s_next) for ag, x, a, s_next, _ in to_observe]
        self.ema_collisions += len(cells) - len(set(cells))
        for ag, x, a, s_next, rewards in to_observe:
            self.observe(ag, x, a, s_next, rewards)
        for n, term in ended.items():
            ag = self.agents[n]
            ag.trials.append(
                [ag.steps, ag.ret, ag.puddles, float(term), ag.im_count, self.coverage(ag)]
            )
            ag.s = ag.start
            ag.steps, ag.ret, ag.puddles, ag.im_count = 0, 0.0, 0, 0
            if self.trial_mode and self.kshare:
                ag.in_imag_trial = bool(u[n][U_CHOICE] >= self.p)

    def plan(self, ag: Agent, s: int, a: int, s_next: int, r, term: bool, un) -> None:
        """Dyna-Q: remember the last observation of (s, a), then plan on visited pairs."""
        if (s, a) not in ag.last:
            ag.visited.append((s, a))
        ag.last[(s, a)] = (s_next, r, term)
        for i in range(self.cfg.planning_steps):
            k = int(F32(un[U_PLAN + i]) * F32(len(ag.visited)))
            ps, pa = ag.visited[k]
            pn, pr, pt = ag.last[(ps, pa)]
            q_learning_update(ag.q, ps, pa, pr, pn, pt, self.cfg.alpha, self.cfg.gamma)
            ag.im_count += 1

    def coverage(self, ag: Agent) -> float:
        if self.kshare:
            seen = len(self.groups[ag.group].counts)
        elif self.cfg.learner == "dyna":
            seen = len(ag.visited)
        else:
            return 0.0
        return float(F32(seen) / F32(self.valid_pairs))

    # --- views in the batch's layout -------------------------------------------------------

    def q_table(self) -> np.ndarray:
        """[N, S, 4] float32."""
        return np.stack([ag.q for ag in self.agents])

    def counts(self) -> np.ndarray:
        """[G, S, 4, S] int64 group counts."""
        S = self.n_states
        out = np.zeros((len(self.groups), S, 4, S), dtype=np.int64)
        for g, gm in enumerate(self.groups):
            for (s, a), succ in gm.counts.items():
                for s_next, c in succ.items():
                    out[g, s, a, s_next] = c
        return out

    def own_counts(self) -> np.ndarray:
        """[N, S, 4, S] int64: each agent's own real transitions."""
        S = self.n_states
        out = np.zeros((len(self.agents), S, 4, S), dtype=np.int64)
        for n, ag in enumerate(self.agents):
            for (s, a, s_next), c in ag.own_counts.items():
                out[n, s, a, s_next] = c
        return out

    def common_rewards(self) -> np.ndarray:
        """[G, S, 4, S] float32 R_hat of the common kind."""
        S = self.n_states
        out = np.zeros((len(self.groups), S, 4, S), dtype=F32)
        for g, gm in enumerate(self.groups):
            for (s, a, s_next), v in gm.common.items():
                out[g, s, a, s_next] = v
        return out

    def task_rewards(self) -> np.ndarray:
        """[N, S, 4, S] float32 R_hat of the goal kind, per agent."""
        S = self.n_states
        out = np.zeros((len(self.agents), S, 4, S), dtype=F32)
        for n, ag in enumerate(self.agents):
            for (s, a, s_next), v in ag.task.items():
                out[n, s, a, s_next] = v
        return out

    def trials_done(self) -> list[int]:
        return [len(ag.trials) for ag in self.agents]
