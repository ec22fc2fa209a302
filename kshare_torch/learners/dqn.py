"""The DQN learner: neural Q-learning with the shared environment model.

The engine's tick with a Q-network per agent in place of the table (step mode):
- acting: epsilon-greedy on the agent's own network (epsilon falls from 1 over the first
  `explore_trials` trials);
- real steps go into the agent's replay ring, imaginary steps (the same shared SlotModel and
  rollouts as the proposed method, when p < 1) into its imaginary ring;
- every `train_every` ticks one gradient step of every network: B samples per agent, each
  one imaginary w.p. 1 - p (from the imaginary ring) and real otherwise, so the share of
  imaginary data in training is 1 - p, as the share of imaginary Q-updates is in the table.

Rewards enter the loss multiplied by `reward_scale`; the Q-values written to final.pt are
divided back, so they are in the units of the tabular Q-table. final.pt holds each agent's
network as it was when the agent finished its last trial.

The straggler tail: the engine compacts the rows (`state` holds the rows still acting, by
`state["row"]`), and the learner drops finished agents from training: their networks, Adam's
moments and target weights go (`DQNLearner.keep`), their replay is no longer sampled. The
kept stack is laid out by `keep_layout`, so every kept network trains bit for bit as it would
have in the whole stack: the results are those of training every network to the end.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from numba import njit

from kshare_torch.compiled import numpy_view, piece, uniforms_block
from kshare_torch.learners import base, kshare
from kshare_torch.learners.base import Learner, Step
from kshare_torch.learners.kshare import KShare
from kshare_torch.model.counts import load_tables
from kshare_torch.nets.qnet import (
    AgentRing,
    BatchedQNet,
    DQNLearner,
    NetTables,
    RingTables,
    fixed_order,
    keep_layout,
    net_tables,
    net_values,
    ring_add,
    ring_tables,
    ring_take,
)
from kshare_torch.rng import Streams

# The minibatch streams are keyed by the gradient step; a salted seed keeps them apart.
_BATCH_SEED_SALT = 0x5DEECE66
RING_TABLES = ("s", "a", "s_next", "r", "stop", "count")


class DQN(KShare):
    def __init__(self, batch):
        Learner.__init__(self, batch)  # no Q-table: the networks are the values
        self.n_rows = batch.n_rows
        cfg, dev, net_cfg = batch.cfg, batch.device, batch.cfg.dqn
        self.n_states = batch.n_states
        N, S = batch.n_rows, batch.n_states
        self._init_model(batch, cfg.p < 1)  # p = 1: real steps only, no model (slot storage)
        run, agent = batch.run_index, batch.agent_index
        self.batch_streams = Streams(
            cfg.seed ^ _BATCH_SEED_SALT, run, agent, 2 * net_cfg.batch_size
        )
        net = BatchedQNet(
            N,
            S,
            batch.world.width,
            net_cfg.hidden,
            net_cfg.encoding,
            seeds=(cfg.seed, run.tolist(), agent.tolist()),
            bias=net_cfg.bias,
            init=net_cfg.init,
        )
        self.dqn = DQNLearner(
            net.to(dev),
            cfg.gamma,
            net_cfg.lr,
            net_cfg.loss,
            net_cfg.target,
            net_cfg.tau,
            net_cfg.target_interval,
            optimizer=net_cfg.optimizer,
            compile=net_cfg.compile,
            double=net_cfg.double,
        )
        self.real_ring = AgentRing(N, net_cfg.buffer_size, dev)
        self.imag_ring = AgentRing(N, net_cfg.imag_buffer_size, dev)
        # Each agent's network as it was when the agent finished its last real trial.
        self.final_q = torch.zeros(N, S, 4, device=dev)
        self.final_weights = {k: torch.zeros_like(v) for k, v in net.named_parameters()}
        # The networks still trained: batch rows `held` [M] (ascending); slot[row] is the
        # row's network in the stack, or M (a dummy) once it is dropped.
        self.held = torch.arange(N, device=dev)
        self.slot = torch.arange(N + 1, device=dev)
        self.p_row = torch.full((N,), float(cfg.p), device=dev)  # every DQN row's p (one config)
        self.dropped_warm = False  # a dropped network held `warmup` transitions (see train_step)
        self.done = torch.zeros(N, dtype=torch.bool, device=dev)  # rows that finished
        # The fused engine draws the minibatches in compiled code (`sample_in_kernel`).
        self.sampler = None
        self._rings = None

    def _all_rows(self, state) -> bool:
        """Every row acts and every network is held: row i is network i (no indexing)."""
        n = self.n_rows
        return self.held.shape[0] == n and state.batch_size[0] == n

    def values(self, state, x, rx):
        if self._all_rows(state):
            return self.dqn.q_values(x)
        if not self.held.shape[0]:  # every row is done: they are inert
            return self.final_q.view(-1, 4).index_select(0, rx)
        # Rows already dropped are inert (their actions are never used): a held one stands in.
        nets = self.slot.index_select(0, state["row"]).clamp(max=self.held.shape[0] - 1)
        return self.dqn.q_values(x, nets)

    def epsilon(self, state):
        """Compiled twin: `_epsilon`."""
        eps, over = self.cfg.epsilon, self.cfg.dqn.explore_trials
        if not over:
            return eps
        # From 1 down to epsilon over the first explore_trials trials of each agent.
        return (1 - (1 - eps) * state["trials_done"] / over).clamp(min=eps)

    def learn(self, state, step: Step):
        """The tick's transitions into the replay rings (compiled twin: `_learn`); online
        training takes its gradient step here."""
        scale = self.cfg.dqn.reward_scale
        rows = state["row"]
        self.real_ring.add(step.x, step.a, step.r_real * scale, step.s_real, step.term,
                           step.real_act, rows)  # fmt: skip
        if step.dream is not None:
            sample, _ = step.dream
            self.imag_ring.add(step.x, step.a, sample.reward * scale, sample.s_next,
                               step.stop_im, step.imag_ok, rows)  # fmt: skip
        if self.cfg.dqn.train == "online":
            # One gradient step on this tick's own transition, real or imaginary, where the
            # table updates its Q: with the bridge settings it is the tabular update (a test).
            if step.dream is not None:
                real = step.real
                r = torch.where(real, step.r_real, sample.reward)
                s_next = torch.where(real, step.s_real, sample.s_next)
                stop = torch.where(real, step.term, step.stop_im)
                ok = step.real_act | step.imag_ok
            else:
                r, s_next, stop, ok = step.r_real, step.s_real, step.term, step.real_act
            x, a = step.x, step.a
            if not self._all_rows(state):
                # The held networks' rows of this tick (held rows the engine dropped: none).
                at = torch.full_like(self.slot, -1)
                at[rows] = torch.arange(rows.shape[0], device=rows.device)
                at = at.index_select(0, self.held)
                ok = torch.where(at >= 0, ok[at.clamp(min=0)], False)
                x, a, r, s_next, stop = (v[at.clamp(min=0)] for v in (x, a, r, s_next, stop))
            if self.held.shape[0]:
                self.dqn.update(x[:, None], a[:, None], (r * scale)[:, None],
                                s_next[:, None], stop[:, None], ok[:, None])  # fmt: skip
            else:
                self.dqn.steps += 1
        return None

    def after_tick(self, state, step: Step, ended, tick: int) -> None:
        finished = ended & ~state["active"]  # rows that did their last trial
        if bool(finished.any()):
            rows = state["row"][finished]
            self._freeze(rows)
            self._drop(rows)
        # Train while any agent acted this tick (the engine ticks on to its sync point).
        replay = self.cfg.dqn.train == "replay"
        if (
            replay
            and tick % self.cfg.dqn.train_every == 0
            and bool((state["active"] | ended).any())
        ):
            for _ in range(self.cfg.dqn.updates):
                self.train_step()

    def _drop(self, rows: torch.Tensor) -> None:
        """Stop training the networks of `rows` (finished): keep the others (`keep_layout`)."""
        held = self.held
        self.done[rows] = True
        want = ~self.done.index_select(0, held)
        keep = keep_layout(want.cpu(), self.dqn.layout_sizes()).to(held.device)
        if keep.shape[0] == held.shape[0]:
            return
        gone = torch.ones_like(want)
        gone[keep] = False
        size = self.real_ring.size + self.imag_ring.size
        self.dropped_warm |= bool((size[held[gone]] >= max(self.cfg.dqn.warmup, 1)).any())
        self._keep(held[keep])

    def _keep(self, rows: torch.Tensor) -> None:
        """Train only the networks of `rows` (ascending, a subset of `held`) from now on."""
        self.dqn.keep(self.slot.index_select(0, rows))
        self.held = rows
        self.slot.fill_(rows.shape[0])
        self.slot[rows] = torch.arange(rows.shape[0], device=rows.device)

    # --- training ------------------------------------------------------------------------

    def sample_batch(self) -> tuple[torch.Tensor, ...]:
        """B transitions per held network: imaginary w.p. 1 - p (when it holds any), else
        real.

        Returns s, a, r, s_next, stop, weight, imaginary, discount: all [M, B] (M: the held
        networks); weight is False for samples of an agent that holds fewer than `warmup`
        transitions (or none of the kind); with `--dqn.n-step` n > 1 the transitions are
        n-step ones (`AgentRing.n_step`) and discount the factor of each one's bootstrap.
        Compiled twin: `sample_minibatch` (`sample_in_kernel`).
        """
        if self.sampler is not None:
            return self.sampler()
        B, rows = self.cfg.dqn.batch_size, self.held
        full = rows.shape[0] == self.n_rows
        key = self.batch_streams.key if full else self.batch_streams.key[rows]
        u = self.batch_streams.uniforms_block(self.dqn.steps, 1, key)[0]  # [M, 2B]
        p = self.p_row if full else self.p_row[rows]
        real_size, imag_size = self.real_ring.size, self.imag_ring.size
        if not full:
            real_size, imag_size = real_size[rows], imag_size[rows]
        use_imag = (u[:, B:] >= p[:, None]) & (imag_size[:, None] > 0)
        ring_rows = None if full else rows
        n, gamma = self.cfg.dqn.n_step, self.dqn.gamma
        real_t = self.real_ring.n_step(
            self.real_ring.index(u[:, :B], ring_rows), n, gamma, ring_rows
        )
        imag_t = self.imag_ring.n_step(
            self.imag_ring.index(u[:, :B], ring_rows), n, gamma, ring_rows
        )
        s, a, r, s_next, stop, discount = (
            torch.where(use_imag, i, r_) for i, r_ in zip(imag_t, real_t, strict=True)
        )
        enough = (real_size + imag_size >= max(self.cfg.dqn.warmup, 1))[:, None]
        weight = enough & (use_imag | (real_size[:, None] > 0))
        return s, a, r, s_next, stop, weight, use_imag, discount

    def train_step(self) -> None:
        if not self.held.shape[0]:
            self.dqn.steps += 1
            return
        s, a, r, s_next, stop, weight, _, discount = self.sample_batch()
        # A dropped network would have had samples (it had held warmup transitions): the
        # whole stack's Adam step would have run, zero gradients for the kept networks
        # without samples included; so it runs here too.
        if self.dropped_warm or bool(weight.any()):
            self.dqn.update(
                s, a, r, s_next, stop, weight, None if self.cfg.dqn.n_step == 1 else discount
            )
        else:
            self.dqn.steps += 1

    @torch.no_grad()
    def _freeze(self, rows: torch.Tensor) -> None:
        """Keep the Q-values on every state and the weights of the networks of `rows`."""
        nets = self.slot.index_select(0, rows)
        S = self.n_states
        s = torch.arange(S, device=rows.device)[None].expand(rows.shape[0], -1)
        self.final_q[rows] = self.dqn.net.rows(s, nets)
        for k, v in self.dqn.net.named_parameters():
            self.final_weights[k][rows] = v.index_select(0, nets)

    @torch.no_grad()
    def _live(self) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """[N, S, 4] Q and the weights of every row: the held networks' as they are now, the
        dropped ones' as they were frozen."""
        q, w = self.final_q.clone(), {k: v.clone() for k, v in self.final_weights.items()}
        if self.held.shape[0]:
            q[self.held] = self.dqn.net.all_states()
            for k, v in self.dqn.net.named_parameters():
                w[k][self.held] = v
        return q, w

    # --- results and checkpoints -----------------------------------------------------------

    @torch.no_grad()
    def export(self, m, state) -> dict:
        """q [R, A, S, 4] in reward units (each finished agent's network as it was at the end
        of its last trial, the others' as they are now), the weights, the model."""
        R, A, S = m.cfg.runs, m.n_agents, self.n_states
        rows = slice(m.start, m.stop)
        active = state["active"][rows]
        live_q, live_w = self._live()
        q = torch.where(active[:, None, None], live_q[rows], self.final_q[rows])
        q = q / self.cfg.dqn.reward_scale
        shape = (-1,) + (1,) * (live_w["w0"].dim() - 1)
        weights = {
            k: torch.where(active.view(shape), live_w[k][rows], v[rows]).cpu()
            for k, v in self.final_weights.items()
        }
        return {
            "q": q.view(R, A, S, 4).cpu(),
            "weights": weights,
            "model": self._member_model(m),
        }

    def state_dict(self) -> dict:
        out = {
            "gradient_steps": self.dqn.steps,
            # The hard target's count of steps since its last copy (TorchRL's HardUpdate
            # keeps it outside any state_dict).
            "target_counter": getattr(self.dqn.updater, "counter", 0),
            "loss": {k: v.detach() for k, v in self.dqn.loss.state_dict().items()},
            "optim": self.dqn.optim.state_dict(),
            "final_q": self.final_q,
            "final_weights": dict(self.final_weights),
            "held": self.held,
            "done": self.done,
            "dropped_warm": self.dropped_warm,
            "real_ring": {k: getattr(self.real_ring, k) for k in RING_TABLES},
            "imag_ring": {k: getattr(self.imag_ring, k) for k in RING_TABLES},
        }
        if self.model is not None:
            out["model"] = self.model.state_dict()
        return out

    def load_state_dict(self, state: dict) -> None:
        held = state.get("held")
        if held is not None and held.shape[0] != self.held.shape[0]:
            self._keep(held.to(self.held.device))  # the stack as it was saved
        self.dropped_warm = bool(state.get("dropped_warm", False))
        if "done" in state:
            self.done.copy_(state["done"])
        self.dqn.loss.load_state_dict(state["loss"])
        self.dqn.optim.load_state_dict(state["optim"])
        mine = self.state_dict()
        for part in ("final_weights", "real_ring", "imag_ring", "model"):
            if part in mine:
                load_tables(mine[part], state[part])
        load_tables({"final_q": self.final_q}, state)
        self.dqn.steps = state["gradient_steps"]
        if hasattr(self.dqn.updater, "counter"):
            self.dqn.updater.counter = int(state.get("target_counter", 0))

    def summary(self) -> dict:
        return {"gradient_steps": self.dqn.steps}

    # --- the fused engine: the kernel acts and fills the rings, the gradient steps run here

    @staticmethod
    def fused_reason(cfg) -> str | None:
        d = cfg.dqn
        if not fixed_order(d.encoding, len(d.hidden)):
            return "the fused engine runs one-hot DQN networks with at most one hidden layer"
        if d.train != "replay":
            return "the fused engine runs DQN trained from replay (--dqn.train replay)"
        return None

    def kernel_tables(self, state, tick: int) -> DQNTables:
        cfg = self.cfg
        self._rings = ring_tables(self.real_ring), ring_tables(self.imag_ring)
        self.sampler = self.sample_in_kernel
        return DQNTables(
            net_tables(self.dqn.net, self.slot),
            *self._rings,
            self.model_tables(state, tick),
            numpy_view(state["uses_model"]),
            np.float32(1 - cfg.epsilon),
            np.float32(cfg.dqn.explore_trials),
            np.float32(cfg.dqn.reward_scale),
        )

    def kernel_ticks(self, tick: int, n_ticks: int) -> int:
        # Up to the next training tick: the gradient steps run between kernel calls.
        every = self.cfg.dqn.train_every
        return min(n_ticks, every - tick % every)

    def after_kernel(self, state, call) -> bool:
        """`after_tick` for a kernel call: the networks of the rows that did their last trial
        are frozen and dropped (none of them changed since: no gradient step runs inside a
        call), then the gradient steps if the call ended on a training tick in which a row
        acted, as the torch engine's tick does. True: the stack was copied."""
        rows = call.finished.nonzero()[:, 0]
        copied = False
        if rows.numel():
            held = self.held.shape[0]
            self._freeze(rows)
            self._drop(rows)
            copied = self.held.shape[0] != held
        every = self.cfg.dqn.train_every
        if call.tick % every == 0 and call.acted_at_end:
            for _ in range(self.cfg.dqn.updates):
                self.train_step()
        return copied

    def sample_in_kernel(self) -> tuple[torch.Tensor, ...]:
        """`sample_batch`, computed in compiled code (the same values; tests/test_fused.py):
        the uniforms by `uniforms_block`, the ring entries and n-step sums by
        `sample_minibatch`."""
        d = self.cfg.dqn
        held = self.held.numpy()
        streams = self.batch_streams
        keys = streams.key.numpy()[held]
        u = uniforms_block(keys, streams.purpose_key.numpy(), self.dqn.steps, 1)
        M, B = held.shape[0], d.batch_size
        out = (
            np.empty((M, B), np.int64),
            np.empty((M, B), np.int64),
            np.empty((M, B), np.float32),
            np.empty((M, B), np.int64),
            np.empty((M, B), np.bool_),
            np.empty((M, B), np.bool_),
            np.empty((M, B), np.bool_),
            np.empty((M, B), np.float32),
        )
        gamma = np.float32(self.dqn.gamma.item())
        sample_minibatch(
            held, u[0], numpy_view(self.p_row), B, d.warmup, d.n_step, gamma, *self._rings, out
        )
        return tuple(torch.from_numpy(x) for x in out)


# --- the compiled pieces (the fused engine's kernel, trainers/fused/kernel.py) ---------------


class DQNTables(NamedTuple):
    """`DQN.kernel_tables()`: the networks, the replay rings and the group model."""

    net: NetTables
    real_ring: RingTables
    imag_ring: RingTables
    model: NamedTuple
    """NoModel (p = 1) or SlotTables."""
    uses_model: np.ndarray
    eps_fall: np.float32
    """1 - epsilon: epsilon's fall over the first trials."""
    explore: np.float32
    """`--dqn.explore-trials`."""
    scale: np.float32
    """`--dqn.reward-scale`."""


base.imagines.register(DQNTables)(kshare.group_model_imagines)
base.imagine.register(DQNTables)(kshare.group_model_imagine)
base.observe.register(DQNTables)(kshare.group_model_observe)
base.tick_end.register(DQNTables)(kshare.group_model_tick_end)
base.coverage.register(DQNTables)(kshare.group_model_coverage)
base.scratch.register(DQNTables)(kshare.group_model_scratch)


@base.values.register(DQNTables)
@piece
def _values(L, n, x, out):
    net_values(L.net, n, x, out)


@base.epsilon.register(DQNTables)
@piece
def _epsilon(L, n, trials_done, eps):
    """`DQN.epsilon`: from 1 down to epsilon over the first explore_trials trials."""
    if L.explore > 0:
        return max(np.float32(1.0) - L.eps_fall * np.float32(trials_done) / L.explore, eps)
    return eps


@base.learn.register(DQNTables)
@piece
def _learn(L, n, real, x, a, qi, reward, s_next, stop, base_hash, purpose_key, known_goal):
    """`DQN.learn` of row n: its transition into the real or the imaginary ring."""
    ring = L.real_ring if real else L.imag_ring
    ring_add(ring, n, x, a, reward * L.scale, s_next, stop)
    return 0


@njit(cache=True)
def sample_minibatch(held, u, p_row, batch, warmup, steps, gamma, real_ring, imag_ring, out):
    """`DQN.sample_batch` of the held networks (rows `held`) from this step's uniforms
    u [M, 2B] (`Streams.uniforms_block`): the ring entries, imaginary w.p. 1 - p."""
    real_cap, imag_cap = real_ring.capacity, imag_ring.capacity
    for i in range(held.shape[0]):
        n = held[i]
        real_size = min(real_ring.count[n], real_cap)
        imag_size = min(imag_ring.count[n], imag_cap)
        enough = real_size + imag_size >= max(warmup, 1)
        for b in range(batch):
            imag = u[i, batch + b] >= p_row[n] and imag_size > 0
            if imag:
                k = min(int(u[i, b] * np.float32(imag_size)), imag_cap - 1)
                ring_take(imag_ring, n, k, steps, gamma, out, i, b)
            else:
                k = min(int(u[i, b] * np.float32(real_size)), real_cap - 1)
                ring_take(real_ring, n, k, steps, gamma, out, i, b)
            out[5][i, b] = enough and (imag or real_size > 0)
            out[6][i, b] = imag
