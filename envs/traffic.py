"""Traffic as traffic engineers judge it: throughput, control delay and the HCM level of service.

The world counts, from the end of its warm-up, every scripted vehicle that completes its route
(per entry arm and turn) with its *control delay*: its travel time from its arrival at the arm end
(time spent waiting beyond the arm end for room to enter included) less its free-flow travel time
(its desired speed, slowed only by the curves). That is the Highway Capacity Manual's control
delay: deceleration, stopped and queue move-up time and acceleration, all caused by the junction's
control. It also counts, at every 2 Hz sample, how many scripted vehicles stand (slower than
``STANDING_MPS``), and how many arrivals there were.

Levels of service (HCM 6th edition, control delay per vehicle, s):

==========  ===========  ================================
LOS         signalized   two-way stop (minor movements)
==========  ===========  ================================
A           <= 10        <= 10
B           10-20        10-15
C           20-35        15-25
D           35-55        25-35
E           55-80        35-50
F           > 80         > 50
==========  ===========  ================================

At a priority (two-way stop) junction the HCM grades the minor-road movements, which yield; the
major road's delay is reported beside it.
"""

from __future__ import annotations

import bisect
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from .config import WorldConfig
from .world import STANDING_MPS, World

__all__ = ["TrafficReport", "traffic_report", "measure_traffic", "level_of_service", "LOS_SIGNALIZED_S",
           "LOS_TWO_WAY_STOP_S"]

#: upper bounds of LOS A..E in control delay per vehicle (s); above the last bound is F
LOS_SIGNALIZED_S = (10.0, 20.0, 35.0, 55.0, 80.0)
LOS_TWO_WAY_STOP_S = (10.0, 15.0, 25.0, 35.0, 50.0)


def level_of_service(delay_s: float, signalized: bool) -> str:
    """HCM level of service ("A".."F") of a mean control delay per vehicle."""
    if not np.isfinite(delay_s):
        return "-"
    bounds = LOS_SIGNALIZED_S if signalized else LOS_TWO_WAY_STOP_S
    return "ABCDEF"[bisect.bisect_left(bounds, delay_s)]


@dataclass(frozen=True)
class TrafficReport:
    """Traffic figures over a measured stretch of simulated time (see the module docstring)."""

    control: str
    """"signalized (two_phase)", "signalized (split)" or "two-way stop"."""
    duration_s: float
    vehicles: int
    """Scripted vehicles that completed their route in the stretch."""
    throughput_vph: float
    """Completed routes per hour: vehicles through the junction."""
    demand_vph: float
    """Arrivals per hour at the arm ends."""
    mean_delay_s: float
    """Mean control delay per vehicle (all movements) over the vehicles that completed their route
    in the stretch and, with the delay accrued so far, those still in the junction's queues or
    waiting to enter at its end (which is what makes a saturated junction's delay grow)."""
    completed_delay_s: float
    """Mean control delay of the completed trips only."""
    los: str
    """Level of service: of ``mean_delay_s`` when signalized, of ``minor_delay_s`` at a priority junction."""
    minor_delay_s: float
    """Priority junctions: mean control delay of the minor-road vehicles (NaN when signalized)."""
    major_delay_s: float
    """Priority junctions: mean control delay of the major-road vehicles (NaN when signalized)."""
    standing_share: float
    """Mean share of the scripted vehicles in the world standing (slower than 0.5 m/s), over samples."""
    waiting_to_enter: int
    """Vehicles waiting beyond the arm ends for room to enter at the end of the stretch."""
    turned_away: int
    """Arrivals dropped because their lane's waiting queue was full (saturated beyond recovery)."""
    delay_by_turn_s: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        """Plain values, NaN (a figure with no vehicles behind it) as None, so it is valid JSON."""

        def clean(v):
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            return None if isinstance(v, float) and not np.isfinite(v) else v

        return clean(asdict(self))

    def summary(self) -> str:
        """One line, for the command line."""
        s = (f"{self.control}: {self.throughput_vph:.0f} veh/h through (demand {self.demand_vph:.0f} veh/h), "
             f"control delay {self.mean_delay_s:.1f} s/veh")
        if np.isfinite(self.minor_delay_s):
            s += f" (minor road {self.minor_delay_s:.1f} s, major {self.major_delay_s:.1f} s)"
        s += (f", LOS {self.los}, {self.standing_share:.0%} of vehicles standing, "
              f"{self.waiting_to_enter} waiting to enter")
        if self.turned_away:
            s += f", {self.turned_away} turned away"
        return s


def _mean(total: float, n: float) -> float:
    return float(total / n) if n else float("nan")


def traffic_report(world: World) -> TrafficReport:
    """Traffic figures of ``world`` since the end of its warm-up (or its last reset)."""
    c = world.traffic_counts
    lay = world.layout
    cfg = lay.config
    dur = world.time - c["start_time"]
    trips, delay = c["trips"], c["delay_s"]
    n = int(trips.sum())
    open_delay = world.delay_so_far()
    mean = _mean(delay.sum() + open_delay.sum(), n + len(open_delay))
    if cfg.signalized:
        control = f"signalized ({cfg.signal_plan_resolved})"
        minor = major = float("nan")
        los = level_of_service(mean, True)
    else:
        control = "two-way stop"
        is_major = np.isin(np.arange(len(lay.arms)), lay.major_arms)
        minor = _mean(delay[~is_major].sum(), trips[~is_major].sum())
        major = _mean(delay[is_major].sum(), trips[is_major].sum())
        los = level_of_service(minor, False)
    by_turn = {name: _mean(delay[:, t].sum(), trips[:, t].sum())
               for t, name in enumerate(("left", "straight", "right"))}
    per_h = 3600.0 / dur if dur > 0 else float("nan")
    return TrafficReport(
        control=control, duration_s=float(dur), vehicles=n, throughput_vph=n * per_h,
        demand_vph=c["arrivals"] * per_h, mean_delay_s=mean, completed_delay_s=_mean(delay.sum(), n), los=los,
        minor_delay_s=minor, major_delay_s=major,
        standing_share=_mean(c["standing_samples"], c["vehicle_samples"]), waiting_to_enter=world.waiting_vehicles,
        turned_away=int(c["turned_away"]), delay_by_turn_s=by_turn)


def measure_traffic(config: WorldConfig | dict | None = None, seed: int = 0,
                    duration_s: float = 600.0) -> TrafficReport:
    """Run a world for ``duration_s`` simulated seconds after its warm-up and report its traffic."""
    if not (isinstance(duration_s, (int, float)) and duration_s > 0):
        raise ValueError(f"duration_s must be a positive number of seconds, got {duration_s!r}")
    world = World(config, seed=seed)
    world.step(int(round(duration_s / world.config.dt)))
    return traffic_report(world)


assert STANDING_MPS == 0.5  # the docstrings above quote it
