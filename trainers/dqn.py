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
divided back, so they are in the units of the tabular Q-table. final.pt holds each agent's
network as it was when the agent finished its last trial (the batch trains on until the
slowest agent is done). Checkpoints (`batch_state`, `restore`) hold everything the batch
changes, so `kshare run --resume` continues a DQN run to the same files.

The config is trainers.config.TrainConfig with learner "dqn" and its `dqn` settings
(trainers.config.DQNSettings); `dqn_config(**fields)` builds one.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from envs import agent_tensors, load_map, transition, validate_agents
from envs.world import COMMON_KINDS, N_DRAWS
from kshare_torch.dqn import AgentRing, BatchedQNet, DQNLearner
from kshare_torch.learners import epsilon_greedy
from kshare_torch.models import SlotModel
from kshare_torch.rng import Streams
from kshare_torch.runs import trials_frame, write_run
from trainers import checkpoint
from trainers.checkpoint import Checkpointing
from trainers.config import ConfigError, DQNSettings, ResolvedConfig, TrainConfig, run_config_dict
from trainers.progress import Progress
from trainers.tabular import METRICS

U_CHOICE, U_EXPLORE, U_ACTION, U_TIE, U_WORLD, U_MODEL = 0, 1, 2, 3, 4, 4 + N_DRAWS
N_TICK_PURPOSES = U_MODEL + 1
# The minibatch streams are keyed by the gradient step; a salted seed keeps them apart.
_BATCH_SEED_SALT = 0x5DEECE66


DQN_FIELDS = frozenset(f.name for f in dataclasses.fields(DQNSettings))


def dqn_config(**fields) -> ResolvedConfig:
    """A resolved config for the DQN learner; DQNSettings fields may be given flat.

    The DQN learner has no config class of its own: it reads the TrainConfig fields every
    learner shares (world, budget, p, gamma, eta, epsilon, H, step cap, model slots) and its
    network settings from `cfg.dqn` (trainers.config.DQNSettings).

    Examples:
        >>> dqn_config(case=6, runs=2, hidden=(32,)).dqn.hidden
        (32,)
    """
    net = {k: fields.pop(k) for k in list(fields) if k in DQN_FIELDS}
    if net:
        fields["dqn"] = dataclasses.replace(fields.get("dqn", DQNSettings()), **net)
    return TrainConfig(**{"learner": "dqn", **fields}).resolved()


class DQNBatch:
    """The state of one DQN config's R x A agents: networks, rings, model, trial records."""

    def __init__(self, cfg: ResolvedConfig):
        if not isinstance(cfg, ResolvedConfig):
            raise TypeError(
                "DQNBatch takes a resolved config: pass cfg.resolved() or dqn_config(...)"
            )
        if cfg.learner != "dqn":
            raise ConfigError(f"--learner {cfg.learner}: DQNBatch trains --learner dqn only")
        self.cfg = cfg
        net_cfg = cfg.dqn
        dev = torch.device(cfg.device)
        self.world = load_map(cfg.map, slip=cfg.slip, device=dev)
        agents = cfg.specs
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
        local = torch.tensor(cfg.group_ids, device=dev)
        self.n_groups = int(local.max()) + 1
        self.run_index = (cfg.first_run + torch.arange(R, device=dev)).repeat_interleave(A)
        self.agent_index = torch.arange(A, device=dev).repeat(R)
        run_rows = torch.arange(R, device=dev).repeat_interleave(A)
        self.group = run_rows * self.n_groups + local.repeat(R)  # [N], runs never share
        self.streams = Streams(cfg.seed, self.run_index, self.agent_index, N_TICK_PURPOSES)
        self.batch_streams = Streams(
            cfg.seed ^ _BATCH_SEED_SALT, self.run_index, self.agent_index, 2 * net_cfg.batch_size
        )
        self.rows = torch.arange(N, device=dev)
        self.row_base = self.rows * S
        self.valid_pairs = int((~self.world.is_wall).sum()) * 4
        self.common_kinds = torch.tensor(COMMON_KINDS, device=dev)
        self.snapshots = torch.tensor(list(cfg.snapshot_trials), device=dev)
        self.n_bands = len(cfg.snapshot_trials) + 1
        self.tick = 0

        net = BatchedQNet(
            N,
            S,
            self.world.width,
            net_cfg.hidden,
            net_cfg.encoding,
            seeds=(cfg.seed, self.run_index.tolist(), self.agent_index.tolist()),
            bias=net_cfg.bias,  # issue 17
            init=net_cfg.init,  # issue 17
        )
        self.learner = DQNLearner(
            net.to(dev),
            cfg.gamma,
            net_cfg.lr,
            net_cfg.loss,
            net_cfg.target,
            net_cfg.tau,
            net_cfg.target_interval,
            optimizer=net_cfg.optimizer,  # issue 17
            compile=net_cfg.compile,  # issue 17
        )
        self.real_ring = AgentRing(N, net_cfg.buffer_size, dev)
        self.imag_ring = AgentRing(N, net_cfg.imag_buffer_size, dev)
        self.model = None
        if cfg.p < 1:  # p = 1: real steps only, no model
            n_common = int(self.common_kinds.sum())
            self.model = SlotModel(
                self.group,
                S,
                self.valid_pairs,
                cfg.eta,
                n_common,
                len(COMMON_KINDS) - n_common,
                slots=cfg.model_slots,
            )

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
        self.metrics = torch.zeros(N, cfg.trials + 1, len(METRICS), dtype=torch.float64, device=dev)
        self.visits = torch.zeros(N * self.n_bands * S + 1, dtype=torch.long, device=dev)
        self.n_real = torch.zeros((), dtype=torch.long, device=dev)
        self.n_imag = torch.zeros((), dtype=torch.long, device=dev)
        self.p = torch.full((N,), cfg.p, device=dev)
        # Each agent's network as it was when the agent finished its last real trial: the
        # batch keeps training every network until the slowest agent is done, so final.pt
        # reads these, which depend on the agent's own history only (as a tabular Q-table).
        self.final_q = torch.zeros(N, S, 4, device=dev)
        self.final_weights = {k: torch.zeros_like(v) for k, v in net.named_parameters()}

    # --- one tick -------------------------------------------------------------------------

    @property
    def n_trials(self) -> torch.Tensor:
        """[] long, real trials completed so far (all rows)."""
        return self.trials_done.sum()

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
        eps = cfg.epsilon
        if cfg.dqn.explore_trials:  # from 1 down to epsilon over the first explore_trials
            eps = (1 - (1 - eps) * self.trials_done / cfg.dqn.explore_trials).clamp(min=eps)
        a = epsilon_greedy(
            self.learner.q_values(x), u[:, U_EXPLORE], u[:, U_ACTION], u[:, U_TIE], eps
        )
        s_real, rewards, term = transition(
            self.world, x, a, self.goal, u[:, U_WORLD : U_WORLD + N_DRAWS]
        )
        r_real = rewards.sum(1)
        self.real_ring.add(x, a, r_real * cfg.dqn.reward_scale, s_real, term, real_act)
        if self.model is not None:
            imag = active & ~real
            s_im, r_im, observed = self.model.sample(x, a, u[:, U_MODEL])
            stop_im = self.known_goal[self.row_base + s_im]
            imag_ok = imag & observed
            self.imag_ring.add(x, a, r_im * cfg.dqn.reward_scale, s_im, stop_im, imag_ok)
            self.model.observe(
                x,
                a,
                s_real,
                rewards[:, self.common_kinds],
                rewards[:, ~self.common_kinds],
                real_act,
            )
            length = torch.where(imag_ok, self.im_len + 1, 0)
            rollout_end = imag & (~observed | stop_im | (length >= cfg.horizon))
            self.im_len = torch.where(imag, torch.where(rollout_end, 0, length), self.im_len)
            self.im_s = torch.where(imag_ok, s_im, im_s)
            self.im_count += imag_ok
            self.n_imag += imag_ok.sum()
        # --- issue 17, train "online": one gradient step on this tick's own transition,
        # real or imaginary, where the tabular learner updates its Q (tabular.py step()).
        if cfg.dqn.train == "online":
            if self.model is not None:
                r_t = torch.where(real, r_real, r_im)
                s_t = torch.where(real, s_real, s_im)
                stop_t = torch.where(real, term, stop_im)
                ok_t = real_act | imag_ok
            else:
                r_t, s_t, stop_t, ok_t = r_real, s_real, term, real_act
            self.learner.update(
                x[:, None],
                a[:, None],
                (r_t * cfg.dqn.reward_scale)[:, None],
                s_t[:, None],
                stop_t[:, None],
                ok_t[:, None],
            )
        # --- end issue 17
        self.known_goal[
            torch.where(real_act & term, self.row_base + s_real, self.known_goal.shape[0] - 1)
        ] = True
        band = (self.trials_done[:, None] >= self.snapshots).sum(1)
        visit = (self.rows * self.n_bands + band) * self.n_states + x
        self.visits.index_put_(
            (torch.where(real_act, visit, self.visits.shape[0] - 1),),
            real_act.long(),
            accumulate=True,
        )
        self.n_real += real_act.sum()

        self.steps += real_act
        self.ret += torch.where(real_act, r_real, 0.0)
        self.puddles += real_act & (rewards[:, 1] != 0)
        ended = real_act & (term | (self.steps >= cfg.step_cap))
        coverage = self.model.coverage() if self.model is not None else torch.zeros_like(self.p)
        record = torch.stack(
            [
                self.steps.double(),
                self.ret,
                self.puddles.double(),
                term.double(),
                self.im_count.double(),
                coverage.double(),
            ],
            1,
        )
        self.metrics[self.rows, torch.where(ended, self.trials_done, cfg.trials)] = record
        self.trials_done += ended
        finished = ended & (self.trials_done == cfg.trials)
        if bool(finished.any()):
            self._freeze(finished)
        self.s = torch.where(ended, self.start, torch.where(real_act, s_real, self.s))
        keep = ~ended
        self.steps *= keep
        self.ret *= keep
        self.puddles *= keep
        self.im_count *= keep
        self.active = self.trials_done < cfg.trials
        if cfg.dqn.train == "replay" and self.tick % cfg.dqn.train_every == 0:  # issue 17
            self.train_step()

    def sample_batch(self) -> tuple[torch.Tensor, ...]:
        """B transitions per agent: imaginary w.p. 1 - p (when it holds any), else real.

        Returns s, a, r, s_next, stop, weight, imaginary: all [N, B]; weight is False for
        samples of an agent that holds fewer than `warmup` transitions (or none of the kind).
        """
        B = self.cfg.dqn.batch_size
        u = self.batch_streams.uniforms(self.learner.steps)  # [N, 2B]
        use_imag = (u[:, B:] >= self.p[:, None]) & (self.imag_ring.size[:, None] > 0)
        idx_real = self.real_ring.index(u[:, :B])
        idx_imag = self.imag_ring.index(u[:, :B])
        real_t = self.real_ring.gather(idx_real)
        imag_t = self.imag_ring.gather(idx_imag)
        s, a, r, s_next, stop = (
            torch.where(use_imag, i, r_) for i, r_ in zip(imag_t, real_t, strict=True)
        )
        held = self.real_ring.size + self.imag_ring.size
        enough = (held >= max(self.cfg.dqn.warmup, 1))[:, None]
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
                progress(int(self.n_trials), int(self.n_real), int(self.n_imag))
            if not bool(self.active.any()):
                break

    # --- results ---------------------------------------------------------------------------

    @torch.no_grad()
    def _freeze(self, rows: torch.Tensor) -> None:
        """Keep the Q-values on every state and the weights of the networks of `rows`."""
        q = self.learner.net.all_states()
        self.final_q[rows] = q[rows]
        for k, v in self.learner.net.named_parameters():
            self.final_weights[k][rows] = v[rows]

    @torch.no_grad()
    def greedy_q(self) -> torch.Tensor:
        """[R, A, S, 4] Q-values on every state, in reward units: each finished agent's
        network as it was at the end of its last trial, the others' as they are now."""
        q = (
            torch.where(self.active[:, None, None], self.learner.net.all_states(), self.final_q)
            / self.cfg.dqn.reward_scale
        )
        return q.view(self.R, self.A, self.n_states, 4).cpu()

    def results(self) -> tuple[dict[str, torch.Tensor], dict]:
        """The trial table (as columns) and final.pt contents."""
        cfg, R, A, S, N = self.cfg, self.R, self.A, self.n_states, self.n_rows
        rec = self.metrics[:, : cfg.trials].cpu()
        cols = {
            "run": self.run_index.cpu()[:, None].expand(-1, cfg.trials),
            "agent": self.agent_index.cpu()[:, None].expand(-1, cfg.trials),
            "trial": torch.arange(cfg.trials)[None, :].expand(N, -1),
        }
        for i, name in enumerate(METRICS):
            cols[name] = rec[..., i]
        visits = self.visits[:-1].view(N, self.n_bands, S).cpu()
        n_snap = len(cfg.snapshot_trials)
        live = dict(self.learner.net.named_parameters())
        shape = (-1,) + (1,) * (live["w0"].dim() - 1)
        weights = {
            k: torch.where(self.active.view(shape), live[k].detach(), v).cpu()
            for k, v in self.final_weights.items()
        }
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
        w = md.n_successors
        return {
            "common_reward": md.common[:-1].view(R, G, S, 4, w, -1).cpu(),
            "task_reward": md.task[:-1].view(R, A, S, 4, w, -1).cpu(),
            "group": (
                self.group - torch.arange(R, device=self.group.device).repeat_interleave(A) * G
            )
            .view(R, A)
            .cpu(),
            "successor": md.successor[:-1].view(R, G, S, 4, w).to(torch.int32).cpu(),
            "count": md.count[:-1].view(R, G, S, 4, w).to(torch.int32).cpu(),
        }


# --- checkpoints ------------------------------------------------------------------------------

CHECKPOINT_FORMAT = 1
CHECKPOINT_NAME = "checkpoint-0.pt"


def _tensor_owners(batch: DQNBatch) -> dict[str, object]:
    found = {
        "batch": batch,
        "model": batch.model,
        "real_ring": batch.real_ring,
        "imag_ring": batch.imag_ring,
    }
    return {k: v for k, v in found.items() if v is not None}


def batch_state(batch: DQNBatch) -> dict:
    """Everything a DQN batch changes: its tensors, the model's and the rings', the online and
    target networks, Adam's moments, the tick and the gradient-step count. The random streams
    are counter based (keyed by the tick and the gradient step), so nothing else is needed."""
    state: dict = {
        "format": CHECKPOINT_FORMAT,
        "learner": "dqn",
        "tick": batch.tick,
        "gradient_steps": batch.learner.steps,
        "loss": {k: v.detach().cpu() for k, v in batch.learner.loss.state_dict().items()},
        "optim": batch.learner.optim.state_dict(),
        "final_weights": {k: v.cpu() for k, v in batch.final_weights.items()},
    }
    for name, owner in _tensor_owners(batch).items():
        for key, value in vars(owner).items():
            if isinstance(value, torch.Tensor):
                state[f"tensor.{name}.{key}"] = value.cpu()
    return state


def restore(batch: DQNBatch, state: dict) -> None:
    """Load `batch_state` output into a batch built from the same config."""
    if state.get("format") != CHECKPOINT_FORMAT or state.get("learner") != "dqn":
        raise ConfigError(
            "the checkpoint was not written by this version's DQN learner; "
            "delete it to start the run again"
        )
    owners = _tensor_owners(batch)
    for key, value in state.items():
        if not key.startswith("tensor."):
            continue
        _, name, attr = key.split(".", 2)
        current = getattr(owners[name], attr)
        if current.shape != value.shape:
            raise ConfigError(
                f"the checkpoint does not fit this config ({name}.{attr}: "
                f"{tuple(value.shape)} against {tuple(current.shape)})"
            )
        current.copy_(value)
    batch.learner.loss.load_state_dict(state["loss"])
    batch.learner.optim.load_state_dict(state["optim"])
    for k, v in state["final_weights"].items():
        batch.final_weights[k].copy_(v)
    batch.tick = state["tick"]
    batch.learner.steps = state["gradient_steps"]


def save_checkpoint(batch: DQNBatch, path: Path, extra: dict) -> None:
    """Write through a temporary file and a rename, so no crash leaves a torn file."""
    checkpoint.save(batch, path, extra, state_of=batch_state)


# --- training ---------------------------------------------------------------------------------


def _config_text(config: dict) -> str:
    """config.json's text: what a checkpoint records to recognise its run."""
    return json.dumps(config, sort_keys=True)


def train_dqn(
    cfg: ResolvedConfig,
    out: str | Path,
    progress: bool = False,
    checkpoints: Checkpointing | None = None,
) -> Path:
    """Train one DQN config and write its run folder (docs/run_folder.md); returns the folder.

    With `checkpoints.folder` set, a checkpoint is written there while training and a
    checkpoint already there (of the same config) is resumed; the files then equal those of
    an uninterrupted run. `kshare run --learner dqn` comes here through trainers.run.train.

    Examples:
        >>> train_dqn(dqn_config(map="maze9", agents="0,0:8,8", runs=1, trials=2),
        ...           "/tmp/dqn")  # doctest: +SKIP
    """
    checkpoints = checkpoints or Checkpointing()
    if torch.device(cfg.device).type == "cpu":
        torch.set_num_threads(1)
    batch = DQNBatch(cfg)
    config = run_config_dict(cfg, batch.world)
    path = None
    elapsed = 0.0
    bar = Progress(cfg.runs * cfg.n_agents * cfg.trials, cfg.label(), progress)
    if checkpoints.folder is not None:
        path = Path(checkpoints.folder) / CHECKPOINT_NAME
        if path.is_file():
            state = torch.load(path, weights_only=True, map_location="cpu")
            if state.get("extra", {}).get("config") != _config_text(config):
                raise ConfigError(
                    f"{path}: written for another config; delete it or resume "
                    "with the folder's own config.json"
                )
            restore(batch, state)
            elapsed = state["extra"].get("elapsed", 0.0)
            bar.write(f"resumed {out} at tick {batch.tick}")
    t0 = time.perf_counter()

    def extra():
        return {"config": _config_text(config), "elapsed": elapsed + time.perf_counter() - t0}

    # save_to looks save_checkpoint up at each call (a test wraps it).
    saver = checkpoint.Checkpointer(
        batch,
        path,
        bar,
        checkpoints.every_trials,
        checkpoints.minutes,
        extra,
        save_to=lambda *args: save_checkpoint(*args),
    )
    try:
        batch.run(saver)
    finally:
        bar.close()
    wall = elapsed + time.perf_counter() - t0
    cols, final = batch.results()
    summary = {
        "wall_seconds": wall,
        "batch_rows": batch.n_rows,
        "ticks": batch.tick,
        "real_steps": int(cols["steps"].sum()),
        "imaginary_steps": int(cols["imaginary_steps"].sum()),
        "gradient_steps": batch.learner.steps,
    }
    folder = write_run(out, config, trials_frame(cols), final, summary)
    if path is not None:
        path.unlink(missing_ok=True)
    return folder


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

SMALL_AGENTS = "1,1:9,9;9,9:1,1;1,9:9,1;9,1:1,9;9,5:1,5;1,5:9,5;5,1:5,9;5,9:5,1"
"""Table 1 scaled to 11 x 11: corners (1,1), (9,9), (1,9), (9,1) and edge midpoints."""

EXPERIMENT_CASES = {
    "dqn_q": dict(p=1.0, groups="none"),
    "dqn_model": dict(groups="none"),
    "dqn_shared": dict(groups="all"),
}
"""Neural Q-learning without a model (p = 1), with the model alone, with the model shared."""


def _claim_row(name: str, a: np.ndarray, b: np.ndarray, direction: str = "above") -> str:
    """One claim: mean(a) - mean(b) with its paired bootstrap CI over runs, decided by the
    rule of the tabular claims (`kshare_torch.claims.compare_runs`): "above", "below" or
    "noninf" (the CI lies above -5% of |mean(b)|)."""
    from kshare_torch.claims import compare_runs

    est, lo, hi, holds = compare_runs(a, b, direction)
    return f"| {name} | {est:+.3f} | [{lo:+.3f}, {hi:+.3f}] | {'yes' if holds else 'no'} |"


def _speedup(a: np.ndarray, b: np.ndarray, higher_is_faster: bool) -> tuple[str, str, int]:
    """Difference mean(a) - mean(b) over runs, its CI, the change in % of mean(b), and the
    verdict: +1 significantly faster, -1 significantly slower, 0 no significant difference."""
    from kshare_torch.stats import bootstrap_diff_ci

    est, lo, hi = bootstrap_diff_ci(a, b)
    base = float(np.mean(b))
    pct = f"{100 * est / abs(base):+.0f}%" if base != 0 else "n/a"
    if lo > 0:
        verdict = 1 if higher_is_faster else -1
    elif hi < 0:
        verdict = -1 if higher_is_faster else 1
    else:
        verdict = 0
    return f"{est:+.3f} [{lo:+.3f}, {hi:+.3f}]", pct, verdict


def sharing_section(
    measures: dict[str, dict[str, np.ndarray]],
    pairs=(("dqn_shared", "dqn_model"), ("dqn_shared", "dqn_q"), ("dqn_model", "dqn_q")),
) -> list[str]:
    """Markdown: does sharing (and the model) speed up the DQN learner, by how much?

    measures[case] holds per-run arrays [R]: early (mean gain of the early trials, higher is
    faster), plateau (summed trials to plateau, lower is faster) and steps (real steps over
    all trials, summed over agents, lower is faster). Every verdict comes from the paired 95%
    bootstrap interval over runs; nothing is typed in.
    """
    kinds = (
        ("early", "early gain", True),
        ("plateau", "summed trials to plateau", False),
        ("steps", "real steps for all trials", False),
    )
    words = {1: "faster", -1: "slower", 0: "no significant difference"}
    lines = [
        "| A vs B | measure | A | B | A - B [95% CI] | change | verdict |",
        "|---|---|---|---|---|---|---|",
    ]
    headline = {}
    for a, b in pairs:
        verdicts = []
        for key, name, higher in kinds:
            diff, pct, v = _speedup(measures[a][key], measures[b][key], higher)
            verdicts.append(v)
            lines.append(
                f"| {a} vs {b} | {name} | {np.mean(measures[a][key]):.3f} | "
                f"{np.mean(measures[b][key]):.3f} | {diff} | {pct} | {words[v]} |"
            )
        headline[(a, b)] = verdicts
    out = []
    for (a, b), v in headline.items():
        n_fast, n_slow = v.count(1), v.count(-1)
        if n_fast and not n_slow:
            verdict = f"**{a} learns faster than {b}** ({n_fast} of 3 measures significant)"
        elif n_slow and not n_fast:
            verdict = f"**{a} learns slower than {b}** ({n_slow} of 3 measures significant)"
        elif n_fast and n_slow:
            verdict = f"**mixed**: {a} is faster on {n_fast} and slower on {n_slow} of 3 measures"
        else:
            verdict = f"**no significant difference** between {a} and {b} on any measure"
        out.append(f"- {verdict}.")
    return [
        "Verdicts (95% paired bootstrap intervals over runs; 'change' is A - B in % of "
        "|B|; early gain: higher is faster, trials to plateau and real steps: lower is "
        "faster):",
        "",
        *out,
        "",
        *lines,
        "",
    ]


WORLDS = ("small11", "puddle25")
"""The experiment's worlds: small11 (SMALL_MAP, SMALL_AGENTS, step cap 500) or puddle25
(the paper's world, Table 1's agents, step cap 5000)."""


def experiment_configs(
    runs: int = 4,
    trials: int = 60,
    out: str | Path = "results-dqn",
    quick: bool = False,
    device: str = "cpu",
    world: str = "small11",
    **overrides,
) -> dict[str, ResolvedConfig]:
    """The experiment's three configs by case name (EXPERIMENT_CASES); writes small11.txt
    into `out` for the small world. `quick`: 2 runs x 15 trials, step cap 200."""
    if world not in WORLDS:
        raise ConfigError(f"--world {world!r}: choose one of {', '.join(WORLDS)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if world == "small11":
        map_path = out / "small11.txt"
        map_path.write_text(SMALL_MAP)
        base = dict(map=str(map_path), agents=SMALL_AGENTS, step_cap=500)
    else:
        base = dict(map="puddle25", agents="table1", step_cap=5000)
    base.update(runs=runs, trials=trials, device=device)
    if quick:
        base.update(runs=2, trials=15, step_cap=200)
    base.update(overrides)
    return {name: dqn_config(**{**base, **extra}) for name, extra in EXPERIMENT_CASES.items()}


def dqn_experiment(
    runs: int = 4,
    trials: int = 60,
    out: str | Path = "results-dqn",
    quick: bool = False,
    device: str = "cpu",
    world: str = "small11",
    **overrides,
) -> Path:
    """Claims 1 and 3 of SPEC 6 for the DQN learner; writes run folders, DQN.md, a figure.

    World (`world`): small11, the 11 x 11 SMALL_MAP with the eight SMALL_AGENTS and a step
    cap of 500, or puddle25 with Table 1's agents and the step cap of 5000 (its early trials
    cost far more CPU). `quick`: 2 runs x 15 trials, step cap 200. `overrides`: any
    TrainConfig or DQNSettings field for all three cases (e.g. step_cap=100, train_every=1).
    """
    out = Path(out)
    for name, cfg in experiment_configs(
        runs, trials, out, quick, device, world, **overrides
    ).items():
        train_dqn(cfg, out / name)
    return dqn_report(out)


def dqn_report(out: str | Path) -> Path:
    """DQN.md, dqn_gain.png and dqn_experiment.json from the experiment's three run folders
    in `out` (written by dqn_experiment; this reads them only, so it can be rerun)."""
    import matplotlib.pyplot as plt

    from kshare_torch import figures, stats
    from kshare_torch.runs import load_run

    out = Path(out)
    loaded = {name: load_run(out / name) for name in EXPERIMENT_CASES}
    walls = {k: r.summary["wall_seconds"] for k, r in loaded.items()}
    cfg = loaded["dqn_shared"].config
    runs, trials, step_cap = cfg["runs"], cfg["trials"], cfg["step_cap"]
    train_every = cfg["dqn"]["train_every"]
    g = {k: stats.gain_matrix(r.trials) for k, r in loaded.items()}
    n_early = min(stats.EARLY_TRIALS, max(1, trials // 3))
    early = {k: stats.early_gain(v, n_early).mean(1) for k, v in g.items()}  # [R]
    final = {k: stats.final_gain(v).mean(1) for k, v in g.items()}
    levels = stats.plateau_levels(g["dqn_q"])
    window = max(1, min(stats.PLATEAU_WINDOW, trials // 3))
    plateau = {k: stats.trials_to_plateau(v, levels, window) for k, v in g.items()}
    summed = {k: n.sum(1).astype(float) for k, (n, _) in plateau.items()}
    censored = {k: int(c.sum()) for k, (_, c) in plateau.items()}
    steps = {
        k: stats.metric_matrix(r.trials, "steps").sum((1, 2)).astype(float)
        for k, r in loaded.items()
    }
    measures = {k: {"early": early[k], "plateau": summed[k], "steps": steps[k]} for k in g}
    n_agents = g["dqn_q"].shape[1]
    if cfg["map"].endswith("small11.txt"):
        world = f"11 x 11 scaled puddle world, {n_agents} agents (Table 1 scaled)"
    else:
        world = f"{cfg['map']} ({cfg['width']} x {cfg['height']}), {n_agents} agents"
    lines = [
        "## DQN learner: does sharing the model speed it up? (claims 1 and 3 of SPEC 6)",
        "",
        f"World: {world}, step cap {step_cap}; {runs} runs x {trials} trials per case; a "
        f"gradient step every {train_every} ticks; epsilon from 1 down to {cfg['epsilon']} "
        f"over each agent's first {cfg['dqn']['explore_trials']} trials. dqn_q: no model "
        "(p = 1); dqn_model: the model, each agent alone (p = 1/11); dqn_shared: one model "
        "shared by all agents. Early gain: mean gain "
        f"of the first {n_early} trials; final gain: last 20%; plateau: first trial at which "
        f"the trailing {window}-trial mean gain reaches 90% of dqn_q's final gain (per agent; "
        "agents that never do count as all trials: censored).",
        "",
        "### Sharing",
        "",
        *sharing_section(measures),
        "![learning curves](dqn_gain.png)",
        "",
        "### All cases",
        "",
        "| case | early gain | final gain | summed trials to plateau (censored) | "
        "real steps, all trials | wall s |",
        "|---|---|---|---|---|---|",
    ]
    for k in EXPERIMENT_CASES:
        lines.append(
            f"| {k} | {early[k].mean():.3f} | {final[k].mean():.3f} | "
            f"{summed[k].mean():.1f} ({censored[k]}) | {steps[k].mean():.0f} | "
            f"{walls[k]:.0f} |"
        )
    lines += [
        "",
        "### The claims",
        "",
        "| claim | estimate (difference of means over runs) | 95% bootstrap CI | holds |",
        "|---|---|---|---|",
        _claim_row(
            "1a: model fewer trials to plateau than no model (sum over agents)",
            summed["dqn_model"],
            summed["dqn_q"],
            "below",
        ),
        _claim_row("1b: model early gain above no model", early["dqn_model"], early["dqn_q"]),
        _claim_row(
            "1c: model final gain at least no model's (CI above -5% of it)",
            final["dqn_model"],
            final["dqn_q"],
            "noninf",
        ),
        _claim_row(
            "3a: shared fewer trials to plateau than alone",
            summed["dqn_shared"],
            summed["dqn_model"],
            "below",
        ),
        _claim_row("3b: shared early gain above alone", early["dqn_shared"], early["dqn_model"]),
        "",
    ]
    (out / "DQN.md").write_text("\n".join(lines) + "\n")
    fig = figures.gain_figure(
        loaded,
        list(EXPERIMENT_CASES),
        "DQN: no model, model alone, model shared by all (95% bands over runs)",
        smooth=5,
        n_boot=500,
    )
    fig.savefig(out / "dqn_gain.png", dpi=120)
    plt.close(fig)
    (out / "dqn_experiment.json").write_text(
        json.dumps(
            {
                "map": Path(cfg["map"]).name,
                "runs": runs,
                "trials": trials,
                "step_cap": step_cap,
                "train_every": train_every,
                "explore_trials": cfg["dqn"]["explore_trials"],
                "wall_seconds": walls,
            },
            indent=2,
        )
    )
    return out / "DQN.md"


# --- commands (for trainers/cli.py) ---------------------------------------------------------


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
    """2 runs x 15 trials, step cap 200 (a few minutes on one CPU thread)."""
    device: str = "cpu"
    """Torch device: cpu or cuda."""
    world: Literal["small11", "puddle25"] = "small11"
    """small11: the 11 x 11 world, step cap 500 (minutes); puddle25: the paper's world and
    Table 1's agents, step cap 5000 (2-3 hours for 4 runs x 40 trials here)."""

    def execute(self) -> None:
        report = dqn_experiment(
            self.runs, self.trials, self.out, self.quick, self.device, self.world
        )
        print(f"report: {report}")
