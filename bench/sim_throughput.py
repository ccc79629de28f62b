"""Simulator and raster throughput (issue: simulator). Prints its figures; the last line is JSON.

    python bench/sim_throughput.py [--quick]

* ``sim_seconds_per_wall_second``: simulated seconds per wall-clock second on one core, with about
  20 vehicles and 10 pedestrians alive and no observations (median over repeated 1,000-step blocks).
* ``raster_ms_default`` / ``raster_ms_0p1``: one target's full raster (static layers, signals,
  agents with faded history) at 0.5 m/px (100x100) and 0.1 m/px (500x500), median per call.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import numpy as np  # noqa: E402

from envs import World, WorldConfig  # noqa: E402

BUSY = {"max_vehicles": 20, "max_pedestrians": 10, "vehicle_demand_vphpl": 360.0, "pedestrian_rate_per_arm": 0.1}


def sim_throughput(blocks: int, steps: int) -> dict:
    w = World(WorldConfig(traffic=BUSY), seed=0)
    per_step, n_veh, n_ped = [], [], []
    for _ in range(blocks):
        t0 = time.perf_counter()
        w.step(steps)
        per_step.append((time.perf_counter() - t0) / steps)
        n_veh.append(len(w.vehicle_slots))
        n_ped.append(len(w.pedestrian_slots))
    med = float(np.median(per_step))
    return {
        "sim_seconds_per_wall_second": w.config.dt / med,
        "step_us_median": med * 1e6,
        "step_us_min": min(per_step) * 1e6,
        "mean_vehicles": float(np.mean(n_veh)),
        "mean_pedestrians": float(np.mean(n_ped)),
        "contacts": len(w.contacts),
    }


def raster_ms(mpp: float, reps: int) -> tuple[float, int]:
    w = World(WorldConfig(traffic=BUSY, raster={"meters_per_pixel": mpp}), seed=1)
    w.step(5 - w.step_count % 5)  # land on a 2 Hz sample
    slots = [int(s) for s in w.vehicle_slots if w.hist_id[w.hist_ptr, s] == w.agent_id[s]]
    out = np.empty((9, w.config.raster.height, w.config.raster.width), np.uint8)
    w.raster(slots[0], out=out)  # build the static layers (once per layout)
    times = []
    for k in range(reps):
        s = slots[k % len(slots)]
        t0 = time.perf_counter()
        w.raster(s, out=out)
        times.append(time.perf_counter() - t0)
    n_agents = int(w.history_world()["valid"][-1].sum())
    return float(np.median(times)) * 1e3, n_agents


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (smoke test)")
    args = ap.parse_args()
    blocks, reps = (3, 200) if args.quick else (15, 3000)
    sim = sim_throughput(blocks, 1000)
    print(f"simulation: {sim['sim_seconds_per_wall_second']:.0f} simulated s per wall s "
          f"(median step {sim['step_us_median']:.1f} us, best {sim['step_us_min']:.1f} us; "
          f"{sim['mean_vehicles']:.1f} vehicles, {sim['mean_pedestrians']:.1f} pedestrians alive; "
          f"{sim['contacts']} contacts)")
    r05, n05 = raster_ms(0.5, reps)
    print(f"raster 0.5 m/px (100x100): {r05:.4f} ms median per target ({n05} agents in the scene)")
    r01, n01 = raster_ms(0.1, max(reps // 5, 50))
    print(f"raster 0.1 m/px (500x500): {r01:.4f} ms median per target ({n01} agents in the scene)")
    result = {**sim, "raster_ms_default": r05, "raster_ms_0p1": r01,
              "targets": {"sim_seconds_per_wall_second": 1500, "raster_ms_default": 0.1, "raster_ms_0p1": 2.0}}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
