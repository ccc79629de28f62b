"""An LSTM whose input is the same vector at every step (MHA-JAM's decoder: z_l at every future
step), with its own forward and backward for the CPU.

PyTorch's fused CPU LSTM (oneDNN) projects the input at every step and back-propagates through
every step's input projection, although here the input never changes. Written by hand because no
library op exploits that: the input projection ``W_ih z + b`` is computed once; in the backward
the gate gradients of all steps sum to the one gradient of that projection (so ``dz``, ``dW_ih``
and the biases' gradients are one matmul each, not one per step), and ``dW_hh`` is one matmul over
all steps at once. The recurrence itself stays a loop of one matmul and a few element-wise ops per
step. tanh is taken as ``2 sigmoid(2x) - 1`` (the same function; on the AVX2 machines this was
built on, PyTorch's tanh runs about 3.7x slower than its sigmoid, and the sigmoid is taken over all
four gates in one call).

Measured on 2 threads at the default decoder size (128 inputs, 128 units, 12 steps): see
``bench/predictor_throughput.py`` (its ``decoder_*`` keys).
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

__all__ = ["const_input_lstm"]


def _gate_scale(H: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """[4H] multipliers of the gate pre-activations: 2 on the cell gate (tanh = 2 sigmoid(2x) - 1)."""
    s = torch.ones(4 * H, dtype=dtype, device=device)
    s[2 * H:3 * H] = 2.0
    return s


def _run(z, w_ih, w_hh, b, steps: int, keep: bool):
    """The forward recurrence; ``keep``: also return what the backward needs."""
    R, H = z.shape[0], w_hh.shape[1]
    scale = _gate_scale(H, z.dtype, z.device)
    xp = torch.addmm(b * scale, z, (w_ih * scale[:, None]).t())  # [R, 4H], the input side, once
    whh_t = (w_hh * scale[:, None]).t()
    if not keep:
        return _run_lean(xp, whh_t, R, H, steps), None, None, None
    hs = z.new_empty(steps, R, H)
    acts = z.new_empty(steps, R, 4 * H)  # i, f, g, o after their nonlinearity
    cs = z.new_empty(steps, R, H)  # c_t
    tcs = z.new_empty(steps, R, H)  # tanh(c_t)
    c = None
    for t in range(steps):
        pre = xp if t == 0 else torch.addmm(xp, hs[t - 1], whh_t)
        a = torch.sigmoid(pre, out=acts[t])
        g = a[:, 2 * H:3 * H]
        g.mul_(2.0).sub_(1.0)  # tanh of the cell gate
        i, f, o = a[:, :H], a[:, H:2 * H], a[:, 3 * H:]
        c_new = i * g if c is None else torch.addcmul(i * g, f, c)
        cs[t] = c_new
        tc = torch.sigmoid(c_new.mul(2.0), out=tcs[t]).mul_(2.0).sub_(1.0)
        torch.mul(o, tc, out=hs[t])
        c = c_new
    return hs, acts, cs, tcs


def _run_lean(xp, whh_t, R: int, H: int, steps: int) -> torch.Tensor:
    """:func:`_run` without ``keep`` (inference, and the forward of the row-sparse training): the
    same recurrence in 6 element-wise ops a step instead of 10, with ``e = 2 c`` and ``m = -h``
    carried instead of c and h. With s = sigma(2 x_g), so that g = 2 s - 1:
    ``q = i - 2 i s = -i g``; ``e' = 2 (f c + i g) = f e - 2 q``; ``sigma(e') = sigma(2 c')``, so
    ``tanh(c') = 2 sigma(e') - 1`` and ``m' = -o tanh(c') = o - 2 o sigma(e')``; the next step's
    ``h W_hh^T`` is ``-(m W_hh^T)`` (addmm's alpha). The states are negated back once at the end.
    The same function to float rounding (tests/test_const_lstm.py compares it with nn.LSTM in
    float64; 2.4e-7 from the 10-op loop in float32). Side by side on 2 threads, 12 steps without
    gradients: 0.95x the 10-op loop's time at 256 rows (16 targets' modes), 0.97x at 512."""
    # written batch-major, [R, steps, H], and returned as its [steps, R, H] transpose like _run's
    # kept states: the caller's [R, steps, H] then needs no copy
    hs = xp.new_empty(R, steps, H).transpose(0, 1)
    e = None
    for t in range(steps):
        pre = xp if t == 0 else torch.addmm(xp, hs[t - 1], whh_t, alpha=-1.0)
        a = torch.sigmoid(pre)
        i, f, s, o = a[:, :H], a[:, H:2 * H], a[:, 2 * H:3 * H], a[:, 3 * H:]
        q = torch.addcmul(i, i, s, value=-2.0)
        e = q.mul_(-2.0) if e is None else torch.mul(f, e).add_(q, alpha=-2.0)
        torch.addcmul(o, o, torch.sigmoid(e), value=-2.0, out=hs[t])
    return hs.neg_()


def _backward(z, w_ih, w_hh, hs, acts, cs, tcs, dout, need_dz: bool):
    """Gradients (dz, dW_ih, dW_hh, db) of the recurrence that :func:`_run` kept, given ``dout``
    [R, steps, H]."""
    F_, R, H = hs.shape
    dH = dout.transpose(0, 1)  # [F, R, H]
    dA = torch.empty_like(acts)  # d loss / d pre-activation, per step
    other = acts.new_empty(R, 4, H)  # per step: what multiplies dc (i, f, g gates) or dh (o gate)
    dh = dc = None
    for t in range(F_ - 1, -1, -1):  # per-step work stays in cache ([R, 4H])
        a = acts[t]
        i, f, g, o = a[:, :H], a[:, H:2 * H], a[:, 2 * H:3 * H], a[:, 3 * H:]
        tc = tcs[t]
        dh = dH[t] if dh is None else dH[t] + dh
        q = (1 - tc * tc).mul_(o)  # dc_t / dh_t through h_t = o tanh(c_t)
        dc = dh * q if dc is None else torch.addcmul(dc, dh, q)
        other[:, 0] = g
        if t:
            other[:, 1] = cs[t - 1]
        else:
            other[:, 1].zero_()
        other[:, 2] = i
        other[:, 3] = tc
        d = dA[t].view(R, 4, H)
        torch.mul(a, 1 - a, out=dA[t])  # sigmoid' of the i, f, o gates
        d[:, 2] = 1 - g * g  # tanh' of the cell gate
        d.mul_(other)
        d[:, :3].mul_(dc[:, None])
        d[:, 3].mul_(dh)
        if t:
            dc = dc * f
            dh = dA[t] @ w_hh
    dxp = dA.sum(0)  # [R, 4H]: the input projection is shared by all steps
    db = dxp.sum(0)
    dz = dxp @ w_ih if need_dz else None
    dw_ih = dxp.t() @ z
    dw_hh = dA[1:].reshape(-1, 4 * H).t() @ hs[:-1].reshape(-1, H)  # h_{-1} = 0
    return dz, dw_ih, dw_hh, db


class _ConstInputLSTM(torch.autograd.Function):
    @staticmethod
    def forward(ctx, z, w_ih, w_hh, b_ih, b_hh, steps):
        hs, acts, cs, tcs = _run(z, w_ih, w_hh, b_ih + b_hh, steps, keep=True)
        ctx.save_for_backward(z, w_ih, w_hh, hs, acts, cs, tcs)
        return hs.transpose(0, 1)  # [R, steps, H]

    @staticmethod
    @once_differentiable
    def backward(ctx, dout):
        z, w_ih, w_hh, hs, acts, cs, tcs = ctx.saved_tensors
        dz, dw_ih, dw_hh, db = _backward(z, w_ih, w_hh, hs, acts, cs, tcs, dout, ctx.needs_input_grad[0])
        return dz, dw_ih, dw_hh, db, db, None


class _ConstInputLSTMRowRecompute(torch.autograd.Function):
    """The same function; the forward keeps nothing but its inputs, and the backward recomputes the
    recurrence for the rows whose output gradient is not all zero, and back-propagates those only.
    Exact: a row of zero output gradient adds exactly zero to every gradient. For a loss that
    reaches few rows (MHA-JAM's L_reg trains only the best of the L modes, L_cl reads no
    trajectory), that is one no-gradient pass over all rows plus a training pass over a 1/L share
    of them, instead of a training pass over all. Under autocast the forward is autocast's fused
    LSTM (the values a plain ``nn.LSTM`` gives there) and the recompute runs in the weights' dtype."""

    @staticmethod
    def forward(ctx, z, w_ih, w_hh, b_ih, b_hh, steps):
        if torch.is_autocast_enabled(z.device.type):
            out = _fused(z, (w_ih, w_hh, b_ih, b_hh), steps)  # autocast's LSTM, in its dtype
        else:
            out = _run(z, w_ih, w_hh, b_ih + b_hh, steps, keep=False)[0].transpose(0, 1)
        ctx.save_for_backward(z, w_ih, w_hh, b_ih, b_hh)
        ctx.steps = steps
        return out

    #: below this many rows the recompute runs as PyTorch's fused LSTM under autograd (its one call
    #: beats this module's ~30 small ops per step there; on 2 threads, forward and backward of 32
    #: rows: 4.2 against 6.3 ms, of 64: 7.7 against 8.8; on 1 thread they cross near 40 rows)
    FUSED_BELOW = 48

    @staticmethod
    @once_differentiable
    def backward(ctx, dout):
        z, w_ih, w_hh, b_ih, b_hh = ctx.saved_tensors
        rows = dout.reshape(dout.shape[0], -1).any(1).nonzero().squeeze(1)  # rows with a nonzero gradient
        need_dz = ctx.needs_input_grad[0]
        if rows.numel() == 0:  # no row reaches the loss: every gradient is zero
            zero = [torch.zeros_like(t) for t in (w_ih, w_hh, b_ih, b_hh)]
            return (torch.zeros_like(z) if need_dz else None), *zero, None
        # in the weights' dtype (a forward under autocast had z and dout in bf16), whatever autocast
        # context the backward is called from
        wdt = w_ih.dtype
        zr, dr = z.index_select(0, rows).to(wdt), dout.index_select(0, rows).to(wdt)
        with torch.autocast(zr.device.type, enabled=False):
            if rows.numel() < _ConstInputLSTMRowRecompute.FUSED_BELOW:
                # recomputed by the fused LSTM, with gradients
                with torch.enable_grad():
                    leaves = [zr.detach().requires_grad_(need_dz)] + [w.detach().requires_grad_() for w in
                                                                       (w_ih, w_hh, b_ih, b_hh)]
                    out = _fused(leaves[0], leaves[1:], ctx.steps, train=True)
                    grads = torch.autograd.grad(out, leaves if need_dz else leaves[1:], dr)
                dzr = grads[0] if need_dz else None
                dw_ih, dw_hh, db_ih, db_hh = grads[-4:]
            else:
                hs, acts, cs, tcs = _run(zr, w_ih, w_hh, b_ih + b_hh, ctx.steps, keep=True)
                dzr, dw_ih, dw_hh, db_ih = _backward(zr, w_ih, w_hh, hs, acts, cs, tcs, dr, need_dz)
                db_hh = db_ih
        dz = z.new_zeros(z.shape).index_copy_(0, rows, dzr.to(z.dtype)) if dzr is not None else None
        return dz, dw_ih, dw_hh, db_ih, db_hh, None


def _fused(z, weights, steps: int, train: bool = False) -> torch.Tensor:
    """[R, steps, H]: PyTorch's fused LSTM (as ``nn.LSTM`` calls it: autocast applies) fed ``z`` [R, I]
    at every step, from a zero state."""
    h0 = z.new_zeros(1, z.shape[0], weights[1].shape[1])
    return torch.lstm(z[:, None].expand(-1, steps, -1), (h0, h0), list(weights), True, 1, 0.0, train, False,
                      True)[0]


def const_input_lstm(z: torch.Tensor, w_ih: torch.Tensor, w_hh: torch.Tensor, b_ih: torch.Tensor,
                     b_hh: torch.Tensor, steps: int, sparse_rows: bool = False) -> torch.Tensor:
    """Hidden states [R, steps, H] of a one-layer LSTM (PyTorch's gate order and equations, zero
    initial state) fed ``z`` [R, I] at every one of ``steps`` steps: equal to
    ``nn.LSTM(I, H, batch_first=True)(z[:, None].expand(-1, steps, -1))[0]`` with the same weights,
    to float rounding. Differentiable in ``z`` and all weights (first order).

    ``sparse_rows``: the same values and gradients, computed for a loss whose gradient reaches few
    rows: the forward keeps no activations and the backward recomputes only the rows with a
    nonzero output gradient (:class:`_ConstInputLSTMRowRecompute`). Faster when few rows get a
    gradient, slower (one extra forward) when all do.

    Under autocast on ``z``'s device the values are autocast's fused LSTM's (``nn.LSTM``'s, in bf16
    there, with their rounding); with ``sparse_rows`` the backward then recomputes the rows with a
    gradient in the weights' dtype (float32: the exact gradient at the same inputs, given the bf16
    forward's output gradient) instead of back-propagating every row through the bf16 LSTM: on
    the avx512_bf16 EPYC of 2026-12-24, 512 rows of the decoder with one row in 16 reaching the
    loss trained in 7.0-7.3 ms this way against 13.4-22.8 ms through autocast's LSTM (two runs of
    ``bench/predictor_throughput.py``, its ``decoder_*_autocast_train_ms_512_rows`` keys)."""
    if steps < 1:
        raise ValueError(f"const_input_lstm: steps must be >= 1, got {steps}")
    if z.dim() != 2 or z.shape[1] != w_ih.shape[1]:
        raise ValueError(f"const_input_lstm: z must be [rows, {w_ih.shape[1]}], got {tuple(z.shape)}")
    grad = torch.is_grad_enabled() and any(t.requires_grad for t in (z, w_ih, w_hh, b_ih, b_hh))
    if grad and sparse_rows:
        return _ConstInputLSTMRowRecompute.apply(z, w_ih, w_hh, b_ih, b_hh, steps)
    if torch.is_autocast_enabled(z.device.type):  # autocast's own LSTM (in bf16, its gates too)
        return _fused(z, (w_ih, w_hh, b_ih, b_hh), steps, train=grad)
    if grad:
        return _ConstInputLSTM.apply(z, w_ih, w_hh, b_ih, b_hh, steps)
    return _run(z, w_ih, w_hh, b_ih + b_hh, steps, keep=False)[0].transpose(0, 1)
