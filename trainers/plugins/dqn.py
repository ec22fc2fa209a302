"""The DQN learner (issue #7): neural Q-learning with the shared environment model.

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
network as it was when the agent finished its last trial (the batch trains on until the
slowest agent is done). Its networks are [N]-batched, so the engine does not compact it.
"""

from __future__ import annotations

import torch

from kshare_torch.dqn import AgentRing, BatchedQNet, DQNLearner
from kshare_torch.models import load_tables
from kshare_torch.rng import Streams
from trainers.plugins import Learner, Step
from trainers.plugins.kshare import KShare

# The minibatch streams are keyed by the gradient step; a salted seed keeps them apart.
_BATCH_SEED_SALT = 0x5DEECE66
RING_TABLES = ("s", "a", "s_next", "r", "stop", "count")


class DQN(KShare):
    compacts = False

    def __init__(self, batch):
        Learner.__init__(self, batch)  # no Q-table: the networks are the values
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
        )
        self.real_ring = AgentRing(N, net_cfg.buffer_size, dev)
        self.imag_ring = AgentRing(N, net_cfg.imag_buffer_size, dev)
        # Each agent's network as it was when the agent finished its last real trial.
        self.final_q = torch.zeros(N, S, 4, device=dev)
        self.final_weights = {k: torch.zeros_like(v) for k, v in net.named_parameters()}

    def values(self, state, x, rx):
        return self.dqn.q_values(x)

    def epsilon(self, state):
        eps, over = self.cfg.epsilon, self.cfg.dqn.explore_trials
        if not over:
            return eps
        # From 1 down to epsilon over the first explore_trials trials of each agent.
        return (1 - (1 - eps) * state["trials_done"] / over).clamp(min=eps)

    def learn(self, state, step: Step):
        scale = self.cfg.dqn.reward_scale
        self.real_ring.add(step.x, step.a, step.r_real * scale, step.s_real, step.term,
                           step.real_act)  # fmt: skip
        if step.dream is not None:
            sample, _ = step.dream
            self.imag_ring.add(step.x, step.a, sample.reward * scale, sample.s_next,
                               step.stop_im, step.imag_ok)  # fmt: skip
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
            self.dqn.update(step.x[:, None], step.a[:, None], (r * scale)[:, None],
                            s_next[:, None], stop[:, None], ok[:, None])  # fmt: skip
        return None

    def after_tick(self, state, step: Step, ended, tick: int) -> None:
        finished = ended & ~state["active"]  # rows that did their last trial
        if bool(finished.any()):
            self._freeze(finished)
        # Train while any agent acted this tick (the engine ticks on to its sync point).
        replay = self.cfg.dqn.train == "replay"
        if (
            replay
            and tick % self.cfg.dqn.train_every == 0
            and bool((state["active"] | ended).any())
        ):
            self.train_step(state["p"])

    # --- training ------------------------------------------------------------------------

    def sample_batch(self, p: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """B transitions per agent: imaginary w.p. 1 - p (when it holds any), else real.
        p: [N] each row's p (the engine's state: DQN rows are never compacted).

        Returns s, a, r, s_next, stop, weight, imaginary: all [N, B]; weight is False for
        samples of an agent that holds fewer than `warmup` transitions (or none of the kind).
        """
        B = self.cfg.dqn.batch_size
        u = self.batch_streams.uniforms(self.dqn.steps)  # [N, 2B]
        use_imag = (u[:, B:] >= p[:, None]) & (self.imag_ring.size[:, None] > 0)
        real_t = self.real_ring.gather(self.real_ring.index(u[:, :B]))
        imag_t = self.imag_ring.gather(self.imag_ring.index(u[:, :B]))
        s, a, r, s_next, stop = (
            torch.where(use_imag, i, r_) for i, r_ in zip(imag_t, real_t, strict=True)
        )
        held = self.real_ring.size + self.imag_ring.size
        enough = (held >= max(self.cfg.dqn.warmup, 1))[:, None]
        weight = enough & (use_imag | (self.real_ring.size[:, None] > 0))
        return s, a, r, s_next, stop, weight, use_imag

    def train_step(self, p: torch.Tensor) -> None:
        s, a, r, s_next, stop, weight, _ = self.sample_batch(p)
        if bool(weight.any()):
            self.dqn.update(s, a, r, s_next, stop, weight)
        else:
            self.dqn.steps += 1

    @torch.no_grad()
    def _freeze(self, rows: torch.Tensor) -> None:
        """Keep the Q-values on every state and the weights of the networks of `rows`."""
        q = self.dqn.net.all_states()
        self.final_q[rows] = q[rows]
        for k, v in self.dqn.net.named_parameters():
            self.final_weights[k][rows] = v[rows]

    # --- results and checkpoints -----------------------------------------------------------

    @torch.no_grad()
    def export(self, m, state) -> dict:
        """q [R, A, S, 4] in reward units (each finished agent's network as it was at the end
        of its last trial, the others' as they are now), the weights, the model."""
        R, A, S = m.cfg.runs, m.n_agents, self.n_states
        rows = slice(m.start, m.stop)
        active = state["active"][rows]
        live = self.dqn.net.all_states()[rows]
        q = torch.where(active[:, None, None], live, self.final_q[rows]) / self.cfg.dqn.reward_scale
        params = dict(self.dqn.net.named_parameters())
        shape = (-1,) + (1,) * (params["w0"].dim() - 1)
        weights = {
            k: torch.where(active.view(shape), params[k].detach()[rows], v[rows]).cpu()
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
            "loss": {k: v.detach() for k, v in self.dqn.loss.state_dict().items()},
            "optim": self.dqn.optim.state_dict(),
            "final_q": self.final_q,
            "final_weights": dict(self.final_weights),
            "real_ring": {k: getattr(self.real_ring, k) for k in RING_TABLES},
            "imag_ring": {k: getattr(self.imag_ring, k) for k in RING_TABLES},
        }
        if self.model is not None:
            out["model"] = self.model.state_dict()
        return out

    def load_state_dict(self, state: dict) -> None:
        self.dqn.loss.load_state_dict(state["loss"])
        self.dqn.optim.load_state_dict(state["optim"])
        mine = self.state_dict()
        for part in ("final_weights", "real_ring", "imag_ring", "model"):
            if part in mine:
                load_tables(mine[part], state[part])
        load_tables({"final_q": self.final_q}, state)
        self.dqn.steps = state["gradient_steps"]

    def summary(self) -> dict:
        return {"gradient_steps": self.dqn.steps}
