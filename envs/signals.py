"""Fixed-time traffic signal plan: one vehicle phase per arm, then an exclusive pedestrian phase.

Split phasing (one arm moves at a time) means no two vehicle movements released together cross; an
all-red interval after each phase clears the junction, and vehicles still inside keep their right of
way through the conflict-zone rules of :mod:`envs.world`. Pedestrians walk only in their own phase
(all crosswalks at once), so no signal releases vehicles and pedestrians into the same crosswalk.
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
    """Signal states as a function of time. ``state(t)`` -> (vehicle [arms], pedestrian [arms]) uint8."""

    def __init__(self, config: LayoutConfig, crossing_length_m: float, offset_s: float = 0.0):
        k = config.num_arms
        self.enabled = config.signalized
        phases: list[tuple[float, np.ndarray, np.ndarray]] = []
        red = np.full(k, VEH_RED, np.uint8)
        dont = np.full(k, PED_DONT_WALK, np.uint8)
        for a in range(k):
            g = red.copy()
            g[a] = VEH_GREEN
            y = red.copy()
            y[a] = VEH_YELLOW
            phases += [(config.green_s, g, dont), (config.yellow_s, y, dont)]
            if config.all_red_s > 0:
                phases.append((config.all_red_s, red, dont))
        clearance = crossing_length_m / config.ped_clearance_speed_mps
        phases += [(config.ped_walk_s, red, np.full(k, PED_WALK, np.uint8)),
                   (clearance, red, np.full(k, PED_FLASHING, np.uint8))]
        if config.all_red_s > 0:
            phases.append((config.all_red_s, red, dont))
        self.durations = np.array([p[0] for p in phases])
        self.starts = np.concatenate(([0.0], np.cumsum(self.durations)[:-1])).tolist()
        self.cycle_s = float(self.durations.sum())
        self._veh = [p[1] for p in phases]
        self._ped = [p[2] for p in phases]
        self.offset_s = float(offset_s) % self.cycle_s
        self._none = (np.zeros(k, np.uint8), np.zeros(k, np.uint8))

    def phase(self, t: float) -> int:
        return bisect.bisect_right(self.starts, (t + self.offset_s) % self.cycle_s) - 1

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        if not self.enabled:
            return self._none
        i = self.phase(t)
        return self._veh[i], self._ped[i]
