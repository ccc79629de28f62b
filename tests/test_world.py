import math

import cv2
import numpy as np
import pytest

from envs import LayoutConfig, RasterConfig, World, WorldConfig, sample_layout
from envs.config import PEDESTRIAN
from envs.layout import LEFT, RIGHT, STRAIGHT
from envs.raster import Rasterizer


def _footprint_ok(raster: Rasterizer, world: World, slot: int) -> bool:
    """All pixels of a vehicle's box (shrunk by 0.15 m) are drivable, seen in its own frame."""
    mask = raster.drivable_mask(world.pos[slot], float(world.heading[slot]))
    rc = raster.config
    mpp = rc.meters_per_pixel
    hl, hw = world.length[slot] / 2 - 0.15, world.width[slot] / 2 - 0.15
    rows = slice(int(math.floor((rc.ahead_m - hl) / mpp)), int(math.ceil((rc.ahead_m + hl) / mpp)))
    cols = slice(int(math.floor((rc.side_m - hw) / mpp)), int(math.ceil((rc.side_m + hw) / mpp)))
    return bool(mask[rows, cols].all())


def _on_crosswalk(world: World, xy: np.ndarray) -> bool:
    L = world.layout
    for c in np.flatnonzero(L.cross_drawn):
        poly = L.crossing_polygon(c).astype(np.float32)
        if cv2.pointPolygonTest(poly, (float(xy[0]), float(xy[1])), True) > -0.35:
            return True
    return False


@pytest.fixture(scope="module")
def long_runs():
    """10,000 simulated steps over random layouts (signalized and not) and seeds, checked as they run."""
    local = RasterConfig(meters_per_pixel=0.1, ahead_m=8.0, behind_m=8.0, side_m=4.0)
    report = {"contacts": [], "offroad": [], "ped_on_road": [], "turns": set(), "steps": 0, "agents": 0,
              "unsignalized": 0, "peds": 0, "vehicle_checks": 0}
    for seed in range(5):
        rng = np.random.default_rng(100 + seed)
        layout = sample_layout(rng, signalized=seed % 2 == 0)
        cfg = WorldConfig(layout=layout, traffic={"vehicle_demand_vphpl": 450.0, "pedestrian_rate_per_arm": 0.12,
                                                  "max_vehicles": 30, "max_pedestrians": 16})
        world = World(cfg, seed=seed)
        report["unsignalized"] += not layout.signalized
        raster = Rasterizer(world.layout, local)
        for step in range(2000):
            world.step()
            if step % 10 == 0:
                report["vehicle_checks"] += len(world.vehicle_slots)
                for i in world.vehicle_slots:
                    if not _footprint_ok(raster, world, int(i)):
                        report["offroad"].append((seed, step, int(i)))
                    report["turns"].add(int(world.layout.route_turn[world.path[i]]))
                for i in world.pedestrian_slots:
                    m = raster.drivable_mask(world.pos[i], float(world.heading[i]))
                    r, c = int(local.ahead_m / 0.1), int(local.side_m / 0.1)
                    if m[r, c] and not _on_crosswalk(world, world.pos[i]):
                        report["ped_on_road"].append((seed, step, int(i)))
                report["peds"] += len(world.pedestrian_slots)
        report["contacts"] += world.contacts
        report["steps"] += 2000
        report["agents"] += world._next_id
    return report


def test_ten_thousand_steps_without_collisions(long_runs):
    assert long_runs["steps"] == 10_000
    assert long_runs["agents"] > 300  # the junctions were busy
    assert long_runs["contacts"] == []


def test_vehicles_stay_on_the_drivable_area(long_runs):
    assert long_runs["vehicle_checks"] > 10_000  # ~26k measured: the footprint check did run
    assert long_runs["offroad"] == []


def test_pedestrians_use_the_roadway_only_on_crosswalks(long_runs):
    assert long_runs["peds"] > 1000
    assert long_runs["ped_on_road"] == []


def test_every_movement_occurs(long_runs):
    assert long_runs["turns"] == {LEFT, STRAIGHT, RIGHT}
    assert long_runs["unsignalized"] >= 2


def test_same_seed_same_state_different_seed_differs():
    cfg = WorldConfig(random_layout=True)
    a, b, c = World(cfg, seed=7), World(cfg, seed=7), World(cfg, seed=8)
    for w in (a, b, c):
        w.step(1000)
    sa, sb, sc = a.state_arrays(), b.state_arrays(), c.state_arrays()
    for k in sa:
        np.testing.assert_array_equal(sa[k], sb[k], err_msg=k)
    assert a.layout.config == b.layout.config
    assert a.layout.config != c.layout.config or not np.array_equal(sa["pos"], sc["pos"])
    assert not np.array_equal(sa["pos"], sc["pos"])
    # reset with the same seed replays exactly
    a.reset(seed=7)
    a.step(1000)
    np.testing.assert_array_equal(a.state_arrays()["pos"], sa["pos"])


def test_state_is_synced_with_pymunk():
    w = World(seed=3)
    w.step(7)
    assert w.active.sum() >= 10
    for i in np.flatnonzero(w.active):
        b = w.bodies[i]
        assert (b.position.x, b.position.y) == tuple(w.pos[i])
        assert b.angle == w.heading[i]


def test_contacts_are_detected_by_pymunk():
    """Two vehicles placed overlapping are reported, per agent, by pymunk's collision handler."""
    cfg = WorldConfig(traffic={"warmup_s": 0.0, "vehicle_demand_vphpl": 0.0, "pedestrian_rate_per_arm": 0.0})
    w = World(cfg, seed=0)
    i = w.spawn_vehicle(0, s=20.0, speed=0.0, external=True, auto_steer=True)
    j = w.spawn_vehicle(0, s=40.0, speed=0.0, external=True)
    # drive the first one into the other, standing still ahead
    w.command(j, -8.0)
    w.command(i, 3.0)
    for _ in range(80):
        w.step()
        if w.contacts:
            break
    assert w.contacts, "no contact reported"
    _, id_a, id_b, sa, sb = w.contacts[0]
    assert {sa, sb} == {i, j} and {id_a, id_b} == {w.agent_id[i], w.agent_id[j]}


def test_histories_in_target_frame():
    w = World(seed=5)
    w.step(3)  # not on a sample: histories refer to the latest 2 Hz sample
    assert w.step_count % w.config.steps_per_sample != 0
    sampled = [int(i) for i in w.vehicle_slots if w.hist_id[w.hist_ptr, i] == w.agent_id[i]]
    assert len(sampled) >= 5
    slot = max(sampled, key=lambda i: w.speed[i])
    h = w.agent_histories(slot)
    tgt = h["target"]
    assert tgt.shape == (5, 5) and tgt.dtype == np.float32
    np.testing.assert_allclose(tgt[-1, :2], 0.0, atol=1e-5)  # at the origin at the prediction time
    assert h["target_valid"].all()
    # the fastest vehicle moves forward: past positions lie behind (negative y), nearly on the y axis
    assert tgt[-1, 2] > 3.0 and (tgt[:, 2] > 1.0).all()
    assert (np.diff(tgt[:, 1]) > 0).all()
    assert np.abs(tgt[:, 0]).max() < 0.5 * abs(tgt[0, 1]) + 0.5
    n = h["neighbours"]
    assert n.shape[1:] == (5, 5) and len(n) == len(h["neighbour_cls"]) == len(h["neighbour_valid"])
    rc = w.config.raster
    cur = n[:, -1]
    assert (np.abs(cur[:, 0]) <= rc.side_m).all() and (cur[:, 1] <= rc.ahead_m).all()
    assert (cur[:, 1] >= -rc.behind_m).all()
    assert slot not in h["neighbour_slot"]
    # neighbour positions agree with the world state at the latest sample
    k = w.hist_ptr
    from envs.geometry import world_to_target

    exp = world_to_target(w.hist_xy[k, h["neighbour_slot"]], h["origin"], h["heading"])
    np.testing.assert_allclose(cur[:, :2], exp, atol=1e-4)
    # classes include pedestrians somewhere in a busy junction
    assert set(np.unique(w.cls[w.active]).tolist()) >= {PEDESTRIAN}
    # a vehicle placed after the latest sample has no target frame yet
    placed = [w.spawn_vehicle(r) for r in range(len(w.layout.veh))]
    placed = [i for i in placed if i >= 0]
    assert placed, "no lane entry was free"
    for i in placed:
        assert w.hist_id[w.hist_ptr, i] != w.agent_id[i]
        with pytest.raises(ValueError, match="no sample"):
            w.agent_histories(i)


def test_spawn_rejects_an_occupied_lane_entry():
    cfg = WorldConfig(traffic={"warmup_s": 0.0, "vehicle_demand_vphpl": 0.0, "pedestrian_rate_per_arm": 0.0})
    w = World(cfg, seed=0)
    assert w.spawn_vehicle(0) >= 0
    assert w.spawn_vehicle(0) == -1


def test_bad_world_arguments():
    with pytest.raises(TypeError, match="config"):
        World(config=3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="unknown config key"):
        World({"lanes": 2})
    w = World(seed=0)
    with pytest.raises(ValueError, match="slot"):
        w.agent_histories(w.A + 5)
    assert LayoutConfig(num_arms=3).num_arms == 3


def test_exact_overlap_check_of_pymunk_contacts():
    """The confirmation test behind contact reports: parallel boxes a metre apart do not touch."""
    import pymunk

    from envs.world import _shapes_overlap

    keep = []  # a shape refers to its body weakly: keep the bodies alive

    def box(x, y, angle, size=(4.5, 1.9)):
        b = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        b.position, b.angle = (x, y), angle
        keep.append(b)
        return pymunk.Poly.create_box(b, size)

    def circle(x, y):
        b = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        b.position = (x, y)
        keep.append(b)
        return pymunk.Circle(b, 0.3)

    h = -1.2457960248243538  # the case Chipmunk reported as a 5.6 m deep contact
    c, s = math.cos(h), math.sin(h)
    truck = box(0.0, 0.0, h, (8.5, 2.5))
    assert not _shapes_overlap(truck, box(2.0 * c + 3.37 * s, 2.0 * s - 3.37 * c, h))
    assert _shapes_overlap(truck, box(2.0 * c + 2.0 * s, 2.0 * s - 2.0 * c, h))
    assert _shapes_overlap(box(0, 0, 0.3), box(1.0, 0.5, 1.2))
    assert not _shapes_overlap(box(0, 0, 0.0), circle(0.0, 1.3))
    assert _shapes_overlap(box(0, 0, 0.0), circle(0.0, 1.2))
    assert _shapes_overlap(box(0, 0, 0.0), circle(2.4, 1.1))  # near the corner, within 0.3 m
    assert not _shapes_overlap(box(0, 0, 0.0), circle(2.5, 1.2))
