"""The tabular trainer: many configs, runs and agents stepped together as one tensor batch.

One tick = every agent that still has real trials to do takes one step (SPEC 4):
1. draw its uniforms (counter-based, so a run's draws never depend on the batch);
2. choose real or imaginary (step mode: w.p. p each step; trial mode: per trial);
3. epsilon-greedy action from the real or the imaginary state;
4. real rows go through the world's kernel, imaginary rows through the model's sample;
5. one Q update per row (real: true reward; imaginary: the sum of R_hat);
6. model and sharing updates from the real rows only;
7. trial bookkeeping into preallocated tensors.
Rows are agents, flat over (config, run, agent); no Python loop runs over them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from envs import World, agent_tensors, load_map, transition, validate_agents
from envs.world import COMMON_KINDS, N_DRAWS
from kshare_torch.learners import LastObservationModel, epsilon_greedy, q_update
from kshare_torch.models import DenseModel, SlotModel
from kshare_torch.rng import Streams
from trainers.config import ConfigError, TrainConfig

METRICS = ("steps", "return", "puddle_hits", "reached_goal", "imaginary_steps", "coverage")
"""Columns of the per-trial record, in trials.csv order after run, agent, trial."""

# Columns of each tick's uniforms.
U_CHOICE, U_EXPLORE, U_ACTION, U_TIE, U_WORLD, U_MODEL = 0, 1, 2, 3, 4, 4 + N_DRAWS
U_PLAN = U_MODEL + 1

BATCH_FIELDS = ("learner", "map", "slip", "alpha", "gamma", "eta", "epsilon", "step_cap",
                "planning_steps", "model", "model_slots", "seed", "device")
"""Fields that must agree for configs to share one batch; the others may differ per row."""


def batch_key(cfg: TrainConfig) -> tuple:
    learner = "dyna" if cfg.learner == "dyna" else "tabular"
    return (learner,) + tuple(getattr(cfg, f) for f in BATCH_FIELDS[1:])


@dataclass
class Member:
    """One config's rows in the batch: rows[start:stop] are its runs x agents."""

    cfg: TrainConfig
    start: int
    stop: int
    n_agents: int
    n_groups: int
    group_offset: int


class TabularBatch:
    """The state of a batch of configs that share a learner family and hyperparameters.

    Args:
        cfgs: resolved configs; `batch_key` must agree across them.
        world: the world (defaults to the configs' map), already on the configs' device.
    """

    def __init__(self, cfgs: list[TrainConfig], world: World | None = None):
        if len({batch_key(c) for c in cfgs}) != 1:
            raise ConfigError("configs in one batch must agree on " + ", ".join(BATCH_FIELDS))
        base = cfgs[0]
        self.cfg = base
        dev = torch.device(base.device)
        self.world = world or load_map(base.map, slip=base.slip, device=dev)
        self.dyna = base.learner == "dyna"
        S = self.world.n_states
        rows: dict[str, list] = {k: [] for k in ("start", "goal", "group", "run", "agent", "p",
                                                 "trial_mode", "horizon", "budget",
                                                 "uses_model")}
        snaps = []
        self.members: list[Member] = []
        n_rows, n_groups = 0, 0
        for cfg in cfgs:
            agents = cfg.agent_specs()
            validate_agents(self.world, agents)
            start, goal = agent_tensors(self.world, agents, "cpu")
            local = cfg.group_index()
            g_count = max(local) + 1
            for r in range(cfg.runs):
                for a in range(len(agents)):
                    rows["start"].append(int(start[a]))
                    rows["goal"].append(int(goal[a]))
                    rows["group"].append(n_groups + r * g_count + local[a])
                    rows["run"].append(cfg.first_run + r)
                    rows["agent"].append(a)
                    rows["p"].append(cfg.p if cfg.learner == "kshare" else 1.0)
                    rows["trial_mode"].append(cfg.mode == "trial")
                    rows["horizon"].append(cfg.horizon if cfg.mode == "step" else cfg.step_cap)
                    rows["budget"].append(cfg.trials)
                    rows["uses_model"].append(cfg.learner == "kshare")
                    snaps.append(list(cfg.snapshot_trials))
            size = cfg.runs * len(agents)
            self.members.append(Member(cfg, n_rows, n_rows + size, len(agents), g_count,
                                       n_groups))
            n_rows += size
            n_groups += cfg.runs * g_count
        t = {k: torch.tensor(v, device=dev) for k, v in rows.items()}
        self.n_rows, self.n_states = n_rows, S
        self.start, self.goal, self.group = t["start"], t["goal"], t["group"]
        self.p, self.trial_mode, self.horizon = t["p"].float(), t["trial_mode"], t["horizon"]
        self.budget, self.uses_model = t["budget"], t["uses_model"]
        self.run_index, self.agent_index = t["run"], t["agent"]
        n_snap = max(len(s) for s in snaps)
        big = max(self.budget.tolist()) + 1
        self.snapshots = torch.tensor([s + [big] * (n_snap - len(s)) for s in snaps], device=dev)
        self.n_bands = n_snap + 1
        n_purposes = U_PLAN + (base.planning_steps if self.dyna else 0)
        self.streams = Streams(base.seed, self.run_index, self.agent_index, n_purposes)
        self.rows = torch.arange(n_rows, device=dev)
        self.row_base = self.rows * S
        self.valid_pairs = int((~self.world.is_wall).sum()) * 4
        self.common_kinds = torch.tensor(COMMON_KINDS, device=dev)
        self.tick = 0

        self.q = torch.zeros(n_rows, S, 4, device=dev)
        self.s = self.start.clone()
        self.im_s = self.start.clone()
        self.im_len = torch.zeros(n_rows, dtype=torch.long, device=dev)
        self.in_imag_trial = torch.zeros(n_rows, dtype=torch.bool, device=dev)
        self.known_goal = torch.zeros(n_rows * S + 1, dtype=torch.bool, device=dev)
        self.steps = torch.zeros(n_rows, dtype=torch.long, device=dev)
        self.ret = torch.zeros(n_rows, dtype=torch.float64, device=dev)
        self.puddles = torch.zeros(n_rows, dtype=torch.long, device=dev)
        self.im_count = torch.zeros(n_rows, dtype=torch.long, device=dev)
        self.trials_done = torch.zeros(n_rows, dtype=torch.long, device=dev)
        self.active = self.trials_done < self.budget
        self.max_trials = int(self.budget.max())
        self.metrics = torch.zeros(n_rows, self.max_trials + 1, len(METRICS),
                                   dtype=torch.float64, device=dev)
        self.visits = torch.zeros(n_rows * self.n_bands * S + 1, dtype=torch.long, device=dev)
        self.n_real = torch.zeros((), dtype=torch.long, device=dev)
        self.n_imag = torch.zeros((), dtype=torch.long, device=dev)

        self.model = None
        self.dyna_model = None
        if self.dyna:
            self.dyna_model = LastObservationModel(n_rows, S, dev)
        elif bool(self.uses_model.any()):
            n_common = int(self.common_kinds.sum())
            args = (self.group, S, self.valid_pairs, base.eta, n_common,
                    len(COMMON_KINDS) - n_common)
            self.model = (SlotModel(*args, slots=base.model_slots) if base.model == "slot"
                          else DenseModel(*args))

    # --- one tick -------------------------------------------------------------------------

    def step(self) -> None:
        """Advance every active agent by one step (real or imaginary)."""
        cfg = self.cfg
        u = self.streams.uniforms(self.tick)
        self.tick += 1
        active = self.active
        if self.model is not None:
            real = torch.where(self.trial_mode, ~self.in_imag_trial, u[:, U_CHOICE] < self.p)
            real = real | ~self.uses_model
            fresh = self.im_len == 0
            im_s = torch.where(fresh, torch.where(self.trial_mode, self.start, self.s), self.im_s)
            x = torch.where(real, self.s, im_s)
        else:
            real = torch.ones_like(active)
            x = self.s
        real_act = active & real
        q_rows = self.q.view(-1, 4)[self.row_base + x]
        a = epsilon_greedy(q_rows, u[:, U_EXPLORE], u[:, U_ACTION], u[:, U_TIE], cfg.epsilon)
        s_real, rewards, term = transition(self.world, x, a, self.goal,
                                           u[:, U_WORLD:U_WORLD + N_DRAWS])
        r_real = rewards.sum(1)
        if self.model is not None:
            imag = active & ~real
            s_im, r_im, observed = self.model.sample(x, a, u[:, U_MODEL])
            stop_im = self.known_goal[self.row_base + s_im]
            imag_ok = imag & observed
            q_update(self.q, x, a, torch.where(real, r_real, r_im),
                     torch.where(real, s_real, s_im), torch.where(real, term, stop_im),
                     real_act | imag_ok, cfg.alpha, cfg.gamma)
            self.model.observe(x, a, s_real, rewards[:, self.common_kinds],
                               rewards[:, ~self.common_kinds], real_act & self.uses_model)
            # Rollouts end at a known own goal, an unobserved pair, or after the horizon.
            length = torch.where(imag_ok, self.im_len + 1, 0)
            rollout_end = imag & (~observed | stop_im | (length >= self.horizon))
            self.im_len = torch.where(imag, torch.where(rollout_end, 0, length), self.im_len)
            self.im_s = torch.where(imag_ok, s_im, im_s)
            self.im_count += imag_ok
            self.n_imag += imag_ok.sum()
        else:
            q_update(self.q, x, a, r_real, s_real, term, real_act, cfg.alpha, cfg.gamma)
            if self.dyna:
                self._plan(x, a, s_real, r_real, term, real_act, u)
        self.known_goal[torch.where(real_act & term, self.row_base + s_real,
                                    self.known_goal.shape[0] - 1)] = True
        band = (self.trials_done[:, None] >= self.snapshots).sum(1)
        visit = (self.rows * self.n_bands + band) * self.n_states + x
        self.visits.index_put_((torch.where(real_act, visit, self.visits.shape[0] - 1),),
                               real_act.long(), accumulate=True)
        self.n_real += real_act.sum()

        self.steps += real_act
        self.ret += torch.where(real_act, r_real, 0.0)
        self.puddles += real_act & (rewards[:, 1] != 0)
        ended = real_act & (term | (self.steps >= cfg.step_cap))
        coverage = (self.model.coverage() if self.model is not None
                    else self.dyna_model.coverage(self.valid_pairs) if self.dyna
                    else torch.zeros_like(self.p))
        record = torch.stack([self.steps.double(), self.ret, self.puddles.double(),
                              term.double(), self.im_count.double(), coverage.double()], 1)
        self.metrics[self.rows, torch.where(ended, self.trials_done, self.max_trials)] = record
        self.trials_done += ended
        self.s = torch.where(ended, self.start, torch.where(real_act, s_real, self.s))
        keep = ~ended
        self.steps *= keep
        self.ret *= keep
        self.puddles *= keep
        self.im_count *= keep
        if self.model is not None:
            # Trial mode: a new trial (after a real one, or an imaginary one that ended) is
            # real w.p. p. The first trial is real: an empty model has nothing to imagine.
            new_trial = self.trial_mode & (ended | (imag & rollout_end))
            self.in_imag_trial = torch.where(new_trial, u[:, U_CHOICE] >= self.p,
                                             self.in_imag_trial)
        self.active = self.trials_done < self.budget

    def _plan(self, s, a, s_next, reward, term, real_act, u) -> None:
        """Dyna-Q: record the real step, then n planning updates from visited pairs."""
        model = self.dyna_model
        model.observe(s, a, s_next, reward, term, real_act)
        for i in range(self.cfg.planning_steps):
            ps, pa, ps_next, pr, pterm, ok = model.draw(u[:, U_PLAN + i])
            ok = ok & real_act
            q_update(self.q, ps, pa, pr, ps_next, pterm, ok, self.cfg.alpha, self.cfg.gamma)
            self.im_count += ok
            self.n_imag += ok.sum()

    # --- the loop ----------------------------------------------------------------------------

    def run(self, progress=None, sync_every: int = 256) -> None:
        """Tick until every agent has its trials; `progress(done, real, imag)` runs at syncs."""
        while True:
            for _ in range(sync_every):
                self.step()
            if self.model is not None and hasattr(self.model, "check"):
                self.model.check()
            if progress is not None:
                progress(int(self.trials_done.sum()), int(self.n_real), int(self.n_imag))
            if not bool(self.active.any()):
                break

    def total_trials(self) -> int:
        return int(self.budget.sum())

    # --- results ---------------------------------------------------------------------------

    def member_results(self, m: Member) -> tuple[dict[str, torch.Tensor], dict]:
        """The trial table (as columns) and final.pt contents of one config."""
        cfg, R, A, S = m.cfg, m.cfg.runs, m.n_agents, self.n_states
        rows = slice(m.start, m.stop)
        rec = self.metrics[rows, :cfg.trials].cpu()  # [R*A, T, F]
        cols = {"run": self.run_index[rows].cpu()[:, None].expand(-1, cfg.trials),
                "agent": self.agent_index[rows].cpu()[:, None].expand(-1, cfg.trials),
                "trial": torch.arange(cfg.trials)[None, :].expand(R * A, -1)}
        for i, name in enumerate(METRICS):
            cols[name] = rec[..., i]
        visits = self.visits[:-1].view(self.n_rows, self.n_bands, S)[rows].cpu()
        n_snap = len(cfg.snapshot_trials)
        final = {
            "q": self.q[rows].cpu().view(R, A, S, 4).clone(),
            "visits": visits.sum(1).view(R, A, S),
            "visits_at": visits[:, :n_snap].cumsum(1).view(R, A, n_snap, S),
            "snapshot_trials": list(cfg.snapshot_trials),
            "model": self._member_model(m),
        }
        return cols, final

    def _member_model(self, m: Member) -> dict[str, torch.Tensor]:
        R, A, S = m.cfg.runs, m.n_agents, self.n_states
        if self.dyna_model is not None:
            d = self.dyna_model
            span = slice(m.start * S * 4, m.stop * S * 4)
            return {"next_state": d.next_state[span].view(R, A, S, 4).cpu(),
                    "reward": d.reward[span].view(R, A, S, 4).cpu(),
                    "n_visited": d.n_visited[m.start:m.stop].view(R, A).cpu()}
        if self.model is None or m.cfg.learner != "kshare":
            return {}
        md = self.model
        G = m.n_groups
        g0, g1 = m.group_offset * S * 4, (m.group_offset + R * G) * S * 4
        a0, a1 = m.start * S * 4, m.stop * S * 4
        w = md.width
        out = {"common_reward": md.common[g0 * w:g1 * w].view(R, G, S, 4, w, -1).cpu(),
               "task_reward": md.task[a0 * w:a1 * w].view(R, A, S, 4, w, -1).cpu(),
               "group": self.group[m.start:m.stop].view(R, A).cpu() - m.group_offset
               - torch.arange(R)[:, None] * G}
        if isinstance(md, SlotModel):
            out["successor"] = md.successor[g0:g1].view(R, G, S, 4, w).to(torch.int32).cpu()
        out["count"] = md.count[g0 * w:g1 * w].view(R, G, S, 4, w).to(torch.int32).cpu()
        return out


def train_batch(cfgs: list[TrainConfig], progress=None) -> tuple[TabularBatch, float]:
    """Train resolved configs that share a batch; returns the batch and its wall seconds."""
    batch = TabularBatch(cfgs)
    t0 = time.perf_counter()
    batch.run(progress)
    return batch, time.perf_counter() - t0
