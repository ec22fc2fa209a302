"""Dyna-Q (the paper's baseline, SPEC 3): Q-learning plus n planning updates per real step,
drawn uniformly from the agent's own visited pairs (its last observation of each)."""

from __future__ import annotations

import torch

from kshare_torch.learners import LastObservationModel, q_update_flat
from trainers.plugins import QTable, Step


class DynaQ(QTable):
    def __init__(self, batch):
        super().__init__(batch)
        self.valid_pairs = batch.valid_pairs
        self.extra_purposes = batch.cfg.planning_steps
        self.model = LastObservationModel(batch.n_rows, batch.n_states, batch.device)

    def learn(self, state, step: Step) -> torch.Tensor:
        """The real update, then n planning updates from visited pairs.

        Only acting rows plan, and each has at least the pair just observed, so every
        planning update of an acting row is valid: the counters move by n at once.
        The draws of all n updates depend on u only, so they are gathered together; the
        Q updates themselves stay sequential.
        """
        cfg, n = self.cfg, self.cfg.planning_steps
        row_base, real_act = state["row_base"], step.real_act
        q_update_flat(
            self.q,
            step.qi,
            step.r_real,
            row_base + step.s_real,
            step.term,
            real_act,
            cfg.alpha,
            cfg.gamma,
        )
        rows = state["row"]
        self.model.observe(rows, step.x, step.a, step.s_real, step.r_real, step.term, real_act)
        if n == 0:
            return real_act * n
        idx, ps_next, pr, pterm = self.model.draw_flat(rows, step.u[:, :n])
        rs_next = row_base[:, None] + ps_next
        for i in range(n):
            q_update_flat(
                self.q, idx[:, i], pr[:, i], rs_next[:, i], pterm[:, i], real_act,
                cfg.alpha, cfg.gamma,
            )  # fmt: skip
        return real_act * n

    def coverage(self, state):
        return self.model.coverage(state["row"], self.valid_pairs)

    def export(self, m, state) -> dict:
        R, A, S = m.cfg.runs, m.n_agents, self.n_states
        d = self.model
        span = slice(m.start * S * 4, m.stop * S * 4)
        return {
            "q": self.member_q(m),
            **self.member_snapshots(m),
            "model": {
                "next_state": d.next_state[span].view(R, A, S, 4).cpu().clone(),
                "reward": d.reward[span].view(R, A, S, 4).cpu().clone(),
                "n_visited": d.n_visited[m.start : m.stop].view(R, A).cpu().clone(),
            },
        }

    def state_dict(self) -> dict:
        return {**self.table_state(), "model": self.model.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.load_q(state)
        self.model.load_state_dict(state["model"])
