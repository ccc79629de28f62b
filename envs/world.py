"""The intersection world: scripted traffic and pedestrians on a pymunk space, state in flat arrays.

Slots ``0 .. V-1`` hold vehicles and ``V .. V+P-1`` pedestrians (``V = max_vehicles``,
``P = max_pedestrians``); ``active`` marks the live ones. Every agent is a kinematic pymunk body.
Three rates: every ``dt`` pymunk moves the bodies and detects contacts and one batch call reads the
poses back into the arrays; at ``control_hz`` the vehicle controller computes every slot's
velocity, handed to pymunk in one batch call; at ``decision_hz`` every driver and pedestrian
re-perceives the scene. The controller and the decision layer are small compiled loops over the
slots (numba: the same rules written with numpy took 25-60 small-array calls each, which made up
nearly all of a step's cost); there is no per-agent Python except spawning and despawning.

Behaviour:

* Vehicles follow routes (inbound lane -> connector -> outbound lane) with IDM longitudinal control
  and a curvature feed-forward plus heading/lateral feedback steering law on a kinematic bicycle.
  Leaders are vehicles on a shared stretch of lane (pair tables from :class:`envs.layout.Layout`).
* Junction access: the first vehicle of a queue, near its stop line, asks for the junction. It gets
  it when its signal allows (green, or yellow too close to stop) and, for a permitted left turn, an
  accepted gap in the oncoming traffic; or, without signals, when it has priority or an accepted
  gap (minor arms stop first); and no vehicle already granted on a crossing route is still inside
  the conflict zone. Simultaneous requests on crossing routes are resolved by priority. A grant not
  yet used is released when the light changes and the vehicle can still stop.
* Vehicles stop before any crossing that a pedestrian occupies; pedestrians step out only when
  their signal (if any) allows, their hesitation has passed and every vehicle that could reach the
  crossing can still stop comfortably.
"""

from __future__ import annotations

import bisect
import collections
import math
from typing import Any

import numba
import numpy as np
import pymunk
import pymunk.batch as pb

from .config import (
    DRIVER_STYLES,
    PEDESTRIAN,
    PEDESTRIAN_RADIUS_M,
    VEHICLE_CLASSES,
    LayoutConfig,
    WorldConfig,
)
from .geometry import world_to_target
from .layout import LEFT, Layout, cached_layout, sample_layout
from .raster import CHANNELS as RASTER_CHANNELS
from .signals import PED_WALK, VEH_GREEN, VEH_YELLOW, SignalPlan

__all__ = ["World", "STATE_FIELDS"]

STATE_FIELDS = ("x", "y", "v", "a", "yaw_rate")
COLL_VEHICLE, COLL_PEDESTRIAN = 1, 2
B_MAX = 8.0  # hard braking limit, m/s^2
STANDING_MPS = 0.5  # a vehicle slower than this is standing (traffic statistics)
MAX_WAITING_PER_LANE = 200  # arrivals beyond this many waiting to enter a lane are turned away (counted)
STEER_MAX = 0.6  # rad
PED_SAFE_DECEL = 2.5  # a pedestrian steps out only if approaching vehicles can stop at this decel


@numba.njit(cache=True, nogil=True)
def _vehicle_control(dt, elapsed, S, ds, tx, ty, tcos, tsin, theading, tkappa, tvcurve,
                     active, pos, heading, base, act_f, lead, lead_c, stop_c, s0, headway, idm_c, a_max, v_des,
                     sqrt_lat, k_head, steer_c, external, auto_steer, ext_accel, ext_steer,
                     s, lat_err, speed, accel, yaw_rate, rec):  # pragma: no cover  (compiled)
    """Per vehicle slot: project the pose on the route (arc length ``s``, lateral error), then IDM
    towards the nearer of the leader and the stop point, and curvature feed-forward plus heading
    and cross-track feedback steering on a kinematic bicycle; writes speed, acceleration, yaw rate
    and the pymunk velocity records. Route tables are flat ([route * S + sample]).

    A compiled loop: written with numpy it is ~45 small-array calls (~45 us) per control tick,
    the largest cost of a simulation step.
    """
    V = lead.shape[0]
    flat = np.empty(V, np.int64)
    for i in range(V):
        # progress: project the new pose near where the last command took the vehicle (clamped:
        # an external vehicle may leave its route, and then its projection is meaningless)
        k = int((s[i] + speed[i] * elapsed) / ds + 0.5)
        k = min(max(k, 0), S - 1)
        f = k + base[i]
        flat[i] = f
        dx, dy = pos[i, 0] - tx[f], pos[i, 1] - ty[f]
        c, sn = tcos[f], tsin[f]
        if active[i]:
            s[i] = k * ds + dx * c + dy * sn
        lat_err[i] = (dy * c - dx * sn) * act_f[i]
    two_pi = 2.0 * math.pi
    tan_max = math.tan(STEER_MAX)
    for i in range(V):
        f = flat[i]
        v = speed[i]
        j = lead[i]
        g_lead = s[j] - s[i] - lead_c[i]
        g_stop = stop_c[i] - s[i]
        if g_stop < g_lead:
            gap, v_lead = g_stop, 0.0
        else:
            gap, v_lead = g_lead, speed[j]
        s_star = s0[i] + max(0.0, v * (headway[i] + (v - v_lead) * idm_c[i]))
        inter = s_star / max(gap, 0.1)
        v0 = min(v_des[i], tvcurve[f] * sqrt_lat[i])
        r = v / v0
        r *= r
        acc = a_max[i] * (1.0 - r * r - inter * inter)
        acc = min(max(acc, -B_MAX), a_max[i])
        if external[i]:
            acc = ext_accel[i]
        v_new = max(v + acc * dt, 0.0)
        accel[i] = (v_new - v) / dt
        psi = heading[i] - theading[f]
        psi = (psi + math.pi) % two_pi - math.pi
        w = v * tkappa[f] - k_head[i] * psi - lat_err[i] / max(v, 1.0)
        w_lim = v_new * steer_c[i]
        w = min(max(w, -w_lim), w_lim)
        if external[i] and not auto_steer[i]:
            steer = min(max(ext_steer[i], -STEER_MAX), STEER_MAX)
            w = v_new * math.tan(steer) * steer_c[i] / tan_max
        speed[i] = v_new
        yaw_rate[i] = w
        h_mid = heading[i] + 0.5 * dt * w
        rec[i, 0] = v_new * math.cos(h_mid)
        rec[i, 1] = v_new * math.sin(h_mid)
        rec[i, 2] = w


@numba.njit(cache=True, nogil=True)
def _pedestrian_decide(dt, active, s, V, phase, hesitate, v_des, cross, kerb, s_end_cross, sig_arm, ped_sig,
                       length, speed, vc_id, vc_s0, vc_s1, walk_speed, s_hold, occupied):  # pragma: no cover
    """Pedestrians at their kerb step out when their signal (if any) allows, their hesitation has
    passed and every vehicle that could reach the crossing can still stop comfortably (or none is
    on it); on the far side they are done with it. Writes walking speeds, how far each may walk
    (the kerb until allowed) and which crossings are occupied. Pedestrian arrays are indexed
    0..P-1; ``s``, ``length`` and ``speed`` are the world's full arrays (pedestrians from ``V``)."""
    P = phase.shape[0]
    any_kerb = False
    for i in range(P):
        if phase[i] == 0 and s[V + i] >= kerb[i]:
            any_kerb = True
            break
    unsafe = np.zeros(occupied.shape[0], np.bool_)
    if any_kerb:
        # crossings that a vehicle could not stop for, looking one decision period ahead, or is on
        for j in range(vc_id.shape[0]):
            half = 0.5 * length[j]
            v = speed[j]
            reach = s[j] + half + v * v * (0.5 / PED_SAFE_DECEL) + v * (1.0 + dt)
            rear = s[j] - half
            for k in range(vc_id.shape[1]):
                if vc_s0[j, k] < reach and vc_s1[j, k] > rear:
                    unsafe[vc_id[j, k]] = True
    for i in range(P):
        walk = active[i]
        sg = ped_sig[sig_arm[i]]
        if phase[i] == 0 and s[V + i] >= kerb[i]:
            hesitate[i] -= dt
            if (sg == PED_WALK or sg == 0) and hesitate[i] <= 0 and not unsafe[cross[i]]:
                phase[i] = 1
            else:
                walk = False
        sp = v_des[i] if walk else 0.0
        if phase[i] == 1:
            if s[V + i] > s_end_cross[i]:
                phase[i] = 2
            else:
                occupied[cross[i]] = True
                if sg != PED_WALK and sg != 0:
                    sp *= 1.3  # hurry once the walk signal has ended
        walk_speed[i] = sp
        # until allowed onto its crossing a pedestrian goes no further than the kerb
        s_hold[i] = max(s[V + i], kerb[i]) if phase[i] == 0 else np.inf


@numba.njit(cache=True, nogil=True)
def _vehicle_decide(dt, signalized, veh_sig, active, s, speed, length, external, committed, stopped, wait_s,
                    b_comf, s0, gap_accept, lo, hi, off, conf, zin, zout, vc_id, vc_s0, occupied,
                    stopline, arm, major, rank, lead, lead_c, stop_c):  # pragma: no cover  (compiled)
    """Per vehicle slot: its leader (the nearest vehicle ahead whose box overlaps a stretch of lane
    the two routes share), its stop point (the nearest occupied crossing ahead, and the stop line
    until it holds the junction), and junction access: a vehicle near its stop line is granted the
    junction when its signal allows (green, or yellow too close to stop) or, without signals, when
    its route has priority or it has stopped, no granted vehicle on a crossing route is still in
    the conflict zone, no higher-priority vehicle on one arrives within its accepted gap, and no
    simultaneous request on a crossing route has precedence (priority, waiting time, slot). Only the
    head of a queue may ask (its leader, if any, holds the junction already), and at a signal a grant
    not yet used (the front still before the line) is released when the light stops allowing it and
    the vehicle can still stop. Priority ranks: the major road over the minor arms; at a signal,
    oncoming traffic over a permitted left turn, which may also clear at yellow after waiting."""
    V = lead.shape[0]
    INF = np.inf
    for i in range(V):
        best_j, best = i, INF
        for j in range(V):
            sj = s[j] - off[i, j]
            if sj >= lo[i, j] and sj <= hi[i, j] and sj > s[i] and sj < best:
                best, best_j = sj, j
        if best < INF:
            lead[i] = best_j
            lead_c[i] = off[i, best_j] + 0.5 * (length[best_j] + length[i])
        else:
            lead[i] = i
            lead_c[i] = -INF
    # junction access
    to_line = np.empty(V)
    sig_go = np.zeros(V, np.bool_)  # its signal lets it enter now (signalized only)
    decide = np.zeros(V, np.bool_)
    n_decide = 0
    for i in range(V):
        to_line[i] = stopline[i] - (s[i] + 0.5 * length[i])
        if active[i] and external[i] and to_line[i] < 0.0:
            committed[i] = True  # an external vehicle holds the junction once past its stop line
        if not active[i]:
            continue
        v = speed[i]
        if signalized:
            sg = veh_sig[arm[i]]
            can_stop = to_line[i] > v * v / (2.0 * b_comf[i]) - 0.5
            # permitted left turners (rank 0) that waited at the line for a gap may clear at yellow
            sig_go[i] = sg == VEH_GREEN or (sg == VEH_YELLOW and (not can_stop or (rank[i] == 0 and stopped[i])))
            if committed[i] and not external[i] and to_line[i] > 0.0 and not sig_go[i] and can_stop:
                committed[i] = False  # the light changed before it reached the line: stop after all
        if external[i]:
            continue
        if not committed[i] and to_line[i] < 15.0:
            if to_line[i] < 3.0 and v < 0.5:
                stopped[i] = True
            if v < 1.0:
                wait_s[i] += dt
            # only the first vehicle of a queue may take the junction: one that commits behind a
            # leader still waiting at the line would hold its conflict zones while it cannot move,
            # and two such vehicles on crossing routes lock each other out for good
            j = lead[i]
            head = j == i or committed[j]
            # look ahead by one decision period so a grant is never too late to use
            if head and to_line[i] < v * v / (2.0 * b_comf[i]) + 8.0 + v * dt:
                ok = sig_go[i] if signalized else (major[i] or stopped[i])
                if ok:
                    decide[i] = True
                    n_decide += 1
    if n_decide:
        cand = decide.copy()
        key = np.empty(V)
        for i in range(V):
            key[i] = wait_s[i] * 10.0 - i * 1e-3 + rank[i] * 1e6
            if not decide[i]:
                continue
            for j in range(V):
                if not conf[i, j]:
                    continue
                if committed[j] and s[j] - 0.5 * length[j] < zout[i, j]:
                    cand[i] = False  # j holds a conflict zone
                    break
                # yield to j if it has priority (the major road; at a signal, oncoming traffic
                # over a permitted left turn), may enter, and arrives within the accepted gap
                if not committed[j] and rank[j] > rank[i] and (sig_go[j] or not signalized):
                    t_zone = (zin[i, j] - (s[j] + 0.5 * length[j])) / max(speed[j], 0.5)
                    if t_zone > -1.0 and t_zone < gap_accept[i]:
                        cand[i] = False  # a vehicle with priority arrives within the accepted gap
                        break
        grant = np.zeros(V, np.bool_)
        for i in range(V):
            if cand[i]:
                grant[i] = True
                for j in range(V):
                    if conf[i, j] and cand[j] and key[j] > key[i]:
                        grant[i] = False
                        break
        for i in range(V):
            if grant[i]:
                committed[i] = True
    # stop points, in centre coordinates, aiming to halt 0.5 m short (IDM keeps s0 from an obstacle)
    for i in range(V):
        front = s[i] + 0.5 * length[i]
        stop_front = INF
        for k in range(vc_id.shape[1]):
            if occupied[vc_id[i, k]] and vc_s0[i, k] > front - 0.2:
                stop_front = min(stop_front, vc_s0[i, k])
        stop_front -= 1.0
        if not committed[i] and to_line[i] > -0.5:
            stop_front = min(stop_front, stopline[i])
        stop_c[i] = stop_front - 0.5 * length[i] + s0[i] - 0.5 if (active[i] and not external[i]) else INF


@numba.njit(cache=True, nogil=True)
def _pedestrian_control(dt, V, S, ds, px, py, nx, ny, ph, base, walk_speed, s_hold, offset, act_f,
                        s, pos, heading, speed, yaw_rate, rec):  # pragma: no cover  (compiled)
    """Pedestrian velocities for the next decision period ``dt``: straight to the point of their
    path (shifted by their lateral offset) they reach by then; paths are smooth, so the chord stays
    within centimetres of them. ``s`` then holds where each will be at the end of the period."""
    two_pi = 2.0 * math.pi
    for i in range(base.shape[0]):
        a = V + i
        s_new = min(s[a] + walk_speed[i] * dt, s_hold[i])
        f = min(int(s_new / ds + 0.5), S - 1) + base[i]
        g = act_f[i] / dt
        vx = (px[f] + offset[i] * nx[f] - pos[a, 0]) * g
        vy = (py[f] + offset[i] * ny[f] - pos[a, 1]) * g
        w = ((ph[f] - heading[a] + math.pi) % two_pi - math.pi) * g
        rec[a, 0], rec[a, 1], rec[a, 2] = vx, vy, w
        speed[a] = math.hypot(vx, vy)
        yaw_rate[a] = w
        s[a] = s_new


def _shapes_overlap(a: pymunk.Shape, b: pymunk.Shape) -> bool:
    """Exact overlap test of a box (vehicle) with a box or a circle (pedestrian), by separating axes."""

    def corners(sh):
        return [sh.body.local_to_world(v) for v in sh.get_vertices()]

    pa = corners(a)
    if isinstance(b, pymunk.Circle):
        c = b.body.position
        # distance from the circle's centre to the box, in the box's frame
        loc = a.body.world_to_local(c)
        vs = a.get_vertices()
        hx, hy = max(v.x for v in vs), max(v.y for v in vs)
        dx, dy = max(abs(loc.x) - hx, 0.0), max(abs(loc.y) - hy, 0.0)
        return dx * dx + dy * dy < b.radius * b.radius
    pb_ = corners(b)
    for poly in (pa, pb_):
        for k in range(2):
            e = poly[k + 1] - poly[k]
            n = (-e.y, e.x)
            sa = [p.x * n[0] + p.y * n[1] for p in pa]
            sb = [p.x * n[0] + p.y * n[1] for p in pb_]
            if max(sa) <= min(sb) or max(sb) <= min(sa):
                return False
    return True


class _FlatTable:
    """A :class:`PathTable` flattened to 1-D arrays indexed by ``path * S + sample``, as the
    compiled kernels read them."""

    def __init__(self, table, vcurve: np.ndarray | None = None):
        S = table.heading.shape[1]
        self.S, self.ds = S, table.ds
        self.x, self.y = table.xy[..., 0].reshape(-1).copy(), table.xy[..., 1].reshape(-1).copy()
        self.heading = table.heading.reshape(-1).copy()
        self.cos, self.sin = np.cos(self.heading), np.sin(self.heading)
        self.nx, self.ny = -self.sin, self.cos  # left normals
        # curvature averaged over the next ~2 m: the steering feed-forward looks a little ahead
        n = max(1, int(round(2.0 / table.ds)))
        k = np.cumsum(np.pad(table.kappa, ((0, 0), (0, n))), axis=1)
        self.kappa_ff = ((k[:, n:] - k[:, :-n]) / n).reshape(-1)
        self.vcurve = None if vcurve is None else vcurve.reshape(-1).copy()


class World:
    """A running intersection scenario. See the module docstring for the model.

    Parameters
    ----------
    config: a :class:`WorldConfig` (or a dict for :meth:`WorldConfig.from_dict`).
    seed: seed of the world's ``np.random.Generator``; :meth:`reset` may pass a new one.
    reserved_slots: vehicle slots that only external vehicles (:meth:`spawn_vehicle` with
        ``external=True``) may take: the scripted traffic never fills them.
    """

    def __init__(self, config: WorldConfig | dict[str, Any] | None = None, seed: int | None = None,
                 reserved_slots: int = 0):
        if config is None:
            config = WorldConfig()
        elif isinstance(config, dict):
            config = WorldConfig.from_dict(config)
        elif not isinstance(config, WorldConfig):
            raise TypeError(f"config must be a WorldConfig or a dict, got {type(config).__name__}")
        self.config = config
        tc = config.traffic
        self.V, self.P = tc.max_vehicles, tc.max_pedestrians
        self.A = self.V + self.P
        if not (isinstance(reserved_slots, int) and 0 <= reserved_slots <= self.V):
            raise ValueError(f"reserved_slots must be an integer in [0, max_vehicles = {self.V}], "
                             f"got {reserved_slots!r}")
        #: vehicle slots the scripted traffic leaves free for external (learning) vehicles, so that
        #: a busy junction can never take a learner's place
        self.reserved_slots = reserved_slots
        self.layout: Layout | None = None
        self._raster = None
        self._alloc()
        self._build_space()
        self.reset(seed=seed)

    # ------------------------------------------------------------------------------------------
    # allocation
    def _alloc(self) -> None:
        A, V = self.A, self.V
        f = np.float64
        self.pos = np.zeros((A, 2), f)
        self.heading = np.zeros(A, f)
        self.speed = np.zeros(A, f)
        self.accel = np.zeros(A, f)
        self.yaw_rate = np.zeros(A, f)
        self.length = np.zeros(A, f)
        self.width = np.zeros(A, f)
        self.cls = np.zeros(A, np.int8)
        self.cls[V:] = PEDESTRIAN
        self.active = np.zeros(A, bool)
        self.agent_id = np.full(A, -1, np.int64)
        self.path = np.zeros(A, np.intp)  # route (vehicles) or pedestrian path index
        self.s = np.zeros(A, f)  # arc length of the agent's centre along its path
        self.collided = np.zeros(A, bool)
        # vehicle behaviour parameters
        self.v_des = np.zeros(V, f)
        self.headway = np.ones(V, f)
        self.a_max = np.ones(V, f)
        self.b_comf = np.ones(V, f)
        self.s0 = np.ones(V, f)
        self.gap_accept = np.ones(V, f)
        self.lat_acc = np.ones(V, f)
        self.committed = np.zeros(V, bool)
        self.stopped_at_line = np.zeros(V, bool)
        self.wait_s = np.zeros(V, f)
        self.external = np.zeros(V, bool)  # controlled from outside (a learning agent)
        self._t_arrive = np.zeros(V, f)  # when the vehicle arrived (it may have waited to enter)
        self._t_free = np.zeros(V, f)  # its free-flow travel time from where it entered
        self._s_enter = np.zeros(V, f)  # where it entered its route
        self.ext_auto_steer = np.zeros(V, bool)  # external acceleration, scripted path-tracking steering
        self.ext_accel = np.zeros(V, f)
        self.ext_steer = np.zeros(V, f)
        self.lat_err = np.zeros(V, f)
        # pedestrians
        P = self.P
        self.ped_v_des = np.zeros(P, f)
        self.ped_offset = np.zeros(P, f)
        self.ped_phase = np.zeros(P, np.int8)  # 0 before its crossing, 1 on it, 2 past it
        self.ped_hesitate = np.zeros(P, f)
        self._ped_walk_speed = np.zeros(P, f)
        self._ped_s_hold = np.full(P, np.inf)
        self._ped_base = np.zeros(P, np.intp)
        self._ped_act_f = np.zeros(P, f)
        # cached by the decision layer / at spawn for the per-step controller
        self._lead = np.arange(V)
        self._lead_c = np.full(V, -np.inf)  # gap to leader = s[lead] - s - lead_c; -inf: none
        self._stop_c = np.full(V, np.inf)
        self._base = np.zeros(V, np.intp)
        self._idm_c = np.zeros(V, f)
        self._sqrt_lat = np.ones(V, f)
        self._k_head = np.zeros(V, f)
        self._steer_c = np.zeros(V, f)
        self._veh_act_f = np.zeros(V, f)
        self._s_end = np.full(A, np.inf)
        # slot-pair tables, refreshed for a slot when it spawns (routes change only then)
        # (separate contiguous [V, V] arrays: strided views of a [V, V, k] array are slower to use)
        self._lo_vv = np.full((V, V), np.inf)  # i may follow j if s_j - off <= hi and >= lo
        self._hi_vv = np.full((V, V), -np.inf)
        self._off_vv = np.zeros((V, V))
        self._zin_vv = np.full((V, V), np.nan)  # [i, j]: zone on j's route with respect to i's
        self._zout_vv = np.full((V, V), np.nan)
        self._conf_vv = np.zeros((V, V), bool)
        self._n_external = 0
        self._force_control = False
        self._any_contact = False
        # physics records
        self._vel_rec = np.zeros((A, 3), f)
        self._park = np.stack((-1.0e4 - 30.0 * np.arange(A), np.full(A, -1.0e4)), axis=1)

    def _build_space(self) -> None:
        self.space = pymunk.Space()
        self.bodies: list[pymunk.Body] = []
        self.shapes: list[pymunk.Shape] = []
        ped_filter = pymunk.ShapeFilter(group=1)  # pedestrians pass each other (no crowd model)
        for i in range(self.A):
            b = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            b.position = tuple(self._park[i])
            if i < self.V:
                sh = pymunk.Poly.create_box(b, VEHICLE_CLASSES[0][1:3])
                sh.collision_type = COLL_VEHICLE
            else:
                sh = pymunk.Circle(b, PEDESTRIAN_RADIUS_M)
                sh.collision_type = COLL_PEDESTRIAN
                sh.filter = ped_filter
            sh.slot = i
            self.space.add(b, sh)
            self.bodies.append(b)
            self.shapes.append(sh)
        self._shape_class = np.zeros(self.V, np.int8)
        # pre_solve runs every step while pymunk finds two shapes touching; a contact is recorded
        # once per touching spell (until separate), after an exact check (see _on_touch)
        for b in (COLL_VEHICLE, COLL_PEDESTRIAN):
            self.space.on_collision(COLL_VEHICLE, b, pre_solve=self._on_touch, separate=self._on_separate)
        self._touching: set[tuple[int, int]] = set()
        self._vel_flags = pb.BodyFields.VELOCITY | pb.BodyFields.ANGULAR_VELOCITY
        lay = pb.get_body_layout(self._vel_flags)
        assert lay[pb.BodyFields.VELOCITY] == (0, 2) and lay[pb.BodyFields.ANGULAR_VELOCITY] == (2, 1)
        self._vel_buf = pb.Buffer()
        self._vel_buf.set_float_buf(self._vel_rec)
        self._pose_flags = pb.BodyFields.POSITION | pb.BodyFields.ANGLE
        lay = pb.get_body_layout(self._pose_flags)
        assert lay[pb.BodyFields.ANGLE] == (0, 1) and lay[pb.BodyFields.POSITION] == (1, 2)
        self._pose_buf = pb.Buffer()
        ids = pb.Buffer()
        pb.get_space_bodies(self.space, pb.BodyFields.BODY_ID, ids)
        assert list(np.frombuffer(ids.int_buf(), dtype=np.uintp)) == [b.id for b in self.bodies]

    # pickling (vector-env workers, checkpoints): the pymunk space is rebuilt from the arrays
    _UNPICKLED = ("space", "bodies", "shapes", "_vel_buf", "_pose_buf", "_raster", "_hist_cache",
                  "_hist_key")

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k not in self._UNPICKLED}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._raster = None
        self._hist_key = None
        shape_class = self._shape_class.copy()
        self._build_space()
        for i in range(self.A):
            b = self.bodies[i]
            if i < self.V and shape_class[i] != 0:
                self._reshape(i, int(shape_class[i]))
            b.position = (float(self.pos[i, 0]), float(self.pos[i, 1]))
            b.angle = float(self.heading[i])
            b.velocity = (float(self._vel_rec[i, 0]), float(self._vel_rec[i, 1]))
            b.angular_velocity = float(self._vel_rec[i, 2])

    def _reshape(self, i: int, cls: int) -> None:
        """Give vehicle slot ``i`` the box of class ``cls``."""
        length, width = VEHICLE_CLASSES[cls][1:3]
        self.space.remove(self.shapes[i])
        sh = pymunk.Poly.create_box(self.bodies[i], (length, width))
        sh.collision_type = COLL_VEHICLE
        sh.slot = i
        self.space.add(sh)
        self.shapes[i] = sh
        self._shape_class[i] = cls

    def _on_touch(self, arbiter, space, data) -> None:
        a, b = arbiter.shapes
        ia, ib = a.slot, b.slot
        key = (int(self.agent_id[ia]), int(self.agent_id[ib]))
        if key in self._touching:
            return
        # Chipmunk's polygon test now and then reports a deep contact between two exactly parallel
        # boxes that are a metre apart (two cars standing side by side at a stop line): confirm it
        if not _shapes_overlap(a, b):
            return
        self._touching.add(key)
        self.collided[ia] = self.collided[ib] = True
        self._any_contact = True
        self.contacts.append((self.time + self.config.dt, key[0], key[1], ia, ib))

    def _on_separate(self, arbiter, space, data) -> None:
        a, b = arbiter.shapes
        self._touching.discard((int(self.agent_id[a.slot]), int(self.agent_id[b.slot])))

    # ------------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, layout: LayoutConfig | None = None) -> None:
        """Start a new scenario: new layout (if random or given), empty junction, then warm-up."""
        if seed is not None or not hasattr(self, "rng"):
            self.rng = np.random.default_rng(seed)
        cfg = self.config
        if layout is not None:
            lc = layout
        elif cfg.random_layout:
            lc = sample_layout(self.rng)
        else:
            lc = cfg.layout
        if self.layout is None or self.layout.config != lc:
            self.layout = cached_layout(lc)
            self._raster = None
            self._prepare_layout_arrays()
        L = self.layout
        crossing = float(L.cross_length[L.cross_drawn].max()) + 2.0
        self.signals = SignalPlan(L.config, crossing, offset_s=float(self.rng.uniform(0, 1e4)))
        self._raster_phase = None  # signal phase drawn in the rasterizer's layers
        self._decide_every = cfg.steps_per_decision
        self._decide_dt = cfg.steps_per_decision * cfg.dt
        self._control_every = cfg.steps_per_control
        self._control_dt = cfg.steps_per_control * cfg.dt
        self._progress_time = 0.0
        self._next_control = 0
        self._next_decide = 0
        k = len(L.arms)
        veh_rate = np.asarray(L.config.lanes) * (cfg.traffic.vehicle_demand_vphpl / 3600.0)
        if not L.config.signalized:
            veh_rate[~np.isin(np.arange(k), L.major_arms)] *= cfg.traffic.minor_road_demand_factor
        rates = np.concatenate((veh_rate,
                                np.full(k, cfg.traffic.pedestrian_rate_per_arm if self.P else 0.0)))
        self._arrival_p = 1.0 - np.exp(-rates * self._decide_dt)
        self.time = 0.0
        self.step_count = 0
        self._next_id = 0
        self._waiting: dict[int, collections.deque] = {int(x): collections.deque() for x in np.unique(self._route_lane)}
        self._n_waiting = 0
        self.traffic_counts = self._zero_counts()
        self.contacts: list[tuple] = []
        self._touching.clear()
        self.committed[:] = False
        for i in range(self.A):
            self._despawn(i)
        self.external[:] = False
        self._n_external = 0
        self.heading[:] = 0.0
        self.s[:] = 0.0
        H = cfg.history_len
        self.hist_xy = np.zeros((H, self.A, 2))
        self.hist_heading = np.zeros((H, self.A))
        self.hist_state = np.zeros((H, self.A, 3))  # v, a, yaw_rate
        self.hist_id = np.full((H, self.A), -1, np.int64)
        self.hist_time = np.full(H, -np.inf)
        self.hist_ptr = -1
        self.samples = 0
        self._hist_key = None
        self._veh_sig, self._ped_sig = self.signals.state(self.time)
        n_warm = int(round(cfg.traffic.warmup_s / cfg.dt))
        n_warm -= n_warm % cfg.steps_per_sample
        for _ in range(n_warm):
            self._step_once()
        self.contacts.clear()
        self.collided[:] = False
        self.traffic_counts = self._zero_counts()  # traffic is measured from the end of the warm-up

    def _zero_counts(self) -> dict[str, Any]:
        k = len(self.layout.arms)
        return {"trips": np.zeros((k, 3), np.int64), "delay_s": np.zeros((k, 3)), "arrivals": 0, "turned_away": 0,
                "vehicle_samples": 0, "standing_samples": 0, "samples": 0, "start_time": self.time}

    @property
    def waiting_vehicles(self) -> int:
        """Vehicles that arrived and wait beyond an arm end for room to enter."""
        return self._n_waiting

    def delay_so_far(self) -> np.ndarray:
        """Control delay accrued until now by every scripted vehicle that has not completed its route:
        those in the world (time since arrival less the free-flow time of the distance covered) and
        those waiting to enter (time since arrival). A saturated junction's completed trips alone
        would understate its delay: the vehicles stuck in its queues have not finished."""
        V = self.V
        out = [self.time - q[0] for lane in self._waiting.values() for q in lane]
        for i in np.flatnonzero(self.active[:V] & ~self.external):
            span = max(self._s_end[i] - self._s_enter[i], 1e-9)
            done = min(max((self.s[i] - self._s_enter[i]) / span, 0.0), 1.0)
            out.append((self.time - self._t_arrive[i]) - self._t_free[i] * done)
        return np.asarray(out, np.float64)

    def _prepare_layout_arrays(self) -> None:
        L = self.layout
        self._arm_routes = L.routes_by_arm
        self._arm_peds = [np.flatnonzero((L.ped_entry_arm == a.index) & ~L.ped_jaywalk) for a in L.arms]
        self._arm_jay = [np.flatnonzero((L.ped_entry_arm == a.index) & L.ped_jaywalk) for a in L.arms]
        # pair tables packed for one fancy-index per step
        self._pair = np.stack((L.follow_lo, L.follow_hi, L.follow_offset), axis=-1)
        self._zone = np.stack((L.zone_in, L.zone_out), axis=-1)
        self._n_cross = len(L.cross_arm)
        V, P = self.V, self.P
        K = L.route_cross.shape[1]
        self._vc_id = np.full((V, K), self._n_cross, np.intp)
        self._vc_s0 = np.full((V, K), np.inf)
        self._vc_s1 = np.full((V, K), -np.inf)
        self._v_stopline = np.zeros(V)
        self._v_lane = np.full(V, -1, np.intp)  # entry lane of each live vehicle (-1: free slot)
        self._route_lane = L.route_entry_arm * 4 + L.route_entry_lane
        self._v_arm = np.zeros(V, np.intp)
        self._v_major = np.zeros(V, bool)
        self._v_rank = np.zeros(V, np.int64)
        self._pc = np.full(P, self._n_cross, np.intp)
        self._pc_kerb = np.full(P, np.inf)
        self._pc_s1 = np.full(P, np.inf)
        self._pc_sigarm = np.full(P, len(L.arms), np.intp)
        self._ped_sig_ext = np.zeros(len(L.arms) + 1, np.uint8)
        self._no_cross = np.zeros(self._n_cross + 1, bool)
        self._signalized = L.config.signalized
        # priority ranks of the routes (higher goes first; a lower rank yields by gap acceptance):
        # the major road's at a priority junction; at a signal, permitted left turns (0: their arm
        # shares its phase with the opposite arm) yield to all other movements (1)
        if self._signalized:
            shared = np.array([len(g) > 1 for a in range(len(L.arms)) for g in L.config.phase_groups if a in g])
            self._route_rank = np.where((L.route_turn == LEFT) & shared[L.route_entry_arm], 0, 1)
        else:
            self._route_rank = L.route_rank
        self._occupied = self._no_cross
        self._cross_sig_arm = np.where(L.cross_drawn, L.cross_arm, -1)
        tc = self.config.traffic
        self._arm_route_cdf = []
        for routes in self._arm_routes:
            w = np.asarray(tc.turn_weights)[L.route_turn[routes]]
            if w.sum() <= 0:  # this arm offers none of the weighted turns: use its routes evenly
                w = np.ones(len(routes))
            self._arm_route_cdf.append((routes, list(np.cumsum(w) / w.sum())))
        self._class_cdf = list(np.cumsum(tc.class_mix) / sum(tc.class_mix))
        self._style_cdf = list(np.cumsum(tc.style_weights) / sum(tc.style_weights))
        self._tab = _FlatTable(L.veh, vcurve=L.route_vcurve_ref)
        self._ptab = _FlatTable(L.ped)

    def _park_body(self, i: int) -> None:
        b = self.bodies[i]
        b.position = tuple(self._park[i])
        b.angle = 0.0
        b.velocity = (0.0, 0.0)
        b.angular_velocity = 0.0
        self.pos[i] = self._park[i]
        self.heading[i] = 0.0
        self._vel_rec[i] = 0.0

    def _despawn(self, i: int) -> None:
        """Free slot ``i``; the controller then leaves it at rest (zero gains)."""
        self.active[i] = False
        self.agent_id[i] = -1
        self._hist_key = None  # cached histories hold this slot's validity
        self.speed[i] = self.accel[i] = self.yaw_rate[i] = 0.0
        self._s_end[i] = np.inf
        # a free slot still takes part in the table look-ups of the kernels (without bounds checks)
        # and of _refresh_pairs: point it at path 0, which every layout has, so that no index from
        # an earlier layout survives into the next one
        self.path[i] = 0
        self.s[i] = 0.0
        self._park_body(i)
        V = self.V
        if i < V:
            self._base[i] = 0
            self.cls[i] = 0
            self.a_max[i], self.v_des[i], self._k_head[i] = 0.0, 1.0, 0.0
            self._steer_c[i] = self._veh_act_f[i] = 0.0
            self.lat_err[i] = 0.0
            self._stop_c[i] = np.inf
            stale = self._lead == i
            self._lead[stale] = np.flatnonzero(stale)
            self._lead_c[stale] = -np.inf
            self._lo_vv[:, i] = np.inf
            self._conf_vv[:, i] = False
            self._conf_vv[i, :] = False
            self._vc_s0[i] = np.inf
            self._vc_s1[i] = -np.inf
            self._v_lane[i] = -1
            self.committed[i] = False
            if self.external[i]:
                self.external[i] = False
                self.ext_auto_steer[i] = False
                self._n_external -= 1
        else:
            self._ped_base[i - V] = 0
            self._ped_walk_speed[i - V] = 0.0
            self._ped_act_f[i - V] = 0.0
            self._ped_s_hold[i - V] = np.inf
            self.ped_phase[i - V] = 2

    # ------------------------------------------------------------------------------------------
    # spawning
    def _new_id(self) -> int:
        self._next_id += 1
        return self._next_id - 1

    def _arrivals(self) -> None:
        """Poisson arrivals at every arm end for one decision period (one random draw), then the
        vehicles waiting to enter (see :meth:`_enter_waiting`)."""
        u = self.rng.random(self._arrival_p.shape[0])
        hit = u < self._arrival_p
        if hit.any():
            k = len(self.layout.arms)
            for j in np.flatnonzero(hit):
                if j < k:
                    self._arrive_vehicle(int(j))
                else:
                    self._arrive_pedestrian(int(j - k))
        if self._n_waiting:
            self._enter_waiting()

    def _arrive_vehicle(self, a: int) -> None:
        u = self.rng.random(4).tolist()
        routes, cdf = self._arm_route_cdf[a]
        route = int(routes[min(bisect.bisect_right(cdf, u[0]), len(routes) - 1)])
        c = min(bisect.bisect_right(self._class_cdf, u[1]), 2)
        style = min(bisect.bisect_right(self._style_cdf, u[2]), 2)
        # desired-speed noise: uniform with standard deviation speed_noise
        noise = self.config.traffic.speed_noise * math.sqrt(3.0) * (2.0 * u[3] - 1.0)
        self.traffic_counts["arrivals"] += 1
        q = self._waiting[int(self._route_lane[route])]
        if len(q) >= MAX_WAITING_PER_LANE:
            self.traffic_counts["turned_away"] += 1
            return
        q.append((self.time, route, c, style, noise))
        self._n_waiting += 1

    def _enter_waiting(self) -> None:
        """Vehicles that arrived while their lane's entry was occupied (or every slot in use) wait
        beyond the arm end, first come first served per lane, and enter as soon as there is room;
        their wait counts in their control delay (the queue is part of the junction's)."""
        V = self.V
        if not self._scripted_room():
            return
        # the spawn's own first test, for every lane at once: is the entry clear?
        rear = np.where(self.active[:V], self.s[:V] - self.length[:V] * 0.5, np.inf)
        for lane, q in self._waiting.items():
            if not q:
                continue
            near = rear[self._v_lane == lane]
            if len(near) and near.min() < VEHICLE_CLASSES[q[0][2]][1] + 4.0:
                continue
            while q:
                t0, route, c, style, noise = q[0]
                i = self.spawn_vehicle(route, cls=c, style=style, speed_noise=noise)
                if i < 0:
                    break
                q.popleft()
                self._n_waiting -= 1
                self._t_arrive[i] = t0
                if not self._scripted_room():
                    return

    def spawn_vehicle(self, route: int, cls: int = 0, style: int = 1, speed_noise: float = 0.0,
                      s: float | None = None, speed: float | None = None, external: bool = False,
                      auto_steer: bool = False) -> int:
        """Place a vehicle on ``route`` (centre at arc length ``s``; default: the lane entry).

        ``external`` vehicles take their commands from :meth:`command` (a learning agent); with
        ``auto_steer`` only the acceleration is external and the path-tracking controller steers.
        Returns the slot, or -1 if the spot is occupied or every vehicle slot is in use."""
        L = self.layout
        length, width = VEHICLE_CLASSES[cls][1:3]
        s_c = length / 2 if s is None else float(s)
        if s is None:  # cheap test first: the entry of this lane must be clear
            rear = self.s[: self.V] - self.length[: self.V] * 0.5
            if (rear[self._v_lane == self._route_lane[route]] < length + 4.0).any():
                return -1
        free = np.flatnonzero(~self.active[: self.V])
        if len(free) == 0 or (not external and not self._scripted_room()):
            return -1
        # clear of every vehicle sharing this stretch of lane?
        act = np.flatnonzero(self.active[: self.V])
        v0 = L.config.speed_limit_mps * DRIVER_STYLES[list(DRIVER_STYLES)[style]][0] * (1 + speed_noise)
        v_init = v0 if speed is None else float(speed)
        lead, lead_c = None, -np.inf
        if len(act):
            pr = self.path[act]
            lo, hi, off = (self._pair[route, pr, k] for k in range(3))
            sj = self.s[act] - off
            shared = (sj + self.length[act] / 2 >= lo) & (sj - self.length[act] / 2 <= hi)
            gap = np.abs(sj - s_c) - (self.length[act] + length) / 2
            if np.any(shared & (gap < 4.0)):
                return -1
            ahead = shared & (sj > s_c)
            if np.any(ahead):
                j = np.argmin(np.where(ahead, sj, np.inf))
                safe_v = math.sqrt(max(0.0, 2.0 * 2.0 * max(gap[j] - 3.0, 0.0))) + self.speed[act[j]]
                v_init = min(v_init, safe_v)
                lead = int(act[j])
                lead_c = off[j] + (self.length[lead] + length) / 2
        i = int(free[0])
        name = list(DRIVER_STYLES)[style]
        fv, T, amax, bc, s0, gap_acc, alat = DRIVER_STYLES[name]
        # a pedestrian may already be on a crossing ahead: start able to stop for it
        cid, cs0 = L.route_cross[route], L.route_cross_s0[route]
        occ = self._occupied[np.where(cid >= 0, cid, self._n_cross)] & (cs0 > s_c + length / 2 - 0.2)
        stop_c = np.inf
        if occ.any():
            stop_front = float(cs0[occ].min()) - 1.0
            stop_c = stop_front - length / 2 + s0 - 0.5
            room = stop_front - (s_c + length / 2) - 1.0
            if room < 0.5:
                return -1
            v_init = min(v_init, math.sqrt(2.0 * 3.0 * room))
        self.v_des[i] = max(2.0, L.config.speed_limit_mps * fv * (1.0 + speed_noise))
        self.headway[i], self.a_max[i], self.b_comf[i], self.s0[i] = T, amax, bc, s0
        self.gap_accept[i], self.lat_acc[i] = gap_acc, alat
        self.committed[i] = False
        self.stopped_at_line[i] = False
        self.wait_s[i] = 0.0
        self.external[i] = external
        self.ext_auto_steer[i] = external and auto_steer
        self._n_external += int(external)
        self.ext_accel[i] = self.ext_steer[i] = 0.0
        self._set_agent(i, route, s_c, max(0.0, v_init), cls, length, width)
        self._refresh_pairs(i, route)
        self._lead[i] = i if lead is None else lead
        self._lead_c[i] = lead_c
        self._stop_c[i] = stop_c
        self._base[i] = route * self._tab.S
        self._idm_c[i] = 1.0 / (2.0 * math.sqrt(amax * bc))
        self._sqrt_lat[i] = math.sqrt(alat)
        self._k_head[i] = 2.0
        self._steer_c[i] = math.tan(STEER_MAX) / (0.6 * length)
        self._veh_act_f[i] = 1.0
        self._s_end[i] = L.veh.length[route] + length / 2
        self._t_arrive[i] = self.time
        self._t_free[i] = self._free_flow_time(i, route, s_c)
        self._s_enter[i] = s_c
        if self._shape_class[i] != cls:
            self._reshape(i, cls)
        return i

    def _scripted_room(self) -> bool:
        """Is there a free vehicle slot the scripted traffic may take (beyond the reserved ones
        that no external vehicle holds)?"""
        n_free = self.V - int(np.count_nonzero(self.active[: self.V]))
        return n_free > max(self.reserved_slots - self._n_external, 0)

    def command(self, slot: int, accel: float, steer: float = 0.0) -> None:
        """Set an external vehicle's acceleration (m/s^2) and steering angle (rad, clipped to
        +-0.6); applied from the next physics step on."""
        if not (0 <= slot < self.V) or not self.external[slot] or not self.active[slot]:
            raise ValueError(f"slot {slot} is not an active external vehicle")
        self.ext_accel[slot] = accel
        self.ext_steer[slot] = steer
        self._force_control = True

    def release(self, slot: int) -> None:
        """Hand an external vehicle to the scripted driver model (the traffic's own decisions,
        gap acceptance and control from now on): the rule-based ego of the RL baselines."""
        if not (0 <= slot < self.V) or not self.active[slot] or not self.external[slot]:
            raise ValueError(f"slot {slot} is not an active external vehicle")
        self.external[slot] = False
        self.ext_auto_steer[slot] = False
        self._n_external -= 1
        self.ext_accel[slot] = self.ext_steer[slot] = 0.0

    def remove(self, slot: int) -> None:
        """Take an agent out of the world (its slot becomes free)."""
        if not (0 <= slot < self.A) or not self.active[slot]:
            raise ValueError(f"slot {slot} is not an active agent")
        self._despawn(int(slot))

    def _refresh_pairs(self, i: int, route: int) -> None:
        """Slot-pair and per-slot route tables for a vehicle that just took slot ``i``."""
        V, L = self.V, self.layout
        p = self.path[:V]
        act = self.active[:V]
        half = self.length[:V] * 0.5
        row = self._pair[route, p]  # i follows j
        col = self._pair[p, route]  # j follows i
        self._lo_vv[i] = np.where(act, row[:, 0] - half, np.inf)
        self._hi_vv[i] = row[:, 1] + half
        self._off_vv[i] = row[:, 2]
        self._lo_vv[:, i] = col[:, 0] - half[i]
        self._hi_vv[:, i] = col[:, 1] + half[i]
        self._off_vv[:, i] = col[:, 2]
        self._lo_vv[i, i] = np.inf
        zr, zc = self._zone[p, route], self._zone[route, p]
        self._zin_vv[i], self._zout_vv[i] = zr[:, 0], zr[:, 1]
        self._zin_vv[:, i], self._zout_vv[:, i] = zc[:, 0], zc[:, 1]
        self._conf_vv[i] = L.conflict[route, p] & act
        self._conf_vv[:, i] = L.conflict[p, route] & act
        self._conf_vv[i, i] = False
        K = L.route_cross.shape[1]
        cid = L.route_cross[route]
        self._vc_id[i, :K] = np.where(cid >= 0, cid, self._n_cross)
        self._vc_s0[i, :K] = L.route_cross_s0[route]
        self._vc_s1[i, :K] = L.route_cross_s1[route] + 0.5
        self._v_stopline[i] = L.route_s_stop[route]
        self._v_lane[i] = self._route_lane[route]
        self._v_arm[i] = L.route_entry_arm[route]
        self._v_major[i] = L.route_major[route]
        self._v_rank[i] = self._route_rank[route]

    def _set_agent(self, i, path, s, v, cls, length, width) -> None:
        table = self.layout.veh if i < self.V else self.layout.ped
        k = table.index(s)
        self.path[i], self.s[i] = path, s
        self.pos[i] = table.xy[path, k]
        self.heading[i] = table.heading[path, k]
        if i >= self.V:
            h = self.heading[i]
            self.pos[i] += self.ped_offset[i - self.V] * np.array([-math.sin(h), math.cos(h)])
        self.speed[i], self.accel[i], self.yaw_rate[i] = v, 0.0, 0.0
        self.cls[i], self.length[i], self.width[i] = cls, length, width
        self.active[i] = True
        self.agent_id[i] = self._new_id()
        if i < self.V:
            self.lat_err[i] = 0.0
        b = self.bodies[i]
        b.position = (float(self.pos[i, 0]), float(self.pos[i, 1]))
        b.angle = float(self.heading[i])

    def _arrive_pedestrian(self, a: int) -> None:
        tc, rng = self.config.traffic, self.rng
        u = rng.random(5)
        options = self._arm_jay[a] if u[0] < tc.jaywalk_probability else self._arm_peds[a]
        q = int(options[int(u[1] * len(options))])
        lo, hi = tc.pedestrian_speed_range_mps
        h0, h1 = tc.hesitation_range_s
        self.spawn_pedestrian(q, lo + (hi - lo) * u[2], h0 + (h1 - h0) * u[3], -0.5 + 1.0 * u[4])

    def spawn_pedestrian(self, path: int, speed: float, hesitation_s: float = 0.0, offset_m: float = 0.0) -> int:
        """Place a pedestrian at the start of pedestrian path ``path``; -1 if no slot is free or
        another pedestrian stands on the spot."""
        V = self.V
        free = np.flatnonzero(~self.active[V:])
        if len(free) == 0:
            return -1
        same = self.active[V:] & (self.path[V:] == path) & (self.s[V:] < 1.2)
        if same.any():
            return -1
        i = int(free[0])
        j = V + i
        self.ped_v_des[i], self.ped_hesitate[i], self.ped_offset[i] = speed, hesitation_s, offset_m
        L = self.layout
        c = int(L.ped_cross[path])
        self.ped_phase[i] = 0 if c >= 0 else 2
        self._pc[i] = c if c >= 0 else self._n_cross
        self._pc_kerb[i] = L.ped_cross_s0[path] - 0.6
        self._pc_s1[i] = L.ped_cross_s1[path] + 0.3
        self._pc_sigarm[i] = L.cross_arm[c] if (c >= 0 and L.cross_drawn[c]) else len(L.arms)
        r = PEDESTRIAN_RADIUS_M
        self._set_agent(j, path, 0.0, speed, PEDESTRIAN, 2 * r, 2 * r)
        self._ped_base[i] = path * self._ptab.S
        self._ped_walk_speed[i] = speed
        self._ped_s_hold[i] = np.inf
        self._ped_act_f[i] = 1.0
        self._s_end[j] = self.layout.ped.length[path]
        return j

    # ------------------------------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps of ``config.dt``."""
        for _ in range(int(n)):
            self._step_once()

    def _step_once(self) -> None:
        cfg = self.config
        k = self.step_count
        control = self._force_control or k >= self._next_control
        if k >= self._next_decide:
            self._decide()
            self._next_decide = k + self._decide_every
            control = True
        if control:
            # commands hold for one control period; a new external command (or a new decision)
            # starts a period at once
            self._control(self._control_dt)
            self._next_control = k + self._control_every
            self._force_control = False
            # arc lengths only change here: agents past their path's end leave
            done = self.s > self._s_end
            if done.any():
                for i in np.flatnonzero(done):
                    if i < self.V and not self.external[i]:
                        self._count_trip(int(i))
                    self._despawn(int(i))
            pb.set_space_bodies(self.space, self._vel_flags, self._vel_buf)
        # pymunk keeps a kinematic body's velocity until it is set again
        if self._any_contact:
            self.collided[:] = False
            self._any_contact = False
        self.space.step(cfg.dt)
        self._pose_buf.clear()
        pb.get_space_bodies(self.space, self._pose_flags, self._pose_buf)
        poses = np.frombuffer(self._pose_buf.float_buf(), dtype=np.float64).reshape(self.A, 3)
        self.pos[:] = poses[:, 1:3]
        self.heading[:] = poses[:, 0]
        self.time += cfg.dt
        self.step_count = k + 1
        if self.step_count % cfg.steps_per_sample == 0:
            self._record_sample()

    def _count_trip(self, i: int) -> None:
        """A scripted vehicle completed its route: add its control delay (travel time from its
        arrival, waiting beyond the arm end included, less its free-flow time) to the counters."""
        L, c = self.layout, self.traffic_counts
        r = int(self.path[i])
        a, t = int(L.route_entry_arm[r]), int(L.route_turn[r])
        c["trips"][a, t] += 1
        c["delay_s"][a, t] += (self.time - self._t_arrive[i]) - self._t_free[i]

    def _free_flow_time(self, i: int, route: int, s_from: float) -> float:
        """Seconds vehicle ``i`` needs from ``s_from`` to the end of ``route`` at its desired speed,
        slowed only by the curves (its lateral-acceleration budget): the HCM free-flow reference."""
        t = self._tab
        k0 = min(int(s_from / t.ds), t.S - 1)
        k1 = min(int(math.ceil(self._s_end[i] / t.ds)), t.S)
        vc = t.vcurve[route * t.S + k0 : route * t.S + k1]
        return float(np.sum(t.ds / np.minimum(self.v_des[i], vc * self._sqrt_lat[i])))

    # ------------------------------------------------------------------------------------------
    # decision layer: leaders, stop points, junction access, pedestrians stepping out, arrivals
    def _decide(self) -> None:
        self._veh_sig, self._ped_sig = self.signals.state(self.time)
        self._ped_sig_ext[:-1] = self._ped_sig
        occupied = self._pedestrians_decide()
        self._occupied = occupied
        self._vehicles_decide(occupied)
        self._arrivals()
        if self.P:
            self._ped_control(self._decide_dt)

    def _pedestrians_decide(self) -> np.ndarray:
        """Which pedestrians walk, and which crossings they occupy (bool [C + 1]; the last entry
        stands for "no crossing"). See :func:`_pedestrian_decide`."""
        V = self.V
        occupied = np.zeros(self._n_cross + 1, np.bool_)
        _pedestrian_decide(
            self._decide_dt, self.active[V:], self.s, V, self.ped_phase, self.ped_hesitate, self.ped_v_des,
            self._pc, self._pc_kerb, self._pc_s1, self._pc_sigarm, self._ped_sig_ext,
            self.length, self.speed, self._vc_id, self._vc_s0, self._vc_s1,
            self._ped_walk_speed, self._ped_s_hold, occupied)
        return occupied

    def _vehicles_decide(self, occupied: np.ndarray) -> None:
        """Leaders, stop points and junction access for every vehicle slot (:func:`_vehicle_decide`)."""
        V = self.V
        sig = self._veh_sig if self._signalized else np.zeros(len(self.layout.arms), np.uint8)
        _vehicle_decide(
            self._decide_dt, self._signalized, sig, self.active[:V], self.s, self.speed, self.length,
            self.external, self.committed, self.stopped_at_line, self.wait_s, self.b_comf, self.s0,
            self.gap_accept, self._lo_vv, self._hi_vv, self._off_vv, self._conf_vv, self._zin_vv, self._zout_vv,
            self._vc_id, self._vc_s0, occupied, self._v_stopline, self._v_arm, self._v_major, self._v_rank,
            self._lead, self._lead_c, self._stop_c)

    # ------------------------------------------------------------------------------------------
    # control layer: every physics step, a fixed short sequence of array operations
    def _control(self, dt: float) -> None:
        """Commands for the next control period ``dt``: IDM and steering for every vehicle slot
        (:func:`_vehicle_control`). Free slots have zero gains and speed, so they get zero commands."""
        V = self.V
        t = self._tab
        elapsed = self.time - self._progress_time
        self._progress_time = self.time
        _vehicle_control(
            dt, elapsed, t.S, t.ds, t.x, t.y, t.cos, t.sin, t.heading, t.kappa_ff, t.vcurve,
            self.active[:V], self.pos, self.heading, self._base, self._veh_act_f,
            self._lead, self._lead_c, self._stop_c, self.s0, self.headway, self._idm_c, self.a_max, self.v_des,
            self._sqrt_lat, self._k_head, self._steer_c, self.external, self.ext_auto_steer, self.ext_accel,
            self.ext_steer, self.s, self.lat_err, self.speed, self.accel, self.yaw_rate, self._vel_rec)

    def _ped_control(self, dt: float) -> None:
        """Pedestrian velocities for the next decision period ``dt`` (:func:`_pedestrian_control`)."""
        pt = self._ptab
        _pedestrian_control(dt, self.V, pt.S, pt.ds, pt.x, pt.y, pt.nx, pt.ny, pt.heading, self._ped_base,
                            self._ped_walk_speed, self._ped_s_hold, self.ped_offset, self._ped_act_f,
                            self.s, self.pos, self.heading, self.speed, self.yaw_rate, self._vel_rec)

    # ------------------------------------------------------------------------------------------
    # histories
    def _record_sample(self) -> None:
        V, c = self.V, self.traffic_counts
        scripted = self.active[:V] & ~self.external
        c["vehicle_samples"] += int(scripted.sum())
        c["standing_samples"] += int((scripted & (self.speed[:V] < STANDING_MPS)).sum())
        c["samples"] += 1
        H = self.hist_xy.shape[0]
        self.hist_ptr = k = (self.hist_ptr + 1) % H
        self.hist_xy[k] = self.pos
        self.hist_heading[k] = self.heading
        st = self.hist_state[k]
        st[:, 0], st[:, 1], st[:, 2] = self.speed, self.accel, self.yaw_rate
        self.hist_id[k] = np.where(self.active, self.agent_id, -1)
        self.hist_time[k] = self.time
        self.samples += 1

    def _hist_order(self) -> np.ndarray:
        """Ring-buffer indices from oldest to newest sample."""
        H = self.hist_xy.shape[0]
        return (self.hist_ptr + 1 + np.arange(H)) % H

    def history_world(self) -> dict[str, np.ndarray]:
        """All slots' histories in the world frame, oldest first: ``xy`` [T, A, 2], ``heading``
        [T, A], ``state`` [T, A, 3] (v, a, yaw_rate), ``valid`` [T, A] (the slot held its current
        agent at that sample), ``time`` [T]. Computed once per sample (treat as read-only)."""
        key = (self.samples, self.step_count)
        if self._hist_key != key:
            o = self._hist_order()
            valid = (self.hist_id[o] == self.agent_id[None, :]) & self.active[None, :]
            self._hist_cache = {"xy": self.hist_xy[o], "heading": self.hist_heading[o],
                                "state": self.hist_state[o], "valid": valid, "time": self.hist_time[o]}
            self._hist_key = key
        return self._hist_cache

    def target_pose(self, slot: int) -> tuple[np.ndarray, float]:
        """Pose of ``slot`` at the latest 2 Hz sample: the origin of its target frame."""
        self._check_slot(slot)
        k = self.hist_ptr
        if self.hist_id[k, slot] != self.agent_id[slot]:
            raise ValueError(f"slot {slot} has no sample yet at the latest sample time")
        return self.hist_xy[k, slot].copy(), float(self.hist_heading[k, slot])

    def _check_slot(self, slot: int) -> None:
        if not (0 <= slot < self.A) or not self.active[slot]:
            raise ValueError(f"slot {slot} is not an active agent")
        if self.hist_ptr < 0:
            raise ValueError("no history sample has been recorded yet")

    def agent_histories(self, slot: int, *, extents: tuple[float, float, float] | None = None,
                        max_agents: int | None = None) -> dict[str, np.ndarray]:
        """Histories of a target and of every agent in its interaction space, in its frame.

        Returns ``target`` [T, 5] and ``target_valid`` [T]; ``neighbours`` [N, T, 5],
        ``neighbour_valid`` [N, T], ``neighbour_cls`` [N], ``neighbour_id`` [N] and
        ``neighbour_slot`` [N], nearest first. The state is (x, y, v, a, yaw_rate), oldest sample
        first, the last one being the prediction time. ``extents`` = (ahead, behind, side) in m
        (default: the raster's); an agent is in the interaction space if its position at the
        prediction time is.
        """
        origin, heading = self.target_pose(slot)
        rc = self.config.raster
        ahead, behind, side = extents if extents is not None else (rc.ahead_m, rc.behind_m, rc.side_m)
        h = self.history_world()
        valid = h["valid"]
        # who is in the interaction space at the prediction time; then only those are transformed
        cur = world_to_target(h["xy"][-1], origin, heading)  # [A, 2]
        inside = valid[-1] & (np.abs(cur[:, 0]) <= side) & (cur[:, 1] <= ahead) & (cur[:, 1] >= -behind)
        inside[slot] = False
        idx = np.flatnonzero(inside)
        idx = idx[np.argsort(np.hypot(cur[idx, 0], cur[idx, 1]), kind="stable")]
        if max_agents is not None:
            idx = idx[:max_agents]
        sel = np.concatenate(([slot], idx))
        st = np.empty((len(sel), valid.shape[0], 5), np.float32)  # [1 + N, T, 5]
        st[..., :2] = world_to_target(h["xy"][:, sel], origin, heading).transpose(1, 0, 2)
        st[..., 2:] = h["state"][:, sel].transpose(1, 0, 2)
        vsel = valid[:, sel].T  # [1 + N, T]
        st[~vsel] = 0.0
        return {
            "target": st[0],
            "target_valid": vsel[0].copy(),
            "neighbours": st[1:],
            "neighbour_valid": vsel[1:].copy(),
            "neighbour_cls": self.cls[idx].copy(),
            "neighbour_id": self.agent_id[idx].copy(),
            "neighbour_slot": idx,
            "origin": origin,
            "heading": heading,
        }

    # ------------------------------------------------------------------------------------------
    # rasters
    @property
    def rasterizer(self):
        if self._raster is None:
            from .raster import Rasterizer

            self._raster = Rasterizer(self.layout, self.config.raster)
            self._raster_phase = None
        return self._raster

    def raster(self, slot: int, out: np.ndarray | None = None, as_stored: bool = False) -> np.ndarray:
        """BEV raster [C, H, W] uint8 of ``slot``'s interaction space at the latest sample.
        ``as_stored``: draw from headings and sizes rounded to float32, as the datasets' tracks hold
        them, so that the raster equals a dataset's bit for bit (:func:`envs.observations.vehicle_inputs`)."""
        origin, heading = self.target_pose(slot)
        r = self.rasterizer
        phase = self.signals.phase(max(self.hist_time[self.hist_ptr] - 1e-9, 0.0))
        if phase != self._raster_phase:  # the signal layers change only with the phase
            r.set_signals(*self._sig_at_sample())
            self._raster_phase = phase
        h = self.history_world()
        shape = (len(RASTER_CHANNELS), r.height, r.width)
        if out is None:
            out = np.empty(shape, np.uint8)
        elif out.shape != shape or out.dtype != np.uint8 or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous uint8 array of shape {shape}")
        hh, length, width = h["heading"], self.length, self.width
        if as_stored:
            f32, f64 = np.float32, np.float64
            heading = float(f32(heading))
            hh, length, width = (x.astype(f32).astype(f64) for x in (hh, length, width))
        # the world's own arrays are of the right kinds: skip the rasterizer's argument checks
        return r.render_trusted(origin, heading, h["xy"], hh, h["valid"], length, width, self.cls, slot, out)

    def footprint(self, slot: int) -> np.ndarray:
        """World corners [4, 2] of an agent's box (front-left, front-right, rear-right, rear-left)."""
        h = float(self.heading[slot])
        c, s = math.cos(h), math.sin(h)
        hl, hw = float(self.length[slot]) * 0.5, float(self.width[slot]) * 0.5
        fx, fy, rx, ry = c * hl, s * hl, s * hw, -c * hw
        x, y = float(self.pos[slot, 0]), float(self.pos[slot, 1])
        return np.array([[x + fx - rx, y + fy - ry], [x + fx + rx, y + fy + ry],
                         [x - fx + rx, y - fy + ry], [x - fx - rx, y - fy - ry]])

    def offroad_distance(self, slot: int) -> float:
        """How far (m) the farthest corner of an agent's box lies outside the drivable area (0 if on it)."""
        return self.rasterizer.max_distance_at(self.footprint(slot).tolist())

    def _sig_at_sample(self):
        t = self.hist_time[self.hist_ptr] - 1e-9
        return self.signals.state(max(t, 0.0))

    # ------------------------------------------------------------------------------------------
    # introspection
    @property
    def vehicle_slots(self) -> np.ndarray:
        return np.flatnonzero(self.active[: self.V])

    @property
    def pedestrian_slots(self) -> np.ndarray:
        return self.V + np.flatnonzero(self.active[self.V:])

    def state_arrays(self) -> dict[str, np.ndarray]:
        """Copies of the flat state arrays (for determinism checks and logging)."""
        return {"pos": self.pos.copy(), "heading": self.heading.copy(), "speed": self.speed.copy(),
                "accel": self.accel.copy(), "yaw_rate": self.yaw_rate.copy(), "active": self.active.copy(),
                "cls": self.cls.copy(), "agent_id": self.agent_id.copy(), "s": self.s.copy()}
