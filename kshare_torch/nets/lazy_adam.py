"""Lazy (sparse) Adam for the one-hot layer of `BatchedQNet` (`--dqn.optimizer lazy-adam`).

With one-hot input the first layer `w0` [N, S, H] is a row lookup, and a minibatch of B
samples per network touches at most B of its S rows. Dense Adam still passes over every
element of w0 each step (the lookup's backward fills a dense zero gradient, and Adam decays
every moment); lazy Adam updates only the rows looked up this step: their moments and
weights, with the global step count for bias correction (`torch.optim.SparseAdam`'s
semantics, as TensorFlow's LazyAdam). The rows not looked up keep their weights and their
moments as they are (dense Adam would decay their moments and keep moving them by those).

- `RowLookup`: the forward is the same `index_select` as `BatchedQNet`'s; the backward is a
  sparse COO gradient of w0's shape, sparse over (network, state) and dense over H, one
  entry per row looked up (ascending, unique: coalesced, though autograd's gradient
  accumulation drops the flag), whose samples are summed in sample order as the dense
  `index_add_` sums them (bit for bit the same values on the rows it holds).
- `online_q`: `BatchedQNet.forward` on its own parameters with `RowLookup` as the first
  layer (the same values bit for bit; tests/test_dqn_nets.py).
- `RowSparseAdam`: `torch.optim.SparseAdam`, bit for bit, its step by index ops on the
  rows (cheaper than SparseAdam's sparse tensor ops).
- `LazyAdam`: `RowSparseAdam` for w0 and fused `torch.optim.Adam` for the other
  parameters, one object with the optimiser methods the learner and checkpoints use.

SparseAdam's arithmetic on a row is a chain of correctly rounded elementwise operations (no
fused multiply-add, no reduction), so an element's update does not depend on where it lies
in the tensor: dropping networks from the stack (`DQNLearner.keep`) leaves the kept rows'
updates bit for bit as they were, whatever the layout.
"""

from __future__ import annotations

import math

import torch


class RowLookup(torch.autograd.Function):
    """rows [R] of w0 [N, S, H] viewed as [N * S, H] -> [R, H], with a sparse gradient."""

    @staticmethod
    def forward(ctx, w0: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(rows)
        ctx.w0_shape = w0.shape
        return w0.reshape(-1, w0.shape[-1]).index_select(0, rows)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (rows,) = ctx.saved_tensors
        n, s, h = ctx.w0_shape
        uniq, inverse = torch.unique(rows, sorted=True, return_inverse=True)
        # index_add_ sums the samples of a row in order from 0, as index_select's backward.
        values = grad.new_zeros(uniq.shape[0], h).index_add_(0, inverse, grad)
        indices = torch.stack([uniq // s, uniq % s])
        g = torch.sparse_coo_tensor(
            indices, values, (n, s, h), is_coalesced=True, check_invariants=False
        )
        return g, None


def online_q(net, s: torch.Tensor) -> torch.Tensor:
    """`net(s)` (a one-hot `BatchedQNet`, its own parameters): Q [N, B, 4], the same values,
    with w0's gradient sparse (`RowLookup`)."""
    p = {k: getattr(net, k) for k in net._names}
    n, b = s.shape
    rows = (net._rows(n, s.device) + s).reshape(-1)
    h = RowLookup.apply(p["w0"], rows).view(n, b, -1)
    if net.bias:
        h = h + p["b0"]
    for k in range(1, net.n_layers):
        if net.bias:
            h = torch.baddbmm(p[f"b{k}"], torch.relu(h), p[f"w{k}"])
        else:
            h = torch.bmm(torch.relu(h), p[f"w{k}"])
    return h


class RowSparseAdam(torch.optim.SparseAdam):
    """`torch.optim.SparseAdam` (its state, its state_dict, its arithmetic bit for bit) with
    the step done by index ops on the gradient's rows instead of sparse tensor ops.

    SparseAdam's step reads the moments' rows with `sparse_mask` and writes the moments and
    the weights by adding sparse tensors (and coalesces the gradient again: autograd drops
    its flag); `index_select` / `index_copy_` / `index_add_` on the [rows, H] views do the
    same work cheaper: for 32 networks x 625 states x 64, ~1000 rows a step, 1.1 against
    1.7 ms on this 2-core CPU; in the update at case 6, 4 runs (after 2000 ticks) the
    optimiser step (with fused Adam on the other layers) took 1.4 against 1.9 ms. Every
    value is computed by the same correctly rounded operations in the same order (the new
    moment is old + (new - old) * (1 - beta), as SparseAdam's), so the results are equal
    (tests/test_dqn_nets.py).
    """

    @staticmethod
    def _flat_rows(grad: torch.Tensor, shape) -> torch.Tensor:
        """The flat row (over the sparse dims) of each of grad's entries."""
        indices = grad._indices()
        rows = indices[0]
        for d in range(1, grad.sparse_dim()):
            rows = rows * shape[d] + indices[d]
        return rows

    @torch.no_grad()
    def step(self, closure=None):
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            eps, lr = group["eps"], float(group["lr"])
            for p in group["params"]:
                if p.grad is None:
                    continue
                if not p.grad.is_sparse:
                    raise RuntimeError(
                        "SparseAdam does not support dense gradients, please consider Adam instead"
                    )
                state = self.state[p]
                if len(state) == 0:
                    state["step"] = 0
                    state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["step"] += 1
                grad = p.grad
                if grad._values().numel() == 0:
                    continue
                rows = self._flat_rows(grad, p.shape)
                # The update is non-linear: rows must be unique. RowLookup's gradient is
                # (rows ascending, unique), but autograd hands it over unflagged.
                if not (grad.is_coalesced() or bool((rows[1:] > rows[:-1]).all())):
                    grad = grad.coalesce()
                    rows = self._flat_rows(grad, p.shape)
                values = grad._values()
                if group.get("maximize", False):
                    values = -values
                sd = grad.sparse_dim()
                shape = (-1, *p.shape[sd:])
                exp_avg, exp_avg_sq = state["exp_avg"].view(shape), state["exp_avg_sq"].view(shape)
                old = exp_avg.index_select(0, rows)
                numer = values.sub(old).mul_(1 - beta1).add_(old)
                exp_avg.index_copy_(0, rows, numer)
                old = exp_avg_sq.index_select(0, rows)
                sq = values.pow(2).sub_(old).mul_(1 - beta2).add_(old)
                exp_avg_sq.index_copy_(0, rows, sq)
                denom = sq.sqrt_().add_(eps)
                step = state["step"]
                step_size = lr * math.sqrt(1 - beta2**step) / (1 - beta1**step)
                p.view(shape).index_add_(0, rows, numer.div_(denom).mul_(-step_size))
        return loss


class LazyAdam:
    """(Row)SparseAdam on `sparse` (parameters whose gradients are sparse, here w0) and fused
    Adam on `dense`, both with step size `lr` (and Adam's default betas and eps).

    `state` maps each parameter to its optimiser state (exp_avg, exp_avg_sq, step) as
    `torch.optim.Optimizer.state` does; `state_dict` / `load_state_dict` hold both.
    """

    def __init__(self, sparse: list, dense: list, lr: float):
        self.sparse = RowSparseAdam(sparse, lr=lr)
        self.dense = torch.optim.Adam(dense, lr=lr, fused=True) if dense else None
        self._optims = [o for o in (self.sparse, self.dense) if o is not None]

    @property
    def state(self) -> dict:
        out = {}
        for o in self._optims:
            out.update(o.state)
        return out

    @property
    def param_groups(self) -> list:
        return [g for o in self._optims for g in o.param_groups]

    def zero_grad(self, set_to_none: bool = True) -> None:
        for o in self._optims:
            o.zero_grad(set_to_none=set_to_none)

    def step(self) -> None:
        for o in self._optims:
            o.step()

    def state_dict(self) -> dict:
        out = {"sparse": self.sparse.state_dict()}
        if self.dense is not None:
            out["dense"] = self.dense.state_dict()
        return out

    def load_state_dict(self, state: dict) -> None:
        self.sparse.load_state_dict(state["sparse"])
        if self.dense is not None:
            self.dense.load_state_dict(state["dense"])
