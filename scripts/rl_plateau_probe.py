"""Has PPO without the feature stopped improving? Evaluate three PPO runs (continued with
``jam rl train --resume --frames N``) on the experiment's 100 evaluation seeds and run the
experiment's plateau check on their training curves; write the figures to a JSON file.

    python scripts/rl_plateau_probe.py RUNS_DIR results/rl_ppo_200k.json   # RUNS_DIR/ppo-s{0,1,2}
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents.experiment import evaluate_arm, plateau, run_dir  # noqa: E402
from agents.rl import load_rl_checkpoint  # noqa: E402
from training.datagen import _atomic_write_bytes  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", type=Path, help="folder holding ppo-s0, ppo-s1, ... (as jam rl experiment names them)")
    ap.add_argument("out", type=Path, help="JSON file to write")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--episodes", type=int, default=100)
    args = ap.parse_args()
    seeds = tuple(int(s) for s in args.seeds.split(","))
    frames = set()
    for s in seeds:
        run = run_dir(args.runs, "ppo", s)
        if not (run / "last.pt").exists():
            sys.exit(f"error: {run} holds no RL run (no last.pt)")
        frames.add(int(load_rl_checkpoint(run)["frames"]))
    if len(frames) != 1:
        sys.exit(f"error: the runs were trained for different numbers of frames: {sorted(frames)}")
    evaluation, _ = evaluate_arm(args.runs, "ppo", seeds, args.episodes, progress=False)
    rep = {"frames": frames.pop(), "seeds": list(seeds), "episodes_per_policy": args.episodes,
           "evaluation": evaluation, "plateau": plateau(args.runs, "ppo", seeds)}
    _atomic_write_bytes(args.out, json.dumps(rep, indent=2).encode())
    e, p = rep["evaluation"], rep["plateau"]
    print(f"ppo at {rep['frames']:,} frames: success {e['success']:.2f} {e['success_ci95']}, collision "
          f"{e['collision']:.2f} {e['collision_ci95']}; return change over the last quarter "
          f"{p['change']['episode_return']:+.2f} {p['change_ci95']['episode_return']}, improving: {p['improving']}")


if __name__ == "__main__":
    main()
