"""A batched Q-network learner: one small MLP per agent, all agents in one tensor program.

N = runs x agents networks live in stacked parameters (`w[N, in, out]`), so a forward or a
backward pass over every agent is a handful of `gather`/`baddbmm` calls and no Python loop
runs over agents. Each network's parameters only ever meet its own agent's samples, so the
agents' gradients stay separate (tests/test_dqn.py checks it).

TorchRL pieces: `QValueActor` wraps the network, `DQNLoss` (with a delayed target network)
computes the TD loss and `SoftUpdate` / `HardUpdate` move the target. The replay memory is a
per-agent tensor ring buffer (`AgentRing`): a TorchRL `ReplayBuffer` keeps one flat stream,
and keeping N streams separate with it needs N buffers (a Python loop per step) or
per-sample agent filtering (rejection work that grows with N), while here every agent fills
its own rows at its own rate with one masked write per tick.

State encoding (`encoding`):
- "onehot": the one-hot of the cell, S inputs. The first layer of a one-hot input is a row
  lookup, so it is computed as `gather(w1, s)`: exactly the one-hot matmul, O(hidden) per
  sample instead of O(S * hidden).
- "xy": the cell's (x, y) scaled to [-1, 1], 2 inputs (a dense first layer).
Each network belongs to one agent with one fixed goal, so goal features would be a constant
input and are left out.

Examples:
    >>> net = BatchedQNet(n_nets=6, n_states=81, width=9, hidden=(32,))
    >>> net(torch.zeros(6, 5, dtype=torch.long)).shape  # [N, B, 4]
    torch.Size([6, 5, 4])
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import Categorical
from torchrl.modules import QValueActor
from torchrl.objectives import DQNLoss, HardUpdate, SoftUpdate

N_ACTIONS = 4
ENCODINGS = ("onehot", "xy")


def _init_generator(seed: int, run: int, agent: int) -> torch.Generator:
    # Each network's initial weights depend on (seed, run, agent) only, as the streams do.
    return torch.Generator().manual_seed((seed * 1_000_003 + run) * 1_000_003 + agent)


class BatchedQNet(nn.Module):
    """N independent MLPs state -> Q[4], stacked: `w{k}` [N, in, out] and `b{k}` [N, 1, out].

    Args:
        n_nets: N.  n_states: S.  width: the grid width (s = y * width + x).
        hidden: sizes of the hidden layers (ReLU).  encoding: one of ENCODINGS.
        seeds: optional (seed, run [N], agent [N]) so that each network's init depends on its
            own (seed, run, agent) only; default: torch's global generator.

    forward(s [N, B] long) -> Q [N, B, 4]; row n of s is evaluated by network n only.
    """

    def __init__(
        self,
        n_nets: int,
        n_states: int,
        width: int,
        hidden: tuple[int, ...] = (64,),
        encoding: str = "onehot",
        seeds: tuple[int, list, list] | None = None,
    ):
        super().__init__()
        if encoding not in ENCODINGS:
            raise ValueError(f"encoding {encoding!r}: choose one of {ENCODINGS}")
        self.n_nets, self.n_states, self.width, self.encoding = n_nets, n_states, width, encoding
        height = n_states // width
        ys, xs = torch.arange(n_states) // width, torch.arange(n_states) % width
        xy = torch.stack([2 * xs / max(width - 1, 1) - 1, 2 * ys / max(height - 1, 1) - 1], 1)
        self.register_buffer("xy", xy.float())  # [S, 2]
        sizes = [n_states if encoding == "onehot" else 2, *hidden, N_ACTIONS]
        self.n_layers = len(sizes) - 1
        for k, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
            # PyTorch's nn.Linear init (uniform +-1/sqrt(fan_in)), one draw per network; the
            # one-hot layer uses fan_in 1 (a lookup feeds one row), as nn.Embedding would.
            bound = 1 / math.sqrt(1 if (k == 0 and encoding == "onehot") else fan_in)
            w = torch.empty(n_nets, fan_in, fan_out)
            b = torch.empty(n_nets, 1, fan_out)
            for n in range(n_nets):  # init only, never on the hot path
                gen = (
                    None
                    if seeds is None
                    else _init_generator(seeds[0], int(seeds[1][n]), int(seeds[2][n]) + 7919 * k)
                )
                w[n].uniform_(-bound, bound, generator=gen)
                b[n].uniform_(-bound, bound, generator=gen)
            if k == 0 and encoding == "onehot":
                w.mul_(0.1)  # small first-layer rows: initial Q values near 0, as tabular
            setattr(self, f"w{k}", nn.Parameter(w))
            setattr(self, f"b{k}", nn.Parameter(b))

    def forward(self, s: torch.Tensor) -> torch.Tensor:
        w0, b0 = self.w0, self.b0
        if self.encoding == "onehot":
            h = torch.gather(w0, 1, s[..., None].expand(-1, -1, w0.shape[-1])) + b0
        else:
            h = torch.baddbmm(b0, self.xy[s], w0)
        for k in range(1, self.n_layers):
            h = torch.baddbmm(getattr(self, f"b{k}"), torch.relu(h), getattr(self, f"w{k}"))
        return h  # [N, B, 4]

    def all_states(self) -> torch.Tensor:
        """[N, S, 4]: every network evaluated on every state."""
        s = torch.arange(self.n_states, device=self.w0.device)
        return self(s[None].expand(self.n_nets, -1))


class AgentRing:
    """N ring buffers of transitions, one per agent: s, a, s_next [N, C] long, r [N, C], stop.

    `add` writes one transition for the rows where `valid` is true; `sample` draws B indices
    per row uniformly from what that row holds (rows that hold nothing give index 0 and must
    be masked by the caller with `size > 0`).
    """

    def __init__(self, n_rows: int, capacity: int, device):
        self.n_rows, self.capacity = n_rows, capacity
        z = dict(device=device)
        self.s = torch.zeros(n_rows * capacity + 1, dtype=torch.long, **z)
        self.a = torch.zeros_like(self.s)
        self.s_next = torch.zeros_like(self.s)
        self.r = torch.zeros(n_rows * capacity + 1, **z)
        self.stop = torch.zeros(n_rows * capacity + 1, dtype=torch.bool, **z)
        self.count = torch.zeros(n_rows, dtype=torch.long, **z)  # ever written
        self.base = torch.arange(n_rows, **z) * capacity

    @property
    def size(self) -> torch.Tensor:
        return self.count.clamp(max=self.capacity)

    def add(self, s, a, r, s_next, stop, valid) -> None:
        idx = torch.where(valid, self.base + self.count % self.capacity, self.s.shape[0] - 1)
        self.s[idx], self.a[idx], self.r[idx] = s, a, r
        self.s_next[idx], self.stop[idx] = s_next, stop
        self.count += valid

    def index(self, u: torch.Tensor) -> torch.Tensor:
        """u [N, B] uniforms -> [N, B] flat indices into the storage."""
        k = (u * self.size[:, None]).long().clamp(max=self.capacity - 1)
        return self.base[:, None] + k

    def gather(self, idx: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return self.s[idx], self.a[idx], self.r[idx], self.s_next[idx], self.stop[idx]


class DQNLearner:
    """The networks, TorchRL's DQNLoss with a target network, the target updater and Adam.

    Args:
        net: the online BatchedQNet.  gamma: discount.  lr: Adam's step size.
        loss: "smooth_l1" (Huber) or "l2".  target: "soft" (Polyak, rate tau per step) or
        "hard" (copy every `target_interval` gradient steps).

    Examples:
        >>> net = BatchedQNet(2, 9, 3, (8,))
        >>> learner = DQNLearner(net, gamma=0.9)
        >>> s = torch.zeros(2, 4, dtype=torch.long)
        >>> loss = learner.update(s, s, torch.zeros(2, 4), s, torch.zeros(2, 4, dtype=torch.bool),
        ...                       torch.ones(2, 4, dtype=torch.bool))
    """

    def __init__(
        self,
        net: BatchedQNet,
        gamma: float,
        lr: float = 1e-3,
        loss: str = "smooth_l1",
        target: str = "soft",
        tau: float = 0.01,
        target_interval: int = 100,
    ):
        self.net = net
        self.actor = QValueActor(
            module=net,
            in_keys=["observation"],
            spec=Categorical(N_ACTIONS),
            action_space="categorical",
        )
        self.loss = DQNLoss(
            self.actor,
            loss_function=loss,
            delay_value=True,
            action_space="categorical",
            reduction="none",
        )
        self.loss.make_value_estimator(gamma=gamma)
        self.updater = (
            SoftUpdate(self.loss, tau=tau)
            if target == "soft"
            else HardUpdate(self.loss, value_network_update_interval=target_interval)
        )
        # fused: one kernel over each parameter instead of ~10 elementwise passes; the same
        # Adam update (measured 0.9 ms against 8.4 ms per step for 32 networks on puddle25,
        # where the one-hot layer holds 625 x 64 weights per network).
        self.optim = torch.optim.Adam(net.parameters(), lr=lr, fused=True)
        self.steps = 0

    def update(self, s, a, r, s_next, stop, weight) -> torch.Tensor:
        """One gradient step on every network at once. All [N, B]; weight masks samples.

        The loss of network n is the weighted mean over its own B samples; the total is their
        sum over n, so each network's gradient is that of its own loss alone, whatever N is.
        """
        n, b = s.shape
        td = TensorDict(
            {
                "observation": s,
                "action": a,
                "next": {
                    "observation": s_next,
                    "reward": r[..., None],
                    "done": stop[..., None],
                    "terminated": stop[..., None],
                },
            },
            batch_size=[n, b],
            device=s.device,
        )
        per_sample = self.loss(td)["loss"].reshape(n, b)  # reduction none
        w = weight.float()
        loss = ((per_sample * w).sum(1) / w.sum(1).clamp(min=1)).sum()
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        self.optim.step()
        self.updater.step()
        self.steps += 1
        return loss.detach()

    @torch.no_grad()
    def q_values(self, s: torch.Tensor) -> torch.Tensor:
        """[N] states -> [N, 4] online Q-values (one state per network)."""
        return self.net(s[:, None])[:, 0]

    def target_net(self) -> dict[str, torch.Tensor]:
        """The target network's parameters (name -> [N, ...])."""
        params = self.loss.target_value_network_params
        return {
            k.split(".")[-1] if isinstance(k, str) else k[-1]: v.detach().clone()
            for k, v in params.flatten_keys(".").items()
        }
