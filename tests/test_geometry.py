import math

import numpy as np
import pytest

from envs import Layout, LayoutConfig, sample_layout
from envs.geometry import target_to_world, world_to_target, wrap_angle


def test_target_frame_axes():
    # a target at (10, 5) heading north: +y is north, +x (its right) is east
    p = world_to_target(np.array([[10.0, 8.0], [12.0, 5.0]]), np.array([10.0, 5.0]), math.pi / 2)
    np.testing.assert_allclose(p, [[0.0, 3.0], [2.0, 0.0]], atol=1e-12)
    # heading east: right is south
    p = world_to_target(np.array([[0.0, -1.0]]), np.zeros(2), 0.0)
    np.testing.assert_allclose(p, [[1.0, 0.0]], atol=1e-12)


def test_frame_transforms_invert():
    rng = np.random.default_rng(0)
    pts = rng.normal(0, 50, (100, 2))
    for _ in range(10):
        o, h = rng.normal(0, 30, 2), rng.uniform(-7, 7)
        np.testing.assert_allclose(target_to_world(world_to_target(pts, o, h), o, h), pts, atol=1e-9)
        np.testing.assert_allclose(world_to_target(target_to_world(pts, o, h), o, h), pts, atol=1e-9)
        # distances are preserved
        d0 = np.linalg.norm(pts[1:] - pts[:-1], axis=1)
        q = world_to_target(pts, o, h)
        np.testing.assert_allclose(np.linalg.norm(q[1:] - q[:-1], axis=1), d0, rtol=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_routes_are_continuous_in_position_and_heading(seed):
    cfg = LayoutConfig() if seed == 0 else sample_layout(np.random.default_rng(seed))
    L = Layout(cfg)
    ds = L.veh.ds
    for p in range(len(L.veh)):
        n = int(L.veh.length[p] / ds)
        xy = L.veh.xy[p, : n + 1]
        step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        assert step.max() < ds * 1.01 + 1e-9, "position jump along a route"
        # the tightest turn has a radius of ~5 m: a kink (lane joining a connector at an angle)
        # would show as a heading change far above ds / 5 m between samples
        dh = np.abs(wrap_angle(np.diff(L.veh.heading[p, : n + 1])))
        assert dh.max() < ds / 3.5, f"heading jump {dh.max():.3f} rad at route {p}"
        # the route starts on the inbound lane pointing to the junction and ends pointing away
        a_in, a_out = L.arms[L.route_entry_arm[p]], L.arms[L.route_exit_arm[p]]
        h0, h1 = L.veh.heading[p, 0], L.veh.heading[p, n]
        assert abs(wrap_angle(h0 - (a_in.angle + math.pi))) < 1e-6
        assert abs(wrap_angle(h1 - a_out.angle)) < 1e-6


def test_every_arm_offers_left_straight_right_on_a_cross():
    L = Layout(LayoutConfig(num_arms=4, lanes_per_direction=2))
    for a in L.arms:
        turns = set(L.route_turn[L.route_entry_arm == a.index].tolist())
        assert turns == {0, 1, 2}
    T = Layout(LayoutConfig(num_arms=3))
    stem_turns = set(T.route_turn[T.route_entry_arm == 1].tolist())
    assert stem_turns == {0, 2}  # the stem of a T has no straight movement


def test_keep_right_lane_sides():
    L = Layout(LayoutConfig(num_arms=4, lanes_per_direction=1))
    east = L.arms[0]  # pointing east: westbound inbound traffic keeps right, i.e. to the north
    p = np.flatnonzero(L.route_entry_arm == 0)[0]
    assert L.veh.xy[p, 0, 1] > 0 and abs(L.veh.xy[p, 0, 0] - east.r_end) < 1e-9


def test_conflicts_are_symmetric_and_same_lane_routes_follow():
    L = Layout(LayoutConfig())
    assert (L.conflict == L.conflict.T).all()
    same_in = (L.route_entry_arm[:, None] == L.route_entry_arm[None]) & (
        L.route_entry_lane[:, None] == L.route_entry_lane[None])
    assert not (L.conflict & same_in).any()
    assert not np.isnan(L.follow_hi[same_in]).any()
    # a left turn crosses the opposing straight traffic
    left0 = np.flatnonzero((L.route_entry_arm == 0) & (L.route_turn == 0))[0]
    straight2 = np.flatnonzero((L.route_entry_arm == 2) & (L.route_turn == 1))
    assert L.conflict[left0, straight2].any()
