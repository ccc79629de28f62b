"""PettingZoo environment ``jam/intersection-v1``: several learning vehicles cross the junction
among scripted traffic and pedestrians.

Module conventions of PettingZoo: :func:`parallel_env` builds the native :class:`raw_env`
(a ``ParallelEnv``: physics steps once per joint action, never once per agent), :func:`env` its AEC
version through ``parallel_to_aec``.

Each agent ``vehicle_<i>`` observes, acts and is rewarded exactly as the ego of
:class:`envs.intersection_env.IntersectionEnv` (same spaces, reward terms and termination rules);
an agent whose episode terminated leaves the world and ``agents``. All are truncated together after
``max_episode_s``. Arguments: the fields of :class:`MultiIntersectionConfig`, and ``render_mode``
("rgb_array" or "human", as in the Gymnasium env; frames show the whole junction, no agent
highlighted).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from .intersection_env import (
    IntersectionConfig,
    Learner,
    action_space,
    align_to_sample,
    check_render_mode,
    fresh_world,
    human_window,
    render_env,
    render_fps,
)
from .observations import build_observation, observation_space
from .world import World

__all__ = ["MultiIntersectionConfig", "raw_env", "parallel_env", "env"]


@dataclass(frozen=True)
class MultiIntersectionConfig(IntersectionConfig):
    """:class:`IntersectionConfig` plus the number of learning vehicles."""

    num_agents: int = 2

    def __post_init__(self) -> None:
        super().__post_init__()
        self._int_range("num_agents", 1, self.world.traffic.max_vehicles)


class raw_env(ParallelEnv):  # noqa: N801  (PettingZoo's module convention)
    metadata = {"name": "jam/intersection-v1", "render_modes": ["rgb_array", "human"], "render_fps": 2,
                "is_parallelizable": True}

    def __init__(self, render_mode: str | None = None, **config: Any):
        self.config = cfg = MultiIntersectionConfig.from_dict(config)
        self.render_mode = check_render_mode(render_mode, self.metadata)
        self.metadata = {**self.metadata, "render_fps": render_fps(cfg.policy_hz)}
        self._window = human_window(self.render_mode, "jam/intersection-v1")
        self.possible_agents = [f"vehicle_{i}" for i in range(cfg.num_agents)]
        self.agents: list[str] = []
        obs_space = observation_space(cfg)
        act_space = action_space(cfg)
        # cached: observation_space(agent) returns the same object every call
        self._obs_spaces = {a: obs_space for a in self.possible_agents}
        self._act_spaces = {a: act_space for a in self.possible_agents}
        self._learners = {a: Learner(cfg) for a in self.possible_agents}
        self.world: World | None = None
        self._renderer = None
        self._rng = np.random.default_rng()

    def observation_space(self, agent: str) -> spaces.Space:
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self._act_spaces[agent]

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.world = fresh_world(self.world, self.config.world, int(self._rng.integers(2**31 - 1)),
                                 self.config.num_agents)
        self._renderer = None
        for a in self.possible_agents:
            self._learners[a].spawn(self.world, self._rng, fresh=True)
        self.agents = list(self.possible_agents)
        align_to_sample(self.world, [self._learners[a] for a in self.agents])
        self._elapsed = 0.0
        obs = {a: self._observe(a) for a in self.agents}
        infos = {a: self._learners[a].reset_info() for a in self.agents}
        if self.render_mode == "human":
            self.render()
        return obs, infos

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("step() called with no live agents: call reset() first")
        missing = [a for a in self.agents if a not in actions]
        extra = [a for a in actions if a not in self.agents]
        if missing or extra:
            raise ValueError(f"actions must cover exactly the live agents {self.agents}: "
                             f"missing {missing}, not live {extra}")
        cfg, w = self.config, self.world
        for a in self.agents:
            self._learners[a].command(w, actions[a])
        w.step(cfg.steps_per_action)
        dt = cfg.steps_per_action * cfg.world.dt
        self._elapsed += dt
        truncate = self._elapsed >= cfg.max_episode_s - 1e-9
        rewards, terms, truncs, infos, obs = {}, {}, {}, {}, {}
        for a in self.agents:
            r, done, info = self._learners[a].evaluate(w, dt)
            rewards[a], terms[a], infos[a] = r, done, info
            truncs[a] = truncate and not done
            obs[a] = self._observe(a)
        for a in list(self.agents):
            if terms[a] or truncs[a]:
                self.agents.remove(a)
                w.remove(self._learners[a].slot)  # out of the way of the others
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terms, truncs, infos

    def _observe(self, agent: str) -> dict[str, np.ndarray]:
        return build_observation(self.world, self._learners[agent].slot, self.config)

    def render(self):
        """"rgb_array": the frame [H, W, 3] uint8; "human": draws it in the window (also done by
        every reset and step) and returns None; no render_mode: None."""
        return render_env(self)

    def close(self) -> None:
        self._renderer = None
        if self._window is not None:
            self._window.close()


def parallel_env(**config: Any) -> raw_env:
    """The native ParallelEnv."""
    return raw_env(**config)


def env(**config: Any):
    """The AEC version (``parallel_to_aec`` of :func:`parallel_env`)."""
    return parallel_to_aec(parallel_env(**config))
