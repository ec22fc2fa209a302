"""The default DQN gradient step written out by hand: one compiled call instead of autograd.

For the default network (one-hot input, one hidden layer, bias), the Huber loss and lazy Adam
on the one-hot layer, `DQNLearner.update` is about 40 small torch ops and an autograd pass,
and at these sizes (32 networks x 32 samples x 64 hidden) their per-op cost, not their
arithmetic, is the time. `hand_step` does the same step in one compiled call: the forward
passes of the online and the target network, the TD targets, the loss's gradient (never the
loss itself: nothing reads it), the backward pass through both layers, and lazy Adam on the
rows of w0 looked up; two torch sums (the biases' gradients) and torch's own fused Adam (the
dense layers) finish it.

Bit for bit the autograd step. Every elementwise operation is the one torch's kernel does, in
float32, in the same order (relu keeps -0.0, amax keeps the first of equal values, the Huber
gradient is `out * g` with out = x or +-1, the gather's backward adds into zeros). A matmul's
order of summation is not specified, so the three small matmuls are written in the order this
machine's BLAS was found to use (`ORDERS`), and `orders_hold` checks it on random inputs of
each new shape against torch's own `baddbmm` / `bmm`; where it does not hold, the learner
takes the autograd step. The biases' gradients keep torch's `sum` (its cascade order) and the
dense layers torch's fused Adam (its vector and scalar paths), as the autograd step does.
tests/test_dqn_hand_step.py trains stacks of several sizes both ways, equal bit for bit.

Shapes: M networks, B samples each, S states, H hidden units, 4 actions.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic

ORDERS = {
    "q": "b1 + sum_j relu_h[j] * w1[j]: from the bias, j ascending, each product rounded",
    "grad_w1": "sum_b relu_h[b] * grad_q[b]: from 0, b ascending, each product rounded",
    "grad_h": "sum_a grad_q[a] * w1[a]: from 0, a ascending, fused multiply-adds",
}
"""The summation order of each matmul (`baddbmm(b1, relu_h, w1)`, `relu_h^T bmm grad_q`,
`grad_q bmm w1^T`) as measured against torch 2.13's MKL on this CPU; `orders_hold` checks
them per shape."""


@intrinsic
def _fma(typingctx, a, b, c):
    """a * b + c rounded once (float32), as the BLAS kernel's fused multiply-add."""
    sig = types.float32(types.float32, types.float32, types.float32)

    def codegen(context, builder, signature, args):
        ft = ir.FloatType()
        fn = builder.module.declare_intrinsic("llvm.fma", [ft], ir.FunctionType(ft, [ft] * 3))
        return builder.call(fn, args)

    return sig, codegen


# The loops below keep each output's order of summation (ORDERS) and run the independent
# sums side by side over a contiguous axis (scratch in transposed layouts), so that LLVM
# vectorises them: one sum after another is bound by the adds' latency (measured 5x slower).


@njit(cache=True, inline="always")
def _q(hT, w1, b1, m, qT):
    """`baddbmm(b1, relu_h, w1)[m]` into qT [4, B], from hT [H, B] (relu_h[m] transposed):
    ORDERS["q"]."""
    H, B = hT.shape
    for c in range(4):
        for b in range(B):
            qT[c, b] = b1[m, 0, c]
    for j in range(H):
        for c in range(4):
            w = w1[m, j, c]
            for b in range(B):
                qT[c, b] = qT[c, b] + hT[j, b] * w


@njit(cache=True, inline="always")
def _grad_w1(relu_h, grad_q, m, gT, out):
    """`relu_h.transpose(1, 2).bmm(grad_q)[m]` into out[m] [H, 4] (ORDERS["grad_w1"]), by
    gT [4, H] scratch."""
    B, H = relu_h.shape[1], relu_h.shape[2]
    for c in range(4):
        for j in range(H):
            gT[c, j] = np.float32(0.0)
    for b in range(B):
        for c in range(4):
            g = grad_q[m, b, c]
            for j in range(H):
                gT[c, j] = gT[c, j] + relu_h[m, b, j] * g
    for j in range(H):
        for c in range(4):
            out[m, j, c] = gT[c, j]


@njit(cache=True, inline="always")
def _grad_h(grad_q, w1T, m, b, out):
    """`grad_q.bmm(w1.transpose(1, 2))[m, b]` into out [H] (ORDERS["grad_h"]), from w1T
    [4, H] (w1[m] transposed)."""
    H = w1T.shape[1]
    g0, g1, g2, g3 = grad_q[m, b, 0], grad_q[m, b, 1], grad_q[m, b, 2], grad_q[m, b, 3]
    for j in range(H):
        acc = _fma(g0, w1T[0, j], np.float32(0.0))
        acc = _fma(g1, w1T[1, j], acc)
        acc = _fma(g2, w1T[2, j], acc)
        out[j] = _fma(g3, w1T[3, j], acc)


@njit(cache=True, inline="always")
def _transpose(x, m, out):
    """out [k, n] = x[m] [n, k] transposed."""
    n, k = x.shape[1], x.shape[2]
    for i in range(n):
        for c in range(k):
            out[c, i] = x[m, i, c]


@njit(cache=True)
def matmuls(relu_h, w1, b1, grad_q, q, grad_w1, grad_h):
    """The three matmuls alone, by the same loops as `hand_step`, for `orders_hold`:
    q [M, B, 4], grad_w1 [M, H, 4] and grad_h [M, B, H] (without the relu mask)."""
    M, B, H = relu_h.shape
    hT, qT = np.empty((H, B), np.float32), np.empty((4, B), np.float32)
    w1T, gT = np.empty((4, H), np.float32), np.empty((4, H), np.float32)
    for m in range(M):
        _transpose(relu_h, m, hT)
        _q(hT, w1, b1, m, qT)
        for b in range(B):
            for c in range(4):
                q[m, b, c] = qT[c, b]
        _transpose(w1, m, w1T)
        for b in range(B):
            _grad_h(grad_q, w1T, m, b, grad_h[m, b])
        _grad_w1(relu_h, grad_q, m, gT, grad_w1)


_checked: dict[tuple, bool] = {}


def _same_bits(x: torch.Tensor, y: torch.Tensor) -> bool:
    return torch.equal(x.view(torch.int32), y.view(torch.int32))


def orders_hold(M: int, B: int, H: int) -> bool:
    """Whether torch's `baddbmm` / `bmm` at these shapes sum as ORDERS says, bit for bit, on
    random inputs (each sum has H or B terms: a different order shows in most outputs).
    Cached per shape."""
    key = (M, B, H, torch.get_num_threads())
    if key not in _checked:
        gen = torch.Generator().manual_seed(M * 1_000_003 + B * 1009 + H)
        relu_h = torch.relu(torch.randn(M, B, H, generator=gen))
        w1, b1 = torch.randn(M, H, 4, generator=gen), torch.randn(M, 1, 4, generator=gen)
        grad_q = torch.randn(M, B, 4, generator=gen)
        q, grad_w1, grad_h = torch.empty(M, B, 4), torch.empty(M, H, 4), torch.empty(M, B, H)
        matmuls(*(t.numpy() for t in (relu_h, w1, b1, grad_q, q, grad_w1, grad_h)))
        # Bit patterns, not values: the signs of zeros must agree too (half of relu_h is 0).
        _checked[key] = (
            _same_bits(q, torch.baddbmm(b1, relu_h, w1))
            and _same_bits(grad_w1, relu_h.transpose(1, 2).bmm(grad_q))
            and _same_bits(grad_h, grad_q.bmm(w1.transpose(1, 2)))
        )
    return _checked[key]


@njit(cache=True)
def hand_step(
    s, a, r, s_next, stop, weight, disc, gamma, use_disc,
    w0, b0, w1, b1, tw0, tb0, tw1, tb1,
    exp_avg, exp_avg_sq, one_minus_beta1, one_minus_beta2,
    relu_h, grad_q, grad_h, grad_w1, slot, rows, row_grad, flat_rows, numer, root,
):  # fmt: skip
    """One gradient step's compiled part (see the module's docstring).

    s, a, s_next [M, B] int64, r [M, B] float32, stop, weight [M, B] bool, disc [M, B]
    float32 (read when use_disc; else gamma); w0 [M, S, H], b0 [M, 1, H], w1 [M, H, 4],
    b1 [M, 1, 4] and the target's tw0... (the online network's without a target);
    exp_avg, exp_avg_sq [M, S, H]: lazy Adam's moments of w0.
    Writes relu_h, grad_h [M, B, H] (the hidden layer and its gradient), grad_q [M, B, 4],
    grad_w1 [M, H, 4]; lazy Adam's moments of the rows of w0 looked up, and for each such
    row k (returns their count n): flat_rows[k] (its row in w0 [M * S, H]), numer[k] (its
    new first moment) and root[k] (its new second moment, to be square-rooted in torch:
    torch's float32 sqrt on this CPU is not the correctly rounded one numba's is; the move
    itself is `move_rows`). Scratch: slot [S] int64 (all -1, left so), rows [B] int64,
    row_grad [B, H].
    """
    M, B = s.shape
    S, H = w0.shape[1], w0.shape[2]
    taken = 0
    hT, tT = np.empty((H, B), np.float32), np.empty((H, B), np.float32)
    qT, next_qT = np.empty((4, B), np.float32), np.empty((4, B), np.float32)
    w1T, gT = np.empty((4, H), np.float32), np.empty((4, H), np.float32)
    zero, one = np.float32(0.0), np.float32(1.0)
    for m in range(M):
        # The loss is sum_m mean_b: network m's samples get 1 / max(its count, 1) each.
        count = 0
        for b in range(B):
            count += weight[m, b]
        per = one / np.float32(max(count, 1))
        # Online: relu(w0's row + b0), then the output layer; the target network the same
        # on s_next.
        for b in range(B):
            row, nxt = s[m, b], s_next[m, b]
            for j in range(H):
                h = w0[m, row, j] + b0[m, 0, j]
                relu_h[m, b, j] = zero if h < zero else h
                h = tw0[m, nxt, j] + tb0[m, 0, j]
                tT[j, b] = zero if h < zero else h
        _transpose(relu_h, m, hT)
        _q(hT, w1, b1, m, qT)
        _q(tT, tw1, tb1, m, next_qT)
        for b in range(B):
            best = next_qT[0, b]  # amax: the first of equal values, NaN propagates
            for c in range(1, 4):
                if next_qT[c, b] > best or next_qT[c, b] != next_qT[c, b]:
                    best = next_qT[c, b]
            not_term = zero if stop[m, b] else one
            g = disc[m, b] if use_disc else gamma
            target = r[m, b] + g * not_term * best
            # smooth_l1_loss_backward: (1 * out) * grad, out = x inside (-1, 1), else +-1.
            x = qT[a[m, b], b] - target
            out = x if abs(x) < one else (one if x > zero else -one)
            d = out * (per * (one if weight[m, b] else zero))
            for c in range(4):
                grad_q[m, b, c] = zero
            grad_q[m, b, a[m, b]] = zero + d  # gather's backward: scatter_add into zeros
        # Backward through the output layer and the relu.
        _grad_w1(relu_h, grad_q, m, gT, grad_w1)
        _transpose(w1, m, w1T)
        for b in range(B):
            _grad_h(grad_q, w1T, m, b, grad_h[m, b])
            for j in range(H):
                if relu_h[m, b, j] <= zero:
                    grad_h[m, b, j] = zero
        # w0's gradient on the rows looked up, each row's samples summed in sample order
        # (RowLookup's index_add_ into zeros), then lazy Adam on those rows
        # (RowSparseAdam's operations, each rounded to float32).
        n_rows = 0
        for b in range(B):
            row = s[m, b]
            k = slot[row]
            if k < 0:
                k = n_rows
                slot[row] = k
                rows[k] = row
                n_rows += 1
                for j in range(H):
                    row_grad[k, j] = zero + grad_h[m, b, j]
            else:
                for j in range(H):
                    row_grad[k, j] = row_grad[k, j] + grad_h[m, b, j]
        for k in range(n_rows):
            row = rows[k]
            slot[row] = -1
            flat_rows[taken] = m * S + row
            for j in range(H):
                v = row_grad[k, j]
                old = exp_avg[m, row, j]
                numer[taken, j] = (v - old) * one_minus_beta1 + old
                exp_avg[m, row, j] = numer[taken, j]
                old = exp_avg_sq[m, row, j]
                sq = (v * v - old) * one_minus_beta2 + old
                exp_avg_sq[m, row, j] = sq
                root[taken, j] = sq
            taken += 1
    return taken


@njit(cache=True)
def move_rows(w0, flat_rows, numer, root, n, eps, neg_step):
    """Lazy Adam's move of the n rows `hand_step` took: w0 [M * S, H] rows flat_rows[k] +=
    numer / (root + eps) * neg_step, with root [n, H] the square roots (torch's)."""
    H = w0.shape[1]
    for k in range(n):
        row = flat_rows[k]
        for j in range(H):
            w0[row, j] = w0[row, j] + numer[k, j] / (root[k, j] + eps) * neg_step


class HandStep:
    """`DQNLearner.update`'s default step by `hand_step` (see the module's docstring), for a
    learner whose network and settings it covers (`covers`)."""

    def __init__(self, learner):
        self.learner = learner
        self._scratch: dict[tuple, tuple] = {}

    @staticmethod
    def covers(learner) -> bool:
        """One-hot input, one hidden layer with bias, lazy Adam, the Huber loss, no Double
        DQN or compile, on the CPU in float32."""
        net = learner.net
        return (
            learner.lazy
            and net.encoding == "onehot"
            and net.n_layers == 2
            and net.bias
            and learner.loss_name == "smooth_l1"
            and not learner.double
            and learner._loss_fn == learner._loss_of
            and net.w0.device.type == "cpu"
            and net.w0.dtype == torch.float32
        )

    def ready(self, s: torch.Tensor) -> bool:
        """Whether this step can run: every optimiser state exists (the first step makes
        them: it takes the autograd path) and the matmul orders hold at this shape."""
        L = self.learner
        opt = L.optim
        if opt.sparse.state.get(L.net.w0) is None or opt.dense is None:
            return False
        if any(p not in opt.dense.state for p in opt.dense.param_groups[0]["params"]):
            return False
        M, B = s.shape
        return orders_hold(M, B, int(L.net.w0.shape[-1]))

    def _buffers(self, M: int, B: int, S: int, H: int) -> tuple:
        key = (M, B, S, H)
        if key not in self._scratch:
            self._scratch = {}  # the stack only shrinks: older shapes are not needed again
            self._scratch[key] = (
                torch.empty(M, B, H),  # relu_h
                torch.empty(M, B, 4),  # grad_q
                torch.empty(M, B, H),  # grad_h
                torch.empty(M, H, 4),  # grad_w1
                np.full(S, -1, np.int64),  # slot
                np.empty(B, np.int64),  # rows
                np.empty((B, H), np.float32),  # row_grad
                np.empty(M * B, np.int64),  # flat_rows
                np.empty((M * B, H), np.float32),  # numer
                torch.empty(M * B, H),  # root
            )
        return self._scratch[key]

    @torch.no_grad()
    def step(self, s, a, r, s_next, stop, weight, discount=None) -> None:
        """One gradient step on every network (all [M, B]; `DQNLearner.update`'s)."""
        L = self.learner
        net, opt = L.net, L.optim
        w0, b0, w1, b1 = net.w0, net.b0, net.w1, net.b1
        target = L.target_params() or {"w0": w0, "b0": b0, "w1": w1, "b1": b1}
        M, B = s.shape
        S, H = int(w0.shape[1]), int(w0.shape[2])
        buffers = self._buffers(M, B, S, H)
        relu_h, grad_q, grad_h, grad_w1, slot, rows, row_grad, flat_rows, numer, root = buffers
        sparse = opt.sparse
        group = sparse.param_groups[0]
        beta1, beta2 = group["betas"]
        state = sparse.state[w0]
        state["step"] += 1
        t = state["step"]
        step_size = float(group["lr"]) * math.sqrt(1 - beta2**t) / (1 - beta1**t)
        use_disc = discount is not None
        v = [x.numpy() for x in (s, a, r, s_next, stop, weight)]
        n = hand_step(
            *v,
            discount.numpy() if use_disc else v[2],
            np.float32(L.gamma.item()) if not use_disc else np.float32(0.0),
            use_disc,
            *(p.detach().numpy() for p in (w0, b0, w1, b1)),
            *(target[k].detach().numpy() for k in ("w0", "b0", "w1", "b1")),
            state["exp_avg"].numpy(),
            state["exp_avg_sq"].numpy(),
            np.float32(1 - beta1),
            np.float32(1 - beta2),
            relu_h.numpy(),
            grad_q.numpy(),
            grad_h.numpy(),
            grad_w1.numpy(),
            slot,
            rows,
            row_grad,
            flat_rows,
            numer,
            root.numpy(),
        )
        root[:n].sqrt_()  # torch's sqrt, as RowSparseAdam's (elementwise: the layout is free)
        move_rows(w0.detach().view(-1, H).numpy(), flat_rows, numer, root.numpy(), n,
                  np.float32(group["eps"]), np.float32(-step_size))  # fmt: skip
        # The biases' gradients as autograd's sum_to_size takes them, and fused Adam on the
        # dense layers as `torch.optim.Adam(fused=True).step` calls it.
        dense = opt.dense
        dg = dense.param_groups[0]
        params = dg["params"]
        grads = {id(b0): grad_h.sum(1, keepdim=True), id(w1): grad_w1,
                 id(b1): grad_q.sum(1, keepdim=True)}  # fmt: skip
        states = [dense.state[p] for p in params]
        steps = [st["step"] for st in states]
        torch._foreach_add_(steps, 1)
        d_beta1, d_beta2 = dg["betas"]
        torch._fused_adam_(
            params,
            [grads[id(p)] for p in params],
            [st["exp_avg"] for st in states],
            [st["exp_avg_sq"] for st in states],
            [],
            steps,
            amsgrad=False,
            lr=float(dg["lr"]),
            beta1=d_beta1,
            beta2=d_beta2,
            weight_decay=dg["weight_decay"],
            eps=dg["eps"],
            maximize=False,
            grad_scale=None,
            found_inf=None,
        )
