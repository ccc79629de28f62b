"""Time of one PPO minibatch step (ClipPPOLoss forward and backward, Adam) of the ego policy, with
the raster as the policy sees it (max-pooled by ``raster_pool``, :class:`agents.policy.PoolRaster`)
and whole (``raster_pool=1``), measured side by side in one run on the same collected frames.

    python bench/ppo_update.py [--minibatch 256] [--repeats 8]

The last line is a JSON object: ``ms_per_minibatch_pool4``, ``ms_per_minibatch_pool1`` and their ratio.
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
    ap.add_argument("--minibatch", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=8, help="timed steps per setting (alternating)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args()
    tune_malloc()  # as the jam command line runs (training/malloc.py)
    if args.threads:
        torch.set_num_threads(args.threads)
    from tensordict.nn import set_composite_lp_aggregate
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    set_composite_lp_aggregate(False).set()
    setups = {}
    for pool in (4, 1):
        cfg = RLConfig(raster_pool=pool)
        env = make_env(cfg, None)
        torch.manual_seed(0)
        actor, value = build_modules(cfg, env)
        env.set_seed(0)
        with torch.no_grad():
            data = env.rollout(args.minibatch // cfg.envs_per_collector, actor, break_when_any_done=False)
            GAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=value, average_gae=True)(data)
        loss_fn = ClipPPOLoss(actor, value, clip_epsilon=cfg.clip_epsilon, entropy_coeff=cfg.entropy_coef,
                              critic_coeff=cfg.critic_coef, loss_critic_type="smooth_l1", normalize_advantage=True)
        opt = torch.optim.Adam(list(actor.parameters()) + list(value.parameters()), lr=cfg.lr)
        setups[pool] = (loss_fn, opt, data.reshape(-1))
        env.close()

    def step(pool: int) -> float:
        loss_fn, opt, batch = setups[pool]
        t0 = time.perf_counter()
        ld = loss_fn(batch)
        loss = ld["loss_objective"] + ld["loss_critic"] + ld["loss_entropy"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        return time.perf_counter() - t0

    for pool in setups:  # warm-up
        step(pool)
    times = {pool: [] for pool in setups}
    for _ in range(args.repeats):
        for pool in setups:
            times[pool].append(step(pool) * 1e3)
    med = {pool: statistics.median(v) for pool, v in times.items()}
    for pool, v in times.items():
        print(f"raster_pool {pool}: median {med[pool]:.0f} ms per {args.minibatch}-frame minibatch "
              f"({', '.join(f'{x:.0f}' for x in v)})")
    print(f"pooled / whole: {med[4] / med[1]:.2f}; torch threads {torch.get_num_threads()}")
    print(json.dumps({"ms_per_minibatch_pool4": med[4], "ms_per_minibatch_pool1": med[1],
                      "ratio": med[4] / med[1], "minibatch": args.minibatch, "repeats": args.repeats,
                      "torch_threads": torch.get_num_threads()}))


if __name__ == "__main__":
    main()
