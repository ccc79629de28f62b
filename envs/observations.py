"""Observations of a vehicle for the RL environments: spaces and the builder shared by Gymnasium
and PettingZoo (one definition, so the two APIs cannot drift apart)."""

from __future__ import annotations

import math

import numpy as np
from gymnasium import spaces

from .config import PEDESTRIAN
from .geometry import wrap_angle
from .instances import target_inputs
from .raster import CHANNELS

__all__ = ["observation_space", "build_observation", "vehicle_inputs", "INPUT_KEYS"]

#: keys of ``obs["neighbour_inputs"]``
INPUT_KEYS = ("history", "neighbours", "neighbour_mask", "neighbour_class", "raster", "pose", "valid", "agent")


def observation_space(cfg) -> spaces.Dict:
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
    ``neighbour_inputs``    Dict (optional)      with ``neighbour_inputs`` = K > 0: what a trajectory
                                                 predictor of this project reads for each of the K
                                                 nearest vehicles in ``agents``, in *that vehicle's*
                                                 target frame, built by the datasets' own code
                                                 (:func:`envs.instances.target_inputs`, the raster
                                                 drawn with ``world.raster``): ``history`` [K, T, 5],
                                                 ``neighbours`` [K, Nn, T, 5], ``neighbour_mask``
                                                 [K, Nn, T] int8, ``neighbour_class`` [K, Nn] int8,
                                                 ``raster`` [K, C, H, W] uint8; ``pose`` [K, 3] its
                                                 (x, y, heading) in the ego frame (heading relative to
                                                 the ego's, rad); ``valid`` [K] int8 (1: a vehicle with
                                                 a full history; else the row is zeros); ``agent`` [K]
                                                 int8 its row in ``agents`` (-1 padding)
    ======================  ===================  =====================================================
    """
    world_cfg, max_agents = cfg.world, cfg.max_agents
    T = world_cfg.history_len
    d = {
        "agents": spaces.Box(-np.inf, np.inf, (max_agents, T, 5), np.float32),
        "agents_mask": spaces.Box(0, 1, (max_agents, T), np.int8),
        "agents_class": spaces.Box(-1, 3, (max_agents,), np.int8),
        "ego": spaces.Box(-np.inf, np.inf, (T, 5), np.float32),
        "route": spaces.Box(0.0, 1.0, (3,), np.float32),
        "goal": spaces.Box(-np.inf, np.inf, (2,), np.float32),
    }
    rc = world_cfg.raster
    raster = spaces.Box(0, 255, (len(CHANNELS), rc.height, rc.width), np.uint8)
    if cfg.observe_raster:
        d = {"raster": raster, **d}
    K, Nn = cfg.neighbour_inputs, cfg.neighbour_inputs_max_neighbours
    if K:
        d["neighbour_inputs"] = spaces.Dict({
            "history": spaces.Box(-np.inf, np.inf, (K, T, 5), np.float32),
            "neighbours": spaces.Box(-np.inf, np.inf, (K, Nn, T, 5), np.float32),
            "neighbour_mask": spaces.Box(0, 1, (K, Nn, T), np.int8),
            "neighbour_class": spaces.Box(-1, 3, (K, Nn), np.int8),
            "raster": spaces.Box(0, 255, (K, *raster.shape), np.uint8),
            "pose": spaces.Box(-np.inf, np.inf, (K, 3), np.float32),
            "valid": spaces.Box(0, 1, (K,), np.int8),
            "agent": spaces.Box(-1, max_agents - 1, (K,), np.int8),
        })
    return spaces.Dict(d)


def goal_point(world, slot: int) -> tuple[float, float]:
    """World point 20 m past the junction exit along the vehicle's route."""
    L = world.layout
    p = int(world.path[slot])
    s_goal = min(float(L.route_s_mouth_out[p]) + 20.0, float(L.veh.length[p]))
    x, y = L.veh.xy[p, int(round(s_goal / L.veh.ds))]
    return float(x), float(y)


def build_observation(world, slot: int, cfg) -> dict[str, np.ndarray]:
    """The observation of vehicle ``slot`` (see :func:`observation_space`) under env config ``cfg``."""
    max_agents = cfg.max_agents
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
    if cfg.observe_raster:
        obs = {"raster": world.raster(slot), **obs}
    if cfg.neighbour_inputs:
        obs["neighbour_inputs"] = neighbour_inputs(world, h, cfg.neighbour_inputs, cfg.neighbour_inputs_max_neighbours)
    return obs


def neighbour_inputs(world, h: dict[str, np.ndarray], K: int, Nn: int) -> dict[str, np.ndarray]:
    """``obs["neighbour_inputs"]`` for the ego whose :meth:`World.agent_histories` is ``h``: the K
    nearest vehicles of ``h`` with a full history, each as a dataset target would be."""
    T = world.config.history_len
    rc = world.config.raster
    out = {"history": np.zeros((K, T, 5), np.float32), "neighbours": np.zeros((K, Nn, T, 5), np.float32),
           "neighbour_mask": np.zeros((K, Nn, T), np.int8), "neighbour_class": np.full((K, Nn), -1, np.int8),
           "raster": np.zeros((K, len(CHANNELS), rc.height, rc.width), np.uint8),
           "pose": np.zeros((K, 3), np.float32), "valid": np.zeros(K, np.int8), "agent": np.full(K, -1, np.int8)}
    # the datasets' targets: vehicles present over their whole history window
    ok = (h["neighbour_cls"] != PEDESTRIAN) & h["neighbour_valid"].all(1)
    for k, j in enumerate(np.flatnonzero(ok)[:K]):
        s = int(h["neighbour_slot"][j])
        t = vehicle_inputs(world, s, Nn, raster_out=out["raster"][k])
        out["history"][k] = t["history"]
        out["neighbours"][k] = t["neighbours"]
        out["neighbour_mask"][k] = t["neighbour_mask"]
        out["neighbour_class"][k] = t["neighbour_class"]
        heading = t["heading"]
        x, y = h["neighbours"][j, -1, :2]
        out["pose"][k] = (x, y, float(wrap_angle(heading - h["heading"])))
        out["valid"][k] = 1
        out["agent"][k] = j
    return out



def vehicle_inputs(world, slot: int, max_neighbours: int,
                   raster_out: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Vehicle ``slot``'s prediction inputs at the latest sample, in its own target frame, exactly
    as a dataset instance of it would hold them (:func:`envs.instances.target_inputs` on the
    world's history window, the raster drawn by ``world.raster``): ``history`` [T, 5],
    ``neighbours`` [Nn, T, 5], ``neighbour_mask`` [Nn, T], ``neighbour_class`` [Nn], ``raster``
    [C, H, W] (into ``raster_out`` when given), ``origin`` [2] and ``heading``."""
    rc = world.config.raster
    hw = world.history_world()
    origin, heading = world.target_pose(slot)
    heading = float(np.float32(heading))  # the datasets' tracks hold headings as float32: the same frame
    t = target_inputs(hw["xy"], hw["state"], hw["valid"], world.cls, slot, origin, heading,
                      (rc.ahead_m, rc.behind_m, rc.side_m), max_neighbours)
    return {"history": t["hist"], "neighbours": t["nb_hist"], "neighbour_mask": t["nb_mask"],
            "neighbour_class": t["nb_cls"], "raster": world.raster(slot, out=raster_out, as_stored=True),
            "origin": origin, "heading": heading}
