"""Fixed-time traffic signal plans: two-phase with permitted left turns, or split phasing.

``two_phase`` (the default where arms pair up as opposites): opposite arms share a vehicle phase.
Their left turns are *permitted*: a left turner yields to the oncoming straight and right-turning
traffic by gap acceptance (see :mod:`envs.world`) and, like every turning vehicle, to pedestrians on
the crosswalk it passes. Pedestrians walk concurrently, on the crosswalks parallel to the moving
traffic (those of the arms that have red), at the start of each phase's green: walk, then the
clearance interval (flashing don't-walk, the longest crosswalk over ``ped_clearance_speed_mps``),
which ends before the phase's yellow; a green shorter than walk plus clearance is lengthened to
fit. An arm that pairs with no other (the stem of a T, or every arm of a Y) gets a phase of its own.

``split``: one vehicle phase per arm, then an exclusive pedestrian phase (every crosswalk at once).
No two vehicle movements released together cross, so nobody yields to anybody inside the junction.

Every phase ends with yellow and an all-red interval that clears the junction; vehicles still
inside keep their right of way through the conflict-zone rules of :mod:`envs.world`.
"""

from __future__ import annotations

import bisect

import numpy as np

from .config import LayoutConfig

__all__ = ["SignalPlan", "VEH_NONE", "VEH_RED", "VEH_YELLOW", "VEH_GREEN", "PED_NONE", "PED_DONT_WALK",
           "PED_FLASHING", "PED_WALK"]

VEH_NONE, VEH_RED, VEH_YELLOW, VEH_GREEN = 0, 1, 2, 3
PED_NONE, PED_DONT_WALK, PED_FLASHING, PED_WALK = 0, 1, 2, 3


class SignalPlan:
    """Signal states as a function of time. ``state(t)`` -> (vehicle [arms], pedestrian [arms]) uint8.

    Attributes: ``groups`` (the arms of each vehicle phase), ``cycle_s``, ``durations`` and
    ``starts`` of the intervals, ``longest_red_s`` (the longest any arm waits at red).
    """

    def __init__(self, config: LayoutConfig, crossing_length_m: float, offset_s: float = 0.0):
        k = config.num_arms
        self.enabled = config.signalized
        self.groups = config.phase_groups
        phases: list[tuple[float, np.ndarray, np.ndarray]] = []
        red = np.full(k, VEH_RED, np.uint8)
        dont = np.full(k, PED_DONT_WALK, np.uint8)
        clearance = crossing_length_m / config.ped_clearance_speed_mps
        if config.signal_plan_resolved == "split":
            for a in range(k):
                g = red.copy()
                g[a] = VEH_GREEN
                y = red.copy()
                y[a] = VEH_YELLOW
                phases += [(config.green_s, g, dont), (config.yellow_s, y, dont)]
                if config.all_red_s > 0:
                    phases.append((config.all_red_s, red, dont))
            phases += [(config.ped_walk_s, red, np.full(k, PED_WALK, np.uint8)),
                       (clearance, red, np.full(k, PED_FLASHING, np.uint8))]
            if config.all_red_s > 0:
                phases.append((config.all_red_s, red, dont))
        else:
            for grp in self.groups:
                g = red.copy()
                g[list(grp)] = VEH_GREEN
                y = red.copy()
                y[list(grp)] = VEH_YELLOW
                parallel = np.ones(k, bool)
                parallel[list(grp)] = False  # the crosswalks over the arms that have red
                walk, flash = dont.copy(), dont.copy()
                walk[parallel], flash[parallel] = PED_WALK, PED_FLASHING
                rest = max(config.green_s - config.ped_walk_s - clearance, 0.0)
                phases += [(config.ped_walk_s, g, walk), (clearance, g, flash)]
                if rest > 0:
                    phases.append((rest, g, dont))
                phases.append((config.yellow_s, y, dont))
                if config.all_red_s > 0:
                    phases.append((config.all_red_s, red, dont))
        self.durations = np.array([p[0] for p in phases])
        self.starts = np.concatenate(([0.0], np.cumsum(self.durations)[:-1])).tolist()
        self.cycle_s = float(self.durations.sum())
        self._veh = [p[1] for p in phases]
        self._ped = [p[2] for p in phases]
        go = np.array([[v[a] in (VEH_GREEN, VEH_YELLOW) for a in range(k)] for v in self._veh])
        self.longest_red_s = max(float(self.durations[~go[:, a]].sum()) for a in range(k))
        self.offset_s = float(offset_s) % self.cycle_s
        self._none = (np.zeros(k, np.uint8), np.zeros(k, np.uint8))

    def phase(self, t: float) -> int:
        return bisect.bisect_right(self.starts, (t + self.offset_s) % self.cycle_s) - 1

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        if not self.enabled:
            return self._none
        i = self.phase(t)
        return self._veh[i], self._ped[i]
