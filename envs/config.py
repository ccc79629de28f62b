"""Frozen, validated configuration dataclasses for the intersection simulator.

Every component has one config. Each is a frozen dataclass validated in ``__post_init__``: a bad
value raises ``ValueError`` naming the field, and :meth:`ConfigBase.from_dict` rejects unknown keys
(with a suggestion for typos) instead of ignoring them. Units are SI; names say the unit.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

# the base lives in a module that imports only the standard library (see there why); re-exported here
from predictor.config_base import ConfigBase, fail

_fail = fail  # the former private name, still imported by modules of envs/ and training/

__all__ = [
    "ConfigBase",
    "LayoutConfig",
    "TrafficConfig",
    "TRAFFIC_PRESETS",
    "RasterConfig",
    "WorldConfig",
    "VEHICLE_CLASSES",
    "PEDESTRIAN",
]

#: Agent classes: index -> (name, length_m, width_m). Index 3 is the pedestrian.
VEHICLE_CLASSES: tuple[tuple[str, float, float], ...] = (
    ("car", 4.5, 1.9),
    ("van", 5.5, 2.1),
    ("truck", 8.5, 2.5),
)
PEDESTRIAN = 3
PEDESTRIAN_RADIUS_M = 0.3
MAX_VEHICLE_WIDTH_M = max(c[2] for c in VEHICLE_CLASSES)


@dataclass(frozen=True)
class LayoutConfig(ConfigBase):
    """Geometry and control of one junction.

    Arms are numbered counter-clockwise by angle; traffic keeps right.
    """

    num_arms: int = 4
    """3 (a T or Y junction) or 4."""
    arm_angles_deg: tuple[float, ...] | None = None
    """Direction of each arm from the centre, degrees counter-clockwise from east. None: evenly spaced
    for 4 arms, (0, 90, 180) for 3. Adjacent arms must be at least 60 degrees apart."""
    lanes_per_direction: int | tuple[int, ...] = 2
    """Lanes in each direction, 1 to 3: one number for all arms, or one per arm."""
    lane_width_m: float = 3.5
    arm_length_m: float = 60.0
    """Length of each arm from the junction mouth (crosswalk) to its end, where agents enter and leave."""
    sidewalk_width_m: float = 3.0
    crosswalk_width_m: float = 4.0
    signalized: bool = True
    """Traffic lights (see ``signal_plan``). False: priority rules (a major road, stop-controlled
    minor arms) with gap acceptance."""
    signal_plan: str = "auto"
    """Signalized only. ``"two_phase"``: opposite arms share a phase, their left turns are permitted
    (yielding to oncoming traffic and to pedestrians), pedestrians walk on the crosswalks parallel to
    the moving traffic; an arm without an opposite gets a phase of its own. ``"split"``: one phase
    per arm, then an exclusive pedestrian phase. ``"auto"``: two-phase where two arms lie opposite
    each other (the movement between them is a straight one), split otherwise. See
    :mod:`envs.signals`."""
    major_arms: tuple[int, int] | None = None
    """Unsignalized only: the two arms of the major road. None: the pair closest to opposite."""
    speed_limit_mps: float = 11.1
    green_s: float = 12.0
    """Green of each vehicle phase, s (a two-phase green that cannot hold the pedestrian walk and
    clearance intervals is lengthened to fit them)."""
    yellow_s: float = 3.0
    all_red_s: float = 2.0
    ped_walk_s: float = 7.0
    ped_clearance_speed_mps: float = 1.2
    """Pedestrian clearance (flashing) lasts the longest crosswalk's length over this speed."""

    def __post_init__(self) -> None:
        cn = type(self).__name__
        self._int_range("num_arms", 3, 4)
        if self.arm_angles_deg is None:
            k = self.num_arms
            angles = (0.0, 90.0, 180.0) if k == 3 else tuple(360.0 * i / k for i in range(k))
        else:
            a = self.arm_angles_deg
            if not isinstance(a, (tuple, list)) or len(a) != self.num_arms or not all(
                isinstance(x, (int, float)) and math.isfinite(x) for x in a
            ):
                _fail(cn, "arm_angles_deg", f"must be {self.num_arms} finite angles, got {a!r}")
            angles = tuple(float(x) % 360.0 for x in a)
        srt = sorted(angles)
        gaps = [(srt[(i + 1) % len(srt)] - srt[i]) % 360.0 for i in range(len(srt))]
        if len(srt) > 1 and min(gaps) < 60.0 - 1e-9:
            _fail(cn, "arm_angles_deg", f"adjacent arms must be >= 60 degrees apart, got {srt}")
        if max(gaps) > 190.0:
            # a wider gap makes the near-straight movement across it bulge over the corner sidewalk
            _fail(cn, "arm_angles_deg", f"no gap between adjacent arms may exceed 190 degrees, got {srt}")
        object.__setattr__(self, "arm_angles_deg", tuple(srt))
        lanes = self.lanes_per_direction
        if isinstance(lanes, (list, tuple)):
            if len(lanes) != self.num_arms:
                _fail(cn, "lanes_per_direction", f"needs one entry per arm ({self.num_arms}), got {lanes!r}")
            for x in lanes:
                self._int_range("lanes_per_direction", 1, 3, value=x)
            object.__setattr__(self, "lanes_per_direction", tuple(int(x) for x in lanes))
        else:
            self._int_range("lanes_per_direction", 1, 3)
        self._range("lane_width_m", 3.0, 5.0)
        self._range("arm_length_m", 30.0, 500.0)
        self._range("sidewalk_width_m", 1.5, 10.0)
        self._range("crosswalk_width_m", 2.0, 10.0)
        if not isinstance(self.signalized, bool):
            _fail(cn, "signalized", f"must be a bool, got {self.signalized!r}")
        if self.major_arms is not None:
            m = self.major_arms
            if not (isinstance(m, (tuple, list)) and len(m) == 2 and all(isinstance(i, int) for i in m)
                    and m[0] != m[1] and all(0 <= i < self.num_arms for i in m)):
                _fail(cn, "major_arms", f"must be two distinct arm indices < {self.num_arms}, got {m!r}")
            object.__setattr__(self, "major_arms", tuple(m))
        self._range("speed_limit_mps", 2.0, 40.0)
        self._positive("green_s", "yellow_s", "ped_walk_s", "ped_clearance_speed_mps")
        self._nonneg("all_red_s")
        if self.signal_plan not in SIGNAL_PLANS:
            _fail(cn, "signal_plan", f"must be one of {', '.join(map(repr, SIGNAL_PLANS))}, got {self.signal_plan!r}")
        if self.signal_plan == "two_phase" and not self.opposite_pairs:
            _fail(cn, "signal_plan", f"'two_phase' needs two arms opposite each other (150-210 degrees apart); "
                  f"arms at {list(self.arm_angles_deg)} have none: use 'split' or 'auto'")
        # settings that only one kind of junction uses must not be given to the other
        if self.signalized and self.major_arms is not None:
            _fail(cn, "major_arms", "applies only to unsignalized junctions (signalized=False)")
        if not self.signalized:
            for name in ("signal_plan", "green_s", "yellow_s", "all_red_s", "ped_walk_s", "ped_clearance_speed_mps"):
                if getattr(self, name) != _LAYOUT_DEFAULTS[name]:
                    _fail(cn, name, "applies only to signalized junctions (signalized=True)")

    @property
    def opposite_pairs(self) -> tuple[tuple[int, int], ...]:
        """Disjoint pairs of opposite arms (150-210 degrees apart: the movement between them is a
        straight one), the most nearly opposite first."""
        a = self.arm_angles_deg
        k = len(a)
        cand = sorted((abs(180.0 - (a[j] - a[i]) % 360.0), i, j) for i in range(k) for j in range(i + 1, k))
        used: set[int] = set()
        pairs = []
        for dev, i, j in cand:
            if dev <= 30.0 and i not in used and j not in used:
                pairs.append((i, j))
                used |= {i, j}
        return tuple(pairs)

    @property
    def signal_plan_resolved(self) -> str:
        """``"two_phase"`` or ``"split"`` (what ``"auto"`` means for these arms)."""
        if self.signal_plan == "auto":
            return "two_phase" if self.opposite_pairs else "split"
        return self.signal_plan

    @property
    def phase_groups(self) -> tuple[tuple[int, ...], ...]:
        """The arms released together in each vehicle phase, in phase order."""
        if self.signal_plan_resolved == "split":
            return tuple((a,) for a in range(self.num_arms))
        pairs = self.opposite_pairs
        paired = {a for p in pairs for a in p}
        groups = [*pairs, *((a,) for a in range(self.num_arms) if a not in paired)]
        return tuple(sorted(groups, key=min))

    @property
    def lanes(self) -> tuple[int, ...]:
        """Lanes per direction, one entry per arm."""
        lanes = self.lanes_per_direction
        return tuple(lanes) if isinstance(lanes, tuple) else (lanes,) * self.num_arms


SIGNAL_PLANS = ("auto", "two_phase", "split")
_LAYOUT_DEFAULTS = {f.name: f.default for f in dataclasses.fields(LayoutConfig)}

#: Driver styles: name -> (desired speed factor, time headway s, max accel m/s^2, comfortable decel
#: m/s^2, jam distance m, accepted gap s, lateral accel limit m/s^2).
DRIVER_STYLES: dict[str, tuple[float, float, float, float, float, float, float]] = {
    "cautious": (0.85, 1.8, 1.2, 1.8, 3.0, 6.0, 1.6),
    "normal": (1.00, 1.4, 1.8, 2.5, 2.5, 4.5, 2.2),
    "aggressive": (1.15, 1.0, 2.6, 3.2, 2.0, 3.2, 3.0),
}


@dataclass(frozen=True)
class TrafficConfig(ConfigBase):
    """Demand and behaviour of the scripted vehicles and pedestrians."""

    max_vehicles: int = 48
    """Capacity of vehicle slots (the most vehicles alive at once)."""
    max_pedestrians: int = 12
    vehicle_demand_vphpl: float = 140.0
    """Demand: mean vehicle arrivals per hour per inbound lane at each arm end (Poisson), so an arm
    with n lanes receives n times this. An arrival that finds its lane's entry occupied (or every
    slot in use) waits beyond the arm end and enters when there is room; that wait counts in its
    control delay (:mod:`envs.traffic`). The default runs the default junction at HCM level of
    service C-D; ``TrafficConfig.preset("peak")`` saturates it."""
    minor_road_demand_factor: float = 0.5
    """At a priority (unsignalized) junction, the minor arms' demand per lane is this fraction of
    ``vehicle_demand_vphpl`` (minor roads carry less traffic; the major road keeps the full demand)."""
    pedestrian_rate_per_arm: float = 0.06
    """Mean pedestrian arrivals per second at each arm end (Poisson)."""
    class_mix: tuple[float, float, float] = (0.75, 0.15, 0.10)
    """Weights of car, van, truck."""
    turn_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Weights of left, straight, right routes (re-normalised over the routes an arm offers)."""
    style_weights: tuple[float, float, float] = (0.25, 0.5, 0.25)
    """Weights of the cautious, normal, aggressive driver styles."""
    speed_noise: float = 0.08
    """Relative standard deviation of each driver's desired speed around its style's."""
    pedestrian_speed_range_mps: tuple[float, float] = (1.0, 1.7)
    hesitation_range_s: tuple[float, float] = (0.0, 2.5)
    """A pedestrian waits a uniform time from this range at the kerb before it may step out."""
    jaywalk_probability: float = 0.0
    """Fraction of pedestrians that cross an arm mid-block (off any crosswalk) instead."""
    warmup_s: float = 40.0
    """Simulated seconds run at reset so the junction starts populated."""

    def __post_init__(self) -> None:
        self._int_range("max_vehicles", 1, 256)
        self._int_range("max_pedestrians", 0, 256)
        self._nonneg("vehicle_demand_vphpl", "pedestrian_rate_per_arm", "warmup_s")
        self._weights("class_mix", 3)
        self._weights("turn_weights", 3)
        self._weights("style_weights", 3)
        self._range("speed_noise", 0.0, 0.3)
        self._range("minor_road_demand_factor", 0.0, 1.0)
        self._pair("pedestrian_speed_range_mps", lo=0.3)
        self._pair("hesitation_range_s")
        self._range("jaywalk_probability", 0.0, 1.0)


    @classmethod
    def preset(cls, name: str, **overrides: Any) -> TrafficConfig:
        """A named traffic setting (:data:`TRAFFIC_PRESETS`), with some fields changed."""
        if name not in TRAFFIC_PRESETS:
            raise ValueError(f"unknown traffic preset {name!r}; presets: {', '.join(TRAFFIC_PRESETS)}")
        return cls.from_dict({**TRAFFIC_PRESETS[name], **overrides})


#: Named traffic settings. ``default``: busy but unsaturated (HCM LOS C-D on the default junction);
#: ``peak``: past capacity, queues that grow through the hour (LOS F).
TRAFFIC_PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "peak": {"vehicle_demand_vphpl": 300.0, "pedestrian_rate_per_arm": 0.1},
}


@dataclass(frozen=True)
class RasterConfig(ConfigBase):
    """Bird's-eye raster of a target's interaction space (paper defaults for the extents)."""

    meters_per_pixel: float = 0.5
    """0.5 (100x100, the fast default) or the paper's 0.1 (500x500); any value that divides the extents."""
    ahead_m: float = 40.0
    behind_m: float = 10.0
    side_m: float = 25.0
    """Extent to each side of the target."""
    image_size: tuple[int, int] | None = None
    """Optional (height, width) check: must equal the extents over the resolution."""
    fade_history: bool = True
    """Draw past boxes (from the 2 Hz history) with fading intensity."""

    def __post_init__(self) -> None:
        cn = type(self).__name__
        self._positive("meters_per_pixel", "ahead_m", "side_m")
        self._nonneg("behind_m")
        h, w = self._pixels(self.ahead_m + self.behind_m, "ahead_m + behind_m"), self._pixels(2 * self.side_m, "side_m")
        if h > 4096 or w > 4096:
            _fail(cn, "meters_per_pixel", f"gives a {h}x{w} image; at most 4096 pixels per side")
        if self.image_size is not None:
            s = self.image_size
            if not (isinstance(s, (tuple, list)) and len(s) == 2) or tuple(s) != (h, w):
                _fail(cn, "image_size", f"{s!r} does not fit the extents: they give (height, width) = ({h}, {w}) "
                      f"at {self.meters_per_pixel} m/px")
            object.__setattr__(self, "image_size", (h, w))

    def _pixels(self, extent: float, name: str) -> int:
        n = extent / self.meters_per_pixel
        if abs(n - round(n)) > 1e-6 or round(n) < 1:
            _fail(type(self).__name__, name, f"extent {extent} m is not a whole number of "
                  f"{self.meters_per_pixel} m pixels")
        return int(round(n))

    @property
    def height(self) -> int:
        return int(round((self.ahead_m + self.behind_m) / self.meters_per_pixel))

    @property
    def width(self) -> int:
        return int(round(2 * self.side_m / self.meters_per_pixel))


@dataclass(frozen=True)
class WorldConfig(ConfigBase):
    """Everything a :class:`envs.world.World` needs besides its seed."""

    _nested: ClassVar[dict[str, type]] = {}

    layout: LayoutConfig = field(default_factory=LayoutConfig)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    raster: RasterConfig = field(default_factory=RasterConfig)
    dt: float = 0.1
    """Physics step, seconds."""
    history_hz: float = 2.0
    """Sampling rate of the agent histories (the paper and nuScenes use 2 Hz)."""
    history_s: float = 2.0
    """Past kept in the history buffers: history_s * history_hz + 1 samples (4 past + current)."""
    control_hz: float = 5.0
    """Rate of the vehicle controllers (IDM, steering); commands hold between updates while pymunk
    integrates and detects contacts every ``dt``."""
    decision_hz: float = 2.0
    """Rate of the decision layer: each driver and pedestrian re-perceives the scene (leaders, stop
    points, junction access, stepping out) every 1 / decision_hz s, i.e. with a human-like reaction
    time of 0.5 s; arrivals are drawn at this rate too. Each decision also starts a control period.
    At most control_hz."""
    random_layout: bool = False
    """Draw a new layout from the seed at every reset (``layout`` must then be left at its default)."""

    def __post_init__(self) -> None:
        cn = type(self).__name__
        for name, typ in (("layout", LayoutConfig), ("traffic", TrafficConfig), ("raster", RasterConfig)):
            v = getattr(self, name)
            if isinstance(v, dict):
                object.__setattr__(self, name, typ.from_dict(v))
            elif not isinstance(v, typ):
                _fail(cn, name, f"must be a {typ.__name__} or a dict, got {type(v).__name__}")
        self._range("dt", 0.01, 0.5)
        self._positive("history_hz", "history_s")
        steps = 1.0 / (self.history_hz * self.dt)
        if abs(steps - round(steps)) > 1e-6:
            _fail(cn, "history_hz", f"1 / (history_hz * dt) = {steps:g} must be a whole number of physics steps")
        n = self.history_s * self.history_hz
        if abs(n - round(n)) > 1e-6:
            _fail(cn, "history_s", f"history_s * history_hz = {n:g} must be a whole number of samples")
        self._positive("control_hz", "decision_hz")
        k = 1.0 / (self.control_hz * self.dt)
        if abs(k - round(k)) > 1e-6 or round(k) < 1:
            _fail(cn, "control_hz", f"1 / (control_hz * dt) = {k:g} must be a whole number >= 1 of physics steps")
        k = 1.0 / (self.decision_hz * self.dt)
        if abs(k - round(k)) > 1e-6 or self.decision_hz > self.control_hz + 1e-9:
            _fail(cn, "decision_hz", f"1 / (decision_hz * dt) = {k:g} must be a whole number of physics steps, "
                  f"and decision_hz at most control_hz ({self.control_hz:g})")
        if not isinstance(self.random_layout, bool):
            _fail(cn, "random_layout", f"must be a bool, got {self.random_layout!r}")
        if self.random_layout and self.layout != LayoutConfig():
            _fail(cn, "layout", "is drawn at random when random_layout is True: leave it at its default "
                  "(or set random_layout to False)")

    @property
    def steps_per_sample(self) -> int:
        return int(round(1.0 / (self.history_hz * self.dt)))

    @property
    def steps_per_control(self) -> int:
        return int(round(1.0 / (self.control_hz * self.dt)))

    @property
    def steps_per_decision(self) -> int:
        return int(round(1.0 / (self.decision_hz * self.dt)))

    @property
    def history_len(self) -> int:
        """Samples per history, current included."""
        return int(round(self.history_s * self.history_hz)) + 1


WorldConfig._nested = {"layout": LayoutConfig, "traffic": TrafficConfig, "raster": RasterConfig}
