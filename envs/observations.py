"""Observations of a vehicle for the RL environments: spaces and the builder shared by Gymnasium
and PettingZoo (one definition, so the two APIs cannot drift apart)."""

from __future__ import annotations

import math

import numpy as np
from gymnasium import spaces

from .raster import CHANNELS

__all__ = ["observation_space", "build_observation"]


def observation_space(world_cfg, max_agents: int, with_raster: bool) -> spaces.Dict:
    """Dict space of one vehicle's observation (all positions in its target frame, metres).

    ======================  ===================  =====================================================
    key                     shape, dtype         meaning
    ======================  ===================  =====================================================
    ``raster``              [C, H, W] uint8      BEV of the interaction space (``envs.raster.CHANNELS``)
    ``agents``              [N, T, 5] float32    histories (x, y, v, a, yaw_rate) of the N nearest
                                                 agents in the interaction space, oldest first
    ``agents_mask``         [N, T] int8          1 where the history sample is valid
    ``agents_class``        [N] int8             0 car, 1 van, 2 truck, 3 pedestrian, -1 padding
    ``ego``                 [T, 5] float32       the vehicle's own history
    ``route``               [3] float32          one-hot turn of its route (left, straight, right)
    ``goal``                [2] float32          the end of its route's junction exit (+20 m)
    ======================  ===================  =====================================================
    """
    T = world_cfg.history_len
    d = {
        "agents": spaces.Box(-np.inf, np.inf, (max_agents, T, 5), np.float32),
        "agents_mask": spaces.Box(0, 1, (max_agents, T), np.int8),
        "agents_class": spaces.Box(-1, 3, (max_agents,), np.int8),
        "ego": spaces.Box(-np.inf, np.inf, (T, 5), np.float32),
        "route": spaces.Box(0.0, 1.0, (3,), np.float32),
        "goal": spaces.Box(-np.inf, np.inf, (2,), np.float32),
    }
    if with_raster:
        rc = world_cfg.raster
        d = {"raster": spaces.Box(0, 255, (len(CHANNELS), rc.height, rc.width), np.uint8), **d}
    return spaces.Dict(d)


def goal_point(world, slot: int) -> tuple[float, float]:
    """World point 20 m past the junction exit along the vehicle's route."""
    L = world.layout
    p = int(world.path[slot])
    s_goal = min(float(L.route_s_mouth_out[p]) + 20.0, float(L.veh.length[p]))
    x, y = L.veh.xy[p, int(round(s_goal / L.veh.ds))]
    return float(x), float(y)


def build_observation(world, slot: int, max_agents: int, with_raster: bool) -> dict[str, np.ndarray]:
    h = world.agent_histories(slot, max_agents=max_agents)
    T = world.config.history_len
    n = len(h["neighbours"])
    agents = np.zeros((max_agents, T, 5), np.float32)
    mask = np.zeros((max_agents, T), np.int8)
    cls = np.full(max_agents, -1, np.int8)
    agents[:n] = h["neighbours"]
    mask[:n] = h["neighbour_valid"]
    cls[:n] = h["neighbour_cls"]
    route = np.zeros(3, np.float32)
    route[int(world.layout.route_turn[world.path[slot]])] = 1.0
    gx, gy = goal_point(world, slot)
    ox, oy = h["origin"]
    c, s = math.cos(h["heading"]), math.sin(h["heading"])
    dx, dy = gx - ox, gy - oy  # to the target frame (as geometry.world_to_target, for one point)
    goal = np.array([dx * s - dy * c, dx * c + dy * s], np.float32)
    obs = {"agents": agents, "agents_mask": mask, "agents_class": cls, "ego": h["target"], "route": route,
           "goal": goal}
    if with_raster:
        obs = {"raster": world.raster(slot), **obs}
    return obs

