"""Collection speed of the PPO ego policy with and without the predictor feature.

Two TorchRL Collectors (the real ones of ``jam rl train``: the task's SerialEnv, the PPO actor of
:mod:`agents.policy`), one with :class:`agents.feature.PredictionFeature` and one without, collect
batches in alternation (so machine noise hits both alike); the medians of their frames per
second and their ratio are printed, the last line a JSON object.

The feature's predictor: ``--predictor RUN`` (any project checkpoint), else an untrained MHA-JAM
of the default config (the same computation as a trained one).

    python bench/rl_throughput.py [--predictor runs/nuscenes/mha-jam] [--batches 6] [--bf16]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from agents.rl import RLConfig, build_modules, make_env  # noqa: E402
from training.malloc import tune_malloc  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--predictor", help="predictor run folder (default: an untrained MHA-JAM)")
    ap.add_argument("--task", default="unprotected-left")
    ap.add_argument("--envs", type=int, default=4, help="envs per collector (one predictor call for all)")
    ap.add_argument("--frames-per-batch", type=int, default=256)
    ap.add_argument("--batches", type=int, default=6, help="timed batches per arm (after one warm-up batch)")
    ap.add_argument("--neighbours", type=int, default=6, help="K, vehicles forecast per env")
    ap.add_argument("--bf16", action="store_true", help="run the predictor under bf16 autocast")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args()
    tune_malloc()  # as the jam command line runs (training/malloc.py)
    if args.threads:
        torch.set_num_threads(args.threads)

    from torchrl.collectors import Collector

    from predictor.interface import LearnedPredictor
    from predictor.registry import build_model

    if args.predictor:
        from training.checkpoint import load_predictor

        predictor = load_predictor(args.predictor)
        name = args.predictor
    else:
        predictor = LearnedPredictor(build_model("mha-jam", {}), name="mha-jam (untrained)")
        name = "mha-jam (untrained, default config)"

    def env_fn(feature: bool):
        cfg = RLConfig(task=args.task, predictor="cv" if feature else "none", neighbour_inputs=args.neighbours,
                       envs_per_collector=args.envs, frames_per_batch=args.frames_per_batch,
                       minibatch_size=min(256, args.frames_per_batch), predictor_bf16=args.bf16)
        return cfg, make_env(cfg, predictor.raster, predictor=predictor if feature else None)

    collectors, fps = {}, {"without": [], "with": []}
    for arm in fps:
        cfg, env = env_fn(arm == "with")
        actor, _ = build_modules(cfg, env)
        env.set_seed(0)
        collectors[arm] = iter(Collector(env, actor, frames_per_batch=args.frames_per_batch, total_frames=-1,
                                         auto_register_policy_transforms=False))
        next(collectors[arm])  # warm-up: world builds, first calls
    for _ in range(args.batches):
        for arm, it in collectors.items():
            t0 = time.perf_counter()
            next(it)
            fps[arm].append(args.frames_per_batch / (time.perf_counter() - t0))
    med = {arm: statistics.median(v) for arm, v in fps.items()}
    ratio = med["with"] / med["without"]
    print(f"predictor: {name}; {args.envs} envs per collector, K = {args.neighbours} vehicles forecast per env, "
          f"torch threads {torch.get_num_threads()}, bf16 {args.bf16}")
    for arm in fps:
        print(f"{arm:8s} feature: median {med[arm]:7.1f} frames/s over {args.batches} batches of "
              f"{args.frames_per_batch} ({', '.join(f'{x:.0f}' for x in fps[arm])})")
    print(f"ratio with / without: {ratio:.2f} (target >= 0.5)")
    print(json.dumps({"frames_per_second_without_feature": med["without"],
                      "frames_per_second_with_feature": med["with"],
                      "ratio": ratio, "predictor": name, "envs_per_collector": args.envs,
                      "neighbour_inputs": args.neighbours, "frames_per_batch": args.frames_per_batch,
                      "batches": args.batches, "torch_threads": torch.get_num_threads(), "bf16": args.bf16}))


if __name__ == "__main__":
    main()
