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

The tables (Q, visits, trial records, models) are indexed by batch row. The per-row vectors
of the tick (ROW_STATE) may cover only the rows that still act: `run` drops finished rows
from them as they finish (`compact`), so stragglers do not pay for the whole batch, and puts
every row back at the end (`expand`). Results do not depend on it (tested bitwise).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from envs import World, agent_tensors, load_map, transition, validate_agents
from envs.world import COMMON_KINDS, N_DRAWS
from kshare_torch.learners import LastObservationModel, epsilon_greedy, q_update_flat
from kshare_torch.models import DenseModel, SlotModel
from kshare_torch.rng import Streams
from trainers.config import ConfigError, ResolvedConfig

METRICS = ("steps", "return", "puddle_hits", "reached_goal", "imaginary_steps", "coverage")
"""Columns of the per-trial record, in trials.csv order after run, agent, trial."""

# Columns of each tick's uniforms.
U_CHOICE, U_EXPLORE, U_ACTION, U_TIE, U_WORLD, U_MODEL = 0, 1, 2, 3, 4, 4 + N_DRAWS
U_PLAN = U_MODEL + 1

BATCH_FIELDS = (
    "learner",
    "map",
    "slip",
    "alpha",
    "gamma",
    "eta",
    "epsilon",
    "step_cap",
    "planning_steps",
    "model",
    "model_slots",
    "seed",
    "device",
    "engine",
)
"""Fields that must agree for configs to share one batch; the others may differ per row."""


def batch_key(cfg: ResolvedConfig) -> tuple:
    learner = "dyna" if cfg.learner == "dyna" else "tabular"
    return (learner,) + tuple(getattr(cfg, f) for f in BATCH_FIELDS[1:])


@dataclass
class _Constants:
    """Index tensors the tick uses every time, made once (see TabularBatch.__init__)."""

    rowT: torch.Tensor
    row_dummy: torch.Tensor
    visit_base: torch.Tensor
    row4: torch.Tensor
    common_idx: torch.Tensor
    task_idx: torch.Tensor
    one: torch.Tensor


ROW_STATE = (
    "start",
    "goal",
    "group",
    "p",
    "trial_mode",
    "horizon",
    "budget",
    "uses_model",
    "run_index",
    "agent_index",
    "rows",
    "row_base",
    "visit_base",
    "s",
    "im_s",
    "im_len",
    "trial_real",
    "trial_acc",
    "trials_done",
    "active",
    "real_steps",
    "imag_steps",
)
"""The tick's per-row vectors: `compact` keeps the acting rows' entries of each."""

SYNC_EVERY = 256
"""Ticks between syncs of `run` (progress, checkpoints, compaction); the fused engine calls
its kernel in whole multiples of it, so both engines end (and checkpoint) on this grid."""

COMPACT_BELOW = 0.75
"""`run` compacts at a sync once at most this share of the working rows still acts."""

U_BLOCK = 64
"""Ticks of uniforms drawn per Streams call (the hash costs ~25 tensor ops per call)."""


@dataclass
class Member:
    """One config's rows in the batch: rows[start:stop] are its runs x agents."""

    cfg: ResolvedConfig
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

    def __init__(self, cfgs: list[ResolvedConfig], world: World | None = None):
        if not all(isinstance(c, ResolvedConfig) for c in cfgs):
            raise TypeError("TabularBatch takes resolved configs: pass cfg.resolved()")
        if len({batch_key(c) for c in cfgs}) != 1:
            raise ConfigError("configs in one batch must agree on " + ", ".join(BATCH_FIELDS))
        base = cfgs[0]
        self.cfg = base
        dev = torch.device(base.device)
        self.world = world or load_map(base.map, slip=base.slip, device=dev)
        self.dyna = base.learner == "dyna"
        S = self.world.n_states
        rows: dict[str, list] = {
            k: []
            for k in (
                "start",
                "goal",
                "group",
                "run",
                "agent",
                "p",
                "trial_mode",
                "horizon",
                "budget",
                "uses_model",
            )
        }
        snaps = []
        self.members: list[Member] = []
        n_rows, n_groups = 0, 0
        for cfg in cfgs:
            agents = cfg.specs
            validate_agents(self.world, agents)
            start, goal = agent_tensors(self.world, agents, "cpu")
            local = cfg.group_ids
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
            self.members.append(Member(cfg, n_rows, n_rows + size, len(agents), g_count, n_groups))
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
        self.visit_base = self.rows * self.n_bands * S  # band 0
        # Trials, real and imaginary steps of the rows that `compact` left out.
        self.retired = torch.zeros(3, dtype=torch.long, device=dev)
        # While compacted: every row's ROW_STATE vectors, and (owner, name, every row's
        # values) of the other per-row vectors (see _row_views).
        self._full: dict[str, torch.Tensor] | None = None
        self._full_views: list[tuple[object, str, torch.Tensor]] = []

        self.q = torch.zeros(n_rows, S, 4, device=dev)
        self.s = self.start.clone()
        self.im_s = self.start.clone()
        self.im_len = torch.zeros(n_rows, dtype=torch.long, device=dev)
        # Trial mode: the current trial is real (the first one is: an empty model has nothing
        # to imagine). Stored positively so `real` needs no negation per tick.
        self.trial_real = torch.ones(n_rows, dtype=torch.bool, device=dev)
        self.known_goal = torch.zeros(n_rows * S + 1, dtype=torch.bool, device=dev)
        # The running record of each row's current trial, in METRICS order: steps, return,
        # puddle hits, reached goal, imaginary steps, coverage. float64 holds the counts
        # exactly; one [N, 6] tensor is written to `metrics` by one index_copy_ per tick.
        self.trial_acc = torch.zeros(n_rows, len(METRICS), dtype=torch.float64, device=dev)
        self.trials_done = torch.zeros(n_rows, dtype=torch.long, device=dev)
        self.active = self.trials_done < self.budget
        self.max_trials = int(self.budget.max())
        T1 = self.max_trials + 1
        self.metrics = torch.zeros(n_rows, T1, len(METRICS), dtype=torch.float64, device=dev)
        self.visits = torch.zeros(n_rows * self.n_bands * S + 1, dtype=torch.long, device=dev)
        self.real_steps = torch.zeros(n_rows, dtype=torch.long, device=dev)
        self.imag_steps = torch.zeros(n_rows, dtype=torch.long, device=dev)

        # Constants of the tick, made once (not tensors of the batch itself, so checkpoints
        # skip them). rowT: a row's first metrics entry; column max_trials is a dummy that
        # the rows whose trial did not end write to.
        trial = torch.arange(T1, device=dev)
        band = (trial[None, :, None] >= self.snapshots[:, None, :]).sum(2)  # [N, T+1]
        self._c = _Constants(
            rowT=self.rows * T1,
            row_dummy=self.rows * T1 + self.max_trials,
            # visit_base[rowT + trials_done] = (row * n_bands + band) * S: a row's visit counts
            # for the snapshot band its trial count is in.
            visit_base=((self.rows[:, None] * self.n_bands + band) * S).reshape(-1),
            row4=self.row_base * 4,
            common_idx=torch.tensor([i for i, c in enumerate(COMMON_KINDS) if c], device=dev),
            task_idx=torch.tensor([i for i, c in enumerate(COMMON_KINDS) if not c], device=dev),
            one=torch.ones((), dtype=torch.long, device=dev),
        )
        self._u_block: tuple[int, torch.Tensor] | None = None

        self.model = None
        self.dyna_model = None
        if self.dyna:
            self.dyna_model = LastObservationModel(n_rows, S, dev)
        elif bool(self.uses_model.any()):
            n_common = int(self.common_kinds.sum())
            args = (
                self.group,
                S,
                self.valid_pairs,
                base.eta,
                n_common,
                len(COMMON_KINDS) - n_common,
            )
            self.model = (
                SlotModel(*args, slots=base.model_slots)
                if base.model == "slot"
                else DenseModel(*args)
            )

    # --- one tick -------------------------------------------------------------------------

    @property
    def n_real(self) -> torch.Tensor:
        """[] long, real steps taken so far (all rows)."""
        return self.real_steps.sum() + self.retired[1]

    @property
    def n_imag(self) -> torch.Tensor:
        """[] long, imaginary steps (kshare) or planning updates (Dyna-Q) so far."""
        return self.imag_steps.sum() + self.retired[2]

    @property
    def n_trials(self) -> torch.Tensor:
        """[] long, real trials completed so far (all rows)."""
        return self.trials_done.sum() + self.retired[0]

    # --- the working set of rows -------------------------------------------------------------

    def _row_views(self) -> list[tuple[object, str]]:
        """(owner, attribute) of every per-row vector outside ROW_STATE: constants of the
        tick and of the model, which a subset of rows selects from but never changes."""
        views = [
            (self._c, "rowT"),
            (self._c, "row_dummy"),
            (self._c, "row4"),
            (self.streams, "key"),
        ]
        if self.model is not None:
            views += [
                (self.model, "group"),
                (self.model, "group_base4"),
                (self.model, "agent_index"),
            ]
        return views

    def compact(self) -> None:
        """Keep only the rows that still act in the tick's per-row vectors.

        Rows that finished are inert (every write of theirs goes to a dummy entry), so
        dropping them changes no result, only the cost of a tick. Dyna-Q's batch is not
        compacted (its model keeps per-row lists by position).
        """
        if self.dyna_model is not None:
            return
        keep = self.active.nonzero()[:, 0]
        if keep.numel() == self.rows.numel():
            return
        if self._full is None:
            self._full = {k: getattr(self, k).clone() for k in ROW_STATE}
            self._full_views = [(o, k, getattr(o, k)) for o, k in self._row_views()]
        self._write_back()
        rows = self.rows[keep]
        for k in ROW_STATE:
            setattr(self, k, getattr(self, k)[keep])
        for owner, k, every_row in self._full_views:
            setattr(owner, k, every_row[rows])
        full = self._full
        self.retired = torch.stack(
            [full["trials_done"].sum(), full["real_steps"].sum(), full["imag_steps"].sum()]
        ) - torch.stack([self.trials_done.sum(), self.real_steps.sum(), self.imag_steps.sum()])
        self._u_block = None  # its rows were the old working set

    def expand(self) -> None:
        """Put every row back into the per-row vectors (undoes `compact`)."""
        if self._full is None:
            return
        self._write_back()
        for k in ROW_STATE:
            setattr(self, k, self._full[k])
        for owner, k, every_row in self._full_views:
            setattr(owner, k, every_row)
        self._full, self._full_views = None, []
        self.retired = torch.zeros_like(self.retired)
        self._u_block = None

    def _write_back(self) -> None:
        for k in ROW_STATE:
            self._full[k][self.rows] = getattr(self, k)

    def world_step(self, s: torch.Tensor, a: torch.Tensor, u: torch.Tensor):
        """The real step of every row: the world's kernel. A subclass may route it elsewhere
        (the benchmark drives it through PuddleWorldEnv.step to time the TorchRL path)."""
        return transition(self.world, s, a, self.goal, u)

    def _uniforms(self) -> torch.Tensor:
        """[N, P] this tick's uniforms, sliced from a block of U_BLOCK ticks drawn at once.

        Blocks start at multiples of U_BLOCK, so a batch restored at any tick meets the same
        values; the block is kept in a tuple so that checkpoints do not store it.
        """
        t0 = self.tick - self.tick % U_BLOCK
        if self._u_block is None or self._u_block[0] != t0:
            self._u_block = (t0, self.streams.uniforms_block(t0, U_BLOCK))
        return self._u_block[1][self.tick - t0]

    def step(self) -> None:
        """Advance every active agent by one step (real or imaginary)."""
        cfg, c = self.cfg, self._c
        u = self._uniforms()
        self.tick += 1
        active = self.active
        model = self.model
        if model is not None:
            # p is 1 for rows without a model (u < 1 always), so they are always real.
            choice = u[:, U_CHOICE] < self.p
            real = torch.where(self.trial_mode, self.trial_real, choice)
            # A fresh rollout starts from the real state (step mode) or the start (trial).
            im_s = torch.where(
                self.im_len == 0, torch.where(self.trial_mode, self.start, self.s), self.im_s
            )
            x = torch.where(real, self.s, im_s)
            real_act = active & real
        else:
            x = self.s
            real_act = active
        rx = self.row_base + x  # the row-state index into q.view(-1, 4)
        a = epsilon_greedy(
            self.q.view(-1, 4).index_select(0, rx),
            u[:, U_EXPLORE],
            u[:, U_ACTION],
            u[:, U_TIE],
            cfg.epsilon,
        )
        qi = rx * 4 + a  # the flat index of Q(x, a) in each row's table
        s_real, rewards, term = self.world_step(x, a, u[:, U_WORLD : U_WORLD + N_DRAWS])
        r_real = rewards.sum(1)
        if model is not None:
            imag = active & ~real
            pair = model.pair_of(qi - c.row4)
            s_im, r_im, observed, succ = model.sample_pairs(pair, qi, u[:, U_MODEL])
            stop_im = self.known_goal[self.row_base + s_im]
            imag_ok = imag & observed
            q_update_flat(
                self.q,
                qi,
                torch.where(real, r_real, r_im),
                self.row_base + torch.where(real, s_real, s_im),
                torch.where(real, term, stop_im),
                real_act | imag_ok,
                cfg.alpha,
                cfg.gamma,
            )
            model.observe_pairs(
                pair,
                qi,
                s_real,
                rewards.index_select(1, c.common_idx),
                rewards.index_select(1, c.task_idx),
                real_act & self.uses_model,
                succ=succ,
            )
            # Rollouts end at a known own goal, an unobserved pair, or after the horizon.
            length = torch.where(imag_ok, self.im_len + 1, 0)
            rollout_end = imag & (~observed | stop_im | (length >= self.horizon))
            self.im_len = torch.where(imag, torch.where(rollout_end, 0, length), self.im_len)
            self.im_s = torch.where(imag_ok, s_im, im_s)
            self.trial_acc[:, 4] += imag_ok
            self.imag_steps += imag_ok
        else:
            q_update_flat(
                self.q, qi, r_real, self.row_base + s_real, term, real_act, cfg.alpha, cfg.gamma
            )
            if self.dyna:
                self._plan(x, a, s_real, r_real, term, real_act, u)
        self.known_goal[
            torch.where(real_act & term, self.row_base + s_real, self.known_goal.shape[0] - 1)
        ] = True
        # Rows that did not act count in the dummy entry (never read).
        self.visits.index_put_(
            (torch.where(real_act, self.visit_base + x, self.visits.shape[0] - 1),),
            c.one,
            accumulate=True,
        )
        self.real_steps += real_act

        acc = self.trial_acc
        acc[:, 0] += real_act
        acc[:, 1] += torch.where(real_act, r_real, 0.0)
        acc[:, 2] += real_act & (rewards[:, 1] != 0)
        acc[:, 3] = term
        acc[:, 5] = (
            model.coverage()
            if model is not None
            else self.dyna_model.coverage(self.valid_pairs)
            if self.dyna
            else 0.0
        )
        ended = real_act & (term | (acc[:, 0] >= cfg.step_cap))
        # Every row writes its record; rows whose trial goes on write to the dummy column.
        self.metrics.view(-1, len(METRICS)).index_copy_(
            0, torch.where(ended, c.rowT + self.trials_done, c.row_dummy), acc
        )
        self.trials_done += ended
        self.visit_base = c.visit_base.index_select(0, c.rowT + self.trials_done)
        self.s = torch.where(ended, self.start, torch.where(real_act, s_real, self.s))
        acc *= ~ended[:, None]
        if model is not None:
            # Trial mode: a new trial (after a real one, or an imaginary one that ended) is
            # real w.p. p.
            new_trial = self.trial_mode & (ended | (imag & rollout_end))
            self.trial_real = torch.where(new_trial, choice, self.trial_real)
        self.active = self.trials_done < self.budget

    def _plan(self, s, a, s_next, reward, term, real_act, u) -> None:
        """Dyna-Q: record the real step, then n planning updates from visited pairs.

        Only acting rows plan, and each has at least the pair just observed, so every
        planning update of an acting row is valid: the counters move by n at once.
        The draws of all n updates depend on u only, so they are gathered together; the
        Q updates themselves stay sequential.
        """
        model, n = self.dyna_model, self.cfg.planning_steps
        model.observe(s, a, s_next, reward, term, real_act)
        if n == 0:
            return
        idx, ps_next, pr, pterm = model.draw_flat(u[:, U_PLAN : U_PLAN + n])  # [N, n] each
        rs_next = self.row_base[:, None] + ps_next
        for i in range(n):
            q_update_flat(
                self.q,
                idx[:, i],
                pr[:, i],
                rs_next[:, i],
                pterm[:, i],
                real_act,
                self.cfg.alpha,
                self.cfg.gamma,
            )
        self.trial_acc[:, 4] += real_act * n
        self.imag_steps += real_act * n

    # --- the loop ----------------------------------------------------------------------------

    def run(self, progress=None, sync_every: int = SYNC_EVERY, compact: bool = True) -> None:
        """Tick until every agent has its trials; `progress(done, real, imag)` runs at syncs.

        compact: at syncs, drop finished rows from the tick (see `compact`); every row is
        back when `run` returns.
        """
        try:
            while True:
                for _ in range(sync_every):
                    self.step()
                if self.model is not None and hasattr(self.model, "check"):
                    self.model.check()
                if progress is not None:  # may checkpoint, which expands the batch
                    progress(int(self.n_trials), int(self.n_real), int(self.n_imag))
                n_active = int(self.active.sum())
                if not n_active:
                    break
                if compact and n_active <= COMPACT_BELOW * self.rows.numel():
                    self.compact()
        finally:
            self.expand()

    # --- results ---------------------------------------------------------------------------

    def member_results(self, m: Member) -> tuple[dict[str, torch.Tensor], dict]:
        """The trial table (as columns) and final.pt contents of one config."""
        cfg, R, A, S = m.cfg, m.cfg.runs, m.n_agents, self.n_states
        rows = slice(m.start, m.stop)
        rec = self.metrics[rows, : cfg.trials].cpu()  # [R*A, T, F]
        cols = {
            "run": self.run_index[rows].cpu()[:, None].expand(-1, cfg.trials),
            "agent": self.agent_index[rows].cpu()[:, None].expand(-1, cfg.trials),
            "trial": torch.arange(cfg.trials)[None, :].expand(R * A, -1),
        }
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
            return {
                "next_state": d.next_state[span].view(R, A, S, 4).cpu().clone(),
                "reward": d.reward[span].view(R, A, S, 4).cpu().clone(),
                "n_visited": d.n_visited[m.start : m.stop].view(R, A).cpu().clone(),
            }
        if self.model is None or m.cfg.learner != "kshare":
            return {}
        md = self.model
        G = m.n_groups
        g0, g1 = m.group_offset * S * 4, (m.group_offset + R * G) * S * 4
        a0, a1 = m.start * S * 4, m.stop * S * 4
        w = md.n_successors
        # clone: a view would save the whole batch's table (every member and the dummy row
        # the torch engine writes to) into this member's final.pt.
        out = {
            "common_reward": md.common[g0 * w : g1 * w].view(R, G, S, 4, w, -1).cpu().clone(),
            "task_reward": md.task[a0 * w : a1 * w].view(R, A, S, 4, w, -1).cpu().clone(),
            "group": self.group[m.start : m.stop].view(R, A).cpu()
            - m.group_offset
            - torch.arange(R)[:, None] * G,
        }
        if isinstance(md, SlotModel):
            out["successor"] = md.successor[g0:g1].view(R, G, S, 4, w).to(torch.int32).cpu()
        out["count"] = md.count[g0 * w : g1 * w].view(R, G, S, 4, w).to(torch.int32).cpu()
        return out
