"""Tests of envs.raster: pixel maps against analytic answers, the static layers against the layout
geometry, signals, agent boxes and argument checks."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from envs.config import PEDESTRIAN, LayoutConfig, RasterConfig
from envs.geometry import target_to_world, wrap_angle
from envs.layout import Layout
from envs.raster import (
    CHANNELS,
    PEDESTRIAN_SIGNAL_VALUES,
    VEHICLE_SIGNAL_VALUES,
    Rasterizer,
    _decode_static,
    _heading_shift,
    decode_lane_direction,
    heading_code,
)

C = {name: i for i, name in enumerate(CHANNELS)}
STEP = 2 * math.pi / 254  # lane heading quantization


@pytest.fixture(scope="module")
def layout4() -> Layout:
    return Layout(LayoutConfig())


@pytest.fixture(scope="module")
def layout3() -> Layout:
    return Layout(LayoutConfig(num_arms=3))


@pytest.fixture(scope="module")
def rasters(layout4, layout3):
    """Rasterizers by (arms, metres per pixel)."""
    return {(n, mpp): Rasterizer(lay, RasterConfig(meters_per_pixel=mpp))
            for n, lay in ((4, layout4), (3, layout3)) for mpp in (0.5, 0.1)}


def inbound_pose(layout: Layout, arm: int, lane: int = 0, r_from_mouth: float = 25.0):
    """A pose on an inbound lane centreline, heading towards the junction."""
    a = layout.arms[arm]
    p = a.point(a.r0 + r_from_mouth, (lane + 0.5) * layout.config.lane_width_m)
    return p, float(wrap_angle(a.angle + math.pi))


def agents(xy, heading, cls, length=None, width=None, valid=None):
    """Histories [T, N] from per-agent arrays (T = 1 if xy is [N, 2])."""
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim == 2:
        xy = xy[None]
    T, N = xy.shape[:2]
    heading = np.broadcast_to(np.asarray(heading, dtype=np.float64), (T, N)).copy()
    cls = np.asarray(cls, dtype=np.int64)
    if length is None:
        length = np.where(cls == PEDESTRIAN, 0.6, 4.5)
    if width is None:
        width = np.where(cls == PEDESTRIAN, 0.6, 1.9)
    valid = np.ones((T, N), bool) if valid is None else np.asarray(valid)
    return xy, heading, valid, np.asarray(length, float), np.asarray(width, float), cls


def bilinear(img: np.ndarray, colrow) -> float:
    c, r = colrow
    c0, r0 = int(math.floor(c)), int(math.floor(r))
    fc, fr = c - c0, r - r0
    p = img[r0:r0 + 2, c0:c0 + 2].astype(np.float64)
    return float(p[0, 0] * (1 - fc) * (1 - fr) + p[0, 1] * fc * (1 - fr) + p[1, 0] * (1 - fc) * fr + p[1, 1] * fc * fr)


def pixel(r: Rasterizer, world_point, origin, heading) -> tuple[int, int]:
    """(row, col) index of the raster pixel nearest to a world point."""
    c, rr = r.world_to_pixel(np.asarray(world_point, float), origin, heading)
    return int(round(rr)), int(round(c))


# --------------------------------------------------------------------------------------------
# pixel maps
@pytest.mark.parametrize("mpp", [0.5, 0.1])
def test_known_point_lands_on_expected_pixel(rasters, mpp):
    r = rasters[(4, mpp)]
    origin, heading = np.array([3.0, -2.0]), 0.7
    world = target_to_world(np.array([5.0, 12.0]), origin, heading)
    col, row = r.world_to_pixel(world, origin, heading)
    assert col == pytest.approx((5 + 25) / mpp - 0.5, abs=1e-9)
    assert row == pytest.approx((40 - 12) / mpp - 0.5, abs=1e-9)
    # the corners of the raster: pixel (0, 0) is ahead-left, the last is behind-right
    tl = target_to_world(np.array([-25 + mpp / 2, 40 - mpp / 2]), origin, heading)
    np.testing.assert_allclose(r.world_to_pixel(tl, origin, heading), [0, 0], atol=1e-9)
    br = target_to_world(np.array([25 - mpp / 2, -10 + mpp / 2]), origin, heading)
    np.testing.assert_allclose(r.world_to_pixel(br, origin, heading), [r.width - 1, r.height - 1], atol=1e-9)


def test_pixel_to_world_inverts_world_to_pixel(rasters):
    r = rasters[(4, 0.5)]
    rng = np.random.default_rng(1)
    pts = rng.uniform(-80, 80, (7, 3, 2))
    for origin, heading in ((np.array([3.0, -2.0]), 0.7), (np.array([-40.0, 12.5]), -2.9)):
        cr = r.world_to_pixel(pts, origin, heading)
        assert cr.shape == pts.shape
        np.testing.assert_allclose(r.pixel_to_world(cr, origin, heading), pts, atol=1e-9)


@pytest.mark.parametrize("mpp", [0.5, 0.1])
def test_warp_matches_world_image_lookup(rasters, mpp):
    """Every raster pixel equals the world-image pixel nearest to its centre (the warp matrix)."""
    r = rasters[(4, mpp)]
    origin, heading = np.array([-7.3, 21.9]), 2.2
    out = r.render(origin, heading, *agents(np.zeros((1, 2)), 0.0, [0]), target=0)
    cols, rows = np.meshgrid(np.arange(r.width), np.arange(r.height))
    world = r.pixel_to_world(np.stack((cols, rows), -1).astype(float), origin, heading)
    u = np.rint((world[..., 0] - r.layout.bounds[0]) / mpp - 0.5).astype(int)
    v = np.rint((r.layout.bounds[3] - world[..., 1]) / mpp - 0.5).astype(int)
    inside = (u >= 0) & (u < r.world_width) & (v >= 0) & (v < r.world_height)
    expect = np.zeros_like(out[C["drivable"]])
    expect[inside] = r.world_layer(C["drivable"])[v[inside], u[inside]]
    assert (out[C["drivable"]] != expect).mean() < 2e-3
    assert out[C["drivable"]].any()


# --------------------------------------------------------------------------------------------
# static layers
@pytest.mark.parametrize("arms", [4, 3])
@pytest.mark.parametrize("mpp", [0.5, 0.1])
def test_inbound_lane_view_is_drivable_and_kerb_side_is_sidewalk(rasters, layout4, layout3, arms, mpp):
    r = rasters[(arms, mpp)]
    lay = layout4 if arms == 4 else layout3
    for arm in range(len(lay.arms)):
        origin, heading = inbound_pose(lay, arm, lane=lay.arms[arm].lanes - 1)
        out = r.render(origin, heading, *agents(origin[None], heading, [0]), target=0)
        assert out.shape == (9, r.height, r.width) and out.dtype == np.uint8
        row, col = pixel(r, origin, origin, heading)
        assert out[C["drivable"], row, col] == 255
        assert out[C["sidewalk"], row, col] == 0
        # 1 m past the kerb on the inbound side (the target's right) is sidewalk, not road
        a = lay.arms[arm]
        kerb = a.point(a.r0 + 25.0, a.half_width + 1.0)
        row, col = pixel(r, kerb, origin, heading)
        assert col > r.width // 2  # to the right of the target
        assert out[C["sidewalk"], row, col] == 255
        assert out[C["drivable"], row, col] == 0


@pytest.mark.parametrize("arms", [4, 3])
def test_junction_centre_drivable_and_distance(rasters, layout4, layout3, arms):
    lay = layout4 if arms == 4 else layout3
    for mpp in (0.5, 0.1):
        r = rasters[(arms, mpp)]
        origin, heading = np.array([0.4, -0.3]), 0.3
        mask = r.drivable_mask(origin, heading)
        assert mask.dtype == np.uint8 and mask.shape == (r.height, r.width)
        assert set(np.unique(mask)) <= {0, 1}
        row, col = pixel(r, [0.0, 0.0], origin, heading)
        assert mask[row, col] == 1
        dist = r.drivable_distance(origin, heading)
        assert dist.dtype == np.float32
        assert dist[row, col] == 0.0
        # 2 m beyond the road edge of an arm (in the sidewalk), seen from a rotated view
        a = lay.arms[0]
        origin, heading = a.point(a.r0 + 20.0, 0.0), a.angle + 0.4
        dist = r.drivable_distance(origin, heading)
        for side in (1, -1):
            out_pt = a.point(a.r0 + 25.0, side * (a.half_width + 2.0))
            assert bilinear(dist, r.world_to_pixel(out_pt, origin, heading)) == pytest.approx(2.0, abs=0.3)
            in_pt = a.point(a.r0 + 25.0, side * (a.half_width - 1.0))
            assert bilinear(dist, r.world_to_pixel(in_pt, origin, heading)) == 0.0
        mask = r.drivable_mask(origin, heading)
        assert mask[pixel(r, a.point(a.r0 + 25.0, 0.5), origin, heading)] == 1
        assert mask[pixel(r, a.point(a.r0 + 25.0, a.half_width + 2.0), origin, heading)] == 0
        # far outside the layout: not drivable, and never 0 m away
        far = r.drivable_distance(np.array([500.0, 500.0]), 0.0)
        assert far.min() > 1.0


def test_static_layers_consistent(rasters):
    r = rasters[(4, 0.5)]
    drivable, crosswalk, sidewalk = (r.world_layer(C[k]) for k in ("drivable", "crosswalk", "sidewalk"))
    assert not np.any((drivable > 0) & (sidewalk > 0))
    assert np.all(drivable[crosswalk > 0] > 0)  # crosswalks lie on the road
    assert np.all(r._dist[drivable > 0] == 0) and np.all(r._dist[drivable == 0] > 0)


def _codes_near(r, lane, world_point, origin, heading):
    """Nonzero lane codes in the 3x3 pixels around a world point."""
    row, col = pixel(r, world_point, origin, heading)
    win = lane[row - 1:row + 2, col - 1:col + 2]
    return win[win > 0]


def test_lane_direction_relative_heading(rasters, layout4):
    for mpp in (0.5, 0.1):
        r = rasters[(4, mpp)]
        origin, heading = inbound_pose(layout4, 1, lane=0)
        out = r.render(origin, heading, *agents(origin[None], heading, [0]), target=0)
        lane = out[C["lane_direction"]]

        own = _codes_near(r, lane, origin, origin, heading)
        assert own.size > 0
        assert np.abs(wrap_angle(decode_lane_direction(own))).max() <= 2 * STEP
        a = layout4.arms[1]
        opposite = a.point(a.r0 + 25.0, -0.5 * layout4.config.lane_width_m)  # outbound lane 0
        opp = _codes_near(r, lane, opposite, origin, heading)
        assert opp.size > 0
        assert np.abs(wrap_angle(decode_lane_direction(opp) - math.pi)).max() <= 2 * STEP
        assert np.isnan(decode_lane_direction(np.array([0]))[0])


def _decode_lane(codes, shift: int) -> np.ndarray:
    """The relative lane codes that render's static decoding makes of world codes [n]."""
    src = np.zeros((1, len(codes), 4), np.uint8)
    src[0, :, 0] = codes
    out = np.zeros((len(CHANNELS), 1, len(codes)), np.uint8)
    _decode_static(src, shift, out)
    return out[C["lane_direction"], 0]


def test_static_decoding_matches_tables():
    """The packed world image decodes exactly: lane codes as the table ``1 + (c - 1 - k) mod 254``
    (0 -> 0), flag bits to 0/255, signal bytes as they are, agent planes cleared."""
    codes = np.arange(256)
    table = 1 + np.mod(codes - 1 - np.arange(254)[:, None], 254)
    table[:, 0] = table[:, 255] = 0
    for k in range(254):
        np.testing.assert_array_equal(_decode_lane(codes, k), table[k])
    rng = np.random.default_rng(0)
    src = rng.integers(0, 256, (7, 9, 4), dtype=np.uint8)
    src[..., 1] &= 7
    out = np.full((len(CHANNELS), 7, 9), 99, np.uint8)
    _decode_static(src, 5, out)
    for name, bit in (("drivable", 1), ("crosswalk", 2), ("sidewalk", 4)):
        np.testing.assert_array_equal(out[C[name]], np.where(src[..., 1] & bit, 255, 0))
    np.testing.assert_array_equal(out[C["vehicle_signal"]], src[..., 2])
    np.testing.assert_array_equal(out[C["pedestrian_signal"]], src[..., 3])
    assert not out[C["target"]:].any()


def test_lane_code_lut_matches_relative_heading():
    rng = np.random.default_rng(3)
    lane_h = rng.uniform(-10, 10, 500)
    for target_h in (0.0, 0.7, -2.5, 3.1, 9.0):
        warped = heading_code(lane_h)
        assert warped.min() >= 1 and warped.max() <= 254
        rel = _decode_lane(warped, _heading_shift(target_h))  # the offset render uses
        err = wrap_angle(decode_lane_direction(rel) - (lane_h - target_h))
        assert np.abs(err).max() <= STEP * 1.01


# --------------------------------------------------------------------------------------------
# signals
def test_signals_redraw_only_on_change(layout4):
    r = Rasterizer(layout4, RasterConfig())
    assert r.vehicle_signal_redraws == 0 and r.pedestrian_signal_redraws == 0
    # both signal layers blank before the first call
    assert not any(r.world_layer(C[k]).any() for k in ("vehicle_signal", "pedestrian_signal"))
    a = layout4.arms[2]
    origin, heading = inbound_pose(layout4, 2, r_from_mouth=15.0)
    p0, p1 = layout4.stop_line(a)
    stop = (np.asarray(p0) + np.asarray(p1)) / 2
    cross = a.point(a.r0 + layout4.config.crosswalk_width_m / 2, 0.0)
    scene = agents(origin[None], heading, [0])

    def look():
        out = r.render(origin, heading, *scene, target=0)
        return out[C["vehicle_signal"]][pixel(r, stop, origin, heading)], \
            out[C["pedestrian_signal"]][pixel(r, cross, origin, heading)], out

    v, p, out = look()
    assert v == 0 and p == 0
    r.set_signals(np.array([0, 0, 1, 0]), np.array([0, 0, 3, 0]))
    v, p, out = look()
    assert v == VEHICLE_SIGNAL_VALUES[1] == 255
    assert p == PEDESTRIAN_SIGNAL_VALUES[3] == 255
    assert set(np.unique(out[C["vehicle_signal"]])) == {0, 255}  # only this arm's line is lit
    assert r.vehicle_signal_redraws == 1 and r.pedestrian_signal_redraws == 1
    r.set_signals(np.array([0, 0, 1, 0]), np.array([0, 0, 3, 0]))  # unchanged: no redraw
    assert r.vehicle_signal_redraws == 1 and r.pedestrian_signal_redraws == 1
    r.set_signals(np.array([1, 1, 3, 1], np.uint8), np.array([0, 0, 3, 0]))  # vehicles only
    assert r.vehicle_signal_redraws == 2 and r.pedestrian_signal_redraws == 1
    v, p, _ = look()
    assert v == 85 and p == 255
    r.set_signals(np.array([1, 1, 2, 1]), np.array([1, 1, 2, 1]))
    v, p, _ = look()
    assert v == 170 and p == 160
    r.set_signals(np.array([1, 1, 2, 1]), np.array([2, 2, 1, 2]))
    assert look()[1] == 64
    r.set_signals(np.zeros(4, int), np.zeros(4, int))
    v, p, out = look()
    assert v == 0 and p == 0 and not out[C["vehicle_signal"]].any() and not out[C["pedestrian_signal"]].any()
    with pytest.raises(ValueError, match="vehicle_state"):
        r.set_signals(np.zeros(3, int), np.zeros(4, int))
    with pytest.raises(ValueError, match="pedestrian_state"):
        r.set_signals(np.zeros(4, int), np.array([0, 0, 4, 0]))


def test_trusted_signals_match_checked_ones(layout4):
    """set_signals_trusted (uint8 states, as a dataset stores them) shows the same layers as
    set_signals and shares its per-state cache."""
    r = Rasterizer(layout4, RasterConfig())
    origin, heading = inbound_pose(layout4, 2, r_from_mouth=15.0)
    scene = agents(origin[None], heading, [0])
    states = [(np.array([1, 3, 1, 2]), np.array([1, 1, 3, 2])), (np.array([2, 0, 3, 1]), np.array([3, 2, 0, 1]))]
    expect = []
    for v, p in states:
        r.set_signals(v, p)
        expect.append(r.render(origin, heading, *scene, target=0))
    redraws = (r.vehicle_signal_redraws, r.pedestrian_signal_redraws)
    for (v, p), want in zip(states * 2, expect * 2, strict=True):
        r.set_signals_trusted(v.astype(np.uint8), p.astype(np.uint8))
        np.testing.assert_array_equal(r.render(origin, heading, *scene, target=0), want)
    assert (r.vehicle_signal_redraws, r.pedestrian_signal_redraws) == redraws  # drawn once per state


# --------------------------------------------------------------------------------------------
# agents
@pytest.mark.parametrize("mpp", [0.5, 0.1])
def test_pedestrian_box_centroid(rasters, mpp):
    r = rasters[(4, mpp)]
    origin, heading = np.array([10.0, -30.0]), -1.1
    ped_t = np.array([-7.3, 9.1])  # target frame
    ped = target_to_world(ped_t, origin, heading)
    car_t = np.array([6.0, -4.0])
    car = target_to_world(car_t, origin, heading)
    out = r.render(origin, heading, *agents([origin, ped, car], [heading, 0.4, heading + 0.5], [1, PEDESTRIAN, 2],
                                            length=[5.5, 0.6, 8.5], width=[2.1, 0.6, 2.5]), target=0)
    for ch, pt in (("pedestrians", ped), ("target", origin), ("vehicles", car)):
        ys, xs = np.nonzero(out[C[ch]])
        assert xs.size > 0, ch
        assert set(np.unique(out[C[ch]])) == {0, 255}
        np.testing.assert_allclose([xs.mean(), ys.mean()], r.world_to_pixel(pt, origin, heading), atol=1.0)
    # the target's box runs along the raster's columns: 5.5 m tall, 2.1 m wide
    ys, xs = np.nonzero(out[C["target"]])
    assert (ys.max() - ys.min() + 1) * mpp == pytest.approx(5.5, abs=1.5 * mpp)
    assert (xs.max() - xs.min() + 1) * mpp == pytest.approx(2.1, abs=1.5 * mpp)
    assert not out[C["pedestrians"]][out[C["vehicles"]] > 0].any()


def test_target_pedestrian_goes_in_target_channel(rasters):
    r = rasters[(4, 0.5)]
    origin = np.array([2.0, 3.0])
    out = r.render(origin, 0.0, *agents([origin, origin + [3.0, 0.0]], 0.0, [PEDESTRIAN, PEDESTRIAN]), target=0)
    assert out[C["target"]].any() and out[C["pedestrians"]].any()
    assert not out[C["vehicles"]].any()
    row, col = pixel(r, origin, origin, 0.0)
    assert out[C["pedestrians"], row - 1:row + 2, col - 1:col + 2].max() == 0


def _moving_car(T=5):
    """A car driving north at 4 m per sample, far enough apart that its boxes never overlap."""
    origin, heading = np.array([0.0, 0.0]), math.pi / 2
    xy = np.zeros((T, 2, 2))
    xy[:, 0] = origin
    xy[:, 1] = np.stack((np.full(T, 8.0), -8.0 + 6.0 * np.arange(T)), -1)
    return origin, heading, xy


def test_faded_history(layout4):
    origin, heading, xy = _moving_car()
    scene = agents(xy, heading, [0, 0])
    for mpp in (0.5, 0.1):
        r = Rasterizer(layout4, RasterConfig(meters_per_pixel=mpp))
        out = r.render(origin, heading, *scene, target=0)
        levels = [out[C["vehicles"]][pixel(r, xy[t, 1], origin, heading)] for t in range(5)]
        assert levels == [51, 102, 153, 204, 255]
        assert levels == sorted(levels)
        # the target's own (stationary) history: the current sample is drawn last, at 255
        assert out[C["target"]][pixel(r, origin, origin, heading)] == 255
        flat = Rasterizer(layout4, RasterConfig(meters_per_pixel=mpp, fade_history=False))
        out = flat.render(origin, heading, *scene, target=0)
        levels = [out[C["vehicles"]][pixel(r, xy[t, 1], origin, heading)] for t in range(5)]
        assert levels == [0, 0, 0, 0, 255]


def test_invalid_and_out_of_view_agents_not_drawn(rasters):
    r = rasters[(4, 0.5)]
    origin, heading, xy = _moving_car()
    valid = np.ones((5, 2), bool)
    valid[1:3, 1] = False
    xy = xy.copy()
    xy[1, 1] = np.nan  # invalid samples may hold anything
    out = r.render(origin, heading, *agents(xy, heading, [0, 0], valid=valid), target=0)
    levels = [out[C["vehicles"]][pixel(r, xy[t, 1], origin, heading)] if valid[t, 1] else -1 for t in range(5)]
    assert levels == [51, -1, -1, 204, 255]
    assert out[C["vehicles"]].max() == 255 and set(np.unique(out[C["vehicles"]])) == {0, 51, 204, 255}
    far = agents([origin, origin + [300.0, 0.0]], heading, [0, PEDESTRIAN])
    out = r.render(origin, heading, *far, target=0)
    assert not out[C["pedestrians"]].any() and out[C["target"]].any()


def _box_pixels(r, origin, heading, xy, h, length, width):
    """Fixed-point (shift 4) raster corners [n, 4, 2] of boxes, for cv2."""
    L = np.asarray(length, dtype=float)[:, None]
    W = np.asarray(width, dtype=float)[:, None]
    fw = np.stack((np.cos(h), np.sin(h)), -1)
    lw = np.stack((-np.sin(h), np.cos(h)), -1)
    corners = np.stack((xy + fw * L / 2 + lw * W / 2, xy + fw * L / 2 - lw * W / 2,
                        xy - fw * L / 2 - lw * W / 2, xy - fw * L / 2 + lw * W / 2), 1)
    return np.rint(r.world_to_pixel(corners, origin, heading) * 16).astype(np.int32)


def _union_reference(r, origin, heading, xy, h, length, width):
    """The pixels whose centres lie inside any of the boxes (the rasterizer's coverage rule),
    computed geometrically from the pixel centres."""
    rows, cols = np.mgrid[0 : r.height, 0 : r.width]
    centres = r.pixel_to_world(np.stack((cols, rows), -1).astype(float), origin, heading)
    inside = np.zeros((r.height, r.width), bool)
    for p, a, ln, wd in zip(xy, h, length, width, strict=True):
        d = centres - p
        along = d[..., 0] * np.cos(a) + d[..., 1] * np.sin(a)
        across = -d[..., 0] * np.sin(a) + d[..., 1] * np.cos(a)
        inside |= (np.abs(along) < ln / 2) & (np.abs(across) < wd / 2)
    return np.where(inside, 255, 0).astype(np.uint8)


@pytest.mark.parametrize("cls", [0, PEDESTRIAN])
def test_overlapping_boxes_fill_their_union(rasters, cls):
    """cv2.fillPoly's even-odd rule would leave the overlap of two boxes drawn in one call empty."""
    r = rasters[(4, 0.1)]
    origin, heading = np.array([0.0, 0.0]), 0.3
    centre = target_to_world(np.array([4.0, 10.0]), origin, heading)
    size = 4.5 if cls == 0 else 0.6
    xy = np.array([origin, centre, centre + [0.12 * size, 0.04 * size], centre + [5 * size, 0.0]])
    h = np.array([heading, 0.2, 0.9, 0.0])
    length = np.array([4.5, size, size, size])
    width = np.array([1.9, size * 0.5 if cls == 0 else size, size * 0.5 if cls == 0 else size, size])
    out = r.render(origin, heading, *agents(xy, h, [0, cls, cls, cls], length=length, width=width), target=0)
    ch = C["vehicles"] if cls == 0 else C["pedestrians"]
    expect = _union_reference(r, origin, heading, xy[1:], h[1:], length[1:], width[1:])
    naive = np.zeros_like(expect)
    cv2.fillPoly(naive, _box_pixels(r, origin, heading, xy[1:], h[1:], length[1:], width[1:]), 255, cv2.LINE_8, 4)
    assert (naive != expect).sum() > 10  # the case this test is about: one call would leave a hole
    np.testing.assert_array_equal(out[ch], expect)


def test_render_into_out_matches_allocation(rasters, layout4):
    r = rasters[(4, 0.5)]
    r.set_signals(np.array([1, 3, 1, 2]), np.array([1, 1, 3, 2]))
    rng = np.random.default_rng(7)
    T, N = 5, 30
    origin, heading = inbound_pose(layout4, 0)
    xy = origin + rng.uniform(-30, 30, (T, N, 2))
    hh = rng.uniform(-4, 4, (T, N))
    valid = rng.random((T, N)) > 0.1
    cls = rng.integers(0, 4, N)
    length = np.where(cls == PEDESTRIAN, 0.6, rng.uniform(4, 9, N))
    width = np.where(cls == PEDESTRIAN, 0.6, rng.uniform(1.8, 2.6, N))
    a = r.render(origin, heading, xy, hh, valid, length, width, cls, target=3)
    buf = np.full((9, r.height, r.width), 7, np.uint8)
    b = r.render(origin, heading, xy, hh, valid, length, width, cls, target=3, out=buf)
    assert b is buf
    np.testing.assert_array_equal(a, b)
    assert a.shape == (len(CHANNELS), r.height, r.width) and a.dtype == np.uint8
    # a second render into the same buffer fully overwrites it
    c = r.render(origin, heading + 1.0, xy[-1:], hh[-1:], valid[-1:], length, width, cls, target=3, out=buf)
    np.testing.assert_array_equal(c, r.render(origin, heading + 1.0, xy[-1:], hh[-1:], valid[-1:], length, width,
                                              cls, target=3))


def test_bad_arguments_raise(rasters):
    r = rasters[(4, 0.5)]
    o, h = np.zeros(2), 0.0
    xy, hh, valid, length, width, cls = agents(np.zeros((5, 3, 2)), 0.0, [0, 1, PEDESTRIAN])
    good = dict(hist_xy=xy, hist_heading=hh, hist_valid=valid, length=length, width=width, cls=cls, target=0)
    r.render(o, h, **good)
    bad = {
        "origin": dict(origin=np.zeros(3)),
        "heading": dict(heading=np.zeros(2)),
        "hist_xy": dict(hist_xy=np.zeros((5, 3))),
        "hist_heading": dict(hist_heading=np.zeros((4, 3))),
        "hist_valid": dict(hist_valid=np.ones((5, 2), bool)),
        "length": dict(length=np.ones(2)),
        "width": dict(width=np.ones((3, 1))),
        "cls": dict(cls=np.array([0, 1, 5])),
        "cls ": dict(cls=np.array([0, -1, 3], np.int8)),
        "cls  ": dict(cls=np.array([0.0, 1.0, 3.0])),
        "target": dict(target=3),
        "out": dict(out=np.zeros((9, r.height, r.width), np.float32)),
    }
    for name, change in bad.items():
        kw = {"origin": o, "heading": h, **good, **change}
        with pytest.raises(ValueError, match=name.strip()):
            r.render(**kw)
    with pytest.raises(ValueError, match="out"):
        r.drivable_distance(o, h, out=np.zeros((r.height, r.width), np.uint8))
    with pytest.raises(ValueError, match="points"):
        r.world_to_pixel(np.zeros(3), o, h)
    with pytest.raises(ValueError, match="config"):
        Rasterizer(r.layout, LayoutConfig())
