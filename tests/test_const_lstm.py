"""The constant-input LSTM (MHA-JAM's CPU decoder) against PyTorch's nn.LSTM: the same outputs and
the same gradients, for any shape; and the model's decoder runs it with nn.LSTM's weights."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from predictor.const_lstm import const_input_lstm
from predictor.mha_jam import MHAJAM, MHAJAMConfig


def _lstm(inp: int, hidden: int, dtype=torch.float32, seed=0):
    torch.manual_seed(seed)
    m = torch.nn.LSTM(inp, hidden, batch_first=True).to(dtype)
    return m, [m.weight_ih_l0, m.weight_hh_l0, m.bias_ih_l0, m.bias_hh_l0]


def _same_grads(ref, out, inputs, **tol):
    """The gradients of one random projection of ``ref`` and of ``out`` w.r.t. ``inputs`` agree."""
    g = torch.randn_like(ref)
    want = torch.autograd.grad((ref * g).sum(), inputs)
    got = torch.autograd.grad((out * g).sum(), inputs)
    for name, a, b in zip(("z", "w_ih", "w_hh", "b_ih", "b_hh"), want, got, strict=True):
        torch.testing.assert_close(b, a, msg=lambda m, name=name: f"d/d{name}: {m}", **tol)


@settings(max_examples=25, deadline=None)
@given(rows=st.integers(1, 9), inp=st.integers(1, 7), hidden=st.integers(1, 6), steps=st.integers(1, 7),
       seed=st.integers(0, 2 ** 16))
def test_outputs_and_every_gradient_equal_nn_lstm(rows, inp, hidden, steps, seed):
    m, w = _lstm(inp, hidden, torch.float64, seed)
    z = torch.randn(rows, inp, dtype=torch.float64, requires_grad=True)
    ref = m(z[:, None].expand(-1, steps, -1))[0]
    out = const_input_lstm(z, *w, steps)
    assert out.shape == (rows, steps, hidden)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    _same_grads(ref, out, [z, *w], rtol=1e-10, atol=1e-12)


def test_float32_at_the_decoders_size_and_without_gradients():
    m, w = _lstm(128, 128)
    z = torch.randn(64, 128, requires_grad=True)
    ref = m(z[:, None].expand(-1, 12, -1))[0]
    out = const_input_lstm(z, *w, 12)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
    _same_grads(ref, out, [z, *w], rtol=1e-4, atol=1e-5)
    with torch.no_grad():
        torch.testing.assert_close(const_input_lstm(z, *w, 12), ref, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("rows_with_grad", [0, 3, 40, 60, 64])
def test_sparse_rows_gives_the_same_values_and_gradients(rows_with_grad, monkeypatch):
    """``sparse_rows``: the forward keeps nothing and the backward recomputes only the rows with a
    nonzero output gradient (through the fused LSTM below FUSED_BELOW rows, this module's recurrence
    above): the values and every gradient equal the full backward's, for none, few, many or all of
    the rows."""
    m, w = _lstm(6, 5, torch.float64)
    z = torch.randn(64, 6, dtype=torch.float64, requires_grad=True)
    g = torch.zeros(64, 4, 5, dtype=torch.float64)
    rows = torch.randperm(64)[:rows_with_grad]
    g[rows] = torch.randn(rows_with_grad, 4, 5, dtype=torch.float64)
    ref = const_input_lstm(z, *w, 4)
    out = const_input_lstm(z, *w, 4, sparse_rows=True)
    assert type(out.grad_fn).__name__ == "_ConstInputLSTMRowRecomputeBackward"
    torch.testing.assert_close(out, ref, rtol=1e-14, atol=1e-14)
    want = torch.autograd.grad((ref * g).sum(), [z, *w])
    import predictor.const_lstm as C

    kept, real_run = [], C._run

    def spy(zz, *a, keep, **k):
        if keep:
            kept.append(zz.shape[0])
        return real_run(zz, *a, keep=keep, **k)

    monkeypatch.setattr(C, "_run", spy)
    got = torch.autograd.grad((out * g).sum(), [z, *w])
    # only the rows with a gradient were recomputed (below FUSED_BELOW by the fused LSTM instead)
    assert kept == ([rows_with_grad] if rows_with_grad >= C._ConstInputLSTMRowRecompute.FUSED_BELOW else [])
    for name, a, b in zip(("z", "w_ih", "w_hh", "b_ih", "b_hh"), want, got, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-12, msg=lambda s, name=name: f"d/d{name}: {s}")
    # z without gradient: only the weights'
    out = const_input_lstm(z.detach(), *w, 4, sparse_rows=True)
    got = torch.autograd.grad((out * g).sum(), w)
    for a, b in zip(want[1:], got, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("z_dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("rows_with_grad", [0, 3, 60])
def test_sparse_rows_under_autocast_keep_autocasts_values_and_give_float32_gradients(rows_with_grad, z_dtype):
    """Under CPU autocast, ``sparse_rows``: the values are autocast's nn.LSTM's, bit for bit (bf16);
    the backward recomputes the rows with a gradient in float32, so every gradient equals the float32
    LSTM's at the same inputs for the bf16 output gradient, and dz comes back in z's dtype."""
    m, w = _lstm(16, 8)
    z = torch.randn(64, 16).to(z_dtype).requires_grad_()
    g = torch.zeros(64, 5, 8)
    rows = torch.randperm(64)[:rows_with_grad]
    g[rows] = torch.randn(rows_with_grad, 5, 8)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = const_input_lstm(z, *w, 5, sparse_rows=True)
        with torch.no_grad():
            want_out = m(z[:, None].expand(-1, 5, -1))[0]
            plain = const_input_lstm(z, *w, 5)  # without sparse_rows (and without gradients): the same
    assert out.dtype == torch.bfloat16 and type(out.grad_fn).__name__ == "_ConstInputLSTMRowRecomputeBackward"
    torch.testing.assert_close(out, want_out, rtol=0, atol=0)
    torch.testing.assert_close(plain, want_out, rtol=0, atol=0)
    got = torch.autograd.grad((out.float() * g).sum(), [z, *w])
    assert got[0].dtype == z_dtype
    z32 = z.detach().float().requires_grad_()
    ref = m(z32[:, None].expand(-1, 5, -1))[0]
    want = torch.autograd.grad((ref * g.bfloat16().float()).sum(), [z32, *w])
    for name, a, b in zip(("z", "w_ih", "w_hh", "b_ih", "b_hh"), want, got, strict=True):
        a = a.to(b.dtype)
        tol = {"rtol": 1e-2, "atol": 1e-3} if b.dtype == torch.bfloat16 else {"rtol": 1e-4, "atol": 1e-5}
        torch.testing.assert_close(b, a, msg=lambda s, name=name: f"d/d{name}: {s}", **tol)


def test_gradcheck():
    torch.manual_seed(1)
    args = [torch.randn(3, 4, dtype=torch.float64, requires_grad=True)]
    args += [torch.randn(*s, dtype=torch.float64, requires_grad=True) for s in ((12, 4), (12, 3), (12,), (12,))]
    assert torch.autograd.gradcheck(lambda *a: const_input_lstm(*a, 5), args)


def test_bad_inputs_name_the_argument():
    _, w = _lstm(4, 3)
    with pytest.raises(ValueError, match="steps"):
        const_input_lstm(torch.randn(2, 4), *w, 0)
    with pytest.raises(ValueError, match=r"z must be \[rows, 4\]"):
        const_input_lstm(torch.randn(2, 5), *w, 3)


def test_the_models_decoder_equals_its_nn_lstm_and_keeps_its_state_dict_keys():
    cfg = MHAJAMConfig(modes=4, head_dim=8, embed_dim=8, encoder_hidden=8, decoder_hidden=16, hidden=16,
                       future_steps=6, grid=(8, 8), backbone={"widths": [4, 8, 8]})
    model = MHAJAM(cfg)
    assert {"decoder.lstm.weight_ih_l0", "decoder.lstm.weight_hh_l0"} <= set(model.state_dict())
    for rows, const in ((model.decoder.CONST_MIN_ROWS, True), (5, False)):  # few rows: the fused nn.LSTM
        z = torch.randn(rows, model.decoder.lstm.input_size, requires_grad=True)
        out = model.decoder(z, 6)
        ref = model.decoder.lstm(z[:, None].expand(-1, 6, -1))[0]
        torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
        assert (type(out.grad_fn).__name__ == "_ConstInputLSTMBackward") == const


def test_the_models_decoder_under_autocast_recomputes_only_rows_with_a_gradient_in_training():
    """Under CPU bf16 autocast the model's decoder gives autocast's nn.LSTM values; asked for
    ``sparse_rows`` (training without the off-road term) its backward is the row recompute, and
    without it every row back-propagates through autocast's LSTM."""
    cfg = MHAJAMConfig(modes=4, head_dim=8, embed_dim=8, encoder_hidden=8, decoder_hidden=16, hidden=16,
                       future_steps=6, grid=(8, 8), backbone={"widths": [4, 8, 8]})
    dec = MHAJAM(cfg).decoder
    z = torch.randn(dec.CONST_MIN_ROWS, dec.lstm.input_size, requires_grad=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        ref = dec.lstm(z[:, None].expand(-1, 6, -1))[0]
        sparse, full = dec(z, 6, sparse_rows=True), dec(z, 6)
    assert type(sparse.grad_fn).__name__ == "_ConstInputLSTMRowRecomputeBackward"
    assert "ConstInputLSTM" not in type(full.grad_fn).__name__
    for out in (sparse, full):
        assert out.dtype == torch.bfloat16
        torch.testing.assert_close(out, ref, rtol=0, atol=0)
