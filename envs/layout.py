"""Junction geometry and lane graph, built once per layout from a :class:`LayoutConfig`.

Arms radiate from the junction centre. Arm ``a`` has outward unit vector ``u`` and ``n`` (``u``
turned 90 degrees counter-clockwise). Traffic keeps right: inbound lanes lie on the ``+n`` side of
the arm axis, outbound lanes on the ``-n`` side, lane 0 nearest the axis. Each arm has a mouth at
``r0`` (where the junction area begins), a crosswalk over ``[r0, r0 + crosswalk_width]``, a stop
line just outside it, and its end at ``r_end`` where agents enter and leave.

Everything the simulation needs per step is precomputed here as flat arrays: the vehicle routes
(inbound lane + connector + outbound lane) sampled every ``VEH_DS`` metres, the pedestrian paths,
the crossings on each path, and per pair of routes where they share a lane (car following) or
cross (conflict zones).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from .config import MAX_VEHICLE_WIDTH_M, VEHICLE_CLASSES, LayoutConfig
from .geometry import chaikin, cubic_bezier, polyline_headings, resample_polyline, wrap_angle

__all__ = ["Arm", "Layout", "PathTable", "cached_layout", "sample_layout", "LEFT", "STRAIGHT", "RIGHT", "TURN_NAMES"]

LEFT, STRAIGHT, RIGHT = 0, 1, 2
TURN_NAMES = ("left", "straight", "right")
VEH_DS = 0.5
PED_DS = 0.25
EXTENSION_M = 40.0  # straight run past a path's end, so look-ahead never falls off the table
JAYWALK_FRACTIONS = (0.45, 0.75)
KERB_M = 0.8  # pedestrian paths meet the road this far outside its edge (room for their lateral offset)
MAX_VEHICLE_LENGTH_M = max(c[1] for c in VEHICLE_CLASSES)
#: roads and sidewalks are drawn this far past the arm ends, so a vehicle that is leaving (it
#: disappears once its rear passes the end) is on road over its whole length
ROAD_OVERRUN_M = MAX_VEHICLE_LENGTH_M + 1.5
#: sharpest connector curve: the longest vehicle (wheelbase 0.6 l, steering <= 0.6 rad) turns on a
#: radius of 7.5 m; connectors are kept at >= 9 m so the tracking controller has authority left
MAX_CONNECTOR_KAPPA = 1.0 / 9.0


def off_tracking(kappa) -> np.ndarray:
    """How far the corners of the longest vehicle swing outside its width on a curve of curvature
    ``kappa``: a box of length l centred on an arc of radius R sticks out by about l^2 / (8 R)."""
    return MAX_VEHICLE_LENGTH_M**2 * np.abs(kappa) / 8.0


@dataclass(frozen=True)
class Arm:
    index: int
    angle: float
    u: np.ndarray
    n: np.ndarray
    lanes: int
    half_width: float  # road half-width (lanes * lane width)
    r0: float  # mouth
    r_end: float

    def point(self, r: float, lateral: float) -> np.ndarray:
        return r * self.u + lateral * self.n


@dataclass
class PathTable:
    """Paths sampled every ``ds`` m, padded to a common length with a straight extension.

    ``xy`` [P, S, 2], ``heading`` [P, S], ``kappa`` [P, S] (signed curvature, 1/m), ``length`` [P]
    (arc length where the path ends; samples beyond are the extension).
    """

    xy: np.ndarray
    heading: np.ndarray
    kappa: np.ndarray
    length: np.ndarray
    ds: float

    @classmethod
    def build(cls, polylines: list[np.ndarray], ds: float, smooth_kappa: int = 5) -> PathTable:
        sampled, lengths = [], []
        for pl in polylines:
            pts, length = resample_polyline(pl, ds)
            d = pts[-1] - pts[-2]
            d = d / np.linalg.norm(d)
            ext = pts[-1] + np.arange(1, int(EXTENSION_M / ds) + 1)[:, None] * ds * d
            sampled.append(np.vstack((pts, ext)))
            lengths.append(length)
        S = max(len(p) for p in sampled)
        P = len(sampled)
        xy = np.zeros((P, S, 2))
        heading = np.zeros((P, S))
        kappa = np.zeros((P, S))
        for i, pts in enumerate(sampled):
            m = len(pts)
            xy[i, :m] = pts
            if m < S:  # continue the extension further
                d = pts[-1] - pts[-2]
                xy[i, m:] = pts[-1] + np.arange(1, S - m + 1)[:, None] * d
            h = polyline_headings(xy[i])
            heading[i] = h
            k = np.gradient(np.unwrap(h)) / ds
            if smooth_kappa > 1:
                k = np.convolve(k, np.ones(smooth_kappa) / smooth_kappa, mode="same")
            kappa[i] = k
        return cls(xy=xy, heading=heading, kappa=kappa, length=np.asarray(lengths), ds=ds)

    def __len__(self) -> int:
        return len(self.length)

    def index(self, s: np.ndarray) -> np.ndarray:
        return np.clip(np.rint(np.asarray(s) / self.ds).astype(np.intp), 0, self.xy.shape[1] - 1)


def _arm_mouths(cfg: LayoutConfig, half_widths: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Smallest mouth radius per arm so that neighbouring arms' roads and sidewalks do not overlap."""
    k = len(angles)
    r0 = half_widths.copy() * 0.5 + 2.0
    outer = half_widths + cfg.sidewalk_width_m
    for a in range(k):
        b = (a + 1) % k  # counter-clockwise neighbour
        ua = np.array([math.cos(angles[a]), math.sin(angles[a])])
        ub = np.array([math.cos(angles[b]), math.sin(angles[b])])
        na, nb = np.array([-ua[1], ua[0]]), np.array([-ub[1], ub[0]])
        # a's +n edge meets b's -n edge: t ua + Wa na = s ub - Wb nb
        A = np.column_stack((ua, -ub))
        rhs = -outer[b] * nb - outer[a] * na
        if abs(np.linalg.det(A)) < 1e-9:
            continue
        t, s = np.linalg.solve(A, rhs)
        if t > 0 and s > 0:
            r0[a] = max(r0[a], t + 1.0)
            r0[b] = max(r0[b], s + 1.0)
    return r0


class Layout:
    """Geometry, lane graph and precomputed interaction tables of one junction."""

    def __init__(self, config: LayoutConfig):
        self.config = cfg = config
        w = cfg.lane_width_m
        angles = np.radians(np.asarray(cfg.arm_angles_deg, dtype=np.float64))
        lanes = np.asarray(cfg.lanes, dtype=np.int64)
        half = lanes * w
        r0 = _arm_mouths(cfg, half, angles)
        # widen the junction until every connector is drivable by the longest vehicle: its tightest
        # curve must not be sharper than that vehicle's turning circle (with a margin)
        for _ in range(40):
            self._make_arms(angles, lanes, half, r0)
            self._build_connectors()
            if max(self._connector_kappa) <= MAX_CONNECTOR_KAPPA:
                break
            r0 = r0 + 1.0
        edge = max(a.half_width for a in self.arms) + cfg.sidewalk_width_m
        self.radius = max(a.r_end for a in self.arms) + edge + 5.0
        self.bounds = (-self.radius, -self.radius, self.radius, self.radius)  # xmin, ymin, xmax, ymax
        self.conflict_distance = min(w - 0.1, MAX_VEHICLE_WIDTH_M + 0.9)
        self._build_crossings()
        self._build_vehicle_routes()
        self._build_pair_tables()
        self._build_pedestrian_paths()
        self._build_major_road()

    def _make_arms(self, angles, lanes, half, r0) -> None:
        self.arms = []
        for i, ang in enumerate(angles):
            u = np.array([math.cos(ang), math.sin(ang)])
            self.arms.append(Arm(i, float(ang), u, np.array([-u[1], u[0]]), int(lanes[i]), float(half[i]),
                                 float(r0[i]), float(r0[i] + self.config.arm_length_m)))

    # ------------------------------------------------------------------------------------------
    # crossings: drawn crosswalks (one per arm) and unmarked mid-block places where jaywalkers cross
    def _build_crossings(self) -> None:
        cw = self.config.crosswalk_width_m
        arm, center, half, drawn = [], [], [], []
        for a in self.arms:
            arm.append(a.index), center.append(a.r0 + cw / 2), half.append(cw / 2), drawn.append(True)
        for a in self.arms:
            for f in JAYWALK_FRACTIONS:
                arm.append(a.index), center.append(a.r0 + cw + f * (a.r_end - a.r0 - cw)), half.append(1.0)
                drawn.append(False)
        self.cross_arm = np.asarray(arm)
        self.cross_center = np.asarray(center)
        self.cross_half = np.asarray(half)
        self.cross_drawn = np.asarray(drawn)
        self.cross_length = np.asarray([2 * self.arms[a].half_width for a in arm])

    def crossing_polygon(self, c: int) -> np.ndarray:
        a = self.arms[self.cross_arm[c]]
        r, h, W = self.cross_center[c], self.cross_half[c], a.half_width
        return np.array([a.point(r - h, -W), a.point(r + h, -W), a.point(r + h, W), a.point(r - h, W)])

    def _interval_on(self, xy: np.ndarray, c: int, lateral_pad: float, along_pad: float, upto: int):
        """First and last sample index of a path inside crossing ``c`` (or None)."""
        a = self.arms[self.cross_arm[c]]
        along = xy[:upto] @ a.u
        lat = xy[:upto] @ a.n
        inside = (np.abs(along - self.cross_center[c]) <= self.cross_half[c] + along_pad) & (
            np.abs(lat) <= a.half_width + lateral_pad
        )
        idx = np.flatnonzero(inside)
        if len(idx) == 0:
            return None
        return idx[0], idx[-1]

    # ------------------------------------------------------------------------------------------
    def _lane_line(self, arm: Arm, lane: int, inbound: bool) -> tuple[np.ndarray, np.ndarray]:
        off = (lane + 0.5) * self.config.lane_width_m
        if inbound:
            return arm.point(arm.r_end, off), arm.point(arm.r0, off)
        return arm.point(arm.r0, -off), arm.point(arm.r_end, -off)

    def _build_connectors(self) -> None:
        """Movements and their connector curves (cubic Beziers tangent to both lanes)."""
        self._movements, connectors, kappas = [], [], []
        for a in self.arms:
            h_in = wrap_angle(a.angle + math.pi)
            for b in self.arms:
                if b.index == a.index:
                    continue
                delta = float(wrap_angle(b.angle - h_in))
                turn = STRAIGHT if abs(delta) < math.radians(30) else (LEFT if delta > 0 else RIGHT)
                if turn == LEFT:
                    pairs = [(0, 0)]
                elif turn == RIGHT:
                    pairs = [(a.lanes - 1, b.lanes - 1)]
                else:
                    pairs = [(i, min(i, b.lanes - 1)) for i in range(a.lanes)]
                for i, j in pairs:
                    s_in, e_in = self._lane_line(a, i, True)
                    s_out, e_out = self._lane_line(b, j, False)
                    d0, d3 = -a.u, b.u
                    chord = float(np.linalg.norm(s_out - e_in))
                    theta = abs(delta)
                    if theta > 0.1:
                        radius = chord / (2 * math.sin(theta / 2))
                        k = (4.0 / 3.0) * math.tan(theta / 4) * radius
                    else:
                        k = chord / 3
                    n_pts = max(8, int(chord / 0.25))
                    conn = cubic_bezier(e_in, e_in + k * d0, s_out - k * d3, s_out, n_pts)
                    connectors.append(conn)
                    h = np.unwrap(polyline_headings(conn))
                    seg = np.linalg.norm(np.diff(conn, axis=0), axis=1)
                    kappas.append(float((np.abs(np.diff(h)) / np.maximum(seg, 1e-9)).max()))
                    self._movements.append((a.index, b.index, i, j, turn, s_in, e_in, s_out, e_out))
        self.connectors = connectors
        self._connector_kappa = kappas

    @staticmethod
    def _sweep(conn: np.ndarray, kappa_max: float, lane_w: float) -> tuple[np.ndarray, float]:
        """The band a connector needs as (centre polyline, width): a lane, widened on the outside
        of the turn by the longest vehicle's off-tracking (its corners swing out, never in)."""
        extra = float(off_tracking(kappa_max))
        h = polyline_headings(conn)
        turn = float(np.sign(wrap_angle(h[-1] - h[0])))  # +1 left turn: its outside is to the right
        normal_left = np.stack((-np.sin(h), np.cos(h)), axis=1)
        return conn - turn * (extra / 2) * normal_left, lane_w + extra

    def _build_vehicle_routes(self) -> None:
        cfg = self.config
        polylines, meta = [], []
        for (ai, bi, i, j, turn, s_in, e_in, s_out, e_out), conn in zip(self._movements, self.connectors, strict=True):
            line = np.vstack((np.linspace(s_in, e_in, 20)[:-1], conn, np.linspace(s_out, e_out, 20)[1:]))
            polylines.append(line)
            meta.append((ai, bi, i, j, turn))
        self.veh = PathTable.build(polylines, VEH_DS, smooth_kappa=5)
        connectors = self.connectors
        # drivable width of each connector: a lane plus the swept path of the longest vehicle
        self.connector_sweeps = [self._sweep(c, k, cfg.lane_width_m) for c, k in
                                 zip(self.connectors, self._connector_kappa, strict=True)]
        del connectors
        m = np.asarray(meta)
        self.route_entry_arm, self.route_exit_arm = m[:, 0], m[:, 1]
        self.route_entry_lane, self.route_exit_lane, self.route_turn = m[:, 2], m[:, 3], m[:, 4]
        ds = self.veh.ds
        P = len(meta)
        self.route_s_mouth_in = np.array([self.arms[a].r_end - self.arms[a].r0 for a in self.route_entry_arm])
        self.route_s_mouth_out = np.array(
            [self.veh.length[p] - (self.arms[m[p, 1]].r_end - self.arms[m[p, 1]].r0) for p in range(P)]
        )
        #: front bumper position of a vehicle waiting at the stop line
        self.route_s_stop = self.route_s_mouth_in - cfg.crosswalk_width_m - 1.0
        # crossings on each route: entry arm and exit arm crossings
        per = []
        for p in range(P):
            items = []
            upto = int(round(self.veh.length[p] / ds)) + 1
            for c in range(len(self.cross_arm)):
                if self.cross_arm[c] not in (m[p, 0], m[p, 1]):
                    continue
                iv = self._interval_on(self.veh.xy[p], c, lateral_pad=0.0, along_pad=0.5, upto=upto)
                if iv is not None:
                    items.append((c, iv[0] * ds, iv[1] * ds))
            per.append(sorted(items, key=lambda t: t[1]))
        K = max(1, max(len(x) for x in per))
        self.route_cross = np.full((P, K), -1, dtype=np.intp)
        self.route_cross_s0 = np.full((P, K), np.inf)
        self.route_cross_s1 = np.full((P, K), -np.inf)
        for p, items in enumerate(per):
            for k, (c, s0, s1) in enumerate(items):
                self.route_cross[p, k], self.route_cross_s0[p, k], self.route_cross_s1[p, k] = c, s0, s1
        # curve speed limit for a 1 m/s^2 lateral-acceleration budget, with braking look-ahead
        v = np.sqrt(1.0 / np.maximum(np.abs(self.veh.kappa), 1e-4))
        v = np.minimum(v, 40.0)
        brake = 1.0  # m/s^2 (scaled by the driver's budget at run time)
        for idx in range(v.shape[1] - 2, -1, -1):
            v[:, idx] = np.minimum(v[:, idx], np.sqrt(v[:, idx + 1] ** 2 + 2 * brake * ds))
        self.route_vcurve_ref = v

    # ------------------------------------------------------------------------------------------
    def _build_pair_tables(self) -> None:
        """Per ordered pair of routes (p, q), in p's arc length:

        * ``follow_lo/hi`` and ``follow_offset``: the stretch of p that q shares (same lane), and
          ``s_q - s_p`` there. A vehicle on q whose box overlaps that stretch can lead one on p.
        * ``zone_in/zone_out``: the stretch of p inside the junction closer than the conflict
          distance to q without being shared (paths that cross, or the approach to a merge).
        """
        P = len(self.veh)
        ds = self.veh.ds
        dc = self.conflict_distance
        lo = np.full((P, P), np.nan)
        hi = np.full((P, P), np.nan)
        off = np.zeros((P, P))
        zin = np.full((P, P), np.nan)
        zout = np.full((P, P), np.nan)
        i0 = np.floor(self.route_s_mouth_in / ds).astype(int)
        i1 = np.ceil(self.route_s_mouth_out / ds).astype(int)
        L = self.veh.length
        sweep = [off_tracking(self.veh.kappa[p, i0[p] : i1[p] + 1]) for p in range(P)]
        for p in range(P):
            seg_p = self.veh.xy[p, i0[p] : i1[p] + 1]
            for q in range(P):
                if p == q:
                    lo[p, q], hi[p, q] = 0.0, np.inf
                    continue
                same_in = (self.route_entry_arm[p] == self.route_entry_arm[q]) and (
                    self.route_entry_lane[p] == self.route_entry_lane[q])
                same_out = (self.route_exit_arm[p] == self.route_exit_arm[q]) and (
                    self.route_exit_lane[p] == self.route_exit_lane[q])
                seg_q = self.veh.xy[q, i0[q] : i1[q] + 1]
                d = np.sqrt(((seg_p[:, None, :] - seg_q[None, :, :]) ** 2).sum(-1))
                # widen by both routes' swept paths on curves (long vehicles off-track)
                close = (d <= dc + sweep[p][:, None] + sweep[q][None, :]).any(1)
                n = len(close)
                start, end = 0, n  # the unshared middle [start, end)
                if same_in:
                    k = np.argmax(~close) if (~close).any() else n
                    start = k
                    lo[p, q], hi[p, q], off[p, q] = 0.0, (i0[p] + k) * ds, 0.0
                if same_out:
                    far = np.flatnonzero(~close)
                    k = far[-1] + 1 if len(far) else 0
                    end = k
                    lo[p, q], hi[p, q], off[p, q] = (i0[p] + k) * ds, np.inf, L[q] - L[p]
                    if not same_in:  # approach to the merge: only one vehicle at a time
                        zin[p, q] = (i0[p] + max(k - 1, 0)) * ds
                        zout[p, q] = (i0[p] + k) * ds + 1.0
                mid = np.flatnonzero(close[start:end]) + start
                if len(mid):
                    a, b = (i0[p] + mid[0]) * ds, (i0[p] + mid[-1]) * ds
                    zin[p, q] = a if np.isnan(zin[p, q]) else min(zin[p, q], a)
                    zout[p, q] = b if np.isnan(zout[p, q]) else max(zout[p, q], b)
        self.follow_lo, self.follow_hi, self.follow_offset = lo, hi, off
        self.zone_in, self.zone_out = zin, zout
        self.conflict = ~np.isnan(zin) | ~np.isnan(zin.T)
        # make zones symmetric in existence: if q conflicts with p, p has a zone too
        for p in range(P):
            for q in range(P):
                if self.conflict[p, q] and np.isnan(zin[p, q]):
                    zin[p, q] = self.route_s_mouth_in[p]
                    zout[p, q] = self.route_s_mouth_out[p]

    # ------------------------------------------------------------------------------------------
    def _build_pedestrian_paths(self) -> None:
        cfg = self.config
        sw, cw = cfg.sidewalk_width_m, cfg.crosswalk_width_m
        k = len(self.arms)
        paths, crossing_of, jay = [], [], []

        def side_pt(a: Arm, r: float, side: int, frac: float = 0.5) -> np.ndarray:
            return a.point(r, side * (a.half_width + frac * sw))

        for a in self.arms:
            rc = a.r0 + cw / 2
            for side in (1, -1):
                start = side_pt(a, a.r_end - 1.0, side)
                near = side_pt(a, rc, side)
                # (A) cross this arm at its crosswalk, walk out on the far side
                paths.append([start, near, a.point(rc, side * (a.half_width + KERB_M)),
                              a.point(rc, -side * (a.half_width + KERB_M)), side_pt(a, rc, -side),
                              side_pt(a, a.r_end - 1.0, -side)])
                crossing_of.append(a.index), jay.append(False)
                # (B)/(C) round the corner to the neighbour on this side
                b = self.arms[(a.index + 1) % k] if side == 1 else self.arms[(a.index - 1) % k]
                rcb = b.r0 + cw / 2
                corner = [near, side_pt(a, a.r0, side, 0.75), side_pt(b, b.r0, -side, 0.75), side_pt(b, rcb, -side)]
                paths.append([start, *corner, side_pt(b, b.r_end - 1.0, -side)])
                crossing_of.append(-1), jay.append(False)
                paths.append([start, *corner, b.point(rcb, -side * (b.half_width + KERB_M)),
                              b.point(rcb, side * (b.half_width + KERB_M)), side_pt(b, rcb, side),
                              side_pt(b, b.r_end - 1.0, side)])
                crossing_of.append(b.index), jay.append(False)
                # jaywalkers: cross mid-block, walk back out
                for f_i in range(len(JAYWALK_FRACTIONS)):
                    c = k + len(JAYWALK_FRACTIONS) * a.index + f_i
                    rj = self.cross_center[c]
                    paths.append([start, side_pt(a, rj, side), a.point(rj, side * (a.half_width + KERB_M)),
                                  a.point(rj, -side * (a.half_width + KERB_M)), side_pt(a, rj, -side),
                                  side_pt(a, a.r_end - 1.0, -side)])
                    crossing_of.append(c), jay.append(True)
        smooth = [chaikin(np.asarray(p), 3) for p in paths]
        self.ped = PathTable.build(smooth, PED_DS, smooth_kappa=1)
        Q = len(paths)
        self.ped_jaywalk = np.asarray(jay)
        self.ped_cross = np.asarray(crossing_of, dtype=np.intp)
        self.ped_cross_s0 = np.full(Q, np.inf)
        self.ped_cross_s1 = np.full(Q, -np.inf)
        for q in range(Q):
            c = self.ped_cross[q]
            if c < 0:
                continue
            upto = int(round(self.ped.length[q] / PED_DS)) + 1
            iv = self._interval_on(self.ped.xy[q], c, lateral_pad=0.3, along_pad=1.5, upto=upto)
            assert iv is not None, "pedestrian crossing path misses its crossing"
            self.ped_cross_s0[q], self.ped_cross_s1[q] = iv[0] * PED_DS, iv[1] * PED_DS
        self.ped_entry_arm = np.repeat(np.arange(k), 2 * (3 + len(JAYWALK_FRACTIONS)))

    def _build_major_road(self) -> None:
        k = len(self.arms)
        if self.config.major_arms is not None:
            major = self.config.major_arms
        else:
            best, major = -1.0, (0, 1)
            for i in range(k):
                for j in range(i + 1, k):
                    d = abs(float(wrap_angle(self.arms[i].angle - self.arms[j].angle)))
                    if d > best:
                        best, major = d, (i, j)
        self.major_arms = tuple(major)
        is_major = np.isin(self.route_entry_arm, major)
        # priority rank: major straight/right 3, major left 2, minor right 1, minor other 0
        rank = np.where(is_major, np.where(self.route_turn == LEFT, 2, 3), np.where(self.route_turn == RIGHT, 1, 0))
        self.route_rank = rank
        self.route_major = is_major

    # ------------------------------------------------------------------------------------------
    # polygons for drawing (world frame)
    def junction_polygon(self) -> np.ndarray:
        pts = []
        for a in self.arms:
            pts += [a.point(a.r0, -a.half_width), a.point(a.r0, a.half_width)]
        return np.asarray(pts)

    def arm_road_polygon(self, a: Arm) -> np.ndarray:
        W = a.half_width
        r0, r1 = a.r0 - 0.5, a.r_end + ROAD_OVERRUN_M
        return np.array([a.point(r0, -W), a.point(r1, -W), a.point(r1, W), a.point(r0, W)])

    def sidewalk_strips(self) -> list[np.ndarray]:
        """The sidewalks along the arms (both sides, from the mouth out). They bound the drivable
        area: connector sweeps never reach over them."""
        sw = self.config.sidewalk_width_m
        polys = []
        for a in self.arms:
            W = a.half_width
            r1 = a.r_end + ROAD_OVERRUN_M
            for side in (1, -1):
                polys.append(np.array([a.point(a.r0, side * W), a.point(r1, side * W),
                                       a.point(r1, side * (W + sw)), a.point(a.r0, side * (W + sw))]))
        return polys

    def sidewalk_polygons(self) -> list[np.ndarray]:
        """The arm sidewalks and the corner walkways between neighbouring arms."""
        sw = self.config.sidewalk_width_m
        polys = self.sidewalk_strips()
        k = len(self.arms)
        for a in self.arms:
            W = a.half_width
            b = self.arms[(a.index + 1) % k]
            polys.append(np.array([a.point(a.r0, W), a.point(a.r0, W + sw),
                                   b.point(b.r0, -(b.half_width + sw)), b.point(b.r0, -b.half_width)]))
        return polys

    def stop_line(self, a: Arm) -> tuple[np.ndarray, np.ndarray]:
        r = a.r0 + self.config.crosswalk_width_m + 0.5
        return a.point(r, 0.0), a.point(r, a.half_width)

    def lane_centerlines(self) -> list[np.ndarray]:
        """Every lane and connector as a dense polyline in its direction of travel."""
        lines = []
        for a in self.arms:
            for i in range(a.lanes):
                for inbound in (True, False):
                    s, e = self._lane_line(a, i, inbound)
                    d = (e - s) / np.linalg.norm(e - s) * ROAD_OVERRUN_M  # on to the end of the drawn road
                    s, e = (s - d, e) if inbound else (s, e + d)
                    lines.append(np.linspace(s, e, 50))
        return lines + list(self.connectors)

    @property
    def routes_by_arm(self) -> list[np.ndarray]:
        return [np.flatnonzero(self.route_entry_arm == a.index) for a in self.arms]


@functools.lru_cache(maxsize=64)
def cached_layout(config: LayoutConfig) -> Layout:
    """The :class:`Layout` of ``config``, built once per process (a build takes 0.1-0.7 s; worlds,
    dataset generation and loaders meet the same few layouts again and again). Treat it as
    read-only: it is shared. The 64 most recent are kept (~1.2 MB each: the nuscenes preset's 56
    layouts fit)."""
    return Layout(config)


def sample_layout(rng: np.random.Generator, signalized: bool | None = None) -> LayoutConfig:
    """Draw a random junction: 3 or 4 arms at jittered angles, 1-3 lanes per arm, varied widths."""
    for _ in range(100):
        num_arms = int(rng.choice([3, 4], p=[0.35, 0.65]))
        if num_arms == 4:
            base = np.array([0.0, 90.0, 180.0, 270.0]) + rng.uniform(-20, 20, 4)
        else:
            base = np.array([0.0, 180.0 + rng.uniform(-8, 8), 90.0 + rng.uniform(-35, 35)])
        base = (base + rng.uniform(0, 360)) % 360
        srt = np.sort(base)
        gaps = np.diff(np.append(srt, srt[0] + 360))
        if gaps.min() >= 62 and gaps.max() <= 188:
            break
    main = int(rng.integers(1, 4))
    lanes = [int(min(3, max(1, main + rng.integers(-1, 1)))) for _ in range(num_arms)]
    lights = bool(rng.random() < 0.6) if signalized is None else signalized
    if not lights:
        # as on real roads, junctions of multi-lane arterials get signals; a priority junction's
        # major road has at most 2 lanes and its minor arms no more than the major road
        lanes = [min(x, 2) for x in lanes]
        # (arms are numbered by angle, and lanes_per_direction follows that numbering)
        pairs = LayoutConfig(num_arms=num_arms, arm_angles_deg=tuple(float(x) for x in base)).opposite_pairs
        if pairs:
            major = pairs[0]  # the pair Layout takes as the major road: the most nearly opposite
            top = max(lanes[m] for m in major)
            lanes = [x if i in major else min(x, top) for i, x in enumerate(lanes)]
    return LayoutConfig(
        num_arms=num_arms,
        arm_angles_deg=tuple(float(x) for x in base),
        lanes_per_direction=tuple(lanes),
        lane_width_m=float(rng.uniform(3.2, 3.8)),
        arm_length_m=float(rng.uniform(50, 70)),
        sidewalk_width_m=float(rng.uniform(2.5, 4.0)),
        crosswalk_width_m=float(rng.uniform(3.0, 4.5)),
        signalized=lights,
        speed_limit_mps=float(rng.uniform(9.0, 13.9)),
    )
