import numpy as np
import pytest
import torch

from predictor.metrics import (
    metric_keys,
    min_ade_k,
    min_fde_k,
    miss_rate_k,
    offroad_points,
    offroad_rate,
    per_instance_offroad,
    per_instance_topk,
    rank_modes,
    topk_metrics,
)


def _line(dx, t=3):
    """A mode at constant lateral offset dx from a gt along +y: [T, 2]."""
    return np.stack([np.full(t, dx, float), np.arange(1, t + 1, dtype=float)], axis=1)


@pytest.fixture
def case():
    # one instance, T = 3, gt straight ahead; three modes at lateral offsets 3, 1, 2 m
    gt = _line(0.0)[None]
    traj = np.stack([_line(3.0), _line(1.0), _line(2.0)])[None]  # [1, 3, 3, 2]
    probs = np.array([[0.5, 0.2, 0.3]])  # ranking: mode 0, mode 2, mode 1
    return traj, probs, gt


def test_rank_modes_descending_ties_to_the_higher_index():
    p = np.array([[0.2, 0.5, 0.2, 0.1], [1.0, 1.0, 1.0, 1.0]])
    np.testing.assert_array_equal(rank_modes(p), [[1, 2, 0, 3], [3, 2, 1, 0]])
    np.testing.assert_array_equal(rank_modes(torch.tensor(p)), rank_modes(p))
    # unsigned ints must not wrap around
    np.testing.assert_array_equal(rank_modes(np.array([[1, 3, 2]], dtype=np.uint8)), [[1, 2, 0]])
    # -inf ranks last
    np.testing.assert_array_equal(rank_modes(np.array([[-np.inf, 0.0, -np.inf]])), [[1, 2, 0]])
    with pytest.raises(ValueError, match="NaN"):
        rank_modes(np.array([[0.1, np.nan]]))


def _devkit_order(probs: np.ndarray) -> np.ndarray:
    """The nuScenes devkit's ranking (eval/prediction/metrics.py, rank_metric_over_top_k_modes:
    ``np.flip(probs.argsort(axis=-1), axis=-1)``), with the sort made stable, as numpy's classic
    introsort is on rows of up to 16 (newer numpy's SIMD sorts are not, and differ by machine)."""
    return np.flip(probs.argsort(axis=-1, kind="stable"), axis=-1)


def test_ranking_matches_the_devkit_with_ties():
    rng = np.random.default_rng(3)
    for k in (2, 5, 16, 40):
        p = rng.integers(0, 3, (200, k)).astype(np.float64)
        np.testing.assert_array_equal(rank_modes(p), _devkit_order(p))
    # its metrics, computed the devkit's way over tied probabilities, equal ours
    n, k, t = 100, 6, 4
    traj, gt = rng.normal(0, 2, (n, k, t, 2)), rng.normal(0, 2, (n, t, 2))
    probs = rng.integers(0, 2, (n, k)).astype(np.float64)
    ade = np.linalg.norm(traj - gt[:, None], axis=-1).mean(-1)
    dev = np.minimum.accumulate(np.take_along_axis(ade, _devkit_order(probs), 1), axis=-1)
    for kk in range(1, k + 1):
        assert min_ade_k(traj, probs, gt, kk) == pytest.approx(dev[:, kk - 1].mean(), rel=1e-12)


def test_topk_hand_computed(case):
    traj, probs, gt = case
    assert min_ade_k(traj, probs, gt, 1) == pytest.approx(3.0)
    assert min_ade_k(traj, probs, gt, 2) == pytest.approx(2.0)  # modes 0 and 2
    assert min_ade_k(traj, probs, gt, 3) == pytest.approx(1.0)
    assert min_fde_k(traj, probs, gt, 2) == pytest.approx(2.0)
    assert miss_rate_k(traj, probs, gt, 1) == 1.0
    assert miss_rate_k(traj, probs, gt, 2) == 1.0  # best max distance exactly 2.0 -> miss
    assert miss_rate_k(traj, probs, gt, 3) == 0.0


def test_k_larger_than_modes_uses_all(case):
    traj, probs, gt = case
    assert min_ade_k(traj, probs, gt, 100) == min_ade_k(traj, probs, gt, 3) == pytest.approx(1.0)
    assert miss_rate_k(traj, probs, gt, 4) == 0.0


def test_single_mode():
    gt = _line(0.0)[None]
    traj = _line(0.5)[None, None]
    traj[0, 0, -1, 0] = 1.5  # last point 1.5 m off
    p = np.ones((1, 1))
    assert min_ade_k(traj, p, gt, 1) == pytest.approx((0.5 + 0.5 + 1.5) / 3)
    assert min_fde_k(traj, p, gt, 5) == pytest.approx(1.5)
    assert miss_rate_k(traj, p, gt, 1) == 0.0
    assert miss_rate_k(traj, p, gt, 1, d=1.5) == 1.0


def test_ties_go_to_the_higher_mode_index():
    gt = _line(0.0)[None]
    traj = np.stack([_line(3.0), _line(1.0), _line(0.0)])[None]
    probs = np.array([[0.3, 0.3, 0.3]])  # all tied: mode 2 first, then 1, then 0
    assert min_ade_k(traj, probs, gt, 1) == pytest.approx(0.0)
    traj = np.stack([_line(0.0), _line(1.0), _line(3.0)])[None]
    assert min_ade_k(traj, probs, gt, 1) == pytest.approx(3.0)
    assert min_ade_k(traj, probs, gt, 2) == pytest.approx(1.0)
    probs = np.array([[0.4, 0.4, 0.2]])  # modes 0 and 1 tied on top: mode 1 wins
    assert min_ade_k(traj, probs, gt, 1) == pytest.approx(1.0)


def test_miss_threshold_is_inclusive():
    gt = _line(0.0)[None]
    p = np.ones((1, 1))
    at = _line(0.0)[None, None]
    at[0, 0, 1, 0] = 2.0  # one point exactly 2 m off, others on the gt
    assert miss_rate_k(at, p, gt, 1) == 1.0
    near = at.copy()
    near[0, 0, 1, 0] = 1.999
    assert miss_rate_k(near, p, gt, 1) == 0.0
    # the miss uses the max over time, not the final step: ADE/FDE are small here
    assert min_fde_k(at, p, gt, 1) == 0.0


def test_scores_and_logits_match_softmax():
    rng = np.random.default_rng(0)
    n, k, t = 20, 6, 5
    traj = rng.normal(0, 3, (n, k, t, 2))
    gt = rng.normal(0, 3, (n, t, 2))
    logits = rng.normal(0, 2, (n, k))
    soft = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    for kk in (1, 2, 3, 6, 10):
        for f in (min_ade_k, min_fde_k, miss_rate_k):
            a = f(traj, logits, gt, kk)
            assert a == f(traj, soft, gt, kk) == f(traj, 5 * logits + 7, gt, kk)
            assert isinstance(a, float)


def test_numpy_and_torch_agree():
    rng = np.random.default_rng(1)
    traj = rng.normal(0, 3, (8, 4, 6, 2)).astype(np.float32)
    gt = rng.normal(0, 3, (8, 6, 2)).astype(np.float32)
    probs = rng.random((8, 4)).astype(np.float32)
    tt, tp, tg = map(torch.from_numpy, (traj, probs, gt))
    for f in (min_ade_k, min_fde_k, miss_rate_k):
        a, b = f(traj, probs, gt, 2), f(tt, tp, tg, 2)
        assert isinstance(b, float) and a == pytest.approx(b, rel=1e-12)
    assert topk_metrics(traj, probs, gt, [1, 3]) == topk_metrics(tt, tp, tg, [1, 3])


def test_topk_metrics_matches_single_functions():
    rng = np.random.default_rng(2)
    n, k, t = 50, 7, 12
    traj = rng.normal(0, 2, (n, k, t, 2))
    gt = rng.normal(0, 2, (n, t, 2))
    probs = rng.integers(0, 3, (n, k)).astype(float)  # many ties
    ks = list(range(1, 16))
    m = topk_metrics(traj, probs, gt, ks)
    assert len(m) == 3 * len(ks)
    for kk in ks:
        ka, kf, km = metric_keys(kk)
        assert km == f"missrate_{kk}_2"
        assert m[ka] == pytest.approx(min_ade_k(traj, probs, gt, kk), rel=1e-12)
        assert m[kf] == pytest.approx(min_fde_k(traj, probs, gt, kk), rel=1e-12)
        assert m[km] == pytest.approx(miss_rate_k(traj, probs, gt, kk), rel=1e-12)
    # monotone in k
    ades = [m[f"minADE_{kk}"] for kk in ks]
    assert all(a >= b for a, b in zip(ades, ades[1:], strict=False))
    # per-instance arrays: the sums over two halves recombine to the full mean
    h1 = per_instance_topk(traj[:20], probs[:20], gt[:20], ks)
    h2 = per_instance_topk(traj[20:], probs[20:], gt[20:], ks)
    for key, v in m.items():
        assert h1[key].shape == (20,)
        assert (h1[key].sum() + h2[key].sum()) / n == pytest.approx(v, rel=1e-12)
    assert metric_keys(5, 1.5)[2] == "missrate_5_1.5"


def test_bad_shapes_and_k_raise(case):
    traj, probs, gt = case
    for bad in (0, -1, 1.0, 2.5, True, "3", None):
        with pytest.raises(ValueError, match="k must be a positive int"):
            min_ade_k(traj, probs, gt, bad)
    assert min_ade_k(traj, probs, gt, np.int64(2)) == pytest.approx(2.0)
    with pytest.raises(ValueError, match="traj"):
        min_ade_k(traj[0], probs, gt, 1)
    with pytest.raises(ValueError, match=r"probs.*\(1, 3\).*\(1, 2\)"):
        min_fde_k(traj, probs[:, :2], gt, 1)
    with pytest.raises(ValueError, match="gt"):
        miss_rate_k(traj, probs, gt[:, :2], 1)
    with pytest.raises(ValueError, match="gt"):
        miss_rate_k(traj, probs, np.concatenate([gt, gt]), 1)
    with pytest.raises(ValueError):
        topk_metrics(traj, probs, gt, [1, 0])
    with pytest.raises(ValueError):
        topk_metrics(traj, probs, gt, [])


# ---------------------------------------------------------------------------------------------- off-road
# grid: mpp 1, ahead 2, behind 1, side 2 -> H = 3 rows (y in (1, 2], (0, 1], (-1, 0]), W = 4 cols
# (x in [-2, -1), [-1, 0), [0, 1), [1, 2))
GRID = dict(meters_per_pixel=1.0, ahead_m=2.0, side_m=2.0)


def test_offroad_points_orientation():
    mask = np.zeros((1, 3, 4), bool)
    mask[0, 0, 3] = True  # far ahead, right-most column: x in [1, 2), y in (1, 2]
    pts = np.array([[1.5, 1.5],  # row 0, col 3 -> on road
                    [1.5, -0.5],  # row 2 (behind), col 3 -> off
                    [-1.5, 1.5],  # row 0, col 0 (left) -> off
                    [1.0, 2.0],  # pixel edges: x = 1 belongs to col 3, y = 2 to row 0 -> on
                    [1.5, 1.0],  # y = 1 belongs to row 1 -> off
                    [2.0, 1.5],  # x = 2 is outside the extent -> off
                    [1.5, 2.5],  # beyond ahead_m -> off
                    [np.nan, 1.5]])  # non-finite -> off
    off = offroad_points(pts[None, None], mask, **GRID)
    assert off.shape == (1, 1, 8) and off.dtype == bool
    np.testing.assert_array_equal(off[0, 0], [False, True, True, False, True, True, True, True])
    # uint8 masks (raster convention: 255 = drivable) and torch inputs work too
    off_u8 = offroad_points(torch.from_numpy(pts[None, None]), torch.from_numpy(mask.astype(np.uint8) * 255), **GRID)
    np.testing.assert_array_equal(off_u8, off)


def test_offroad_rate_hand_made_mask():
    mask = np.zeros((2, 3, 4), np.uint8)
    mask[0, :, 2] = 255  # instance 0: a lane x in [0, 1) along the whole extent
    mask[1] = 1  # instance 1: everything drivable
    on = np.array([[0.5, 1.5], [0.5, 0.5], [0.5, -0.5]])
    off_side = on + [1.0, 0.0]  # x in [1, 2): off in instance 0
    outside = on + [0.0, 1.0]  # last point y = 0.5 fine, first y = 2.5 beyond ahead_m
    traj = np.stack([np.stack([on, off_side, outside]), np.stack([on, off_side, outside])])  # [2, 3, 3, 2]
    probs = np.array([[0.7, 0.2, 0.1], [0.1, 0.2, 0.7]])
    # instance 0 ranks (on, off_side, outside): off = F, T, T; instance 1 ranks (outside, off_side, on): T, F, F
    assert offroad_rate(traj, probs, 1, mask, **GRID) == pytest.approx(1 / 2)
    assert offroad_rate(traj, probs, 2, mask, **GRID) == pytest.approx(2 / 4)
    assert offroad_rate(traj, probs, 3, mask, **GRID) == pytest.approx(3 / 6)
    assert offroad_rate(traj, probs, 10, mask, **GRID) == pytest.approx(3 / 6)
    probs2 = np.array([[0.1, 0.5, 0.4], [0.4, 0.5, 0.1]])
    assert offroad_rate(traj, probs2, 1, mask, **GRID) == pytest.approx(1 / 2)  # off_side: T (inst 0), F (inst 1)
    assert offroad_rate(traj, probs2, 2, mask, **GRID) == pytest.approx(2 / 4)


def test_offroad_rate_realistic_grid():
    # the project's raster grid (0.5 m/px, 40 m ahead, 10 behind, 25 each side): a point 30 m ahead on the
    # centre line maps to row floor((40 - 30) / 0.5) = 20, col floor(25 / 0.5) = 50
    mask = np.zeros((1, 100, 100), bool)
    mask[0, 20, 50] = True
    grid = dict(meters_per_pixel=0.5, ahead_m=40.0, side_m=25.0)
    traj = np.array([[[[0.1, 29.8]], [[0.1, 30.1]], [[-0.1, 29.8]]]])  # [1, 3, 1, 2]
    np.testing.assert_array_equal(offroad_points(traj, mask, **grid)[0, :, 0], [False, True, True])


def test_offroad_bad_inputs():
    traj = np.zeros((1, 2, 3, 2))
    probs = np.ones((1, 2))
    with pytest.raises(ValueError, match="drivable"):
        offroad_rate(traj, probs, 1, np.ones((3, 4), bool), **GRID)
    with pytest.raises(ValueError, match="drivable"):
        offroad_rate(traj, probs, 1, np.ones((2, 3, 4), bool), **GRID)
    with pytest.raises(ValueError, match="width"):
        offroad_rate(traj, probs, 1, np.ones((1, 3, 5), bool), **GRID)
    with pytest.raises(ValueError, match="k must be"):
        offroad_rate(traj, probs, 0, np.ones((1, 3, 4), bool), **GRID)
    with pytest.raises(ValueError, match="probs"):
        offroad_rate(traj, np.ones((1, 3)), 1, np.ones((1, 3, 4), bool), **GRID)


def test_per_instance_offroad_top_k_and_all_modes():
    off = np.array([[False, True, True, False], [True, False, False, False]])
    probs = np.array([[0.4, 0.3, 0.2, 0.1], [0.1, 0.2, 0.3, 0.4]])  # ranks 0, 1, 2, 3 and 3, 2, 1, 0
    m = per_instance_offroad(off, probs, [1, 2, 3, 10])
    np.testing.assert_allclose(m["offroad_1"], [0.0, 0.0])
    np.testing.assert_allclose(m["offroad_2"], [0.5, 0.0])
    np.testing.assert_allclose(m["offroad_3"], [2 / 3, 0.0])
    np.testing.assert_allclose(m["offroad_10"], [0.5, 0.25])  # k > K: all 4
    np.testing.assert_allclose(m["offroad_all"], [0.5, 0.25])  # every mode, whatever its rank
    # a tie on top goes to the higher index
    assert per_instance_offroad(np.array([[True, False]]), np.array([[0.5, 0.5]]), 1)["offroad_1"][0] == 0.0
    with pytest.raises(ValueError, match="offroad must be bool"):
        per_instance_offroad(off.astype(float), probs, 1)
    with pytest.raises(ValueError, match="offroad must have shape"):
        per_instance_offroad(off[0], probs, 1)
    with pytest.raises(ValueError, match="probs must have shape"):
        per_instance_offroad(off, probs[:, :3], 1)
    with pytest.raises(ValueError, match="ks must be a positive int"):
        per_instance_offroad(off, probs, [0])
