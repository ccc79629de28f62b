"""The exact drivable area of a junction, and which points and paths leave it.

The drivable area of a :class:`~envs.layout.Layout` is the one its rasters draw, taken as exact
geometry instead of pixels::

    (junction polygon  U  arm road polygons  U  connector sweeps)  minus  the arm sidewalk strips

where a connector sweep is every point within ``width / 2`` of the sweep's centre polyline
(``layout.connector_sweeps``: round joins and ends, as ``cv2.polylines`` draws a thick line). The
raster's drivable mask converges to this set as its resolution grows; nothing outside the
layout's roads is drivable (an arm ends ``ROAD_OVERRUN_M`` past where agents leave it).

:class:`DrivableArea` answers point queries exactly (crossing-number point-in-polygon and
point-to-segment distances) at a cost close to a mask lookup: at construction every cell of a
``cell_m`` grid over the roads is classified, from the exact distance of its centre to each shape,
as wholly on the road, wholly off it, or on a boundary; only points in boundary cells are tested
against the few shapes whose boundary crosses their cell. :func:`path_offroad` checks paths
linearly interpolated at most ``spacing_m`` apart (0.1 m by default), so a path that cuts a corner
between its samples counts as leaving the road, as in the nuScenes devkit's densely interpolated
check. :func:`drivable_area` caches one instance per layout config.

All inputs are world-frame metres (x east, y north); convert target-frame predictions with
:func:`envs.geometry.target_to_world` first.
"""

from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np

from .config import LayoutConfig
from .layout import Layout, cached_layout

__all__ = ["DrivableArea", "drivable_area", "on_road", "path_offroad", "densify_paths", "DENSE_SPACING_M"]

#: largest spacing (m) between the points at which :func:`path_offroad` checks a path
DENSE_SPACING_M = 0.1
#: layouts whose :class:`DrivableArea` :func:`drivable_area` keeps (least recently used dropped)
CACHE_SIZE = 64
_CACHE: OrderedDict[LayoutConfig, DrivableArea] = OrderedDict()


def _points(points, name: str = "points") -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim < 1 or p.shape[-1] != 2:
        raise ValueError(f"{name} must have shape [..., 2] (world x, y in m), got {p.shape}")
    return p


def _seg_dist(px, py, ax, ay, bx, by) -> np.ndarray:
    """Distance from points (px, py) to segments a-b (all broadcast together)."""
    dx, dy = bx - ax, by - ay
    ll = dx * dx + dy * dy
    t = np.clip(((px - ax) * dx + (py - ay) * dy) / np.where(ll > 0, ll, 1.0), 0.0, 1.0)
    return np.hypot(px - ax - t * dx, py - ay - t * dy)


def _inside(px, py, vx, vy) -> np.ndarray:
    """Crossing-number point-in-polygon: points (px, py) ``[..., 1]`` against polygons whose
    vertices ``vx, vy`` ``[..., V]`` broadcast with them (padded by repeating the last vertex: a
    zero-length edge never crosses). Returns bool ``[...]``."""
    ux, uy = np.roll(vx, -1, -1), np.roll(vy, -1, -1)
    straddle = (vy > py) != (uy > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = vx + (py - vy) * (ux - vx) / (uy - vy)
    return (straddle & (px < xc)).sum(-1) % 2 == 1


class DrivableArea:
    """Exact on-road tests for one layout (see the module docstring for the area's definition).

    Arguments:
        layout: the junction (a :class:`~envs.layout.Layout`, or its :class:`~envs.config.LayoutConfig`).
        cell_m: side of the acceleration grid's cells (m); only the speed depends on it.

    Attributes: ``polygons_in`` (list of [V, 2] world polygons that add road), ``polygons_out``
    (the sidewalk strips that remove it), ``segments`` [S, 4] (x0, y0, x1, y1 of every connector
    sweep segment) with ``radius`` [S] (half the sweep width), and ``bounds`` (xmin, ymin, xmax,
    ymax) of the road: every point outside them is off-road.
    """

    def __init__(self, layout: Layout | LayoutConfig, cell_m: float = 0.5):
        if isinstance(layout, LayoutConfig):
            layout = cached_layout(layout)
        if not isinstance(layout, Layout):
            raise ValueError(f"layout must be an envs.layout.Layout or LayoutConfig, got {type(layout).__name__}")
        if not (isinstance(cell_m, (int, float)) and math.isfinite(cell_m) and cell_m > 0):
            raise ValueError(f"cell_m must be a positive number of metres, got {cell_m!r}")
        self.layout = layout
        self.polygons_in = [np.asarray(p, np.float64) for p in
                            [layout.junction_polygon()] + [layout.arm_road_polygon(a) for a in layout.arms]]
        self.polygons_out = [np.asarray(p, np.float64) for p in layout.sidewalk_strips()]
        segs, rad = [], []
        for centre, width in layout.connector_sweeps:
            c = np.asarray(centre, np.float64)
            segs.append(np.concatenate((c[:-1], c[1:]), 1))
            rad.append(np.full(len(c) - 1, 0.5 * float(width)))
        self.segments = np.concatenate(segs) if segs else np.zeros((0, 4))
        self.radius = np.concatenate(rad) if rad else np.zeros(0)
        self._build_grid(float(cell_m))

    # ------------------------------------------------------------------------------------------
    def _polys(self, polys: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Polygons padded to one vertex count (last vertex repeated): xs, ys [P, V]."""
        v = max(len(p) for p in polys)
        out = np.stack([np.vstack((p, np.repeat(p[-1:], v - len(p), 0))) for p in polys])
        return out[..., 0], out[..., 1]

    def _build_grid(self, cell: float) -> None:
        lo = np.min([p.min(0) for p in self.polygons_in] + ([self.segments[:, :2].min(0) - self.radius.max(),
                                                              self.segments[:, 2:].min(0) - self.radius.max()]
                                                             if len(self.segments) else []), 0)
        hi = np.max([p.max(0) for p in self.polygons_in] + ([self.segments[:, :2].max(0) + self.radius.max(),
                                                              self.segments[:, 2:].max(0) + self.radius.max()]
                                                             if len(self.segments) else []), 0)
        self.bounds = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
        self.cell = cell
        self._origin = lo - cell  # one spare cell on each side
        nx, ny = (np.ceil((hi - lo) / cell).astype(int) + 2).tolist()
        self._shape = (ny, nx)
        h = cell * math.sqrt(0.5)  # half the cell's diagonal: the disc around its centre that covers it
        ncell = nx * ny
        a_full = np.zeros(ncell, bool)
        b_full = np.zeros(ncell, bool)
        self._pin = self._polys(self.polygons_in)
        self._pout = self._polys(self.polygons_out)
        edges: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {"pin": [], "pout": [], "seg": []}

        def cells_near(xmin, ymin, xmax, ymax, pad):
            """Flat indices and centres of the cells whose centres lie in a padded box."""
            c0 = np.clip(np.floor((np.array([xmin, ymin]) - pad - self._origin) / cell).astype(int), 0, [nx, ny])
            c1 = np.clip(np.ceil((np.array([xmax, ymax]) + pad - self._origin) / cell).astype(int) + 1, 0, [nx, ny])
            ix, iy = np.meshgrid(np.arange(c0[0], c1[0]), np.arange(c0[1], c1[1]))
            ix, iy = ix.ravel(), iy.ravel()
            return iy * nx + ix, self._origin[0] + (ix + 0.5) * cell, self._origin[1] + (iy + 0.5) * cell

        for kind, polys, full in (("pin", self.polygons_in, a_full), ("pout", self.polygons_out, b_full)):
            for j, p in enumerate(polys):
                idx, cx, cy = cells_near(*p.min(0), *p.max(0), h)
                q = np.vstack((p, p[:1]))
                d = _seg_dist(cx[:, None], cy[:, None], q[:-1, 0], q[:-1, 1], q[1:, 0], q[1:, 1]).min(1)
                ins = _inside(cx[:, None], cy[:, None], p[None, :, 0], p[None, :, 1])
                full[idx[ins & (d > h)]] = True
                near = d <= h
                edges[kind].append((idx[near], np.full(int(near.sum()), j)))
        # connector sweeps: one capsule per segment, in blocks per connector (its bounding box)
        start = 0
        for centre, _ in self.layout.connector_sweeps:
            n = len(centre) - 1
            s, r = self.segments[start:start + n], self.radius[start:start + n]
            idx, cx, cy = cells_near(*np.minimum(s[:, :2], s[:, 2:]).min(0), *np.maximum(s[:, :2], s[:, 2:]).max(0),
                                     float(r.max()) + h)
            sd = _seg_dist(cx[:, None], cy[:, None], s[:, 0], s[:, 1], s[:, 2], s[:, 3]) - r  # [cells, n]
            a_full[idx[(sd < -h).any(1)]] = True
            ci, sj = np.nonzero(np.abs(sd) <= h)
            edges["seg"].append((idx[ci], sj + start))
            start += n

        # a cell is off if a sidewalk covers it or no road reaches it; on if a road covers it and no
        # sidewalk edge crosses it; otherwise its points are tested against the shapes crossing it
        cat = {k: (np.concatenate([e[0] for e in v]) if v else np.zeros(0, int),
                   np.concatenate([e[1] for e in v]) if v else np.zeros(0, int)) for k, v in edges.items()}
        a_edge = np.zeros(ncell, bool)
        a_edge[cat["pin"][0]] = True
        a_edge[cat["seg"][0]] = True
        b_edge = np.zeros(ncell, bool)
        b_edge[cat["pout"][0]] = True
        state = np.full(ncell, 2, np.int8)  # 0 off, 1 on, 2 boundary
        state[~a_full & ~a_edge] = 0
        state[a_full & ~b_edge] = 1
        state[b_full] = 0
        self._state = state
        self._a_full = a_full
        # per boundary cell, the shapes to test (CSR: records sorted by cell)
        self._csr = {}
        keep = state == 2
        for k, (ci, pj) in cat.items():
            if k != "pout":  # a cell a road covers needs no road shape tested
                m = keep[ci] & ~a_full[ci]
            else:
                m = keep[ci]
            ci, pj = ci[m], pj[m]
            order = np.argsort(ci, kind="stable")
            ptr = np.zeros(ncell + 1, np.int64)
            np.add.at(ptr, ci + 1, 1)
            self._csr[k] = (np.cumsum(ptr), pj[order])

    # ------------------------------------------------------------------------------------------
    def _cell_of(self, p: np.ndarray) -> np.ndarray:
        """Flat cell index of points [P, 2]; -1 outside the grid (or non-finite)."""
        ny, nx = self._shape
        g = (p - self._origin) * (1.0 / self.cell)
        gx, gy = g[:, 0], g[:, 1]
        ok = (gx >= 0) & (gx < nx) & (gy >= 0) & (gy < ny)  # False for NaN
        g[~ok] = 0.0
        g = g.astype(np.int64)  # truncation is floor here: g >= 0
        return np.where(ok, g[:, 1] * nx + g[:, 0], -1)

    def _any(self, kind: str, cells: np.ndarray, p: np.ndarray) -> np.ndarray:
        """For points p [P, 2] in boundary cells: does any shape of ``kind`` listed for its cell hold it."""
        ptr, rec = self._csr[kind]
        n = ptr[cells + 1] - ptr[cells]
        total = int(n.sum())
        if total == 0:
            return np.zeros(len(p), bool)
        owner = np.repeat(np.arange(len(p)), n)
        first = np.repeat(ptr[cells] - np.cumsum(n) + n, n)  # record offset of each pair's point
        j = rec[first + np.arange(total)]
        px, py = p[owner, 0], p[owner, 1]
        if kind == "seg":
            s = self.segments[j]
            hit = _seg_dist(px, py, s[:, 0], s[:, 1], s[:, 2], s[:, 3]) <= self.radius[j]
        else:
            vx, vy = self._pin if kind == "pin" else self._pout
            hit = _inside(px[:, None], py[:, None], vx[j], vy[j])
        return np.bincount(owner[hit], minlength=len(p)) > 0

    def contains(self, points) -> np.ndarray:
        """bool ``[...]``: is each world point ``[..., 2]`` on the drivable area (non-finite: no)."""
        p = _points(points)
        shape = p.shape[:-1]
        p = p.reshape(-1, 2)
        cells = self._cell_of(p)
        st = np.where(cells >= 0, self._state[np.maximum(cells, 0)], 0)
        out = st == 1
        b = np.flatnonzero(st == 2)
        if len(b):
            pb, cb = p[b], cells[b]
            road = self._a_full[cb] | self._any("pin", cb, pb) | self._any("seg", cb, pb)
            out[b] = road & ~self._any("pout", cb, pb)
        return out.reshape(shape)

    def path_offroad(self, paths, spacing_m: float = DENSE_SPACING_M) -> np.ndarray:
        """bool ``[...]``: does each world path ``[..., T, 2]`` leave the drivable area anywhere along
        its linear interpolation (checked at points at most ``spacing_m`` apart, both ends included)."""
        p = _points(paths, "paths")
        if p.ndim < 2 or p.shape[-2] < 1:
            raise ValueError(f"paths must have shape [..., T, 2] with T >= 1, got {p.shape}")
        shape = p.shape[:-2]
        p = p.reshape(-1, *p.shape[-2:])
        # a path with a sample off the road is off; only the others are interpolated (their segments
        # join on-road points, so they are no longer than the road is wide)
        off = ~self.contains(p).all(1)
        todo = np.flatnonzero(~off)
        if len(todo) and p.shape[1] > 1:
            pts, owner = densify_paths(p[todo], spacing_m)
            off[todo] = np.bincount(owner[~self.contains(pts)], minlength=len(todo)) > 0
        return off.reshape(shape)


def densify_paths(paths, spacing_m: float = DENSE_SPACING_M) -> tuple[np.ndarray, np.ndarray]:
    """Points along paths ``[N, T, 2]`` linearly interpolated at most ``spacing_m`` apart, with the
    index of the path each belongs to: (points [P, 2], owner [P]). Every sample is included; a
    segment of length L gets ``ceil(L / spacing_m)`` sub-steps. A non-finite sample makes its
    segments a single non-finite point (off-road wherever it is tested)."""
    p = _points(paths, "paths")
    if p.ndim != 3 or p.shape[1] < 1:
        raise ValueError(f"paths must have shape [N, T, 2] with T >= 1, got {p.shape}")
    if not (isinstance(spacing_m, (int, float)) and math.isfinite(spacing_m) and spacing_m > 0):
        raise ValueError(f"spacing_m must be a positive number of metres, got {spacing_m!r}")
    n, t = p.shape[:2]
    a, b = p[:, :-1].reshape(-1, 2), p[:, 1:].reshape(-1, 2)
    length = np.hypot(*(b - a).T)
    with np.errstate(invalid="ignore"):
        steps = np.where(np.isfinite(length), np.ceil(length / spacing_m), 1).astype(np.int64)
    steps = np.maximum(steps, 1)
    # each segment contributes its start and steps - 1 interior points; the paths' last samples follow
    seg = np.repeat(np.arange(len(a)), steps)
    frac = (np.arange(int(steps.sum())) - np.repeat(np.cumsum(steps) - steps, steps)) / steps[seg]
    inner = a[seg] + frac[:, None] * (b[seg] - a[seg])
    owner = np.concatenate((seg // max(t - 1, 1), np.arange(n))) if t > 1 else np.arange(n)
    pts = np.concatenate((inner, p[:, -1])) if t > 1 else p[:, 0]
    return pts, owner


def drivable_area(layout: Layout | LayoutConfig) -> DrivableArea:
    """The :class:`DrivableArea` of a layout, built once per layout config and cached (the
    ``CACHE_SIZE`` most recently used are kept)."""
    cfg = layout.config if isinstance(layout, Layout) else layout
    if not isinstance(cfg, LayoutConfig):
        raise ValueError(f"layout must be an envs.layout.Layout or LayoutConfig, got {type(layout).__name__}")
    area = _CACHE.get(cfg)
    if area is None:
        area = DrivableArea(layout)
        _CACHE[cfg] = area
        while len(_CACHE) > CACHE_SIZE:
            _CACHE.popitem(last=False)
    else:
        _CACHE.move_to_end(cfg)
    return area


def on_road(layout: Layout | LayoutConfig, points) -> np.ndarray:
    """bool ``[...]``: which world points ``[..., 2]`` lie on the layout's drivable area."""
    return drivable_area(layout).contains(points)


def path_offroad(layout: Layout | LayoutConfig, paths, spacing_m: float = DENSE_SPACING_M) -> np.ndarray:
    """bool ``[...]``: which world paths ``[..., T, 2]`` leave the layout's drivable area anywhere
    along their linear interpolation (see :meth:`DrivableArea.path_offroad`)."""
    return drivable_area(layout).path_offroad(paths, spacing_m)
