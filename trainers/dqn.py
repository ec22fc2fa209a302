"""The DQN trainer (issue #7): neural Q-learning with the shared environment model.

One tick = every agent that still has real trials to do takes one step, as in
trainers/tabular.py (SPEC 4, step mode):
1. draw its uniforms (counter-based streams);
2. real w.p. p, otherwise one step of an imaginary rollout in its group's model (a rollout
   starts at the agent's real state, follows the same epsilon-greedy policy and ends at a known
   own goal, at an unobserved pair or after H steps);
3. epsilon-greedy action from the agent's own Q-network;
4. real rows go through the world's kernel and into the agent's replay ring; imaginary rows
   go through `SlotModel.sample` and into the agent's imaginary ring;
5. model and sharing updates from the real rows only (the same SlotModel and group index as
   the tabular learner);
6. every `train_every` ticks one gradient step of every network: B samples per agent, each
   one imaginary w.p. 1 - p (from the imaginary ring) and real otherwise (from the replay
   ring), so the share of imaginary data in training is 1 - p, as the share of imaginary
   Q-updates is in the tabular learner;
7. trial bookkeeping, visits and metrics exactly as in the tabular trainer.
Rows are agents, flat over (run, agent); no Python loop runs over them.

Rewards enter the loss multiplied by `reward_scale` (the goal's +200 would otherwise give
Q targets of ~200 and very large early gradients); the Q-values written to final.pt are
divided back, so they are in the units of the tabular Q-table.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

import kshare_torch
from envs import agent_tensors, load_map, transition, validate_agents
from envs.agents import parse_agents
from envs.world import COMMON_KINDS, N_DRAWS
from kshare_torch.dqn import ENCODINGS, AgentRing, BatchedQNet, DQNLearner
from kshare_torch.learners import epsilon_greedy
from kshare_torch.models import SlotModel
from kshare_torch.rng import Streams
from kshare_torch.runs import trials_frame, write_run
from trainers.config import (
    ConfigError,
    check_shared_fields,
    default_snapshots,
    parse_groups,
    raise_failed,
)
from trainers.tabular import METRICS

U_CHOICE, U_EXPLORE, U_ACTION, U_TIE, U_WORLD, U_MODEL = 0, 1, 2, 3, 4, 4 + N_DRAWS
N_TICK_PURPOSES = U_MODEL + 1
# The minibatch streams are keyed by the gradient step; a salted seed keeps them apart.
_BATCH_SEED_SALT = 0x5DEECE66


@dataclass(frozen=True)
class DQNConfig:
    """One DQN experiment: R runs of A agents, each agent with its own Q-network."""

    agents: str = "table1"
    """Agent set (table1, case7, case8, case9) or 'sx,sy:gx,gy;...'."""
    groups: str = "none"
    """Model-sharing groups: none (each agent alone), all, or 1-based agents like '1,2;3,4'."""
    map: str = "puddle25"
    """A shipped map name (puddle25, maze9) or the path of a map file."""
    slip: float = 0.2
    """Probability that a move slips to one of the two perpendicular directions (0.1 each)."""
    runs: int = 4
    """Independent runs, batched together."""
    trials: int = 100
    """Real trials each agent completes (the budget T)."""
    seed: int = 0
    """Seed of the counter-based random streams and of the network initialisation."""
    first_run: int = 0
    """Index of the first run: --first-run 5 --runs 1 replays run 5 of a sweep."""
    p: float = 1 / 11
    """Probability of a real step, and the share of real samples in each minibatch; 1: no model."""
    gamma: float = 0.95
    """Discount rate (Table 3)."""
    eta: float = 0.9
    """Model learning rate of the reward averages, eq. 4 (Table 3)."""
    epsilon: float = 0.1
    """Exploration rate of the epsilon-greedy policy (Table 3)."""
    horizon: int = 50
    """H: steps per imaginary rollout."""
    step_cap: int = 5000
    """Steps after which a real trial is cut off; it still counts as a trial."""
    model_slots: int = 4
    """Successors kept per (s, a) by the slot model (a move here reaches at most 3 cells)."""
    encoding: Literal["onehot", "xy"] = "onehot"
    """State encoding: onehot (the cell, S inputs) or xy (the cell's x, y scaled to [-1, 1])."""
    hidden: tuple[int, ...] = (64,)
    """Hidden layer sizes of each agent's MLP (ReLU)."""
    lr: float = 3e-3
    """Adam step size."""
    batch_size: int = 32
    """Samples per agent per gradient step."""
    buffer_size: int = 20000
    """Real transitions kept per agent (the replay ring)."""
    imag_buffer_size: int = 2000
    """Imaginary transitions kept per agent (recent ones only: the model keeps improving)."""
    train_every: int = 1
    """Ticks between gradient steps."""
    warmup: int = 32
    """Transitions an agent must hold (real plus imaginary) before its samples count."""
    target: Literal["soft", "hard"] = "soft"
    """Target network update: soft (Polyak averaging, rate tau) or hard (copy)."""
    tau: float = 0.01
    """Soft target update rate per gradient step."""
    target_interval: int = 200
    """Gradient steps between hard target copies."""
    loss: Literal["smooth_l1", "l2"] = "smooth_l1"
    """TD loss: smooth_l1 (Huber) or l2."""
    reward_scale: float = 0.01
    """Rewards are multiplied by this in the loss (Q is reported unscaled)."""
    snapshot_trials: tuple[int, ...] = ()
    """Trials at which visit counts are snapshot. Default: 5%, 20% and 100% of trials."""
    device: str = "cpu"
    """Torch device: cpu or cuda (the same code runs on both)."""

    def resolved(self) -> DQNConfig:
        """Fill defaults and validate every field."""
        cfg = dataclasses.replace(
            self, hidden=tuple(int(h) for h in self.hidden),
            snapshot_trials=tuple(self.snapshot_trials) or default_snapshots(self.trials))
        cfg.validate()
        return cfg

    def validate(self) -> None:
        check_shared_fields(self, "1 gives DQN without a model")
        raise_failed([
            (self.encoding in ENCODINGS,
             f"--encoding {self.encoding!r}: choose one of {', '.join(ENCODINGS)}"),
            (all(h >= 1 for h in self.hidden),
             f"--hidden {self.hidden}: every hidden layer needs at least 1 unit"),
            (self.lr > 0 and math.isfinite(self.lr), f"--lr {self.lr}: must be > 0"),
            (self.batch_size >= 1, f"--batch-size {self.batch_size}: must be at least 1"),
            (self.buffer_size >= 1, f"--buffer-size {self.buffer_size}: must be at least 1"),
            (self.imag_buffer_size >= 1,
             f"--imag-buffer-size {self.imag_buffer_size}: must be at least 1"),
            (self.train_every >= 1, f"--train-every {self.train_every}: must be at least 1"),
            (self.warmup >= 0, f"--warmup {self.warmup}: must be >= 0"),
            (self.target in ("soft", "hard"), f"--target {self.target!r}: choose soft or hard"),
            (0 < self.tau <= 1, f"--tau {self.tau}: must be in (0, 1]"),
            (self.target_interval >= 1,
             f"--target-interval {self.target_interval}: must be at least 1"),
            (self.loss in ("smooth_l1", "l2"), f"--loss {self.loss!r}: choose smooth_l1 or l2"),
            (self.reward_scale > 0, f"--reward-scale {self.reward_scale}: must be > 0"),
        ])

    @property
    def uses_model(self) -> bool:
        return self.p < 1

    def agent_specs(self):
        return parse_agents(self.agents)

    def group_index(self) -> list[int]:
        return parse_groups(self.groups, len(self.agent_specs()))


class DQNBatch:
    """The state of one DQNConfig's R x A agents: networks, rings, model, trial records."""

    def __init__(self, cfg: DQNConfig):
        cfg = cfg.resolved()
        self.cfg = cfg
        dev = torch.device(cfg.device)
        self.world = load_map(cfg.map, slip=cfg.slip, device=dev)
        agents = cfg.agent_specs()
        try:
            validate_agents(self.world, agents)
        except ValueError as err:
            raise ConfigError(f"--agents on map {cfg.map}: {err}") from None
        R, A, S = cfg.runs, len(agents), self.world.n_states
        self.R, self.A, self.n_states = R, A, S
        N = R * A
        self.n_rows = N
        start, goal = agent_tensors(self.world, agents, dev)
        self.start, self.goal = start.repeat(R), goal.repeat(R)
        local = torch.tensor(cfg.group_index(), device=dev)
        self.n_groups = int(local.max()) + 1
        self.run_index = (cfg.first_run + torch.arange(R, device=dev)).repeat_interleave(A)
        self.agent_index = torch.arange(A, device=dev).repeat(R)
        run_rows = torch.arange(R, device=dev).repeat_interleave(A)
        self.group = run_rows * self.n_groups + local.repeat(R)  # [N], runs never share
        self.streams = Streams(cfg.seed, self.run_index, self.agent_index, N_TICK_PURPOSES)
        self.batch_streams = Streams(cfg.seed ^ _BATCH_SEED_SALT, self.run_index,
                                     self.agent_index, 2 * cfg.batch_size)
        self.rows = torch.arange(N, device=dev)
        self.row_base = self.rows * S
        self.valid_pairs = int((~self.world.is_wall).sum()) * 4
        self.common_kinds = torch.tensor(COMMON_KINDS, device=dev)
        self.snapshots = torch.tensor(list(cfg.snapshot_trials), device=dev)
        self.n_bands = len(cfg.snapshot_trials) + 1
        self.tick = 0

        net = BatchedQNet(N, S, self.world.width, cfg.hidden, cfg.encoding,
                          seeds=(cfg.seed, self.run_index.tolist(), self.agent_index.tolist()))
        self.learner = DQNLearner(net.to(dev), cfg.gamma, cfg.lr, cfg.loss, cfg.target,
                                  cfg.tau, cfg.target_interval)
        self.real_ring = AgentRing(N, cfg.buffer_size, dev)
        self.imag_ring = AgentRing(N, cfg.imag_buffer_size, dev)
        self.model = None
        if cfg.uses_model:
            n_common = int(self.common_kinds.sum())
            self.model = SlotModel(self.group, S, self.valid_pairs, cfg.eta, n_common,
                                   len(COMMON_KINDS) - n_common, slots=cfg.model_slots)

        self.s = self.start.clone()
        self.im_s = self.start.clone()
        self.im_len = torch.zeros(N, dtype=torch.long, device=dev)
        self.known_goal = torch.zeros(N * S + 1, dtype=torch.bool, device=dev)
        self.steps = torch.zeros(N, dtype=torch.long, device=dev)
        self.ret = torch.zeros(N, dtype=torch.float64, device=dev)
        self.puddles = torch.zeros(N, dtype=torch.long, device=dev)
        self.im_count = torch.zeros(N, dtype=torch.long, device=dev)
        self.trials_done = torch.zeros(N, dtype=torch.long, device=dev)
        self.active = torch.ones(N, dtype=torch.bool, device=dev)
        self.metrics = torch.zeros(N, cfg.trials + 1, len(METRICS), dtype=torch.float64,
                                   device=dev)
        self.visits = torch.zeros(N * self.n_bands * S + 1, dtype=torch.long, device=dev)
        self.n_real = torch.zeros((), dtype=torch.long, device=dev)
        self.n_imag = torch.zeros((), dtype=torch.long, device=dev)
        self.p = torch.full((N,), cfg.p, device=dev)

    # --- one tick -------------------------------------------------------------------------

    def step(self) -> None:
        """Advance every active agent by one step (real or imaginary), then maybe train."""
        cfg = self.cfg
        u = self.streams.uniforms(self.tick)
        self.tick += 1
        active = self.active
        if self.model is not None:
            real = u[:, U_CHOICE] < self.p
            im_s = torch.where(self.im_len == 0, self.s, self.im_s)
            x = torch.where(real, self.s, im_s)
        else:
            real = torch.ones_like(active)
            x = self.s
        real_act = active & real
        a = epsilon_greedy(self.learner.q_values(x), u[:, U_EXPLORE], u[:, U_ACTION],
                           u[:, U_TIE], cfg.epsilon)
        s_real, rewards, term = transition(self.world, x, a, self.goal,
                                           u[:, U_WORLD:U_WORLD + N_DRAWS])
        r_real = rewards.sum(1)
        self.real_ring.add(x, a, r_real * cfg.reward_scale, s_real, term, real_act)
        if self.model is not None:
            imag = active & ~real
            s_im, r_im, observed = self.model.sample(x, a, u[:, U_MODEL])
            stop_im = self.known_goal[self.row_base + s_im]
            imag_ok = imag & observed
            self.imag_ring.add(x, a, r_im * cfg.reward_scale, s_im, stop_im, imag_ok)
            self.model.observe(x, a, s_real, rewards[:, self.common_kinds],
                               rewards[:, ~self.common_kinds], real_act)
            length = torch.where(imag_ok, self.im_len + 1, 0)
            rollout_end = imag & (~observed | stop_im | (length >= cfg.horizon))
            self.im_len = torch.where(imag, torch.where(rollout_end, 0, length), self.im_len)
            self.im_s = torch.where(imag_ok, s_im, im_s)
            self.im_count += imag_ok
            self.n_imag += imag_ok.sum()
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
                    else torch.zeros_like(self.p))
        record = torch.stack([self.steps.double(), self.ret, self.puddles.double(),
                              term.double(), self.im_count.double(), coverage.double()], 1)
        self.metrics[self.rows, torch.where(ended, self.trials_done, cfg.trials)] = record
        self.trials_done += ended
        self.s = torch.where(ended, self.start, torch.where(real_act, s_real, self.s))
        keep = ~ended
        self.steps *= keep
        self.ret *= keep
        self.puddles *= keep
        self.im_count *= keep
        self.active = self.trials_done < cfg.trials
        if self.tick % cfg.train_every == 0:
            self.train_step()

    def sample_batch(self) -> tuple[torch.Tensor, ...]:
        """B transitions per agent: imaginary w.p. 1 - p (when it holds any), else real.

        Returns s, a, r, s_next, stop, weight, imaginary: all [N, B]; weight is False for
        samples of an agent that holds fewer than `warmup` transitions (or none of the kind).
        """
        B = self.cfg.batch_size
        u = self.batch_streams.uniforms(self.learner.steps)  # [N, 2B]
        use_imag = (u[:, B:] >= self.p[:, None]) & (self.imag_ring.size[:, None] > 0)
        idx_real = self.real_ring.index(u[:, :B])
        idx_imag = self.imag_ring.index(u[:, :B])
        real_t = self.real_ring.gather(idx_real)
        imag_t = self.imag_ring.gather(idx_imag)
        s, a, r, s_next, stop = (torch.where(use_imag, i, r_) for i, r_ in
                                 zip(imag_t, real_t, strict=True))
        held = self.real_ring.size + self.imag_ring.size
        enough = (held >= max(self.cfg.warmup, 1))[:, None]
        weight = enough & (use_imag | (self.real_ring.size[:, None] > 0))
        return s, a, r, s_next, stop, weight, use_imag

    def train_step(self) -> None:
        s, a, r, s_next, stop, weight, _ = self.sample_batch()
        if bool(weight.any()):
            self.learner.update(s, a, r, s_next, stop, weight)
        else:
            self.learner.steps += 1

    # --- the loop ----------------------------------------------------------------------------

    def run(self, progress=None, sync_every: int = 256) -> None:
        """Tick until every agent has its trials; `progress(done, real, imag)` runs at syncs."""
        while True:
            for _ in range(sync_every):
                self.step()
                if not bool(self.active.any()):
                    break
            if self.model is not None:
                self.model.check()
            if progress is not None:
                progress(int(self.trials_done.sum()), int(self.n_real), int(self.n_imag))
            if not bool(self.active.any()):
                break

    # --- results ---------------------------------------------------------------------------

    @torch.no_grad()
    def greedy_q(self) -> torch.Tensor:
        """[R, A, S, 4] the networks' Q-values on every state, in reward units."""
        q = self.learner.net.all_states() / self.cfg.reward_scale
        return q.view(self.R, self.A, self.n_states, 4).cpu()

    def results(self) -> tuple[dict[str, torch.Tensor], dict]:
        """The trial table (as columns) and final.pt contents."""
        cfg, R, A, S, N = self.cfg, self.R, self.A, self.n_states, self.n_rows
        rec = self.metrics[:, :cfg.trials].cpu()
        cols = {"run": self.run_index.cpu()[:, None].expand(-1, cfg.trials),
                "agent": self.agent_index.cpu()[:, None].expand(-1, cfg.trials),
                "trial": torch.arange(cfg.trials)[None, :].expand(N, -1)}
        for i, name in enumerate(METRICS):
            cols[name] = rec[..., i]
        visits = self.visits[:-1].view(N, self.n_bands, S).cpu()
        n_snap = len(cfg.snapshot_trials)
        weights = {k: v.detach().cpu().clone() for k, v in
                   self.learner.net.state_dict().items() if k != "xy"}
        final = {
            "q": self.greedy_q(),
            "weights": weights,
            "visits": visits.sum(1).view(R, A, S),
            "visits_at": visits[:, :n_snap].cumsum(1).view(R, A, n_snap, S),
            "snapshot_trials": list(cfg.snapshot_trials),
            "model": self._model_dict(),
        }
        return cols, final

    def _model_dict(self) -> dict[str, torch.Tensor]:
        if self.model is None:
            return {}
        md, R, A, G, S = self.model, self.R, self.A, self.n_groups, self.n_states
        w = md.width
        return {"common_reward": md.common[:-1].view(R, G, S, 4, w, -1).cpu(),
                "task_reward": md.task[:-1].view(R, A, S, 4, w, -1).cpu(),
                "group": (self.group - torch.arange(R, device=self.group.device
                                                    ).repeat_interleave(A) * G).view(R, A).cpu(),
                "successor": md.successor[:-1].view(R, G, S, 4, w).to(torch.int32).cpu(),
                "count": md.count[:-1].view(R, G, S, 4, w).to(torch.int32).cpu()}


def config_dict(cfg: DQNConfig, batch: DQNBatch) -> dict:
    """config.json: every DQNConfig field plus what load_run and the figures read."""
    out = dataclasses.asdict(cfg)
    out["snapshot_trials"] = list(cfg.snapshot_trials)
    out["hidden"] = list(cfg.hidden)
    out.update({
        "learner": "dqn", "case": None, "mode": "step",
        "agents": [[*s, *g] for s, g in cfg.agent_specs()],
        "agents_spec": cfg.agents,
        "groups": cfg.group_index(), "groups_spec": cfg.groups,
        "width": batch.world.width, "height": batch.world.height,
        "versions": {"kshare_torch": kshare_torch.__version__, "torch": torch.__version__},
    })
    return out


def train_dqn(cfg: DQNConfig, out: str | Path, progress: bool = False) -> Path:
    """Train one DQNConfig and write its run folder (docs/run_folder.md); returns the folder.

    Examples:
        >>> train_dqn(DQNConfig(map="maze9", agents="0,0:8,8", runs=1, trials=2),
        ...           "/tmp/dqn")  # doctest: +SKIP
    """
    cfg = cfg.resolved()
    if torch.device(cfg.device).type == "cpu":
        torch.set_num_threads(1)
    batch = DQNBatch(cfg)
    bar = None
    if progress:
        from trainers.run import Progress
        bar = Progress(cfg.runs * len(cfg.agent_specs()) * cfg.trials, f"dqn p={cfg.p:.3g}")
    t0 = time.perf_counter()
    try:
        batch.run(bar)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    cols, final = batch.results()
    summary = {"wall_seconds": wall, "batch_rows": batch.n_rows, "ticks": batch.tick,
               "real_steps": int(cols["steps"].sum()),
               "imaginary_steps": int(cols["imaginary_steps"].sum()),
               "gradient_steps": batch.learner.steps}
    return write_run(out, config_dict(cfg, batch), trials_frame(cols), final, summary)


# --- the experiment -------------------------------------------------------------------------

SMALL_MAP = """\
...........
...........
...........
...~~~~~...
...~~~~~...
...~~~~~...
...~~~~~...
...~~~~~...
...........
...........
...........
"""
"""An 11 x 11 puddle world: Fig. 2 scaled down (a central puddle block cuts every straight
start-goal line of the eight agents below; each agent has a puddle-free detour)."""

SMALL_AGENTS = ("1,1:9,9;9,9:1,1;1,9:9,1;9,1:1,9;9,5:1,5;1,5:9,5;5,1:5,9;5,9:5,1")
"""Table 1 scaled to 11 x 11: corners (1,1), (9,9), (1,9), (9,1) and edge midpoints."""

EXPERIMENT_CASES = {"dqn_q": dict(p=1.0, groups="none"),
                    "dqn_model": dict(groups="none"),
                    "dqn_shared": dict(groups="all")}
"""Neural Q-learning without a model (p = 1), with the model alone, with the model shared."""


def _claim_row(name: str, a: np.ndarray, b: np.ndarray, higher: bool = True,
               margin: float = 0.0) -> str:
    """One claim: mean(a) - mean(b) with its paired bootstrap CI over runs.

    higher: holds when the CI lies above -margin; otherwise when it lies below 0.
    """
    from kshare_torch.stats import bootstrap_diff_ci

    est, lo, hi = bootstrap_diff_ci(a, b)
    holds = lo > -margin if higher else hi < 0
    return f"| {name} | {est:+.3f} | [{lo:+.3f}, {hi:+.3f}] | {'yes' if holds else 'no'} |"


def dqn_experiment(runs: int = 4, trials: int = 60, out: str | Path = "results-dqn",
                   quick: bool = False, device: str = "cpu", **overrides) -> Path:
    """Claims 1 and 3 of SPEC 6 for the DQN learner; writes run folders, DQN.md, a figure.

    World: the 11 x 11 SMALL_MAP with the eight SMALL_AGENTS and a step cap of 500 (the full
    25 x 25 world's early trials of up to 5000 steps cost too much CPU for a network learner).
    `quick`: 2 runs x 15 trials, step cap 200 (~10 minutes on one shared CPU thread).
    """
    import matplotlib.pyplot as plt

    from kshare_torch import stats
    from kshare_torch.runs import load_run

    step_cap = 500
    if quick:
        runs, trials, step_cap = 2, 15, 200
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    map_path = out / "small11.txt"
    map_path.write_text(SMALL_MAP)
    base = dict(map=str(map_path), agents=SMALL_AGENTS, runs=runs, trials=trials,
                step_cap=step_cap, device=device)
    base.update(overrides)
    loaded, walls = {}, {}
    for name, extra in EXPERIMENT_CASES.items():
        folder = train_dqn(DQNConfig(**{**base, **extra}), out / name)
        loaded[name] = load_run(folder)
        walls[name] = loaded[name].summary["wall_seconds"]
    g = {k: stats.gain_matrix(r.trials) for k, r in loaded.items()}
    n_early = min(stats.EARLY_TRIALS, max(1, trials // 3))
    early = {k: stats.early_gain(v, n_early).mean(1) for k, v in g.items()}  # [R]
    final = {k: stats.final_gain(v).mean(1) for k, v in g.items()}
    levels = stats.plateau_levels(g["dqn_q"])
    plateau = {k: stats.trials_to_plateau(v, levels, min(stats.PLATEAU_WINDOW, trials // 3))
               for k, v in g.items()}
    summed = {k: n.sum(1).astype(float) for k, (n, _) in plateau.items()}
    censored = {k: int(c.sum()) for k, (_, c) in plateau.items()}
    lines = [
        "## DQN learner: claims 1 and 3 (SPEC 6)", "",
        f"World: 11 x 11 scaled puddle world, 8 agents (Table 1 scaled), step cap {step_cap}; "
        f"{runs} runs x {trials} trials per case. Early gain: first {n_early} trials; "
        "final gain: last 20%; plateau: trailing window reaching 90% of dqn_q's final gain.",
        "", "| case | early gain | final gain | summed trials to plateau (censored) | wall s |",
        "|---|---|---|---|---|"]
    for k in EXPERIMENT_CASES:
        lines.append(f"| {k} | {early[k].mean():.3f} | {final[k].mean():.3f} | "
                     f"{summed[k].mean():.1f} ({censored[k]}) | {walls[k]:.0f} |")
    lines += ["", "| claim | estimate (difference of means over runs) | 95% bootstrap CI | holds |",
              "|---|---|---|---|",
              _claim_row("1a: model fewer trials to plateau than no model (sum over agents)",
                         summed["dqn_model"], summed["dqn_q"], higher=False),
              _claim_row("1b: model early gain above no model", early["dqn_model"],
                         early["dqn_q"]),
              _claim_row("1c: model final gain at least no model's (CI above -5% of it)",
                         final["dqn_model"], final["dqn_q"],
                         margin=stats.NONINFERIORITY_MARGIN * abs(final["dqn_q"].mean())),
              _claim_row("3a: shared fewer trials to plateau than alone", summed["dqn_shared"],
                         summed["dqn_model"], higher=False),
              _claim_row("3b: shared early gain above alone", early["dqn_shared"],
                         early["dqn_model"]), ""]
    (out / "DQN.md").write_text("\n".join(lines) + "\n")
    fig, ax = plt.subplots(figsize=(7, 4.5))
    x = np.arange(1, trials + 1)
    for k in EXPERIMENT_CASES:
        curves = stats.moving_average(g[k].mean(1), 5)
        mean, lo, hi = stats.bootstrap_band(curves, n_boot=500)
        (line,) = ax.plot(x, mean, label=k, lw=1.2)
        ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.2, lw=0)
    ax.set_xlabel("real trial")
    ax.set_ylabel("gain (mean over agents; trailing mean of 5)")
    ax.set_title("DQN: no model, model alone, model shared by all 8")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "dqn_gain.png", dpi=120)
    plt.close(fig)
    (out / "dqn_experiment.json").write_text(json.dumps(
        {"runs": runs, "trials": trials, "wall_seconds": walls}, indent=2))
    return out / "DQN.md"


# --- commands (for trainers/cli.py) ---------------------------------------------------------


@dataclass(frozen=True)
class DQNCommand(DQNConfig):
    """Train the DQN learner (one network per agent, optional shared model); write a run folder."""

    out: Path | None = None
    """Run folder to write (default: runs/dqn__seed{seed}__{time})."""
    force: bool = False
    """Overwrite a non-empty --out folder."""
    progress: bool = True
    """Show a progress bar."""

    def execute(self) -> None:
        from trainers.run import check_out

        own = ("out", "force", "progress")
        cfg = DQNConfig(**{k: v for k, v in self.__dict__.items() if k not in own}).resolved()
        out = self.out or Path("runs") / f"dqn__seed{cfg.seed}__{time.strftime('%Y%m%d-%H%M%S')}"
        check_out(out, self.force)
        path = train_dqn(cfg, out, self.progress)
        print(f"run folder: {path}  (load it with kshare_torch.load_run('{path}'))")


@dataclass(frozen=True)
class DQNExperimentCommand:
    """DQN without a model, with the model alone and shared by all 8: claims 1 and 3."""

    out: Path = Path("results-dqn")
    """Folder for the three run folders, DQN.md and dqn_gain.png."""
    runs: int = 4
    """Runs per case."""
    trials: int = 60
    """Real trials per agent."""
    quick: bool = False
    """2 runs x 15 trials, step cap 200 (~10 minutes on one CPU thread)."""
    device: str = "cpu"
    """Torch device: cpu or cuda."""

    def execute(self) -> None:
        report = dqn_experiment(self.runs, self.trials, self.out, self.quick, self.device)
        print(f"report: {report}")
