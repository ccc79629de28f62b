"""Road-intersection simulator (pymunk) and its RL environments.

Importing this package registers the Gymnasium ids ``jam/Intersection-v1`` (continuous actions) and
``jam/IntersectionDiscrete-v1`` (discrete accelerations, automatic steering), and the PettingZoo id
``jam/intersection-v1``; ``gymnasium.make("envs:jam/Intersection-v1")`` imports it on demand.
"""

import gymnasium as _gym
import pettingzoo as _pz

from .config import LayoutConfig, RasterConfig, TrafficConfig, WorldConfig
from .layout import Layout, sample_layout
from .world import World

__all__ = ["LayoutConfig", "RasterConfig", "TrafficConfig", "WorldConfig", "Layout", "World", "sample_layout"]

if "jam/Intersection-v1" not in _gym.registry:
    _gym.register(id="jam/Intersection-v1", entry_point="envs.intersection_env:IntersectionEnv")
    _gym.register(id="jam/IntersectionDiscrete-v1", entry_point="envs.intersection_env:IntersectionEnv",
                  kwargs={"action_mode": "discrete"})
if "jam/intersection-v1" not in _pz.parallel_registry:
    _pz.register("parallel", "jam/intersection-v1", entry_point="envs.intersection_v1:parallel_env")
