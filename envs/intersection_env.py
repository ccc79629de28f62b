"""Gymnasium environment: a learning vehicle crosses the junction among scripted traffic."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .config import PEDESTRIAN, VEHICLE_CLASSES, ConfigBase, WorldConfig, _fail
from .layout import TURN_NAMES
from .observations import build_observation, observation_space
from .world import STEER_MAX, World

__all__ = ["IntersectionConfig", "IntersectionEnv", "Learner", "action_space"]

ROUTES = ("random", *TURN_NAMES)
REWARD_TERMS = ("progress", "arrival", "collision", "offroad", "comfort", "time")


@dataclass(frozen=True)
class IntersectionConfig(ConfigBase):
    """Configuration of :class:`IntersectionEnv` (every constructor keyword is one of these fields)."""

    world: WorldConfig = field(default_factory=WorldConfig)
    """The simulator (layout, traffic, raster, rates); a dict is accepted (its missing fields take
    :class:`WorldConfig`'s defaults). One vehicle slot per learning vehicle is kept free of traffic."""
    policy_hz: float = 2.0
    """Actions per simulated second; each action holds for 1 / policy_hz s of physics steps. The
    default matches the 2 Hz grid of the histories, so every observation is taken on a sample."""
    action_mode: str = "continuous"
    """"continuous": Box [acceleration m/s^2, steering angle rad]. "discrete": one of
    ``discrete_accels`` while a path-tracking controller steers along the route."""
    discrete_accels: tuple[float, ...] = (-6.0, -3.0, 0.0, 1.5, 3.0)
    accel_range: tuple[float, float] = (-6.0, 3.0)
    ego_route: str = "random"
    """"random", "left", "straight" or "right"."""
    ego_arm: int | str = "random"
    """The arm the ego starts on: "random", "minor" (an arm off the major road: at an unsignalized
    junction the stop-controlled approach), "major", or an arm index."""
    ego_driver: str = "policy"
    """"policy": the actions drive the ego. "scripted": the traffic's own driver model drives it
    (the rule-based baseline in the ego seat); actions are checked and then ignored."""
    ego_class: int = 0
    """0 car, 1 van, 2 truck."""
    ego_start_speed_mps: float = 6.0
    ego_start_distance_m: float = 35.0
    """Distance from the ego's start to its stop line."""
    max_agents: int = 16
    """N, the number of nearest agents whose histories are observed."""
    observe_raster: bool = True
    neighbour_inputs: int = 0
    """K > 0: add ``obs["neighbour_inputs"]``, the prediction inputs of the K nearest vehicles as the
    datasets build them (see :func:`envs.observations.observation_space`), for a policy that runs a
    trajectory predictor on them (``agents.feature.PredictionFeature``). 0: off."""
    neighbour_inputs_max_neighbours: int = 24
    """Nn, the neighbours kept in each of those inputs (the datasets' ``max_neighbours``)."""
    max_episode_s: float = 40.0
    episodes_per_world: int = 16
    """A fresh world (new traffic; a new layout if ``world.random_layout``) is built by
    ``reset(seed=...)`` and after this many episodes; in between, ``reset()`` removes the old ego
    and places a new one into the running traffic, which skips the warm-up."""
    reward_progress_per_m: float = 0.05
    reward_arrival: float = 5.0
    reward_collision: float = -10.0
    reward_offroad: float = -10.0
    reward_comfort: float = -0.002
    """Times the integral of (longitudinal^2 + lateral^2) acceleration over the step."""
    reward_time_per_s: float = 0.0
    """Per second of the episode (<= 0 makes waiting cost: without it a policy that never enters a
    busy junction loses nothing; the RL tasks set it)."""
    offroad_tolerance_m: float = 0.3
    """How far a corner of the ego may stick out of the drivable area before it is off-road."""
    arrival_distance_m: float = 20.0
    """The ego has arrived this far past the junction exit along its route."""

    def __post_init__(self) -> None:
        cn = type(self).__name__
        if isinstance(self.world, dict):
            object.__setattr__(self, "world", WorldConfig.from_dict(self.world))
        elif not isinstance(self.world, WorldConfig):
            _fail(cn, "world", f"must be a WorldConfig or a dict, got {type(self.world).__name__}")
        self._positive("policy_hz", "ego_start_distance_m", "max_episode_s", "arrival_distance_m")

        k = 1.0 / (self.policy_hz * self.world.dt)
        if abs(k - round(k)) > 1e-6 or round(k) < 1:
            _fail(cn, "policy_hz", f"1 / (policy_hz * world.dt) = {k:g} must be a whole number of physics steps")
        if self.action_mode not in ("continuous", "discrete"):
            _fail(cn, "action_mode", f"must be 'continuous' or 'discrete', got {self.action_mode!r}")
        d = self.discrete_accels
        if not (isinstance(d, (tuple, list)) and len(d) >= 2 and all(isinstance(x, (int, float)) for x in d)):
            _fail(cn, "discrete_accels", f"must be at least two accelerations, got {d!r}")
        object.__setattr__(self, "discrete_accels", tuple(float(x) for x in d))
        self._pair("accel_range", lo=-20.0)
        if not (self.accel_range[0] < 0 < self.accel_range[1]):
            _fail(cn, "accel_range", f"must bracket 0, got {self.accel_range}")
        if self.ego_route not in ROUTES:
            _fail(cn, "ego_route", f"must be one of {ROUTES}, got {self.ego_route!r}")
        self._int_range("ego_class", 0, len(VEHICLE_CLASSES) - 1)
        arm = self.ego_arm
        if isinstance(arm, bool) or not (arm in ("random", "minor", "major") or (isinstance(arm, int) and arm >= 0)):
            _fail(cn, "ego_arm", f"must be 'random', 'minor', 'major' or an arm index >= 0, got {arm!r}")
        if isinstance(arm, int) and not self.world.random_layout and arm >= self.world.layout.num_arms:
            _fail(cn, "ego_arm", f"{arm} is not an arm of a {self.world.layout.num_arms}-arm layout")
        if self.ego_driver not in ("policy", "scripted"):
            _fail(cn, "ego_driver", f"must be 'policy' or 'scripted', got {self.ego_driver!r}")
        self._int_range("neighbour_inputs", 0, 64)
        self._int_range("neighbour_inputs_max_neighbours", 1, 512)
        # the start lies on the ego's inbound lane, between the arm end and the stop line (random
        # layouts draw arms of 50 m or more; the stop line lies a crosswalk and 1 m outside the mouth)
        lay = self.world.layout
        arm, crosswalk = (50.0, 4.5) if self.world.random_layout else (lay.arm_length_m, lay.crosswalk_width_m)
        room = arm - crosswalk - 2.0 - VEHICLE_CLASSES[self.ego_class][1] / 2
        if self.ego_start_distance_m > room:
            _fail(cn, "ego_start_distance_m", f"{self.ego_start_distance_m:g} m does not fit on an inbound lane: its "
                  f"stop line lies {room:.1f} m from where a vehicle can start (lower it, or lengthen "
                  f"world.layout.arm_length_m)")
        self._nonneg("ego_start_speed_mps", "offroad_tolerance_m")
        self._int_range("max_agents", 1, 256)
        self._int_range("episodes_per_world", 1)
        if not isinstance(self.observe_raster, bool):
            _fail(cn, "observe_raster", f"must be a bool, got {self.observe_raster!r}")
        for n in ("reward_progress_per_m", "reward_arrival", "reward_collision", "reward_offroad", "reward_comfort",
                  "reward_time_per_s"):
            v = getattr(self, n)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                _fail(cn, n, f"must be a finite number, got {v!r}")

    @property
    def steps_per_action(self) -> int:
        return int(round(1.0 / (self.policy_hz * self.world.dt)))


def action_space(cfg: IntersectionConfig) -> spaces.Space:
    """One vehicle's action space (shared by the Gymnasium and PettingZoo environments)."""
    if cfg.action_mode == "continuous":
        lo, hi = cfg.accel_range
        return spaces.Box(np.array([lo, -STEER_MAX], np.float32), np.array([hi, STEER_MAX], np.float32))
    return spaces.Discrete(len(cfg.discrete_accels))


def check_render_mode(render_mode: str | None, metadata: dict) -> str | None:
    if render_mode is not None and render_mode not in metadata["render_modes"]:
        raise ValueError(f"render_mode must be one of {metadata['render_modes']} or None, got {render_mode!r}")
    return render_mode


def render_fps(policy_hz: float) -> int | float:
    """Frames per second of rendering: one frame per action, an int when whole (as
    ``gymnasium.utils.play`` requires)."""
    return int(policy_hz) if float(policy_hz).is_integer() else float(policy_hz)


def human_window(render_mode: str | None, title: str):
    """The window of ``render_mode="human"`` (None for other modes); raises a clear error at once
    when pygame-ce is missing or there is no display."""
    if render_mode != "human":
        return None
    from .render import HumanWindow

    return HumanWindow(title)


def render_env(env, highlight: int | None = None) -> np.ndarray | None:
    """``env.render()`` of either env: None without a render mode or a world; else the frame of the
    whole junction (``highlight``: a vehicle slot drawn with its route), returned ("rgb_array") or
    drawn in the human window (see :func:`show_frame`). The renderer is built once per world."""
    if env.render_mode is None or env.world is None:
        return None
    if env._renderer is None:
        from .render import FrameRenderer

        env._renderer = FrameRenderer(env.world)
    return show_frame(env, env._renderer.render(highlight=highlight, route_of=highlight))


def show_frame(env, frame: np.ndarray) -> np.ndarray | None:
    """What ``env.render()`` returns for ``frame``: the frame itself, or None once it is drawn in
    the human window at ``env.metadata["render_fps"]``."""
    if env.render_mode == "human":
        env._window.show(frame, env.metadata["render_fps"])
        return None
    return frame


def fresh_world(world: World | None, cfg: WorldConfig, seed: int, learners: int = 1) -> World:
    """``world`` reset with ``seed``, or a new world if there is none yet, keeping a vehicle slot
    free for each of the ``learners``."""
    if world is None:
        return World(cfg, seed=seed, reserved_slots=learners)
    world.reset(seed=seed)
    return world


def align_to_sample(world: World, learners: list[Learner]) -> None:
    """Step, with the learning vehicles coasting under their controllers, to the next 2 Hz sample,
    so that freshly placed vehicles have one (they never do at the moment they are placed); their
    progress and contact baselines start there."""
    k = (-world.step_count) % world.config.steps_per_sample
    for ln in learners:
        if world.external[ln.slot]:  # (a scripted ego drives itself)
            world.command(ln.slot, 0.0, 0.0)
    world.step(k if k else world.config.steps_per_sample)
    for ln in learners:
        ln.s_prev = float(world.s[ln.slot])
        ln.n_contacts = len(world.contacts)


class Learner:
    """Bookkeeping of one learning vehicle: spawn, command, reward terms, end of its episode."""

    def __init__(self, cfg: IntersectionConfig):
        self.cfg = cfg
        self.slot = -1
        self.agent_id = -1
        self.done = False

    def spawn(self, world: World, rng: np.random.Generator, fresh: bool) -> None:
        """Place the vehicle; in a running world (not ``fresh``) the previous one is removed first."""
        cfg = self.cfg
        L = world.layout
        if not fresh and self.slot >= 0 and world.active[self.slot] and world.agent_id[self.slot] == self.agent_id:
            world.remove(self.slot)  # the previous episode's vehicle
        self.slot = -1
        routes = np.arange(len(L.veh))
        if cfg.ego_route != "random":
            routes = routes[L.route_turn == TURN_NAMES.index(cfg.ego_route)]
        if cfg.ego_arm != "random":
            arms = L.route_entry_arm[routes]
            if isinstance(cfg.ego_arm, int):
                routes = routes[arms == cfg.ego_arm]
            else:
                routes = routes[np.isin(arms, L.major_arms) == (cfg.ego_arm == "major")]
        if len(routes) == 0:
            raise ValueError(f"IntersectionConfig.ego_route / ego_arm: this layout has no {cfg.ego_route!r} route "
                             f"from arm {cfg.ego_arm!r}")
        auto = cfg.action_mode == "discrete"
        length = VEHICLE_CLASSES[cfg.ego_class][1]
        for _ in range(60):
            # turns in random order (each equally likely first), then the lanes offering that turn;
            # on each lane the start ``ego_start_distance_m`` before the stop line, else a queue may
            # hold it: then further back, towards the arm end (deterministic for the rng's state)
            turns = rng.permutation(np.unique(L.route_turn[routes]))
            order = [r for t in turns for r in rng.permutation(routes[L.route_turn[routes] == t])]
            for r in order:
                first = max(length / 2 + 1.0, float(L.route_s_stop[r]) - cfg.ego_start_distance_m)
                for s in np.arange(first, length / 2 + 0.5, -8.0):
                    slot = world.spawn_vehicle(int(r), cls=cfg.ego_class, s=float(s), speed=cfg.ego_start_speed_mps,
                                               external=True, auto_steer=auto)
                    if slot >= 0:
                        if cfg.ego_driver == "scripted":
                            world.release(slot)
                        self._start(world, slot)
                        return
            world.step(world.config.steps_per_sample)  # every lane is queued back to its end: let traffic move
        raise RuntimeError("could not place the learning vehicle: every start position on every lane stayed "
                           "occupied for 30 simulated s; lower world.traffic.vehicle_demand_vphpl (the junction is "
                           "saturated) or, in the PettingZoo env, num_agents")

    def _start(self, world: World, slot: int) -> None:
        L = world.layout
        self.slot = slot
        self.agent_id = int(world.agent_id[slot])
        self.done = False
        p = world.path[slot]
        self.s_arrive = float(L.route_s_mouth_out[p]) + self.cfg.arrival_distance_m
        self.s_prev = float(world.s[slot])
        self.route_id = int(L.route_turn[p])
        self.route = TURN_NAMES[self.route_id]
        self.n_contacts = len(world.contacts)

    def command(self, world: World, action) -> None:
        cfg = self.cfg
        scripted = cfg.ego_driver == "scripted"
        if cfg.action_mode == "discrete":
            a = np.asarray(action)
            if a.shape not in ((), (1,)) or not np.issubdtype(a.dtype, np.integer):
                raise ValueError(f"action must be an integer in [0, {len(cfg.discrete_accels)}), got {action!r}")
            k = int(a.reshape(()))
            if not 0 <= k < len(cfg.discrete_accels):
                raise ValueError(f"action must be an integer in [0, {len(cfg.discrete_accels)}), got {k}")
            if not scripted:
                world.command(self.slot, cfg.discrete_accels[k], 0.0)
            return
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (2,):
            raise ValueError(f"action must have shape (2,) = [acceleration, steering], got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action must be finite, got {a.tolist()}")
        if scripted:
            return
        lo, hi = cfg.accel_range
        world.command(self.slot, float(np.clip(a[0], lo, hi)), float(np.clip(a[1], -STEER_MAX, STEER_MAX)))

    def evaluate(self, world: World, dt: float) -> tuple[float, bool, dict[str, Any]]:
        """Reward terms for the step just simulated, and whether this vehicle's episode ended."""
        cfg = self.cfg
        i = self.slot
        new = world.contacts[self.n_contacts:]
        self.n_contacts = len(world.contacts)
        others = [c[4] if c[1] == self.agent_id else c[3] for c in new if self.agent_id in (c[1], c[2])]
        collided = bool(others)
        hit_ped = any(int(world.cls[j]) == PEDESTRIAN for j in others)
        hit_veh = any(int(world.cls[j]) != PEDESTRIAN for j in others)
        offroad_m = world.offroad_distance(i)
        offroad = offroad_m > cfg.offroad_tolerance_m
        s = float(world.s[i])
        progress = s - self.s_prev
        self.s_prev = s
        arrived = s >= self.s_arrive
        a_lon, a_lat = float(world.accel[i]), float(world.speed[i] * world.yaw_rate[i])
        terms = {
            "progress": cfg.reward_progress_per_m * progress,
            "arrival": cfg.reward_arrival if arrived else 0.0,
            "collision": cfg.reward_collision if collided else 0.0,
            "offroad": cfg.reward_offroad if offroad else 0.0,
            "comfort": cfg.reward_comfort * (a_lon**2 + a_lat**2) * dt,
            "time": cfg.reward_time_per_s * dt,
        }
        terminated = collided or offroad or arrived
        info = {**{f"reward_{k}": v for k, v in terms.items()}, "progress_m": progress,
                "speed_mps": float(world.speed[i]), "collided": collided, "collided_vehicle": hit_veh,
                "collided_pedestrian": hit_ped, "offroad": offroad, "arrived": arrived, "route": self.route_id}
        return float(sum(terms.values())), terminated, info

    def reset_info(self) -> dict[str, Any]:
        """The step info's keys with neutral values (numbers only, so wrappers can tensorize it)."""
        return {**{f"reward_{k}": 0.0 for k in REWARD_TERMS}, "progress_m": 0.0, "speed_mps": 0.0,
                "collided": False, "collided_vehicle": False, "collided_pedestrian": False, "offroad": False,
                "arrived": False, "route": self.route_id}


class IntersectionEnv(gym.Env):
    """A learning vehicle drives its route (left, straight or right) through a road junction among
    scripted vehicles and pedestrians.

    **Action space** (``action_mode``):

    ==============  =========================================  ==================================
    mode            space                                      meaning
    ==============  =========================================  ==================================
    continuous      ``Box([-6, -0.6], [3, 0.6], float32)``     acceleration (m/s^2), steering
                                                               angle (rad, + = left); values out
                                                               of range are clipped
    discrete        ``Discrete(5)``                            acceleration from
                                                               ``discrete_accels``; the route is
                                                               tracked automatically
    ==============  =========================================  ==================================

    NaN or infinite actions, and actions of the wrong shape, raise ``ValueError``.

    **Observation space**: a ``Dict``; see :func:`envs.observations.observation_space` (raster
    [9, H, W] uint8, histories of the ``max_agents`` nearest agents [N, T, 5] with mask and class,
    the ego's history [T, 5], its route one-hot [3] and its goal point [2], all in the ego's frame).
    Observations are taken on the 2 Hz history grid when ``policy_hz`` is 2 (the default).

    **Rewards** (each term in ``info["reward_<term>"]``): ``progress`` = 0.05 per metre along the
    route, ``arrival`` = +5 once ``arrival_distance_m`` past the junction, ``collision`` = -10,
    ``offroad`` = -10, ``comfort`` = -0.002 x integral of squared (longitudinal, lateral)
    acceleration, ``time`` = ``reward_time_per_s`` (default 0) per second.

    **Info** (numbers only, so vector and TorchRL wrappers can stack it): the reward terms,
    ``progress_m``, ``speed_mps``, ``collided`` (with ``collided_vehicle`` and ``collided_pedestrian``
    saying with what), ``offroad``, ``arrived`` and ``route`` (index into
    ``envs.layout.TURN_NAMES``: 0 left, 1 straight, 2 right).

    **Episode end**: *terminated* on a collision (a pymunk contact with any agent), going off-road
    (a corner more than ``offroad_tolerance_m`` outside the drivable area) or arrival; *truncated*
    after ``max_episode_s``. Stepping a finished episode raises ``RuntimeError``.

    **Arguments**: every field of :class:`IntersectionConfig`, as keywords (``world`` as a dict of
    :class:`envs.config.WorldConfig` fields); unknown keys raise ``ValueError``.

    **Rendering** (never changes observations): ``render_mode="rgb_array"``: ``render()`` returns
    a top-down frame [H, W, 3] uint8 of the whole junction; ``"human"``: the same frames in a
    pygame window, drawn by every ``reset`` and ``step`` at ``metadata["render_fps"]`` (=
    ``policy_hz``, real time); needs ``pip install -e ".[human]"`` (pygame-ce) and a display
    (``DISPLAY``/``WAYLAND_DISPLAY``, or ``SDL_VIDEODRIVER=dummy`` headless), else the constructor
    raises an error naming what is missing.

    **Version history**: v1: traffic that flows (two-phase signals with permitted left turns where
    arms lie opposite, demand per lane at HCM LOS C-D, the queue-head rule that ended gridlock,
    arrivals that wait to enter), a world of 48 vehicle slots with one kept free for the learner,
    starts moved back along a queued lane, and the ``human`` render mode. v0: initial release
    (split phasing, saturated traffic that could gridlock; ``make`` of a v0 id now says to use v1).
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 2}

    def __init__(self, render_mode: str | None = None, **config: Any):
        self.config = cfg = IntersectionConfig.from_dict(config)
        self.render_mode = check_render_mode(render_mode, self.metadata)
        self.metadata = {**self.metadata, "render_fps": render_fps(cfg.policy_hz)}
        self._window = human_window(self.render_mode, "jam/Intersection-v1")
        self.action_space = action_space(cfg)
        self.observation_space = observation_space(cfg)
        self.world: World | None = None
        self._learner = Learner(cfg)
        self._renderer = None
        self._finished = True
        self._episodes = 0

    # --------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        fresh = seed is not None or self.world is None or self._episodes >= self.config.episodes_per_world
        if fresh:
            self.world = fresh_world(self.world, self.config.world, int(self.np_random.integers(2**31 - 1)), 1)
            self._renderer = None
            self._episodes = 0
        self._episodes += 1
        self._learner.spawn(self.world, self.np_random, fresh)
        align_to_sample(self.world, [self._learner])
        self._finished = False
        self._elapsed = 0.0
        obs = self._observe()
        if self.render_mode == "human":
            self.render()
        return obs, self._learner.reset_info()

    def step(self, action):
        if self._finished:
            raise RuntimeError("step() called on a finished episode: call reset() first")
        cfg, w, ego = self.config, self.world, self._learner
        ego.command(w, action)
        w.step(cfg.steps_per_action)
        dt = cfg.steps_per_action * cfg.world.dt
        self._elapsed += dt
        reward, terminated, info = ego.evaluate(w, dt)
        truncated = not terminated and self._elapsed >= cfg.max_episode_s - 1e-9
        obs = self._observe()
        if terminated or truncated:
            self._finished = True
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, info

    def _observe(self) -> dict[str, np.ndarray]:
        return build_observation(self.world, self._learner.slot, self.config)

    def render(self):
        """"rgb_array": the frame [H, W, 3] uint8; "human": draws it in the window (also done by
        every reset and step) and returns None; no render_mode: None."""
        live = self.world is not None and self.world.active[self._learner.slot]
        return render_env(self, self._learner.slot if live else None)

    def close(self) -> None:
        self._renderer = None
        if self._window is not None:
            self._window.close()
