"""Road-intersection simulator (pymunk) and its RL environments."""

from .config import LayoutConfig, RasterConfig, TrafficConfig, WorldConfig
from .layout import Layout, sample_layout
from .world import World

__all__ = ["LayoutConfig", "RasterConfig", "TrafficConfig", "WorldConfig", "Layout", "World", "sample_layout"]
