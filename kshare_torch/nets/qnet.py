"""A batched Q-network learner: one small MLP per agent, all agents in one tensor program.

N = runs x agents networks live in stacked parameters (`w[N, in, out]`), so a forward or a
backward pass over every agent is a handful of `gather`/`baddbmm` calls and no Python loop
runs over agents. Each network's parameters only ever meet its own agent's samples, so the
agents' gradients stay separate (tests/test_dqn_nets.py checks it).

TorchRL pieces: `QValueActor` wraps the network, `DQNLoss` (with a delayed target network)
computes the TD loss and `SoftUpdate` / `HardUpdate` move the target. The replay memory is a
per-agent tensor ring buffer (`AgentRing`): a TorchRL `ReplayBuffer` keeps one flat stream,
and keeping N streams separate with it needs N buffers (a Python loop per step) or
per-sample agent filtering (rejection work that grows with N), while here every agent fills
its own rows at its own rate with one masked write per tick.

State encoding (`encoding`):
- "onehot": the one-hot of the cell, S inputs. The first layer of a one-hot input is a row
  lookup, so it is computed as `index_select` of weight rows: exactly the one-hot matmul,
  O(hidden) per sample instead of O(S * hidden) (its backward, an `index_add_` into the
  rows, is ~7x cheaper than a `gather` over the stacked weights and sums in the same order).
- "xy": the cell's (x, y) scaled to [-1, 1], 2 inputs (a dense first layer).
Each network belongs to one agent with one fixed goal, so goal features would be a constant
input and are left out.

The straggler tail: `DQNLearner.keep` drops networks from the stack (weights, Adam's moments,
target), laid out by `keep_layout` so that the kept ones train bit for bit as in the whole
stack; `BatchedQNet.rows` evaluates any subset of networks by indexing the stacked weights.

The bridge to the table (tests/test_dqn_bridge.py): one-hot input, hidden (), no bias, zero
init, SGD with step size alpha on half_l2, no target network, one step per transition: then
an update of network n is w0[n, s, a] += alpha * (target - Q(s, a)), tabular Q-learning.

Examples:
    >>> net = BatchedQNet(n_nets=6, n_states=81, width=9, hidden=(32,))
    >>> net(torch.zeros(6, 5, dtype=torch.long)).shape  # [N, B, 4]
    torch.Size([6, 5, 4])
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn
from torchrl.data import Categorical
from torchrl.modules import QValueActor
from torchrl.objectives import DQNLoss, HardUpdate, SoftUpdate

from kshare_torch.compiled import numpy_view, piece
from kshare_torch.nets.hand_step import HandStep
from kshare_torch.nets.lazy_adam import LazyAdam, online_q

N_ACTIONS = 4
ENCODINGS = ("onehot", "xy")
INITS = ("uniform", "zeros")
LOSSES = ("smooth_l1", "l2", "half_l2")
TARGETS = ("soft", "hard", "none")
OPTIMIZERS = ("adam", "sgd", "lazy-adam")


ADAM_UNIT = 16
"""Floats per unit of fused Adam's CPU kernel (one 64-byte cache line): it updates each
parameter in units of 16 floats from its start, the vector path throughout, except the last
`numel % 16` elements, which take its scalar path, rounded differently (no FMA). See
`keep_layout`."""


def keep_layout(want: torch.Tensor, sizes: list[int]) -> torch.Tensor:
    """The networks to keep of a stack of M when only `want` [M] bool are still needed, such
    that fused Adam updates every kept element as it did in the whole stack (bit for bit).

    sizes: each stacked parameter's elements per network. An element takes Adam's scalar path
    when it is among the last `M * size % ADAM_UNIT` of its parameter, else the vector path;
    so the kept stack keeps the last networks that hold such elements (wanted or not) last,
    and pads the wanted ones with unwanted networks to a count K with K = M modulo every
    ADAM_UNIT / gcd(size, ADAM_UNIT): each parameter then has the same tail, of the same
    networks' elements. Returns the kept positions, ascending (all M where nothing is saved).
    """
    M = want.shape[0]
    tail = max(
        (-(-(M * c % ADAM_UNIT) // c) for c in sizes), default=0
    )  # the last networks with scalar-path elements
    mod = max((ADAM_UNIT // math.gcd(c, ADAM_UNIT) for c in sizes), default=1)
    keep = want.clone()
    keep[M - tail :] = True
    spare = (~keep).nonzero()[:, 0].flip(0)  # unwanted networks, last first
    pad = (M - int(keep.sum())) % mod
    keep[spare[:pad]] = True
    return keep.nonzero()[:, 0]


def fixed_order(encoding: str, n_hidden: int) -> bool:
    """One-hot input and at most one hidden layer: `DQNLearner.q_values` sums in a fixed
    order, and the fused engine can run the network (its twin `net_values`)."""
    return encoding == "onehot" and n_hidden <= 1


def acts_in_fixed_order(net: BatchedQNet) -> bool:
    """`fixed_order` of a network."""
    return fixed_order(net.encoding, net.n_layers - 1)


def _init_generator(seed: int, run: int, agent: int) -> torch.Generator:
    # Each network's initial weights depend on (seed, run, agent) only, as the streams do.
    return torch.Generator().manual_seed((seed * 1_000_003 + run) * 1_000_003 + agent)


class BatchedQNet(nn.Module):
    """N independent MLPs state -> Q[4], stacked: `w{k}` [N, in, out] and `b{k}` [N, 1, out].

    Args:
        n_nets: N.  n_states: S.  width: the grid width (s = y * width + x).
        hidden: sizes of the hidden layers (ReLU); () is one linear layer.
        encoding: one of ENCODINGS.
        seeds: optional (seed, run [N], agent [N]) so that each network's init depends on its
            own (seed, run, agent) only; default: torch's global generator.
        bias: each layer has a bias `b{k}` (False: none).
        init: "uniform" (nn.Linear's) or "zeros" (every weight and bias 0: every Q is 0).

    forward(s [N, B] long, params=None) -> Q [N, B, 4]; row n of s is evaluated by network n
    only; `params` (name -> tensor, e.g. a target network's) replaces the module's own.
    """

    def __init__(
        self,
        n_nets: int,
        n_states: int,
        width: int,
        hidden: tuple[int, ...] = (64,),
        encoding: str = "onehot",
        seeds: tuple[int, list, list] | None = None,
        bias: bool = True,
        init: str = "uniform",
    ):
        super().__init__()
        if encoding not in ENCODINGS:
            raise ValueError(f"encoding {encoding!r}: choose one of {ENCODINGS}")
        if init not in INITS:
            raise ValueError(f"init {init!r}: choose one of {INITS}")
        self.n_nets, self.n_states, self.width, self.encoding = n_nets, n_states, width, encoding
        self.bias = bias
        height = n_states // width
        ys, xs = torch.arange(n_states) // width, torch.arange(n_states) % width
        xy = torch.stack([2 * xs / max(width - 1, 1) - 1, 2 * ys / max(height - 1, 1) - 1], 1)
        self.register_buffer("xy", xy.float())  # [S, 2]
        sizes = [n_states if encoding == "onehot" else 2, *hidden, N_ACTIONS]
        self.n_layers = len(sizes) - 1
        for k, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
            w = torch.zeros(n_nets, fan_in, fan_out)
            b = torch.zeros(n_nets, 1, fan_out)
            if init == "uniform":
                # PyTorch's nn.Linear init (uniform +-1/sqrt(fan_in)), one draw per network;
                # the one-hot layer uses fan_in 1 (a lookup feeds one row), as nn.Embedding
                # would. The bias is drawn with bias=False too, so the weights do not depend
                # on it.
                bound = 1 / math.sqrt(1 if (k == 0 and encoding == "onehot") else fan_in)
                for n in range(n_nets):  # init only, never on the hot path
                    gen = (
                        None
                        if seeds is None
                        else _init_generator(
                            seeds[0], int(seeds[1][n]), int(seeds[2][n]) + 7919 * k
                        )
                    )
                    w[n].uniform_(-bound, bound, generator=gen)
                    b[n].uniform_(-bound, bound, generator=gen)
                if k == 0 and encoding == "onehot":
                    w.mul_(0.1)  # small first-layer rows: initial Q values near 0, as tabular
            setattr(self, f"w{k}", nn.Parameter(w))
            if bias:
                setattr(self, f"b{k}", nn.Parameter(b))
        self._row_offsets: dict[torch.device, torch.Tensor] = {}
        self._names = [f"{c}{k}" for k in range(self.n_layers) for c in ("wb" if bias else "w")]

    def _rows(self, n: int, device: torch.device) -> torch.Tensor:
        """[n, 1] i * S: network i's first row in w0 viewed as [n * S, hidden]."""
        off = self._row_offsets.get((n, device))
        if off is None:
            off = torch.arange(n, device=device)[:, None] * self.n_states
            self._row_offsets[(n, device)] = off
        return off

    def forward(self, s: torch.Tensor, params: dict | None = None) -> torch.Tensor:
        # getattr, not self._parameters: TorchRL's loss swaps parameters in as attributes.
        p = params if params is not None else {k: getattr(self, k) for k in self._names}
        return self._mlp(s, p, None)

    def rows(self, s: torch.Tensor, nets: torch.Tensor) -> torch.Tensor:
        """s [n, B] long, nets [n] long -> Q [n, B, 4]: row i of s evaluated by network
        nets[i] only (its weights indexed out of the stack; the same values as `forward`)."""
        p = {k: getattr(self, k) for k in self._names}
        return self._mlp(s, p, nets)

    def _mlp(self, s: torch.Tensor, p: dict, nets: torch.Tensor | None) -> torch.Tensor:
        def take(w: torch.Tensor) -> torch.Tensor:
            return w if nets is None else w.index_select(0, nets)

        w0 = p["w0"]
        n, b = s.shape
        if self.encoding == "onehot":
            # The one-hot matmul is a row lookup: network n's row s of w0.
            first = self._rows(n, s.device) if nets is None else nets[:, None] * self.n_states
            rows = (first + s).reshape(-1)
            h = w0.reshape(-1, w0.shape[-1]).index_select(0, rows).view(n, b, -1)
            if self.bias:
                h = h + take(p["b0"])
        elif self.bias:
            h = torch.baddbmm(take(p["b0"]), self.xy[s], take(w0))
        else:
            h = torch.bmm(self.xy[s], take(w0))
        for k in range(1, self.n_layers):
            if self.bias:
                h = torch.baddbmm(take(p[f"b{k}"]), torch.relu(h), take(p[f"w{k}"]))
            else:
                h = torch.bmm(torch.relu(h), take(p[f"w{k}"]))
        return h  # [n, B, 4]

    def all_states(self) -> torch.Tensor:
        """[N, S, 4]: every network evaluated on every state."""
        s = torch.arange(self.n_states, device=self.w0.device)
        return self(s[None].expand(self.w0.shape[0], -1))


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

    def add(self, s, a, r, s_next, stop, valid, rows: torch.Tensor | None = None) -> None:
        """One transition per row (all [n]) where `valid`; rows [n]: the rings they go to
        (default: row i to ring i, n = N). Compiled twin: `ring_add`."""
        if rows is None or rows.shape[0] == self.n_rows:  # compaction keeps rows in order
            base, count = self.base, self.count
        else:
            base, count = self.base[rows], self.count[rows]
        idx = torch.where(valid, base + count % self.capacity, self.s.shape[0] - 1)
        self.s[idx], self.a[idx], self.r[idx] = s, a, r
        self.s_next[idx], self.stop[idx] = s_next, stop
        if base is self.base:
            self.count += valid
        else:
            self.count.index_add_(0, rows, valid.long())

    def index(self, u: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """u [n, B] uniforms -> [n, B] flat indices into the storage of the rings `rows`
        (default: every ring, n = N)."""
        size, base = (self.size, self.base) if rows is None else (self.size[rows], self.base[rows])
        k = (u * size[:, None]).long().clamp(max=self.capacity - 1)
        return base[:, None] + k

    def gather(self, idx: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return self.s[idx], self.a[idx], self.r[idx], self.s_next[idx], self.stop[idx]

    def n_step(
        self, idx: torch.Tensor, n: int, gamma: torch.Tensor, rows: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, ...]:
        """n-step transitions from the entries idx [m, B] of the rings `rows` (default all):
        s, a of the entry, r = sum_j gamma^j r_j over the entry and the ones after it in its
        ring while they continue it (the next entry starts where the last ended, the last is
        not a stop, and is not the ring's newest), s_next and stop of the last one taken, and
        the discount gamma^m of its successor's value (m: entries taken). n = 1: `gather`
        and gamma. Compiled twin: `ring_take`."""
        s, a, r, s_next, stop = self.gather(idx)
        disc = gamma.expand_as(r)
        if n == 1:
            return s, a, r, s_next, stop, disc
        base, count = (
            (self.base, self.count) if rows is None else (self.base[rows], self.count[rows])
        )
        base, newest = base[:, None], ((count - 1) % self.capacity)[:, None]
        k = idx - base
        alive = ~stop & (k != newest)
        weight = gamma
        for _ in range(n - 1):
            k = (k + 1) % self.capacity
            s_j, _, r_j, next_j, stop_j = self.gather(base + k)
            go = alive & (s_j == s_next)
            r = torch.where(go, r + weight * r_j, r)
            s_next = torch.where(go, next_j, s_next)
            stop = torch.where(go, stop_j, stop)
            disc = torch.where(go, disc * gamma, disc)
            weight = weight * gamma
            alive = go & ~stop_j & (k != newest)
        return s, a, r, s_next, stop, disc


class DQNLearner:
    """The networks, TorchRL's DQNLoss with a target network, the target updater and Adam.

    Args:
        net: the online BatchedQNet.  gamma: discount.  lr: the optimiser's step size.
        loss: "smooth_l1" (Huber), "l2" (squared TD error) or "half_l2" (half of it).
        target: "soft" (Polyak, rate tau per step), "hard" (copy every `target_interval`
        gradient steps) or "none" (the TD target uses the online network, held fixed).
        optimizer: "adam" (fused), "sgd" (plain, no momentum) or "lazy-adam" (the one-hot
            layer w0 by lazy Adam, only the rows looked up this step move, their moments
            too: `torch.optim.SparseAdam` bit for bit, by index ops; the other parameters by
            fused Adam; kshare_torch/nets/lazy_adam.py; xy input has no one-hot layer: adam.
            `update_torchrl` needs a dense w0 gradient: adam or sgd).
        double: Double DQN targets (the online network's argmax, the target's value).
        compile: run the loss and its backward through `torch.compile` (same arithmetic up to
        the order inductor fuses it in; see benchmarks/dqn_bench.py for whether it pays).

    `update` computes TorchRL's DQNLoss (TD(0) target from the target network, the loss on
    the taken action's Q) directly on the stacked tensors: the same values bit for bit as
    `update_torchrl`, which goes through the TensorDict and the loss module, without their
    per-call cost (tests/test_dqn_bridge.py checks both agree exactly).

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
        optimizer: str = "adam",
        compile: bool = False,
        double: bool = False,
    ):
        for name, value, allowed in (
            ("loss", loss, LOSSES),
            ("target", target, TARGETS),
            ("optimizer", optimizer, OPTIMIZERS),
        ):
            if value not in allowed:
                raise ValueError(f"{name} {value!r}: choose one of {allowed}")
        # Lazy Adam is Adam on a one-hot layer's rows; xy input has no such layer: Adam.
        self.lazy = optimizer == "lazy-adam" and net.encoding == "onehot"
        self.net, self.loss_name, self.target_kind = net, loss, target
        self.double = double
        self.actor = QValueActor(
            module=net,
            in_keys=["observation"],
            spec=Categorical(N_ACTIONS),
            action_space="categorical",
        )
        self.loss = DQNLoss(
            self.actor,
            loss_function="l2" if loss == "half_l2" else loss,
            delay_value=target != "none",
            double_dqn=double,
            action_space="categorical",
            reduction="none",
        )
        self.loss.make_value_estimator(gamma=gamma)
        self.updater = (
            None
            if target == "none"
            else SoftUpdate(self.loss, tau=tau)
            if target == "soft"
            else HardUpdate(self.loss, value_network_update_interval=target_interval)
        )
        # The soft update as one `_foreach_lerp_` over the tensors SoftUpdate lerps, with its
        # weight: its result bit for bit without its per-call TensorDict path (~0.35 ms of
        # ~1.15 ms at case 6, 4 runs); the tensors are looked up again after a load or `keep`.
        self._soft: tuple[list, list] | None = None
        if target == "soft":
            self._soft_tensors()
            self.loss.register_load_state_dict_post_hook(lambda *_: self._soft_tensors())
        # The TD(0) estimator's own gamma (a float32 tensor), so targets round as TorchRL's.
        self.gamma = self.loss._value_estimator.gamma
        # fused: one kernel over each parameter instead of ~10 elementwise passes; the same
        # Adam update (measured 0.9 ms against 8.4 ms per step for 32 networks on puddle25,
        # where the one-hot layer holds 625 x 64 weights per network).
        if self.lazy:
            # w0's gradient is sparse (lazy_adam.RowLookup): (Row)SparseAdam moves only its
            # rows looked up this step; the other parameters take fused Adam as with "adam".
            dense = [p for name, p in net.named_parameters() if name != "w0"]
            self.optim = LazyAdam([net.w0], dense, lr=lr)
        else:
            self.optim = (
                torch.optim.SGD(net.parameters(), lr=lr)
                if optimizer == "sgd"
                else torch.optim.Adam(net.parameters(), lr=lr, fused=True)
            )
        self.steps = 0
        self._loss_fn = torch.compile(self._loss_of, dynamic=False) if compile else self._loss_of
        # The default network's step in one compiled call, bit for bit autograd's (hand_step.py;
        # None: autograd's step, as for every other network and setting).
        self.hand = HandStep(self) if HandStep.covers(self) else None
        self._target: dict[str, torch.Tensor] | None = None  # target_params, looked up once
        self.loss.register_load_state_dict_post_hook(lambda *_: self._forget_target())

    @torch.no_grad()
    def keep(self, positions: torch.Tensor) -> None:
        """Keep only the networks at `positions` [K] (ascending) of the stack: their weights,
        Adam's moments and the target network's weights; the others are gone. With positions
        from `keep_layout` the kept networks train on exactly as they would in the whole
        stack (tests/test_dqn_drop.py)."""
        target = self.target_params() or {}
        for name, p in self.net.named_parameters():
            p.data = p.data.index_select(0, positions)
            state = self.optim.state.get(p, {})
            for k in ("exp_avg", "exp_avg_sq"):
                if k in state:
                    state[k] = state[k].index_select(0, positions)
            if name in target:
                target[name].data = target[name].data.index_select(0, positions)
        self.net.n_nets = int(positions.shape[0])
        self._forget_target()
        if self._soft is not None:
            self._soft_tensors()

    def _forget_target(self) -> None:
        self._target = None

    def _soft_tensors(self) -> None:
        """The (targets, sources) SoftUpdate.step lerps, as two lists of tensors."""
        targets, sources = [], []
        for key, source in self.updater._sources.items(True, True):
            key = key if isinstance(key, tuple) else (key,)
            targets.append(self.updater._targets[("target_" + key[0], *key[1:])])
            sources.append(source)
        self._soft = targets, sources

    @torch.no_grad()
    def update_target(self) -> None:
        """The target network's update of one gradient step (none without a target)."""
        if self._soft is not None:
            # SoftUpdate._step: target.data.lerp_(source.data, 1 - eps), by _foreach_lerp_.
            torch._foreach_lerp_(*self._soft, 1 - self.updater.eps)
        elif isinstance(self.updater, HardUpdate) and not self.updater._copy_due:
            # HardUpdate.step without a copy due only counts (its pass over the parameters
            # does nothing): count here, without the pass.
            self.updater.counter += 1
        elif self.updater is not None:
            self.updater.step()

    def layout_sizes(self) -> list[int]:
        """Elements per network of each stacked parameter that fused Adam updates (for
        `keep_layout`; lazy Adam's w0 updates do not depend on the layout)."""
        return [
            p[0].numel()
            for name, p in self.net.named_parameters()
            if not (self.lazy and name == "w0")
        ]

    def target_params(self) -> dict[str, torch.Tensor] | None:
        """The target network's parameters as the tensors TorchRL keeps (name -> [N, ...]),
        updated in place by the updater; None without a target network."""
        if self.target_kind == "none":
            return None
        if self._target is None:
            # The same tensors every step (updated in place); looked up again after `keep`
            # or a load.
            params = self.loss.target_value_network_params
            self._target = {k.split(".")[-1]: v for k, v in params.flatten_keys(".").items()}
        return self._target

    def _loss_of(self, s, a, r, s_next, stop, weight, target_params, discount=None):
        """The summed per-network loss: TorchRL's DQNLoss term by term (see `update`)."""
        q = online_q(self.net, s) if self.lazy else self.net(s)  # lazy: w0's grad sparse
        pred = torch.gather(q, -1, a[..., None]).squeeze(-1)
        with torch.no_grad():
            next_q = self.net(s_next, target_params)
            if self.double:
                # Double DQN: the online network picks the action, the target values it.
                pick = self.net(s_next).argmax(-1, keepdim=True)
                next_value = next_q.gather(-1, pick)
            else:
                # QValueActor's chosen_action_value: the Q of the argmax action, the max.
                next_value = next_q.amax(-1, keepdim=True)
            not_terminated = (~stop[..., None]).int()
            # discount [N, B]: each sample's (n-step targets, `AgentRing.n_step`); None: gamma.
            gamma = self.gamma if discount is None else discount[..., None]
            target = (r[..., None] + gamma * not_terminated * next_value).squeeze(-1)
        if self.loss_name == "smooth_l1":
            per_sample = F.smooth_l1_loss(pred, target, reduction="none")
        else:
            per_sample = F.mse_loss(pred, target, reduction="none")
            if self.loss_name == "half_l2":
                per_sample = 0.5 * per_sample
        w = weight.float()
        return ((per_sample * w).sum(1) / w.sum(1).clamp(min=1)).sum()

    def update(self, s, a, r, s_next, stop, weight, discount=None) -> torch.Tensor:
        """One gradient step on every network at once. All [N, B]; weight masks samples.

        The loss of network n is the weighted mean over its own B samples; the total is their
        sum over n, so each network's gradient is that of its own loss alone, whatever N is.
        Returns the loss, or None when the step ran by hand (`hand_step`: the same step bit
        for bit; it never computes the loss).
        """
        if self.hand is not None and self.hand.ready(s):
            self.hand.step(s, a, r, s_next, stop, weight, discount)
            self.update_target()
            self.steps += 1
            return None
        loss = self._loss_fn(s, a, r, s_next, stop, weight, self.target_params(), discount)
        return self._step(loss)

    def update_torchrl(self, s, a, r, s_next, stop, weight) -> torch.Tensor:
        """`update` through TorchRL's TensorDict and DQNLoss module (the reference)."""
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
        if self.loss_name == "half_l2":
            per_sample = 0.5 * per_sample
        w = weight.float()
        loss = ((per_sample * w).sum(1) / w.sum(1).clamp(min=1)).sum()
        return self._step(loss)

    def _step(self, loss: torch.Tensor) -> torch.Tensor:
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        self.optim.step()
        self.update_target()
        self.steps += 1
        return loss.detach()

    @torch.no_grad()
    def q_values(self, s: torch.Tensor, nets: torch.Tensor | None = None) -> torch.Tensor:
        """[n] states -> [n, 4] online Q-values (one state per network: its row only);
        nets [n]: the network of each state (default: state i is network i's).

        The values epsilon-greedy acts on. With one-hot input and at most one hidden layer
        (`acts_in_fixed_order`) they are summed in a fixed order: the hidden layer's products
        (each rounded to float32) added left to right in double, rounded once, then the bias;
        its compiled twin `net_values` repeats that order, so both engines choose the same
        actions. A matmul's order of summation is not specified."""
        net = self.net
        if not acts_in_fixed_order(net):
            if nets is None:
                return net(s[:, None])[:, 0]
            return net.rows(s[:, None], nets)[:, 0]
        first = net._rows(s.shape[0], s.device)[:, 0] if nets is None else nets * net.n_states
        w0 = net.w0
        h = w0.reshape(-1, w0.shape[-1]).index_select(0, first + s)  # [n, H]: rows of w0

        def take(p: torch.Tensor) -> torch.Tensor:  # [N, 1, k] -> [n, k]
            return (p if nets is None else p.index_select(0, nets))[:, 0]

        if net.bias:
            h = h + take(net.b0)
        if net.n_layers == 1:
            return h
        w1 = net.w1 if nets is None else net.w1.index_select(0, nets)  # [n, H, 4]
        q = (torch.relu(h)[:, :, None] * w1).double().cumsum(1)[:, -1].float()
        return q + take(net.b1) if net.bias else q

    def target_net(self) -> dict[str, torch.Tensor]:
        """The target network's parameters (name -> [N, ...]); the online network's without
        a target network."""
        params = self.target_params()
        if params is None:
            params = dict(self.net.named_parameters())
        return {k: v.detach().clone() for k, v in params.items()}


# --- the compiled twins (the fused engine) -----------------------------------------------


class NetTables(NamedTuple):
    """The kernel's view of a `BatchedQNet` stack (`net_tables`): flat parameters."""

    w0: np.ndarray
    b0: np.ndarray
    w1: np.ndarray
    b1: np.ndarray
    slot: np.ndarray
    """[N + 1] each batch row's network in the stack (`DQN.slot`)."""
    n_states: int
    H: int
    """Hidden units (4 without a hidden layer)."""
    hidden: bool
    bias: bool


def net_tables(net: BatchedQNet, slot: torch.Tensor) -> NetTables:
    """Numpy views of the stack's parameters (the gradient steps between kernel calls are what
    the kernel reads; a stack that `DQNLearner.keep` copied needs new tables)."""
    p = {k: v.detach().view(-1).numpy() for k, v in net.named_parameters()}
    hidden = net.n_layers == 2
    none = np.zeros(1, np.float32)
    return NetTables(
        p["w0"],
        p.get("b0", none),
        p.get("w1", none),
        p.get("b1", none),
        numpy_view(slot),
        net.n_states,
        int(net.w0.shape[-1]) if hidden else 4,
        hidden,
        bool(net.bias),
    )


@piece
def net_values(T, n, x, out):
    """`DQNLearner.q_values` of batch row n's network at state x into out[0:4]: the one-hot
    layer's row (plus bias); with a hidden layer, its ReLU times w1 summed left to right in
    double (each product rounded to float32), rounded once, plus the bias."""
    net, S, H = T.slot[n], T.n_states, T.H
    if not T.hidden:
        r0 = (net * S + x) * 4
        for a in range(4):
            out[a] = T.w0[r0 + a] + T.b0[net * 4 + a] if T.bias else T.w0[r0 + a]
        return
    r0 = (net * S + x) * H
    acc0 = acc1 = acc2 = acc3 = 0.0
    for j in range(H):
        h = T.w0[r0 + j] + T.b0[net * H + j] if T.bias else T.w0[r0 + j]
        if not h > 0:
            h = np.float32(0.0)
        k = (net * H + j) * 4
        acc0 += np.float64(h * T.w1[k])
        acc1 += np.float64(h * T.w1[k + 1])
        acc2 += np.float64(h * T.w1[k + 2])
        acc3 += np.float64(h * T.w1[k + 3])
    out[0], out[1], out[2], out[3] = (
        np.float32(acc0),
        np.float32(acc1),
        np.float32(acc2),
        np.float32(acc3),
    )
    if T.bias:
        for a in range(4):
            out[a] = out[a] + T.b1[net * 4 + a]


class RingTables(NamedTuple):
    """The kernel's view of an `AgentRing` (`ring_tables`)."""

    s: np.ndarray
    a: np.ndarray
    r: np.ndarray
    s_next: np.ndarray
    stop: np.ndarray
    count: np.ndarray
    base: np.ndarray
    capacity: int


def ring_tables(ring: AgentRing) -> RingTables:
    return RingTables(
        numpy_view(ring.s),
        numpy_view(ring.a),
        numpy_view(ring.r),
        numpy_view(ring.s_next),
        numpy_view(ring.stop),
        numpy_view(ring.count),
        numpy_view(ring.base),
        int(ring.capacity),
    )


@piece
def ring_add(ring, n, s, a, r, s_next, stop):
    """`AgentRing.add` of one transition to row n's ring."""
    i = ring.base[n] + ring.count[n] % ring.capacity
    ring.s[i], ring.a[i], ring.r[i], ring.s_next[i], ring.stop[i] = s, a, r, s_next, stop
    ring.count[n] += 1


@piece
def ring_take(ring, n, k, steps, gamma, out, i, b):
    """`AgentRing.n_step` of entry k of row n's ring into out[...][i, b] (s, a, r, s_next,
    stop, -, -, discount)."""
    base, cap = ring.base[n], ring.capacity
    newest = (ring.count[n] - 1) % cap
    j = base + k
    s_next, stop, r, disc = ring.s_next[j], ring.stop[j], ring.r[j], gamma
    out[0][i, b], out[1][i, b] = ring.s[j], ring.a[j]
    alive = not stop and k != newest
    weight = gamma
    for _ in range(steps - 1):
        k = (k + 1) % cap
        j = base + k
        go = alive and ring.s[j] == s_next
        if go:
            r = r + weight * ring.r[j]
            s_next, stop, disc = ring.s_next[j], ring.stop[j], disc * gamma
        weight = weight * gamma
        alive = go and not ring.stop[j] and k != newest
    out[2][i, b], out[3][i, b], out[4][i, b], out[7][i, b] = r, s_next, stop, disc
