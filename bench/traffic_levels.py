"""How the traffic runs, as traffic engineers measure it: throughput, HCM control delay and level of
service, and the share of vehicles standing, over many worlds. Prints a table; the last line is JSON.

    python bench/traffic_levels.py [--seeds 10] [--random-seeds 40] [--seconds 600] [--out results/traffic]

Three settings: the default world (the fixed 4-arm two-phase junction, default demand), random
layouts (signalized and priority junctions, 3 and 4 arms, 1-3 lanes) at the default demand, and the
``peak`` traffic preset on the default junction. Each world runs ``--seconds`` simulated seconds
after its warm-up. These are simulation outcomes, not timings: a busy machine gives the same figures.
With ``--out`` it writes ``traffic.md`` and ``traffic.json`` there.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from envs import WorldConfig  # noqa: E402
from envs.config import TrafficConfig  # noqa: E402
from envs.traffic import measure_traffic  # noqa: E402


def setting(name: str, cfg: WorldConfig, seeds: range, seconds: float) -> dict:
    reps = [measure_traffic(cfg, seed=s, duration_s=seconds) for s in tqdm(seeds, desc=name, leave=False)]
    sig = [r for r in reps if r.control.startswith("signalized")]
    twsc = [r for r in reps if not r.control.startswith("signalized")]
    return {
        "setting": name, "worlds": len(reps), "seconds": seconds,
        "throughput_vph_median": float(np.median([r.throughput_vph for r in reps])),
        "demand_vph_median": float(np.median([r.demand_vph for r in reps])),
        "delay_s_median": float(np.median([r.mean_delay_s for r in reps])),
        "delay_s_p90": float(np.percentile([r.mean_delay_s for r in reps], 90)),
        "signalized_delay_s_median": float(np.median([r.mean_delay_s for r in sig])) if sig else None,
        "two_way_stop_minor_delay_s_median": float(np.median([r.minor_delay_s for r in twsc])) if twsc else None,
        "los": dict(sorted(Counter(r.los for r in reps).items())),
        "standing_share_mean": float(np.mean([r.standing_share for r in reps])),
        "waiting_to_enter_median": float(np.median([r.waiting_to_enter for r in reps])),
        "turned_away": int(sum(r.turned_away for r in reps)),
        "left_delay_s_median": float(np.nanmedian([r.delay_by_turn_s["left"] for r in reps])),
    }


def markdown(rows: list[dict]) -> str:
    out = ["| setting | worlds | veh/h through (demand) | control delay s/veh, median (p90) | LOS count | "
           "standing | waiting to enter | left-turn delay s |", "|---|---:|---:|---:|---|---:|---:|---:|"]
    for r in rows:
        los = ", ".join(f"{k} {v}" for k, v in r["los"].items())
        out.append(f"| {r['setting']} | {r['worlds']} "
                   f"| {r['throughput_vph_median']:.0f} ({r['demand_vph_median']:.0f}) "
                   f"| {r['delay_s_median']:.1f} ({r['delay_s_p90']:.1f}) | {los} | {r['standing_share_mean']:.0%} "
                   f"| {r['waiting_to_enter_median']:.0f} | {r['left_delay_s_median']:.1f} |")
    return "\n".join(out) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10, help="worlds of the default and peak settings")
    ap.add_argument("--random-seeds", type=int, default=40, help="random-layout worlds")
    ap.add_argument("--seconds", type=float, default=600.0)
    ap.add_argument("--out", help="folder for traffic.md and traffic.json")
    a = ap.parse_args()
    rows = [
        setting("default", WorldConfig(), range(a.seeds), a.seconds),
        setting("random layouts", WorldConfig(random_layout=True), range(a.random_seeds), a.seconds),
        setting("peak", WorldConfig(traffic=TrafficConfig.preset("peak")), range(a.seeds), a.seconds),
    ]
    md = markdown(rows)
    print(md)
    if a.out:
        from training.datagen import _atomic_write_bytes

        out = Path(a.out)
        head = ("# Traffic levels\n\n`python bench/traffic_levels.py --out results/traffic` "
                f"({a.seconds:.0f} simulated s per world after the warm-up). Control delay and level of service "
                "as the HCM defines them (signalized: LOS C 20-35 s, D 35-55 s, F > 80 s; two-way stop, graded "
                "on the minor road: C 15-25 s, D 25-35 s); see `envs/traffic.py`.\n\n")
        _atomic_write_bytes(out / "traffic.md", (head + md).encode())
        _atomic_write_bytes(out / "traffic.json", (json.dumps(rows, indent=2) + "\n").encode())
    print(json.dumps({"settings": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
