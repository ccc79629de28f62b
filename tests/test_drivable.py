import math

import numpy as np
import pytest

from envs import Layout, LayoutConfig, RasterConfig, sample_layout
from envs.drivable import DrivableArea, _inside, _seg_dist, densify_paths, drivable_area, on_road, path_offroad
from envs.geometry import target_to_world, world_to_target
from envs.raster import Rasterizer
from predictor.metrics import offroad_points

# the default junction: 4 arms at 0/90/180/270 deg, 2 lanes of 3.5 m each way (road half width 7 m),
# mouth r0 = 15 m, arm end 75 m, roads drawn 10 m past it, sidewalks 3 m
DEFAULT = LayoutConfig()


@pytest.fixture(scope="module")
def default_layout():
    return Layout(DEFAULT)


def _brute(area: DrivableArea, p: np.ndarray) -> np.ndarray:
    """The definition, with no grid: in a road polygon or a sweep capsule, and in no sidewalk strip."""
    px, py = p[:, 0:1], p[:, 1:2]
    road = np.zeros(len(p), bool)
    for poly in area.polygons_in:
        road |= _inside(px, py, poly[None, :, 0], poly[None, :, 1])
    s = area.segments
    for i in range(0, len(s), 256):
        b = s[None, i:i + 256]
        road |= (_seg_dist(px, py, b[..., 0], b[..., 1], b[..., 2], b[..., 3]) <= area.radius[None, i:i + 256]).any(1)
    walk = np.zeros(len(p), bool)
    for poly in area.polygons_out:
        walk |= _inside(px, py, poly[None, :, 0], poly[None, :, 1])
    return road & ~walk


def test_hand_picked_points_of_the_default_junction(default_layout):
    pts = np.array([[0.0, 0.0],  # junction centre
                    [40.0, 5.25],  # east arm, inbound lane 1 (inbound lanes on the +n = north side)
                    [40.0, -6.9],  # east arm, just inside the south kerb
                    [40.0, 7.5],  # east arm, on the north sidewalk
                    [40.0, 20.0],  # between the east and north arms
                    [17.0, 17.0],  # the north-east corner
                    [84.0, 0.0],  # past the east arm's end, still drawn road (overrun)
                    [86.0, 0.0],  # past the drawn road
                    [0.0, -300.0],  # far away
                    [np.nan, 0.0], [np.inf, 0.0]])
    want = [True, True, True, False, False, False, True, False, False, False, False]
    np.testing.assert_array_equal(on_road(default_layout, pts), want)
    np.testing.assert_array_equal(_brute(drivable_area(default_layout), pts[:-2]), want[:-2])
    # the shape of the input is kept
    assert on_road(default_layout, pts[:8].reshape(2, 4, 2)).shape == (2, 4)


@pytest.mark.parametrize("seed", [0, 3, 7])
def test_grid_answers_exactly_as_the_definition(seed):
    cfg = DEFAULT if seed == 0 else sample_layout(np.random.default_rng(seed))
    area = DrivableArea(Layout(cfg))
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = area.bounds
    uniform = rng.uniform([x0 - 5, y0 - 5], [x1 + 5, y1 + 5], (4000, 2))
    # and points crowded around every boundary: jitter the shapes' own vertices and segment ends
    edges = np.concatenate([*area.polygons_in, *area.polygons_out, area.segments[:, :2]])
    near = edges[rng.integers(len(edges), size=4000)] + rng.normal(0, 0.5, (4000, 2))
    sweep = area.segments[:, :2][rng.integers(len(area.segments), size=4000)]
    ang = rng.uniform(0, 2 * np.pi, 4000)
    r = area.radius.max() * rng.uniform(0.8, 1.2, 4000)
    rim = sweep + r[:, None] * np.stack((np.cos(ang), np.sin(ang)), 1)
    p = np.concatenate((uniform, near, rim))
    got = area.contains(p)
    np.testing.assert_array_equal(got, _brute(area, p))
    assert 0.05 < got.mean() < 0.95  # both answers occur


def test_routes_are_on_road_and_shifted_routes_are_not():
    for seed in (0, 3, 7):
        cfg = DEFAULT if seed == 0 else sample_layout(np.random.default_rng(seed))
        lay = Layout(cfg)
        paths, shifted = [], []
        for p in range(len(lay.veh)):
            n = int(lay.veh.length[p] / lay.veh.ds)
            xy = lay.veh.xy[p, :n + 1]
            paths.append(xy[:: 4][:40])
            # 30 m to the right of the direction of travel, the route's whole length
            h = lay.veh.heading[p, :n + 1]
            shifted.append((xy + 30.0 * np.stack((np.sin(h), -np.cos(h)), 1))[:: 4][:40])
        m = min(len(x) for x in paths)
        assert not path_offroad(lay, np.stack([x[:m] for x in paths])).any()
        assert path_offroad(lay, np.stack([x[:m] for x in shifted])).all()


def test_a_path_that_cuts_a_corner_between_samples_is_off_road(default_layout):
    # east arm inbound to north arm outbound, in one straight 38 m jump over the north-east corner
    path = np.array([[[30.0, 3.5], [3.5, 30.0]]])
    assert on_road(default_layout, path[0]).all()
    assert path_offroad(default_layout, path)[0]
    # the same turn through the junction centre stays on the road
    assert not path_offroad(default_layout, np.array([[[30.0, 3.5], [0.0, 0.0], [3.5, 30.0]]]))[0]


def test_a_path_beyond_any_raster_is_judged_by_the_geometry(default_layout):
    # a target at the west arm's end, inbound (south side, heading east), 150 m straight through to the
    # east arm's end: on the road all the way, though far beyond the old 100 m-ahead evaluation window
    origin, heading = np.array([-74.0, -1.75]), 0.0
    world = np.stack((np.linspace(-72.0, 76.0, 12), np.full(12, -1.75)), 1)
    assert not path_offroad(default_layout, world[None])[0]
    local = world_to_target(world, origin, heading)
    assert local[-1, 1] == pytest.approx(150.0) and abs(local[-1, 0]) < 1e-9
    mask = Rasterizer(default_layout, RasterConfig(meters_per_pixel=0.5, ahead_m=100.0, behind_m=40.0,
                                                   side_m=70.0)).drivable_mask(origin, heading)
    assert offroad_points(local[None, None], mask[None], meters_per_pixel=0.5, ahead_m=100.0, side_m=70.0).any()
    # 12 m further the road ends
    assert path_offroad(default_layout, np.concatenate((world, [[88.0, -1.75]]))[None])[0]


@pytest.mark.parametrize("mpp", [0.5, 0.1])
def test_raster_mask_and_geometry_line_up_in_the_target_frame(mpp):
    lay = Layout(sample_layout(np.random.default_rng(11)))
    area = drivable_area(lay)
    cfg = RasterConfig(meters_per_pixel=mpp, ahead_m=40.0, behind_m=10.0, side_m=25.0)
    ras = Rasterizer(lay, cfg)
    rng = np.random.default_rng(1)
    for _ in range(3):
        route = int(rng.integers(len(lay.veh)))
        s = int(rng.integers(int(0.6 * lay.veh.length[route] / lay.veh.ds)))  # on the route, before its end
        origin, heading = lay.veh.xy[route, s], float(lay.veh.heading[route, s])
        mask = ras.drivable_mask(origin, heading) > 0
        row, col = np.mgrid[0:cfg.height, 0:cfg.width]
        local = np.stack((-cfg.side_m + (col + 0.5) * mpp, cfg.ahead_m - (row + 0.5) * mpp), -1)
        exact = area.contains(target_to_world(local, origin, heading))
        bad = exact != mask
        assert bad.mean() < 0.02 and exact.mean() > 0.1
        # every disagreement lies within the mask's rounding (1/8 m kerbs, nearest-pixel warp) of the edge
        tol = 0.125 + 0.5 * mpp * math.sqrt(2)
        p = target_to_world(local[bad], origin, heading)
        flips = np.zeros(len(p), bool)
        for a in np.linspace(0, 2 * np.pi, 16, endpoint=False):
            flips |= area.contains(p + tol * np.array([np.cos(a), np.sin(a)])) != exact[bad]
        assert flips.all()


def test_densify_spacing_and_ends():
    paths = np.array([[[0.0, 0.0], [0.0, 1.0], [0.35, 1.0], [0.35, 1.0]],
                      [[5.0, 5.0], [5.0, 5.0], [5.0, 5.0], [6.0, 5.0]]])
    pts, owner = densify_paths(paths, 0.1)
    for i in range(2):
        q = pts[owner == i]
        for sample in paths[i]:
            assert np.isclose(q, sample).all(1).any()  # every sample is checked
    first = pts[owner == 0]
    # the interpolated points come in path order, the last sample after them: all <= 0.1 m apart
    assert np.linalg.norm(np.diff(np.vstack((first[:-1], paths[0, -1:])), axis=0), axis=1).max() <= 0.1 + 1e-12
    assert len(first) == 10 + 4 + 1 + 1  # 1 m in 10 steps, 0.35 m in 4, the repeated sample, the end
    assert len(pts[owner == 1]) == 1 + 1 + 10 + 1
    with pytest.raises(ValueError, match="spacing_m"):
        densify_paths(paths, 0.0)
    with pytest.raises(ValueError, match="paths"):
        densify_paths(np.zeros((3, 2)), 0.1)


def test_cache_and_bad_inputs(default_layout):
    a = drivable_area(default_layout)
    assert drivable_area(default_layout) is a and drivable_area(DEFAULT) is a
    assert drivable_area(sample_layout(np.random.default_rng(5))) is not a
    with pytest.raises(ValueError, match="layout must be"):
        drivable_area("default")
    with pytest.raises(ValueError, match="points must have shape"):
        a.contains(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="paths must have shape"):
        a.path_offroad(np.zeros(2))
    with pytest.raises(ValueError, match="cell_m"):
        DrivableArea(default_layout, cell_m=0)
    # a non-finite sample makes its path off-road
    assert path_offroad(default_layout, np.array([[[0.0, 0.0], [np.nan, 1.0]], [[0.0, 0.0], [1.0, 0.0]]])).tolist() \
        == [True, False]
