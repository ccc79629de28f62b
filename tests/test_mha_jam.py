"""MHA-JAM and its variants: shapes, masks, the exact fast attention, the losses against direct
computations, and a training step. Tiny shapes throughout (each test well under a second)."""

import math

import numpy as np
import pytest
import torch

from predictor.losses import best_mode_losses, bivariate_nll, gaussian_params, offroad_distance
from predictor.mha_jam import (
    MHAJAM,
    SCENE_CHANNELS,
    STATE_SCALE,
    VARIANTS,
    GridAttention,
    MHAJAMConfig,
    SparseCells,
    probe_bf16,
    resample_to_grid,
    resampling_matrix,
    social_tensor,
)
from predictor.registry import MODELS, build_model

KEYS = {"traj", "logits", "probs", "gauss", "attention"}
#: a small model: 4 modes, 8x8 grid, a tiny light CNN on a 40x40 raster (0.5 m/px would be 100x100)
SMALL = {"modes": 4, "head_dim": 8, "embed_dim": 8, "encoder_hidden": 8, "decoder_hidden": 16, "hidden": 16,
         "future_steps": 6, "grid": (8, 8), "backbone": {"widths": [4, 8, 8]}}
EXTENT = (40.0, 10.0, 25.0)  # ahead, behind, side (m)


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def batch(B=3, N=5, T=5, F=6, H=40, W=40, grid=(8, 8), seed=0, neighbours=None, dtype=torch.float32):
    """A synthetic batch in the dataset's format; ``neighbours``: how many valid per sample."""
    g = torch.Generator().manual_seed(seed)
    M, Nc = grid
    k = torch.full((B,), N) if neighbours is None else torch.as_tensor(neighbours)
    present = torch.arange(N)[None] < k[:, None]  # [B, N]
    mask = present[..., None].expand(-1, -1, T).clone()
    mask[:, ::2, 0] = False  # some neighbours appeared recently: leading steps invalid
    cls = torch.where(present, torch.randint(0, 4, (B, N), generator=g), -1)
    cell = torch.stack((torch.randint(0, M, (B, N), generator=g), torch.randint(0, Nc, (B, N), generator=g)), -1)
    cell = torch.where(present[..., None], cell, -1)
    nb = torch.randn(B, N, T, 5, generator=g, dtype=dtype) * 3
    nb = torch.where(mask[..., None], nb, 0)
    return {"history": torch.randn(B, T, 5, generator=g, dtype=dtype), "neighbours": nb, "neighbour_mask": mask,
            "neighbour_class": cls, "neighbour_cell": cell,
            "future": torch.cumsum(torch.randn(B, F, 2, generator=g, dtype=dtype), 1),
            "raster": torch.randint(0, 256, (B, 9, H, W), generator=g, dtype=torch.uint8),
            "distance": torch.rand(B, H, W, generator=g, dtype=dtype) * 3}


def small(name="mha-jam", **kw):
    torch.manual_seed(0)
    return build_model(name, {**SMALL, **kw})


def check_out(out, B, L=4, F=6, grid=(8, 8)):
    assert KEYS <= set(out)
    assert out["traj"].shape == (B, L, F, 2) and out["gauss"].shape == (B, L, F, 5)
    assert out["logits"].shape == out["probs"].shape == (B, L)
    assert out["attention"].shape == (B, L, *grid)
    assert torch.isfinite(out["gauss"]).all() and torch.isfinite(out["logits"]).all()
    torch.testing.assert_close(out["probs"].sum(-1), torch.ones(B))
    torch.testing.assert_close(out["attention"].sum((-1, -2)), torch.ones(B, L))
    assert (out["gauss"][..., 2:4] > 0).all() and (out["gauss"][..., 4].abs() < 1).all()
    assert torch.equal(out["traj"], out["gauss"][..., :2])


# ------------------------------------------------------------------------------------------------
def test_shapes_with_and_without_neighbours():
    m = small().eval()
    for counts in ([0, 0, 0], [5, 0, 2]):
        b = batch(neighbours=counts)
        with torch.no_grad():
            check_out(m(b), 3)
    # no neighbour slots at all (N = 0)
    with torch.no_grad():
        check_out(m(batch(N=0)), 3)


def test_masked_neighbours_do_not_change_the_prediction():
    """Padding slots and invalid history steps are ignored: garbage in them changes nothing, and a
    sample with no neighbours predicts as if its padding did not exist."""
    m = small().eval()
    b = batch(neighbours=[2, 0, 5])
    with torch.no_grad():
        ref = m(b)
        junk = dict(b)
        nb = b["neighbours"].clone()
        nb[~b["neighbour_mask"]] = 1e3  # invalid steps and padding
        junk["neighbours"] = nb
        same = m(junk)
        torch.testing.assert_close(same["gauss"], ref["gauss"])
        # a neighbour valid at t_pred whose cell changes moves only its own sample's prediction
        moved = dict(b)
        cell = b["neighbour_cell"].clone()
        cell[0, 0] = torch.tensor([7, 7]) if tuple(cell[0, 0]) != (7, 7) else torch.tensor([0, 0])
        moved["neighbour_cell"] = cell
        o = m(moved)
        assert not torch.allclose(o["gauss"][0], ref["gauss"][0])
        torch.testing.assert_close(o["gauss"][1:], ref["gauss"][1:])


def test_neighbours_on_the_grid_border_and_a_cell_beyond_it():
    m = small().eval()
    b = batch(neighbours=[4, 4, 4])
    b["neighbour_cell"][:, :4] = torch.tensor([[0, 0], [0, 7], [7, 0], [7, 7]])  # the four corners
    with torch.no_grad():
        check_out(m(b), 3)
    b["neighbour_cell"][0, 0] = torch.tensor([8, 0])  # a grid that is not the model's
    with pytest.raises(ValueError, match="grid"):
        m(b)


def test_social_tensor_sums_agents_sharing_a_cell():
    s = torch.tensor([[1.0, 2.0], [10.0, 20.0], [5.0, 5.0]])
    t = social_tensor(s, torch.tensor([0, 0, 1]), torch.tensor([[1, 2], [1, 2], [0, 0]]), 2, (3, 4))
    assert t.shape == (2, 12, 2)
    assert torch.equal(t[0, 1 * 4 + 2], torch.tensor([11.0, 22.0]))
    assert torch.equal(t[1, 0], torch.tensor([5.0, 5.0]))
    assert t.abs().sum() == 11 + 22 + 10


def test_map_features_are_resampled_to_the_grid():
    f = torch.arange(2 * 3 * 7 * 7, dtype=torch.float32).view(2, 3, 7, 7)
    assert resample_to_grid(f, (28, 28)).shape == (2, 3, 28, 28)
    assert resample_to_grid(f, (7, 7)) is f
    down = resample_to_grid(torch.ones(1, 2, 32, 32), (28, 28))
    torch.testing.assert_close(down, torch.ones(1, 2, 28, 28))
    # a constant map stays constant when upsampled (cells cover the same extent)
    up = resample_to_grid(torch.full((1, 1, 7, 7), 2.0), (28, 28))
    torch.testing.assert_close(up, torch.full((1, 1, 28, 28), 2.0))


def test_resampling_matrix_is_the_resampling():
    for shape, grid in (((7, 7), (28, 28)), ((32, 30), (28, 28)), ((5, 9), (8, 8))):
        f = torch.randn(2, 3, *shape, dtype=torch.float64)
        U = resampling_matrix(shape, grid, torch.float64)
        want = resample_to_grid(f, grid).flatten(2)
        torch.testing.assert_close(torch.matmul(U, f.flatten(2).mT).mT, want)
    assert resampling_matrix((28, 28), (28, 28)) is None


def test_target_near_the_raster_edge_and_points_beyond_it():
    """Predictions far outside the map read the border (finite loss, finite gradients)."""
    m = small(offroad_weight=1.0)
    b = batch()
    with torch.no_grad():
        for p in m.out.parameters():
            p.zero_()
        m.out.bias[:2] = torch.tensor([-200.0, 300.0])  # every mean 200 m left, 300 m ahead
    out = m(b)
    terms = m.loss(out, b)
    assert torch.isfinite(terms["loss"])
    terms["loss"].backward()
    assert all(torch.isfinite(p.grad).all() for p in m.parameters() if p.grad is not None)
    # beyond the top-left corner the value of the top-left pixel is read
    d = b["distance"]
    far = offroad_distance(torch.tensor([[[-200.0, 300.0]]]).expand(3, 1, 2), d, *EXTENT)
    torch.testing.assert_close(far[:, 0], d[:, 0, 0])


# ------------------------------------------------------------------------------------------------
def test_nll_equals_the_bivariate_gaussian_density():
    rng = np.random.default_rng(0)
    n = 200
    mu = rng.normal(size=(n, 2)) * 3
    sx, sy = rng.uniform(0.05, 4, n), rng.uniform(0.05, 4, n)
    rho = rng.uniform(-0.99, 0.99, n)
    y = mu + rng.normal(size=(n, 2)) * np.stack((sx, sy), 1)
    # density by hand: N(y; mu, Sigma), Sigma = [[sx^2, rho sx sy], [rho sx sy, sy^2]]
    nll = np.empty(n)
    for i in range(n):
        S = np.array([[sx[i] ** 2, rho[i] * sx[i] * sy[i]], [rho[i] * sx[i] * sy[i], sy[i] ** 2]])
        dv = y[i] - mu[i]
        dens = math.exp(-0.5 * dv @ np.linalg.inv(S) @ dv) / (2 * math.pi * math.sqrt(np.linalg.det(S)))
        nll[i] = -math.log(dens)
    g = torch.tensor(np.concatenate((mu, sx[:, None], sy[:, None], rho[:, None]), 1))
    got = bivariate_nll(g, torch.tensor(y)).numpy()
    np.testing.assert_allclose(got, nll, rtol=1e-10, atol=1e-10)
    assert (got < 0).any()  # small sigmas at the mean: the NLL may be negative (ln 2 pi included)


def test_gaussian_params_floor_sigma_and_keep_rho_inside():
    raw = torch.tensor([[0.0, 0.0, -1e4, 1e4, 1e4], [1.0, -1.0, 0.0, 0.0, -1e4]])
    g = gaussian_params(raw, 0.05, 0.99)
    assert g[0, 2] == pytest.approx(0.05) and torch.isfinite(g).all() and g[0, 3] > 1e3
    assert g[:, 4].abs().max() == pytest.approx(0.99) and (g[:, 4].abs() < 1).all()


def test_regression_is_the_min_mode_nll_and_classification_its_cross_entropy():
    m = small().eval()
    b = batch()
    with torch.no_grad():
        out = m(b)
        t = m.loss(out, b)
    nll = bivariate_nll(out["gauss"], b["future"][:, None]).sum(-1)
    best = nll.argmin(1)
    torch.testing.assert_close(t["regression"], nll.min(1).values.mean())
    ce = -(out["logits"].log_softmax(-1)[torch.arange(3), best]).mean()
    torch.testing.assert_close(t["classification"], ce)
    # L = L_reg + lambda_cl L_cl; offroad_weight 0: L_or is reported, not added
    torch.testing.assert_close(t["loss"], t["regression"] + m.config.cls_weight * t["classification"])
    assert t["offroad"] >= 0


def test_offroad_is_zero_on_the_road_and_grows_off_it():
    """A map whose road is the strip |x| <= 5 m: distance max(|x| - 5, 0) at every pixel centre (exact
    between pixel centres wherever the distance is linear: all but the half pixel at the kerb)."""
    mpp, (ahead, behind, side) = 0.5, EXTENT
    H, W = int((ahead + behind) / mpp), int(2 * side / mpp)
    xc = -side + (torch.arange(W, dtype=torch.float64) + 0.5) * mpp
    d = (xc.abs() - 5).clamp(min=0)[None, None].expand(1, H, W).contiguous()
    xs = torch.tensor([0.0, 3.0, -4.6, 6.0, 8.0, -12.0, 20.0], dtype=torch.float64)
    pts = torch.stack((xs, torch.linspace(-8, 38, len(xs), dtype=torch.float64)), -1)[None].requires_grad_()
    got = offroad_distance(pts, d, ahead, behind, side)[0]
    torch.testing.assert_close(got, (xs.abs() - 5).clamp(min=0), atol=1e-9, rtol=0)
    assert torch.all(got[:3] == 0) and torch.all(got[3:].diff()[:2] > 0)
    got.sum().backward()  # differentiable: off the road the gradient points away from it
    gx = pts.grad[0, :, 0]
    assert torch.all(gx[:3] == 0) and gx[3] > 0 and gx[4] > 0 and gx[5] < 0 and gx[6] > 0
    # the model's loss: distance summed over the horizon, averaged over modes and samples
    m = small(offroad_weight=2.0)
    b = batch(B=1, H=H, W=W)
    b["distance"] = d.float()
    out = m(b)
    t = m.loss(out, b)
    ref = offroad_distance(out["traj"].detach().double(), d, ahead, behind, side).sum(-1).mean()
    torch.testing.assert_close(t["offroad"].double(), ref, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(t["loss"], t["regression"] + m.config.cls_weight * t["classification"]
                               + 2.0 * t["offroad"])


def test_offroad_reads_the_pixel_frame_row_zero_ahead():
    """A map that is 0 only on the pixel row at y = 30.25 m and its column x = -20.25 m."""
    mpp, (ahead, behind, side) = 0.5, EXTENT
    H, W = 100, 100
    d = torch.ones(1, H, W, dtype=torch.float64)
    r, c = int((ahead - 30.25) / mpp - 0.5), int((-20.25 + side) / mpp - 0.5)
    d[0, r, c] = 0.0
    v = offroad_distance(torch.tensor([[[-20.25, 30.25], [20.25, 30.25], [-20.25, -5.0]]], dtype=torch.float64),
                         d, ahead, behind, side)
    torch.testing.assert_close(v[0], torch.tensor([0.0, 1.0, 1.0], dtype=torch.float64), atol=1e-12, rtol=0)


# ------------------------------------------------------------------------------------------------
def test_fast_attention_equals_the_papers_formulation_fp64():
    torch.manual_seed(0)
    att = GridAttention(6, 5 + 7, heads=3, head_dim=4).double()
    q = torch.randn(2, 6, dtype=torch.float64)
    blocks = [torch.randn(2, 20, 5, dtype=torch.float64), torch.randn(2, 20, 7, dtype=torch.float64) * 3]
    fast, a_fast = att(q, blocks)
    ref, a_ref = att.reference(q, blocks)
    torch.testing.assert_close(a_fast, a_ref, atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(fast, ref, atol=1e-12, rtol=1e-12)
    # a key bias (left out of the module) would change nothing: the softmax cancels q_l . b_k,l
    bk = torch.randn(3 * 4, dtype=torch.float64)
    Fj = torch.cat(blocks, -1)
    Q = att.query(q).view(2, 3, 4)
    K = (att.key(Fj) + bk).view(2, 20, 3, 4)
    a_bias = (torch.einsum("bld,bsld->bls", Q, K) / 2.0).softmax(-1)
    torch.testing.assert_close(a_bias, a_ref, atol=1e-12, rtol=1e-12)
    # gradients agree too
    gf = torch.autograd.grad(fast.square().sum(), list(att.parameters()))
    gr = torch.autograd.grad(ref.square().sum(), list(att.parameters()))
    for a, b in zip(gf, gr, strict=True):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-10)
    # the whole model (its 3x3 CNN map resampled to the 8x8 grid inside the attention): swapping in
    # the reference, which builds the resampled joint tensor, changes nothing
    m = small().double().eval()
    b = {k: (v.double() if v.is_floating_point() else v) for k, v in batch().items()}
    b["raster"] = b["raster"].double() / 255
    with torch.no_grad():
        o1 = m(b)
        m.attn.forward = m.attn.reference
        o2 = m(b)
    torch.testing.assert_close(o1["gauss"], o2["gauss"], atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(o1["attention"], o2["attention"], atol=1e-12, rtol=1e-12)


def test_sparse_social_block_equals_the_dense_social_tensor_fp64():
    """The social tensor held as SparseCells (agents' rows only) gives the attention, its weights and
    every gradient of the dense [B, S, C] tensor: with agents sharing a cell, a sample with no agent,
    beside a dense map block on coarse cells (resampled), and alone (MHA-A)."""
    torch.manual_seed(0)
    B, S, C, Cm = 3, 16, 5, 7
    vals = torch.randn(6, C, dtype=torch.float64, requires_grad=True)
    bi = torch.tensor([0, 0, 0, 2, 2, 2])  # sample 1 has no agent
    cell = torch.tensor([3, 3, 15, 0, 7, 7])  # two pairs share a cell
    sp = SparseCells(vals, bi, cell, B, S)
    dense = sp.dense()
    torch.testing.assert_close(dense[0, 3], vals[0] + vals[1])
    assert float(dense[1].detach().abs().sum()) == 0.0
    fmap = torch.randn(B, 4, Cm, dtype=torch.float64, requires_grad=True)  # 2x2 map cells -> 4x4 grid
    U = resampling_matrix((2, 2), (4, 4), torch.float64)
    q = torch.randn(B, 6, dtype=torch.float64)
    for blocks, res, channels in (([sp], None, C), ([sp, fmap], [None, U], C + Cm), ([fmap, sp], [U, None], C + Cm)):
        att = GridAttention(6, channels, heads=3, head_dim=4).double()
        a1, w1 = att(q, blocks, res)
        dblocks = [b.dense() if isinstance(b, SparseCells) else b for b in blocks]
        a2, w2 = att(q, dblocks, res)
        a3, w3 = att.reference(q, blocks, res)
        for a, w in ((a2, w2), (a3, w3)):
            torch.testing.assert_close(a1, a, atol=1e-12, rtol=1e-12)
            torch.testing.assert_close(w1, w, atol=1e-12, rtol=1e-12)
        ins = [vals, fmap, *att.parameters()] if len(blocks) > 1 else [vals, *att.parameters()]
        g1 = torch.autograd.grad((a1.square().sum() + w1.square().sum()), ins)
        g2 = torch.autograd.grad((a2.square().sum() + w2.square().sum()), ins)
        for x, y in zip(g1, g2, strict=True):
            torch.testing.assert_close(x, y, atol=1e-10, rtol=1e-10)
    # no agent at all: the social logits are 0 in every cell (uniform attention for MHA-A)
    empty = SparseCells(vals[:0], bi[:0], cell[:0], B, S)
    att = GridAttention(6, C, heads=3, head_dim=4).double()
    a, w = att(q, [empty])
    torch.testing.assert_close(w, torch.full((B, 3, S), 1.0 / S, dtype=torch.float64))
    torch.testing.assert_close(a, att.value.bias.view(3, 4).expand(B, -1, -1))
    with pytest.raises(ValueError, match="SparseCells"):
        SparseCells(vals, bi[:3], cell, B, S)
    with pytest.raises(ValueError, match="resampler"):
        att(q, [sp], [U])


def test_sparse_social_block_under_bf16_autocast_stays_close_to_fp32():
    """Under CPU bf16 autocast the sparse block's scatters accumulate in float32: attention weights
    and outputs stay within bf16 rounding of the float32 ones."""
    torch.manual_seed(0)
    B, S, C = 2, 16, 8
    vals = torch.randn(40, C)
    sp = SparseCells(vals, torch.randint(0, B, (40,)), torch.randint(0, S, (40,)), B, S)
    att = GridAttention(6, C, heads=3, head_dim=4)
    q = torch.randn(B, 6)
    a32, w32 = att(q, [sp])
    with torch.autocast("cpu", dtype=torch.bfloat16):
        a16, w16 = att(q, [sp.to(torch.bfloat16)])
    assert w16.dtype == torch.float32 and torch.isfinite(a16).all()
    torch.testing.assert_close(w16, w32, atol=2e-2, rtol=5e-2)
    torch.testing.assert_close(a16.float(), a32, atol=5e-2, rtol=5e-2)


@pytest.mark.parametrize("name,B,L", [("mha-jam", 6, 8), ("mha-jam", 50, 2), ("mha-jah", 6, 8),
                                      ("mha-jam-offroad", 6, 8)])
def test_training_gradients_equal_with_and_without_the_row_sparse_decoder(name, B, L):
    """In training without the off-road term the decoder back-propagates only the rows the loss
    reaches (the best mode of each sample): the loss and every parameter's gradient equal the full
    backward's, with B = 6 rows recomputed by the fused LSTM and with B = 50 by the module's own
    recurrence. With the off-road term (mha-jam-offroad) every mode gets a gradient, and the model
    does not ask for the row-sparse backward."""
    import predictor.mha_jam as mj

    m = small(name, modes=L).double().train()  # B L >= 32 rows: the constant-input decoder runs
    b = {k: (v.double() if v.is_floating_point() else v) for k, v in batch(B=B).items()}
    b["raster"] = b["raster"].double() / 255
    # batch norm in train mode updates its running statistics on every forward: the same start
    state = {k: v.clone() for k, v in m.state_dict().items()}

    def grads(sparse_ok: bool):
        m.load_state_dict(state)
        calls = []
        orig = mj.const_input_lstm

        def spy(*a, sparse_rows=False, **k):
            calls.append(sparse_rows)
            return orig(*a, sparse_rows=sparse_rows and sparse_ok, **k)

        mj.const_input_lstm = spy
        try:
            out = m(b)
            t = m.loss(out, b)
            g = torch.autograd.grad(t["loss"], [p for p in m.parameters()], allow_unused=True)
        finally:
            mj.const_input_lstm = orig
        return t["loss"].detach(), g, calls

    l1, g1, calls = grads(True)
    l2, g2, _ = grads(False)
    assert calls == [name != "mha-jam-offroad"]  # the decoder asked for the row-sparse backward
    torch.testing.assert_close(l1, l2, atol=1e-12, rtol=1e-12)
    for p_name, x, y in zip([n for n, _ in m.named_parameters()], g1, g2, strict=True):
        if x is None or y is None:
            assert x is None and y is None, p_name
            continue
        torch.testing.assert_close(x, y, atol=1e-10, rtol=1e-9, msg=lambda s, p_name=p_name: f"{p_name}: {s}")


def test_encoder_skips_invalid_steps():
    """The state of a row with invalid steps is the LSTM run over its valid steps only."""
    m = small().double()
    x = torch.randn(4, 5, 5, dtype=torch.float64)
    e = torch.nn.functional.leaky_relu(m.encoder.embed(x), 0.1)
    ref, _ = m.encoder.lstm(e)
    torch.testing.assert_close(m.encoder(x, None), ref[:, -1])
    mask = torch.ones(4, 5, dtype=torch.bool)
    mask[1, :2] = False  # appeared recently
    mask[2, [1, 3]] = False  # gaps
    mask[3] = False  # never valid: zero state
    h = m.encoder(x, mask)
    torch.testing.assert_close(h[0], ref[0, -1])
    torch.testing.assert_close(h[1], m.encoder.lstm(e[1:2, 2:])[0][0, -1])
    torch.testing.assert_close(h[2], m.encoder.lstm(e[2:3, [0, 2, 4]])[0][0, -1])
    assert torch.equal(h[3], torch.zeros_like(h[3]))


def test_one_optimizer_step_lowers_the_loss():
    m = small().train()  # train mode throughout: BatchNorm uses the batch's statistics both times
    b = batch(B=4)
    opt = torch.optim.Adam(m.parameters(), lr=1e-3)
    loss = m.loss(m(b), b)["loss"]
    opt.zero_grad()
    loss.backward()
    opt.step()
    with torch.no_grad():
        after = m.loss(m(b), b)["loss"].item()
    assert after < loss.item()


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_every_variant_builds_runs_and_backpropagates(name):
    m = small(name).train()
    b = batch()
    out = m(b)
    check_out(out, 3)
    if name == "mha-sam":
        torch.testing.assert_close(out["attention_agents"].sum((-1, -2)), torch.ones(3, 4))
    t = m.loss(out, b)
    assert {"loss", "regression", "classification", "offroad"} <= set(t)
    t["loss"].backward()
    grads = [p.grad for p in m.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads), name
    assert hasattr(m, "backbone") == (name != "mha-a") == m.needs_raster
    assert m.name == name
    if name == "mha-jam-offroad":
        assert m.config.offroad_weight > 0
        torch.testing.assert_close(t["loss"], t["regression"] + m.config.cls_weight * t["classification"]
                              + m.config.offroad_weight * t["offroad"])


def test_variants_are_registered_and_any_L_works():
    for name in VARIANTS:
        assert name in MODELS
    m = small(modes=3).eval()
    with torch.no_grad():
        check_out(m(batch()), 3, L=3)


def test_configs_are_validated():
    with pytest.raises(ValueError, match="unknown config key"):
        MHAJAMConfig.from_dict({"heads": 4})
    with pytest.raises(ValueError, match="context"):
        build_model("mha-a", {"context": "joint"})
    with pytest.raises(ValueError, match="rho_limit"):
        MHAJAMConfig(rho_limit=1.0)
    with pytest.raises(ValueError, match="grid"):
        MHAJAMConfig(grid=(28,))
    with pytest.raises(ValueError, match="offroad_weight"):
        build_model("mha-jam-offroad", {"offroad_weight": 0.0})
    c = MHAJAMConfig.from_dict({"grid": [14, 14], "input_size": [224, 224]})
    assert c.grid == (14, 14) and c.input_size == (224, 224)
    p = MHAJAMConfig.paper()
    assert (p.backbone.kind, p.backbone.resnet_stages, p.input_size, p.modes, p.head_dim) == (
        "resnet50", 2, (224, 224), 16, 64)
    assert MHAJAMConfig.from_dict(p.to_dict()) == p


def test_paper_config_gives_the_papers_28x28x512_map():
    """500x500 (0.1 m/px) raster -> 224x224 -> ResNet-50 conv3_x: 28x28x512, no resampling."""
    m = MHAJAM(MHAJAMConfig.paper(modes=2, future_steps=2)).eval()
    assert m.backbone.out_channels == 512
    r = torch.zeros(1, 9, 500, 500, dtype=torch.uint8)
    with torch.no_grad():
        f, U = m._map({"raster": r})
    assert f.shape == (1, 28 * 28, 512) and U is None


def test_bf16_probe_reports_both_rates():
    p = probe_bf16(n=128, repeats=2)
    assert p["fp32_gflops"] > 0 and p["bf16_gflops"] > 0
    assert p["use_bf16"] == (p["bf16_gflops"] >= 1.2 * p["fp32_gflops"])
    # autocast: outputs stay finite, Gaussian parameters and probabilities float32
    m = small().eval()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = m(batch())
    assert out["gauss"].dtype == torch.float32 and out["probs"].dtype == torch.float32
    check_out(out, 3)


def test_mha_jam_fits_one_fixed_batch():
    """The means must fit, not only the sigmas grow: on a fixed batch the best mode's ADE falls far."""
    from predictor.registry import build_model

    torch.manual_seed(0)
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        g = torch.Generator().manual_seed(0)
        t = torch.arange(1, 13, dtype=torch.float32)[:, None] * 0.5
        fut = torch.stack([torch.cat((0 * t, 5 * t), 1), torch.cat((0.3 * t ** 2, 8 * t), 1),
                           torch.cat((-0.4 * t ** 2, 6 * t), 1), torch.cat((0 * t, 0.5 * t), 1)])
        B = 4
        batch = {"raster": torch.randint(0, 256, (B, 9, 32, 32), dtype=torch.uint8, generator=g),
                 "history": torch.randn(B, 5, 5, generator=g), "future": fut,
                 "neighbours": torch.zeros(B, 0, 5, 5), "neighbour_mask": torch.zeros(B, 0, 5, dtype=torch.bool),
                 "neighbour_class": torch.zeros(B, 0, dtype=torch.int64),
                 "neighbour_cell": torch.zeros(B, 0, 2, dtype=torch.int64), "distance": torch.zeros(B, 32, 32)}
        m = build_model("mha-jam", {"hidden": 32, "modes": 4, "backbone": {"widths": [8, 8, 8]}})
        opt = torch.optim.Adam(m.parameters(), lr=1e-2)

        def ade():
            with torch.no_grad():
                return float((m(batch)["traj"] - fut[:, None]).norm(dim=-1).mean(-1).min(1).values.mean())

        start = ade()
        for _ in range(200):
            loss = m.loss(m(batch), batch)["loss"]
            opt.zero_grad()
            loss.backward()
            opt.step()
        assert ade() < 0.35 * start
    finally:
        torch.set_num_threads(n)


def test_unit_sigma_losses_are_the_nll_with_sigmas_one_and_rho_zero():
    g = torch.Generator().manual_seed(3)
    gauss = gaussian_params(torch.randn(4, 5, 6, 5, generator=g), 0.5, 0.99)
    logits, future = torch.randn(4, 5, generator=g), torch.randn(4, 6, 2, generator=g) * 3
    unit = torch.cat((gauss[..., :2], torch.ones_like(gauss[..., :3])), -1)
    unit[..., 4] = 0.0
    reg, cls, best = best_mode_losses(gauss, logits, future, unit_sigma=True)
    ref_reg, ref_cls, ref_best = best_mode_losses(unit, logits, future)
    torch.testing.assert_close(reg, ref_reg)
    torch.testing.assert_close(cls, ref_cls)
    assert torch.equal(best, ref_best)
    # l* is the mode of least summed squared error, whatever the predicted sigmas say
    sq = (future[:, None] - gauss[..., :2]).square().sum((-1, -2))
    assert torch.equal(best, sq.argmin(1))


def test_best_mode_ade_picks_the_nearest_means_and_trains_that_mode():
    g = torch.Generator().manual_seed(5)
    future = torch.randn(3, 6, 2, generator=g) * 3
    gauss = gaussian_params(torch.randn(3, 2, 6, 5, generator=g), 0.5, 0.99)
    # mode 0: means 1 m off with sigmas of 1 m (a small NLL); mode 1: means 0.5 m off with sigmas of
    # 5 cm (a huge NLL, but the nearer trajectory)
    gauss[:, 0, :, :2], gauss[:, 0, :, 2:4] = future + 1.0, 1.0
    gauss[:, 1, :, :2], gauss[:, 1, :, 2:4] = future - 0.5, 0.05
    gauss[..., 4] = 0.0
    logits = torch.zeros(3, 2)
    nll = bivariate_nll(gauss, future[:, None]).sum(-1)
    _, _, by_nll = best_mode_losses(gauss, logits, future)
    reg, cls, by_ade = best_mode_losses(gauss, logits, future, select="ade")
    assert torch.equal(by_nll, torch.zeros(3, dtype=torch.long)) and torch.equal(by_nll, nll.argmin(1))
    assert torch.equal(by_ade, torch.ones(3, dtype=torch.long))
    torch.testing.assert_close(reg, nll[:, 1].mean())  # L_reg trains the ADE-best mode's NLL
    torch.testing.assert_close(cls, torch.nn.functional.cross_entropy(logits, by_ade))
    # fde: the endpoint only. Mode 0 ends on the ground truth's endpoint, 3 m off everywhere else
    gauss[:, 0, :, :2] = future + 3.0
    gauss[:, 0, -1, :2] = future[:, -1]
    _, _, by_fde = best_mode_losses(gauss, logits, future, select="fde")
    _, _, by_ade = best_mode_losses(gauss, logits, future, select="ade")
    assert torch.equal(by_fde, torch.zeros(3, dtype=torch.long))
    assert torch.equal(by_ade, torch.ones(3, dtype=torch.long))
    with pytest.raises(ValueError, match="select"):
        best_mode_losses(gauss, logits, future, select="minade")


def test_best_mode_is_a_validated_config_field_used_by_the_loss():
    m = small(best_mode="ade")
    b = batch()
    out = m(b)
    ref = best_mode_losses(out["gauss"].float(), out["logits"].float(), b["future"].float(), select="ade")
    torch.testing.assert_close(m.loss(out, b)["regression"], ref[0])
    torch.testing.assert_close(m.loss(out, b)["classification"], ref[1])
    with pytest.raises(ValueError, match="best_mode"):
        small(best_mode="minade")


def test_regression_warmup_counts_training_steps_then_switches_to_the_nll():
    m = small(regression_warmup_steps=2)
    b = batch()
    assert int(m.trained_steps) == 0 and "trained_steps" in m.state_dict()
    assert "trained_steps" not in small().state_dict()  # runs without a warm-up keep their checkpoint keys
    m.eval()
    with torch.no_grad():  # evaluation: the full NLL, and no step counted
        out = m(b)
        t_eval = m.loss(out, b)
    assert int(m.trained_steps) == 0
    nll = bivariate_nll(out["gauss"], b["future"][:, None]).sum(-1)
    torch.testing.assert_close(t_eval["regression"], nll.min(1).values.mean())
    m.train()
    regs = []
    for _ in range(3):
        out = m(b)
        t = m.loss(out, b)
        t["loss"].backward()
        g = out["gauss"].detach()
        regs.append((t["regression"].detach(), g))
    assert int(m.trained_steps) == 3
    for i, (reg, g) in enumerate(regs):
        unit = best_mode_losses(g, torch.zeros(3, 4), b["future"], unit_sigma=True)[0]
        full = best_mode_losses(g, torch.zeros(3, 4), b["future"])[0]
        torch.testing.assert_close(reg, unit if i < 2 else full)
    assert not torch.isclose(regs[2][0], best_mode_losses(regs[2][1], torch.zeros(3, 4), b["future"],
                                                          unit_sigma=True)[0])
    with pytest.raises(ValueError, match="regression_warmup_steps"):
        small(regression_warmup_steps=-1)


def test_map_coordinates_append_each_cells_centre_to_the_map_features():
    for name in ("mha-jam", "mha-sam", "mha-m"):
        m = small(name, map_coordinates=True).eval()
        b = batch()
        with torch.no_grad():
            cells, _ = m._map(b)
            out = m(b)
        check_out(out, 3)
        assert m.map_channels == m.backbone.out_channels + 2 and cells.shape[-1] == m.map_channels
        h, w = m.backbone(b["raster"]).shape[-2:]
        xy = cells[0, :, -2:].reshape(h, w, 2)
        # x grows to the right along a row, y falls down the rows (row 0 is ahead), centres inside (-1, 1)
        assert torch.all(xy[:, 1:, 0] > xy[:, :-1, 0]) and torch.all(xy[1:, :, 1] < xy[:-1, :, 1])
        torch.testing.assert_close(xy[..., 0].mean(), torch.tensor(0.0), atol=1e-6, rtol=0)
        assert xy.abs().max() < 1 and torch.equal(cells[1, :, -2:], cells[0, :, -2:])
    with pytest.raises(ValueError, match="map_coordinates"):
        small(map_coordinates=1)


def test_query_init_std_sets_every_query_layer_and_sharpens_the_initial_attention():
    b = batch()
    spread = {}
    for std in (None, 3.0):
        for name in ("mha-jam", "mha-sam"):
            m = small(name, query_init_std=std)
            layers = [m.attn_agents, m.attn_map] if name == "mha-sam" else [m.attn]
            for a in layers:
                w = a.query.weight
                if std is None:  # PyTorch's default: uniform within 1/sqrt(fan_in)
                    assert w.abs().max() <= w.shape[1] ** -0.5
                else:
                    assert abs(float(w.std()) - std) < 0.1 * std
        with torch.no_grad():
            a = small(query_init_std=std).train()(b)["attention"].flatten(2)
        spread[std] = float(a.log().std(-1).mean())  # spread of the attention logits over the cells
    assert spread[3.0] > 5 * spread[None]
    for bad in (0.0, -1.0, float("nan"), True):
        with pytest.raises(ValueError, match="query_init_std"):
            small(query_init_std=bad)


def test_state_scale_divides_each_state_feature_before_the_embedding():
    """A model with ``state_scale`` s equals, to float rounding, the unscaled model whose embedding
    weights are divided by s feature by feature (the scale folds into the embedding), for the target
    and the neighbours alike; and the scale is not part of the state dict (the config holds it)."""
    b = batch()
    b["neighbours"] = b["neighbours"] * torch.tensor([10.0, 15.0, 3.0, 1.0, 0.1])  # the preset's magnitudes
    scaled = small(state_scale=STATE_SCALE).eval()
    plain = small().eval()
    assert set(scaled.state_dict()) == set(plain.state_dict())
    plain.load_state_dict(scaled.state_dict())
    with torch.no_grad():
        plain.encoder.embed.weight.div_(torch.tensor(STATE_SCALE))
        a, p = scaled(b), plain(b)
        unfolded = small().eval()
        unfolded.load_state_dict(scaled.state_dict())
        u = unfolded(b)
    torch.testing.assert_close(a["gauss"], p["gauss"], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(a["logits"], p["logits"], rtol=1e-5, atol=1e-5)
    assert not torch.allclose(a["gauss"], u["gauss"], atol=1e-3)  # the same weights unscaled differ
    assert MHAJAMConfig.from_dict(scaled.config.to_dict()).state_scale == STATE_SCALE
    for name in ("mha-m", "mha-a", "mha-sam"):  # every variant's encoder takes it
        assert small(name, state_scale=[1, 2, 3, 4, 5]).encoder.inv_scale.tolist() == pytest.approx(
            [1, 1 / 2, 1 / 3, 1 / 4, 1 / 5])
    for bad in ([1.0, 2.0], [1, 1, 1, 1, 0], [1, 1, 1, 1, float("inf")], [1, 1, 1, 1, True], "10"):
        with pytest.raises(ValueError, match="state_scale"):
            small(state_scale=bad)


def test_mlp_decoder_gives_every_mode_and_step_its_own_gaussian_and_trains():
    b = batch()
    for name in ("mha-jam", "mha-sam", "mha-a"):
        m = small(name, decoder="mlp")
        assert isinstance(m.decoder, torch.nn.Sequential) and not hasattr(m, "out")
        out = m(b)
        check_out(out, 3)
        g = out["gauss"]
        assert torch.all(g[..., 2:4] >= m.config.sigma_min) and torch.all(g[..., 4].abs() < 1)
        # the steps of one mode are separate outputs (not one value broadcast over the horizon)
        assert not torch.allclose(g[:, :, 0], g[:, :, -1])
        m.eval()
        with torch.no_grad():  # top-m decodes only the m most probable modes, exactly
            full, top = m(b), m(b, top=2)
        idx = full["logits"].topk(2, -1).indices
        torch.testing.assert_close(top["gauss"], full["gauss"].gather(1, idx[..., None, None].expand(-1, -1, 6, 5)))
    m = small(decoder="mlp")
    opt = torch.optim.Adam(m.parameters(), 1e-2)
    losses = []
    for _ in range(2):
        t = m.loss(m(b), b)
        opt.zero_grad()
        t["loss"].backward()
        opt.step()
        losses.append(float(t["loss"]))
    assert losses[1] < losses[0]
    with pytest.raises(ValueError, match="decoder"):
        small(decoder="gru")


def test_scene_map_layers_read_the_static_scene_only():
    """``map_layers='scene'`` (the paper's map): the map encoder reads the raster's static scene
    channels only, so redrawing the agents' boxes changes nothing, and MHA-M then sees no agent at
    all; with ``all`` the same change moves the prediction."""
    from envs.raster import CH_TARGET, CHANNELS

    assert SCENE_CHANNELS == CH_TARGET == CHANNELS.index("target")  # the scene layers come first
    b = batch()
    moved = {**b, "raster": b["raster"].clone()}
    moved["raster"][:, SCENE_CHANNELS:] = torch.randint(0, 256, moved["raster"][:, SCENE_CHANNELS:].shape,
                                                        generator=torch.Generator().manual_seed(1), dtype=torch.uint8)
    no_agents = {**b, "neighbour_class": torch.full_like(b["neighbour_class"], -1)}
    for name in ("mha-jam", "mha-m", "mha-sam"):
        m = small(name, map_layers="scene").eval()
        assert m.backbone.config.in_channels == SCENE_CHANNELS
        with torch.no_grad():
            out, out_moved = m(b), m(moved)
            check_out(out, 3)
            torch.testing.assert_close(out_moved["gauss"], out["gauss"], atol=0, rtol=0)
            if name == "mha-m":  # neither the boxes nor the social tensor reach it
                torch.testing.assert_close(m(no_agents)["gauss"], out["gauss"], atol=0, rtol=0)
        full = small(name).eval()
        with torch.no_grad():
            assert not torch.allclose(full(moved)["gauss"], full(b)["gauss"])
    m = small("mha-jam", map_layers="scene")
    loss = m.loss(m(b), b)["loss"]
    loss.backward()
    assert m.backbone.stem[0].weight.grad.shape[1] == SCENE_CHANNELS
    with pytest.raises(ValueError, match="map_layers.*not one of"):
        small(map_layers="static")
    with pytest.raises(ValueError, match="map_layers.*in_channels is 6"):
        small(map_layers="scene", backbone={**SMALL.get("backbone", {}), "in_channels": 6})


def test_counted_neighbours_needs_a_class_a_valid_last_step_and_a_cell():
    from predictor.mha_jam import counted_neighbours

    cls = torch.tensor([[0, -1, 1, 0]])
    mask = torch.tensor([[[True, True], [True, True], [True, False], [False, True]]])
    cell = torch.tensor([[[3, 4], [3, 4], [3, 4], [-1, -1]]])
    got = counted_neighbours({"neighbour_class": cls, "neighbour_mask": mask, "neighbour_cell": cell})
    # slot 1: no class; slot 2: invalid at t_pred; slot 3: no cell
    assert got.tolist() == [[True, False, False, False]]



def test_classifier_input_is_what_the_mode_classifier_reads():
    """``classifier_input`` (``jam refit-classifier``'s features): the concatenated z_l the mode
    classifier maps to the logits, for all modes whatever ``top``, and only when asked for."""
    b = batch()
    m = small().eval()
    with torch.no_grad():
        o = m(b, classifier_input=True)
        top = m(b, top=2, classifier_input=True)
        assert torch.allclose(m.prob(o["classifier_input"]), o["logits"])
        assert "classifier_input" not in m(b)
    assert torch.equal(top["classifier_input"], o["classifier_input"])
    assert o["classifier_input"].shape == (b["history"].shape[0], m.prob[0].in_features)


def test_classifier_norm_batch_standardises_the_mode_classifiers_input():
    """``classifier_norm="batch"``: the classifier reads z standardised per input (batch statistics in
    training, running ones in evaluation; no learnt scale or shift), a one-sample training batch
    uses the running statistics without updating them, and ``none`` keeps the paper's two layers
    and every earlier checkpoint's keys."""
    with pytest.raises(ValueError, match="classifier_norm"):
        MHAJAMConfig(classifier_norm="layer")
    assert [k for k in small().state_dict() if k.startswith("prob.")] == [
        "prob.0.weight", "prob.0.bias", "prob.2.weight", "prob.2.bias"]
    m = small(classifier_norm="batch").train()
    b = batch(B=5)
    o = m(b, classifier_input=True)
    z = o["classifier_input"].detach()
    zs = (z - z.mean(0)) / torch.sqrt(z.var(0, unbiased=False) + m.prob[0].eps)
    torch.testing.assert_close(o["logits"], m.prob[1:](zs))
    assert not any(n.startswith("prob.0.") for n, _ in m.named_parameters())  # no affine parameters
    o["loss"] = m.loss(o, b)["loss"]
    o["loss"].backward()
    assert m.prob[1].weight.grad.abs().sum() > 0
    stats = m.prob[0].running_mean.clone(), m.prob[0].running_var.clone()
    assert not torch.equal(stats[0], torch.zeros_like(stats[0]))  # the training batch updated them
    one = {k: v[:1] for k, v in b.items()}
    o1 = m(one, classifier_input=True)  # training mode, one sample: no batch variance
    assert torch.equal(m.prob[0].running_mean, stats[0]) and torch.equal(m.prob[0].running_var, stats[1])
    z1 = o1["classifier_input"].detach()
    torch.testing.assert_close(o1["logits"], m.prob[1:]((z1 - stats[0]) / torch.sqrt(stats[1] + m.prob[0].eps)))
    m.eval()  # the evaluation-mode classifier is the same function (the CNN's own batch norms are not)
    with torch.no_grad():
        torch.testing.assert_close(m.prob(z1), o1["logits"].detach())
