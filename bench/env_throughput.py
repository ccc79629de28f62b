"""Gymnasium env throughput against highway-env's intersection-v0, side by side in one run.

    pip install -e ".[bench]"      # highway-env, for the comparison
    python bench/env_throughput.py [--quick]

Ours: ``jam/Intersection-v1`` at its default config, with full observations (raster + histories)
every step, random actions; theirs: ``intersection-v0`` at its default config (1 action per
simulated second, 15 Hz simulation). Both are measured as simulated seconds per wall second (median
over repeated blocks), and ours also through ``gymnasium.make_vec`` with 2 async processes. The
last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402,F401
from envs.intersection_env import IntersectionConfig  # noqa: E402


def run_blocks(env, steps: int, blocks: int, sim_dt: float) -> tuple[float, float]:
    """Median steps/s and simulated s per wall s over ``blocks`` blocks of ``steps`` steps."""
    env.reset(seed=0)
    env.action_space.seed(0)
    rates = []
    for _ in range(blocks):
        t0 = time.perf_counter()
        for _ in range(steps):
            _, _, term, trunc, _ = env.step(env.action_space.sample())
            if term or trunc:
                env.reset()
        rates.append(steps / (time.perf_counter() - t0))
    med = float(np.median(rates))
    return med, med * sim_dt


def ours(steps: int, blocks: int, **config) -> dict:
    env = gym.make("jam/Intersection-v1", **config)
    sim_dt = 1.0 / env.unwrapped.config.policy_hz
    sps, sim = run_blocks(env, steps, blocks, sim_dt)
    env.close()
    return {"steps_per_second": sps, "sim_seconds_per_wall_second": sim, "seconds_per_step": sim_dt}


def ours_async(steps: int, blocks: int) -> dict:
    vec = gym.make_vec("jam/Intersection-v1", num_envs=2, vectorization_mode="async")
    sim_dt = 1.0 / IntersectionConfig().policy_hz
    vec.reset(seed=0)
    vec.action_space.seed(0)
    rates = []
    for _ in range(blocks):
        t0 = time.perf_counter()
        for _ in range(steps):
            vec.step(vec.action_space.sample())  # autoreset on episode end
        rates.append(2 * steps / (time.perf_counter() - t0))
    vec.close()
    med = float(np.median(rates))
    return {"async2_env_steps_per_second": med, "async2_sim_seconds_per_wall_second": med * sim_dt}


def theirs(steps: int, blocks: int) -> dict | None:
    try:
        import highway_env
    except ImportError:
        return None
    gym.register_envs(highway_env)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make("intersection-v0")
    cfg = env.unwrapped.config
    sim_dt = 1.0 / cfg["policy_frequency"]
    sps, sim = run_blocks(env, steps, blocks, sim_dt)
    env.close()
    return {"highway_env_steps_per_second": sps, "highway_env_sim_seconds_per_wall_second": sim,
            "highway_env_version": getattr(highway_env, "__version__", "?")}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    blocks = 3 if args.quick else 7
    mine = ours(100 if args.quick else 300, blocks)
    print(f"jam/Intersection-v1: {mine['steps_per_second']:.0f} steps/s = "
          f"{mine['sim_seconds_per_wall_second']:.0f} simulated s per wall s (raster + histories every step)")
    other = theirs(10 if args.quick else 30, blocks)
    result = dict(mine)
    if other is None:
        print("highway-env is not installed (pip install -e '.[bench]'): no comparison")
    else:
        result.update(other)
        result["ratio_vs_highway_env"] = mine["sim_seconds_per_wall_second"] / other[
            "highway_env_sim_seconds_per_wall_second"]
        print(f"highway-env intersection-v0: {other['highway_env_steps_per_second']:.1f} steps/s = "
              f"{other['highway_env_sim_seconds_per_wall_second']:.1f} simulated s per wall s")
        print(f"ratio (simulated s per wall s, ours / theirs): {result['ratio_vs_highway_env']:.1f}")
        # the same measure with our policy at highway-env's default rate (1 action per simulated s)
        one = ours(50 if args.quick else 150, blocks, policy_hz=1.0)
        result["sim_seconds_per_wall_second_policy_1hz"] = one["sim_seconds_per_wall_second"]
        result["ratio_vs_highway_env_policy_1hz"] = one["sim_seconds_per_wall_second"] / other[
            "highway_env_sim_seconds_per_wall_second"]
        print(f"with policy_hz=1 (highway-env's policy rate): {one['sim_seconds_per_wall_second']:.0f} simulated s "
              f"per wall s, ratio {result['ratio_vs_highway_env_policy_1hz']:.1f}")
    vec = ours_async(50 if args.quick else 200, blocks)
    result.update(vec)
    print(f"make_vec async x2: {vec['async2_env_steps_per_second']:.0f} env steps/s = "
          f"{vec['async2_sim_seconds_per_wall_second']:.0f} simulated s per wall s")
    result["target_ratio"] = 30
    print(json.dumps(result))


if __name__ == "__main__":
    main()
