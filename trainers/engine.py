"""The engine: many configs, runs and agents stepped together as one tensor batch.

One tick = every agent that still has real trials to do takes one step (SPEC 4):
1. draw its uniforms (counter-based, so a run's draws never depend on the batch);
2. choose real or imaginary (step mode: w.p. p each step; trial mode: per trial);
3. epsilon-greedy action from the real or the imaginary state;
4. real rows go through the world's kernel, imaginary rows through the model's sample;
5. the learner's updates (real: true reward; imaginary: the model's);
6. the learner's model updates from the real rows only;
7. known goals, visits and trial bookkeeping into preallocated tensors.
Rows are agents, flat over (config, run, agent); no Python loop runs over them. The learner
fills in its share (the values of part 3, the model's step of part 4, parts 5 and 6;
kshare_torch/learners/base.py lists its methods); the rest is here. The fused engine
(trainers/fused/kernel.py) runs the same parts, with the same numbers, compiled.

State as data: every per-row vector of the tick lives in one TensorDict, `state`, with batch
size [n] (ROW_KEYS, plus the learner's `row_state`). `run` drops finished rows from it as they
finish (`compact`: `state = full[keep]`), so stragglers do not pay for the whole batch, and
writes them back (`full[rows] = state`) when it returns. The tables (Q, models, visits, trial
records) are indexed by batch row and group, which the state carries. Results do not depend
on compaction (tested bitwise).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict

from envs import World, agent_tensors, load_map, transition, validate_agents
from envs.world import N_DRAWS, REWARD_KINDS
from kshare_torch.learners import registry
from kshare_torch.learners.base import Step, epsilon_greedy
from kshare_torch.learners.teams import Teams, team_of
from kshare_torch.model.exchange import Local
from kshare_torch.rng import (
    U_ACTION,
    U_CHOICE,
    U_EXPLORE,
    U_MODEL,
    U_PLAN,
    U_TIE,
    U_WORLD,
    Streams,
)
from trainers.config import ConfigError, ResolvedConfig

METRICS = ("steps", "return", "puddle_hits", "reached_goal", "imaginary_steps", "coverage")
"""Columns of the per-trial record, in trials.csv order after run, agent, trial."""
STEPS, RETURN, PUDDLE_HITS, REACHED_GOAL, IMAGINARY_STEPS, COVERAGE = range(len(METRICS))
"""The columns' indices (both engines write the record by these names)."""
_PUDDLE = REWARD_KINDS.index("puddle")

BATCH_FIELDS = (
    "learner",
    "map",
    "slip",
    "alpha",
    "alpha_schedule",  # the step-size reading (kshare_torch/learners/schedule.py)
    "alpha_power",
    "gamma",
    "eta",
    "epsilon",
    "step_cap",
    "planning_steps",
    "kappa",
    "theta",
    "world_change",
    "real_steps",
    "share",
    "share_every",
    "model",
    "model_slots",
    "seed",
    "device",
    "engine",
)
"""Fields that must agree for configs to share one batch; the others may differ per row.
"learner" agrees by family (kshare_torch.learners.registry.REGISTRY): Q-learning rows join
the proposed method's batch as rows that never imagine."""

ROW_KEYS = (
    # What a row is (constant): batch row, config-given settings, indices into the tables.
    "row",
    "start",
    "goal",
    "group",
    "team",
    "p",
    "trial_mode",
    "horizon",
    "budget",
    "real_budget",
    "uses_model",
    "run",
    "agent",
    "row_base",
    "row4",
    "row_trials",
    "row_dummy",
    "stream_key",
    # What the tick changes.
    "s",
    "im_s",
    "im_len",
    "trial_real",
    "trial_acc",
    "trials_done",
    "active",
    "real_steps",
    "imag_steps",
    "visit_base",
)
"""The engine's per-row vectors in `state` (the learner may add its own)."""

NO_BUDGET = 2**62
"""`real_budget` of a row whose run ends after its trials (no real-step budget)."""

SYNC_EVERY = 256
"""Ticks between syncs of `run` (progress, checkpoints, compaction); the fused engine calls
its kernel in whole multiples of it, so both engines end (and checkpoint) on this grid."""

COMPACT_BELOW = 0.75
"""`run` compacts at a sync once at most this share of the working rows still acts."""

U_BLOCK = 64
"""Ticks of uniforms drawn per Streams call (the hash costs ~25 tensor ops per call)."""

CHECKPOINT_FORMAT = 2
"""Version of `state_dict`'s layout; a checkpoint of another version is refused."""


def batch_key(cfg: ResolvedConfig) -> tuple:
    """Configs with equal keys share one batch (one tensor program)."""
    info = registry.info(cfg)
    key = (info.family,) + tuple(getattr(cfg, f) for f in BATCH_FIELDS[1:])
    # A learner that trains alone (the DQN learner: its networks' settings and its runs are
    # one stack of networks) batches a config only with its equals.
    return key + ((cfg,) if info.trains_alone else ())


@dataclass
class Member:
    """One config's rows in the batch: rows[start:stop] are its runs x agents."""

    cfg: ResolvedConfig
    start: int
    stop: int
    n_agents: int
    n_groups: int
    group_offset: int
    imagines: bool
    """Its rows imagine from the group model (the registry's word on its learner)."""


class Batch:
    """A batch of configs of one learner family and hyperparameters, and its learner.

    Args:
        cfgs: resolved configs; `batch_key` must agree across them.
        world: the world (defaults to the configs' map), already on the configs' device.
    """

    def __init__(self, cfgs: list[ResolvedConfig], world: World | None = None):
        if not all(isinstance(c, ResolvedConfig) for c in cfgs):
            raise TypeError("Batch takes resolved configs: pass cfg.resolved()")
        if len({batch_key(c) for c in cfgs}) != 1:
            raise ConfigError("configs in one batch must agree on " + ", ".join(BATCH_FIELDS))
        base = cfgs[0]
        self.cfg = base
        self.device = dev = torch.device(base.device)
        self.world = world or load_map(base.map, slip=base.slip, device=dev)
        self.worlds = ((0, self.world),) + tuple(
            (tick, load_map(name, slip=base.slip, device=dev)) for tick, name in base.world_changes
        )
        """(tick, World): the world in force from each tick on (`--world-change`); the first is
        `world`, whose size and walls the tables and the coverage are measured by."""
        S = self.world.n_states
        keys = ("start", "goal", "group", "team", "run", "agent", "p", "trial_mode", "horizon")
        rows: dict[str, list] = {k: [] for k in (*keys, "budget", "real_budget", "uses_model")}
        snaps = []
        self.members: list[Member] = []
        n_rows, n_groups, n_teams = 0, 0, 0
        for cfg in cfgs:
            agents = cfg.specs
            try:
                validate_agents(self.world, agents)
            except ValueError as err:
                raise ConfigError(f"--agents on map {cfg.map}: {err}") from None
            start, goal = agent_tensors(self.world, agents, "cpu")
            # With --share q each agent's model is its own: its team alone shares its group.
            local = list(range(len(agents))) if cfg.share == "q" else cfg.group_ids
            g_count = max(local) + 1
            teams = team_of(list(cfg.group_ids), len(agents), cfg.runs, n_teams)
            imagines = registry.info(cfg).imagines
            for r in range(cfg.runs):
                for a in range(len(agents)):
                    rows["start"].append(int(start[a]))
                    rows["goal"].append(int(goal[a]))
                    rows["group"].append(n_groups + r * g_count + local[a])
                    rows["team"].append(teams[r * len(agents) + a])
                    rows["run"].append(cfg.first_run + r)
                    rows["agent"].append(a)
                    rows["p"].append(cfg.p if imagines else 1.0)
                    rows["trial_mode"].append(cfg.mode == "trial")
                    rows["horizon"].append(cfg.horizon if cfg.mode == "step" else cfg.step_cap)
                    rows["budget"].append(cfg.trials)
                    rows["real_budget"].append(NO_BUDGET if cfg.real_steps is None
                                               else cfg.real_steps)  # fmt: skip
                    rows["uses_model"].append(imagines)
                    snaps.append(list(cfg.snapshot_trials))
            size = cfg.runs * len(agents)
            self.members.append(
                Member(cfg, n_rows, n_rows + size, len(agents), g_count, n_groups, imagines)
            )
            n_rows += size
            n_groups += cfg.runs * g_count
            n_teams = max(teams) + 1
        t = {k: torch.tensor(v, device=dev) for k, v in rows.items()}
        t["p"] = t["p"].float()
        self.run_index, self.agent_index = t["run"], t["agent"]  # [N] every row's (constant)
        self.n_rows, self.n_states = n_rows, S
        self.group = t["group"]  # [N] every row's group (the learner's model layout)
        self.any_uses_model = bool(t["uses_model"].any())
        self.valid_pairs = int((~self.world.is_wall).sum()) * 4
        self.teams = Teams(t["team"], base.share, base.share_every, S)
        """What passes between a team's members besides its model (`--share`)."""
        self.tick = 0
        budget = t["budget"]
        self.max_trials = int(budget.max())
        T1 = self.max_trials + 1
        n_snap = max(len(s) for s in snaps)
        big = self.max_trials + 1
        snapshots = torch.tensor([s + [big] * (n_snap - len(s)) for s in snaps], device=dev)
        self.n_bands = n_snap + 1

        # The tables, indexed by batch row (and the visit band). Rows that do not write this
        # tick write to the dummy last entry (never read).
        self.known_goal = torch.zeros(n_rows * S + 1, dtype=torch.bool, device=dev)
        # The record of each row's trials in METRICS order; column max_trials is a dummy
        # that the rows whose trial did not end write to. float64 holds the counts exactly.
        self.metrics = torch.zeros(n_rows, T1, len(METRICS), dtype=torch.float64, device=dev)
        self.visits = torch.zeros(n_rows * self.n_bands * S + 1, dtype=torch.long, device=dev)
        # visit_bases[row_trials + trials_done] = (row * n_bands + band) * S: a row's visit
        # counts for the snapshot band its trial count is in.
        row = torch.arange(n_rows, device=dev)
        trial = torch.arange(T1, device=dev)
        band = (trial[None, :, None] >= snapshots[:, None, :]).sum(2)  # [N, T+1]
        self.visit_bases = ((row[:, None] * self.n_bands + band) * S).reshape(-1)
        self._one = torch.ones((), dtype=torch.long, device=dev)

        self.info = registry.info(base)
        """The batch's learner in the registry (kshare_torch.learners.registry.LearnerInfo)."""
        self.learner = registry.make(self)
        n_purposes = U_PLAN + self.learner.extra_purposes
        self.streams = Streams(base.seed, t["run"], t["agent"], n_purposes)
        row_base = row * S
        zeros = torch.zeros(n_rows, dtype=torch.long, device=dev)
        self.state = TensorDict(
            {
                "row": row,
                **t,
                "row_base": row_base,
                "row4": row_base * 4,
                "row_trials": row * T1,
                "row_dummy": row * T1 + self.max_trials,
                "stream_key": self.streams.key,
                "s": t["start"].clone(),
                "im_s": t["start"].clone(),
                "im_len": zeros.clone(),
                # Trial mode: the current trial is real (the first one is: an empty model has
                # nothing to imagine). Stored positively so `real` needs no negation per tick.
                "trial_real": torch.ones(n_rows, dtype=torch.bool, device=dev),
                # The running record of each row's current trial, in METRICS order; one
                # [N, 6] tensor is written to `metrics` by one index_copy_ per tick.
                "trial_acc": torch.zeros(n_rows, len(METRICS), dtype=torch.float64, device=dev),
                "trials_done": zeros.clone(),
                "active": zeros < budget,
                "real_steps": zeros.clone(),
                "imag_steps": zeros.clone(),
                "visit_base": self.visit_bases.index_select(0, row * T1),
                **self.learner.row_state(),
            },
            batch_size=[n_rows],
            device=dev,
        )
        # While compacted or restricted: every row's state (`state` holds the acting rows'),
        # and the trials, real and imaginary steps of the home rows left out.
        self._full: TensorDict | None = None
        self.home: torch.Tensor | None = None
        """The rows this process runs (`restrict`; None: every row)."""
        self.exchange = Local()
        """How this process's rows meet the others' (kshare_torch/model/exchange.py)."""
        self.retired = torch.zeros(3, dtype=torch.long, device=dev)
        self._u_block: tuple[int, torch.Tensor] | None = None
        # Each row's trials done and real steps when the world changed (-1: not yet), so
        # that a study can find the trials after a change (`note_changes`).
        self.at_change = torch.full((n_rows, len(self.worlds) - 1, 2), -1, dtype=torch.long,
                                    device=dev)  # fmt: skip
        self._noted = 0

    # --- counters -------------------------------------------------------------------------

    @property
    def n_real(self) -> torch.Tensor:
        """[] long, real steps taken so far (all rows)."""
        return self.state["real_steps"].sum() + self.retired[1]

    @property
    def n_imag(self) -> torch.Tensor:
        """[] long, imaginary steps (kshare) or planning updates (Dyna-Q) so far."""
        return self.state["imag_steps"].sum() + self.retired[2]

    @property
    def n_trials(self) -> torch.Tensor:
        """[] long, real trials completed so far (all rows)."""
        return self.state["trials_done"].sum() + self.retired[0]

    @property
    def any_active(self) -> bool:
        """Whether any row acts still, in this process or (distributed) in any other."""
        return bool(self.exchange.total(self.state["active"].sum()) > 0)

    # --- the working set of rows -------------------------------------------------------------

    def restrict(self, rows: torch.Tensor, exchange) -> None:
        """Run only `rows` (this process's shard) from now on; `exchange` meets the others'.

        The tables stay whole (indexed by batch row); the other rows never act here.
        """
        self.home, self.exchange = rows, exchange
        self.learner.exchange = exchange
        self.teams.restrict(rows, exchange)
        self._full = self._every_row().clone()
        self.state = self._full[rows]
        self._retire()

    def compact(self) -> None:
        """Keep only the rows that still act in `state`.

        Rows that finished are inert (every write of theirs goes to a dummy entry), so
        dropping them changes no result, only the cost of a tick.
        """
        st = self.state
        keep = st["active"].nonzero()[:, 0]
        if keep.numel() == st.batch_size[0]:
            return
        full = self._every_row()
        if self._full is None:
            self._full = full.clone()
        self.state = st[keep]
        self._retire()
        self._u_block = None  # its rows were the old working set

    def expand(self) -> None:
        """Put every home row back into `state` (undoes `compact`)."""
        if self._full is None:
            return
        full = self._every_row()
        if self.home is None:
            self.state, self._full = full, None
        else:
            self.state = full[self.home]
        self._retire()
        self._u_block = None

    def _every_row(self) -> TensorDict:
        """Every row's state, the working rows written back (the state itself if whole)."""
        if self._full is None:
            return self.state
        self._full[self.state["row"]] = self.state
        return self._full

    def _retire(self) -> None:
        """Count the trials and steps of the home rows that `state` leaves out."""
        if self._full is None:
            self.retired = torch.zeros_like(self.retired)
            return
        home = self._full if self.home is None else self._full[self.home]
        keys = ("trials_done", "real_steps", "imag_steps")
        self.retired = torch.stack([home[k].sum() for k in keys]) - torch.stack(
            [self.state[k].sum() for k in keys]
        )

    # --- one tick -------------------------------------------------------------------------

    def world_index(self, tick: int) -> int:
        """The entry of `worlds` in force once `tick` ticks are done."""
        return sum(1 for t, _ in self.worlds[1:] if tick >= t)

    def next_change(self, tick: int) -> int | None:
        """The first tick after `tick` at which the world changes (None: it never does)."""
        return next((t for t, _ in self.worlds[1:] if t > tick), None)

    def note_changes(self) -> None:
        """Record every row's trials done and real steps at each world change the batch's
        tick has reached (both engines call it where their ticks meet a change, and when a
        run ends)."""
        while self._noted < len(self.worlds) - 1 and self.tick >= self.worlds[self._noted + 1][0]:
            every = self._every_row()
            self.at_change[:, self._noted, 0] = every["trials_done"]
            self.at_change[:, self._noted, 1] = every["real_steps"]
            self._noted += 1

    def world_step(self, s: torch.Tensor, a: torch.Tensor, u: torch.Tensor):
        """The real step of every row: the world's kernel, on the map in force. A subclass may
        route it elsewhere (the benchmark drives it through PuddleWorldEnv.step to time the
        TorchRL path)."""
        world = self.worlds[self.world_index(self.tick - 1)][1]
        return transition(world, s, a, self.state["goal"], u)

    def _uniforms(self) -> torch.Tensor:
        """[n, P] this tick's uniforms, sliced from a block of U_BLOCK ticks drawn at once.

        Blocks start at multiples of U_BLOCK, so a batch restored at any tick meets the same
        values; the block is kept in a tuple so that checkpoints do not store it.
        """
        t0 = self.tick - self.tick % U_BLOCK
        if self._u_block is None or self._u_block[0] != t0:
            key = self.state["stream_key"]
            self._u_block = (t0, self.streams.uniforms_block(t0, U_BLOCK, key))
        return self._u_block[1][self.tick - t0]

    def step(self) -> None:
        """Advance every active agent by one step (real or imaginary): parts 1-7 of the module
        docstring, numbered as in its compiled twin, the fused engine's `run_block`
        (trainers/fused/kernel.py)."""
        cfg, st, learner = self.cfg, self.state, self.learner
        if len(self.worlds) > 1:
            self.note_changes()
        # 1. the rows' draws of this tick
        u = self._uniforms()
        self.tick += 1
        active, s, row_base = st["active"], st["s"], st["row_base"]
        trial_mode = st["trial_mode"]
        # 2. real or imaginary
        if learner.imagines:
            # p is 1 for rows without a model (u < 1 always), so they are always real.
            choice = u[:, U_CHOICE] < st["p"]
            real = torch.where(trial_mode, st["trial_real"], choice)
            # A fresh rollout starts from the real state (step mode) or the start (trial).
            im_len = st["im_len"]
            im_s = torch.where(im_len == 0, torch.where(trial_mode, st["start"], s), st["im_s"])
            x = torch.where(real, s, im_s)
            real_act = active & real
        else:
            real, x, real_act = None, s, active
        # 3. epsilon-greedy on the learner's values
        rx = row_base + x  # the row-state index into the learner's [N * S, 4] values
        a = epsilon_greedy(
            learner.values(st, x, rx),
            u[:, U_EXPLORE],
            u[:, U_ACTION],
            u[:, U_TIE],
            learner.epsilon(st),
        )
        qi = rx * 4 + a  # the flat index of Q(x, a) in each row's table
        # 4. the world's step (every row; the imaginary rows' results go unused) ...
        s_real, rewards, term = self.world_step(x, a, u[:, U_WORLD : U_WORLD + N_DRAWS])
        r_real = rewards.sum(1)
        own_u = u[:, U_PLAN:]
        acc = st["trial_acc"]
        if learner.imagines:
            imag = active & ~real
            # ... and the model's
            dream = learner.imagine(st, qi, u[:, U_MODEL])
            sample = dream[0]
            stop_im = self.known_goal[row_base + sample.s_next]
            imag_ok = imag & sample.observed
            step = Step(x, a, qi, real, real_act, s_real, rewards, r_real, term, own_u,
                        imag_ok, dream, stop_im)  # fmt: skip
            # 5. the learner's updates; 6. the real transitions, for the model
            learner.learn(st, step)
            learner.observe(st, step)
            # 7. rollouts end at a known own goal, an unobserved pair, or after the horizon
            length = torch.where(imag_ok, im_len + 1, 0)
            rollout_end = imag & (~sample.observed | stop_im | (length >= st["horizon"]))
            st["im_len"] = torch.where(imag, torch.where(rollout_end, 0, length), im_len)
            st["im_s"] = torch.where(imag_ok, sample.s_next, im_s)
            acc[:, IMAGINARY_STEPS] += imag_ok
            st["imag_steps"] += imag_ok
        else:
            step = Step(x, a, qi, real, real_act, s_real, rewards, r_real, term, own_u)
            # 5. the learner's updates (and its planning); 6. the real transitions
            planned = learner.learn(st, step)
            learner.observe(st, step)
            if planned is not None:
                acc[:, IMAGINARY_STEPS] += planned
                st["imag_steps"] += planned
        # 7. known goals, visits, the trials' records
        self.known_goal[
            torch.where(real_act & term, row_base + s_real, self.known_goal.shape[0] - 1)
        ] = True
        if self.teams.shares:  # the others' transitions, or the average of the Q-tables
            self.teams.after_tick(learner, self.known_goal, st, step, self.tick)
        # Rows that did not act count in the dummy entry (never read).
        self.visits.index_put_(
            (torch.where(real_act, st["visit_base"] + x, self.visits.shape[0] - 1),),
            self._one,
            accumulate=True,
        )
        st["real_steps"] += real_act

        acc[:, STEPS] += real_act
        acc[:, RETURN] += torch.where(real_act, r_real, 0.0)
        acc[:, PUDDLE_HITS] += real_act & (rewards[:, _PUDDLE] != 0)
        acc[:, REACHED_GOAL] = term
        acc[:, COVERAGE] = learner.coverage(st)
        ended = real_act & (
            term | (acc[:, STEPS] >= cfg.step_cap) | (st["real_steps"] >= st["real_budget"])
        )
        # Every row writes its record; rows whose trial goes on write to the dummy column.
        row_trials, trials_done = st["row_trials"], st["trials_done"]
        self.metrics.view(-1, len(METRICS)).index_copy_(
            0, torch.where(ended, row_trials + trials_done, st["row_dummy"]), acc
        )
        trials_done += ended
        st["visit_base"] = self.visit_bases.index_select(0, row_trials + trials_done)
        st["s"] = torch.where(ended, st["start"], torch.where(real_act, s_real, s))
        acc *= ~ended[:, None]
        if learner.imagines:
            # Trial mode: a new trial (after a real one, or an imaginary one that ended) is
            # real w.p. p.
            new_trial = trial_mode & (ended | (imag & rollout_end))
            st["trial_real"] = torch.where(new_trial, choice, st["trial_real"])
        active = (trials_done < st["budget"]) & (st["real_steps"] < st["real_budget"])
        st["active"] = active
        learner.after_tick(st, step, ended, self.tick)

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
                self.learner.check()
                counts = torch.stack(
                    [self.n_trials, self.n_real, self.n_imag, self.state["active"].sum()]
                )
                done, real, imag, n_active = self.exchange.total(counts).tolist()
                if progress is not None:  # may checkpoint
                    progress(done, real, imag)
                if not n_active:  # no row acts in any process
                    break
                here = int(counts[3])  # this process's own rows decide its compaction
                small = here <= COMPACT_BELOW * self.state.batch_size[0]
                if compact and self.learner.compacts and small:
                    self.compact()
            self.note_changes()
        finally:
            self.expand()

    # --- checkpoints -------------------------------------------------------------------------

    def state_dict(self) -> dict:
        """Everything the batch changes: the tick, every row's state, the tables and the
        learner's. The random streams are counter based, so the tick is their whole state."""
        return {
            "format": CHECKPOINT_FORMAT,
            "learner": registry.name_of(self.cfg),
            "tick": self.tick,
            "rows": {k: v.cpu() for k, v in self._every_row().items()},  # every row
            "tables": {
                "known_goal": self.known_goal.cpu(),
                "metrics": self.metrics.cpu(),
                "visits": self.visits.cpu(),
                "at_change": self.at_change.cpu(),
                "team_entries": self.team_entries.cpu(),
            },
            "learner_state": _to_cpu(self.learner.state_dict()),
        }

    def load_state_dict(self, state: dict) -> None:
        """Load `state_dict` output into a batch built from the same configs; ConfigError
        (one line) when it was written by another version or does not fit."""
        if state.get("format") != CHECKPOINT_FORMAT or state.get("learner") != registry.name_of(
            self.cfg
        ):
            raise ConfigError("was written by another version or learner of kshare_torch")
        every = self._every_row()
        try:
            for k, v in state["rows"].items():
                if k not in every.keys() or every[k].shape != v.shape:
                    raise ValueError(f"rows.{k}: {tuple(v.shape)}")
                every[k].copy_(v)
            for k, v in state["tables"].items():
                current = getattr(self, k)
                if current.shape != v.shape:
                    raise ValueError(f"{k}: {tuple(v.shape)} against {tuple(current.shape)}")
                current.copy_(v)
            self.learner.load_state_dict(state["learner_state"])
        except (KeyError, ValueError) as err:
            raise ConfigError(f"does not fit this config ({err})") from None
        self.tick = state["tick"]
        self._noted = int((self.at_change[0, :, 0] >= 0).sum()) if self.n_rows else 0
        if self._full is not None:  # the working rows: back to the home rows, as loaded
            self.state = self._full if self.home is None else self._full[self.home]
            if self.home is None:
                self._full = None
            self._retire()
        self._u_block = None

    @property
    def team_entries(self) -> torch.Tensor:
        """[T] the Q entries each team member has sent so far (`Teams.entries`)."""
        return self.teams.entries

    # --- results ---------------------------------------------------------------------------

    def summary(self, m: Member, cols: dict[str, torch.Tensor], wall: float) -> dict:
        """summary.json's entries for one config's trial columns (`member_results`)."""
        steps = torch.zeros(m.cfg.runs * m.n_agents, dtype=torch.long)
        place = (cols["run"] - m.cfg.first_run) * m.n_agents + cols["agent"]
        steps.index_add_(0, place.reshape(-1), cols["steps"].reshape(-1).long())
        steps = steps.view(m.cfg.runs, m.n_agents)
        return {
            "wall_seconds": wall,
            "batch_rows": self.n_rows,
            "ticks": self.tick,
            "real_steps": int(cols["steps"].sum()),
            "imaginary_steps": int(cols["imaginary_steps"].sum()),
            **self.learner.summary(),
            "communication": self.teams.communication(m, steps, slice(m.start, m.stop)),
        }

    def row_tables(self) -> dict[str, torch.Tensor]:
        """The tables that hold one entry per batch row in dim 0 (views): what a row's
        process must hand over for the results (trainers/distributed.py)."""
        visits = self.visits[:-1].view(self.n_rows, -1)
        return {"metrics": self.metrics, "visits": visits, "at_change": self.at_change,
                **self.learner.row_tables()}  # fmt: skip

    def member_results(self, m: Member) -> tuple[dict[str, torch.Tensor], dict]:
        """The trial table (as columns) and final.pt contents of one config."""
        cfg, R, A, S = m.cfg, m.cfg.runs, m.n_agents, self.n_states
        rows = slice(m.start, m.stop)
        rec = self.metrics[rows, : cfg.trials].cpu()  # [R*A, T, F]
        st = self._every_row()
        cols = {
            "run": st["run"][rows].cpu()[:, None].expand(-1, cfg.trials),
            "agent": st["agent"][rows].cpu()[:, None].expand(-1, cfg.trials),
            "trial": torch.arange(cfg.trials)[None, :].expand(R * A, -1),
        }
        for i, name in enumerate(METRICS):
            cols[name] = rec[..., i]
        if cfg.real_steps is not None:  # budgets of real steps: each agent's trials, as many
            # A recorded trial has at least one step (the metrics, unlike the row state, are
            # whole in every process of a distributed run).
            keep = rec[..., STEPS] > 0
            cols = {k: v[keep] for k, v in cols.items()}
        visits = self.visits[:-1].view(self.n_rows, self.n_bands, S)[rows].cpu()
        n_snap = len(cfg.snapshot_trials)
        learnt = self.learner.export(m, st)
        final = {
            "q": learnt.pop("q"),
            **{k: v for k, v in learnt.items() if k != "model"},
            "visits": visits.sum(1).view(R, A, S),
            "visits_at": visits[:, :n_snap].cumsum(1).view(R, A, n_snap, S),
            "snapshot_trials": list(cfg.snapshot_trials),
            "model": learnt.get("model", {}),
        }
        if len(self.worlds) > 1:
            at = self.at_change[rows].cpu().view(R, A, -1, 2)
            final["world_change"] = {
                "ticks": [t for t, _ in self.worlds[1:]],
                "trials_done": at[..., 0].clone(),
                "real_steps": at[..., 1].clone(),
            }
        return cols, final


def _to_cpu(tree):
    if isinstance(tree, torch.Tensor):
        return tree.detach().cpu()
    if isinstance(tree, dict):
        return {k: _to_cpu(v) for k, v in tree.items()}
    return tree
