"""Multi-agent PPO on the PettingZoo env through TorchRL's ``PettingZooWrapper``: a short example
for researchers (IPPO with one set of parameters shared by every learning vehicle).

    python -m agents.marl --agents 3 --frames 20000 --out runs/ippo

Each vehicle acts on its own observation (:func:`envs.observations.observation_space`) with the
same actor and critic (:func:`agents.policy.make_actor_critic` reading the ``("vehicle",
"observation")`` group); GAE and ClipPPOLoss run on the group's keys. Vehicles that finish early
are masked by the wrapper (``use_mask``) and stay done, contributing zero reward.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["make_marl_env", "train_ippo"]

GROUP = "vehicle"


def make_marl_env(num_agents: int = 2, seed: int = 0, raster_pool: int = 4, **env_kw: Any):
    """The PettingZoo ParallelEnv ``jam/intersection-v1`` (discrete actions) as a TorchRL env whose
    agents form one group, ``"vehicle"``; their rasters (with ``observe_raster``) max-pooled by
    ``raster_pool`` as the single-ego policy sees them (:class:`agents.policy.PoolRaster`)."""
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper
    from torchrl.envs.transforms import Compose, RewardSum, TransformedEnv

    from envs.intersection_v1 import parallel_env

    from .policy import PoolRaster

    pz = parallel_env(num_agents=num_agents, **{"action_mode": "discrete", **env_kw})
    env = PettingZooWrapper(pz, categorical_actions=True, use_mask=True, seed=seed)
    ts = [RewardSum(in_keys=[(GROUP, "reward")], out_keys=[(GROUP, "episode_reward")])]
    if raster_pool > 1 and "raster" in env.observation_spec[GROUP, "observation"].keys():
        ts.insert(0, PoolRaster(raster_pool, key=(GROUP, "observation", "raster")))
    return TransformedEnv(env, Compose(*ts))


def train_ippo(frames: int = 2048, num_agents: int = 2, frames_per_batch: int = 256, ppo_epochs: int = 2,
               minibatch_size: int = 64, lr: float = 3e-4, seed: int = 0, width: int = 32,
               out: str | Path | None = None, env_kw: dict | None = None, log=print) -> list[dict[str, float]]:
    """Train shared-parameter IPPO for ``frames`` env steps; returns one metrics row per batch
    (and writes ``out/ippo.pt`` with the actor and critic when ``out`` is given)."""
    from tensordict.nn import set_composite_lp_aggregate
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
    from torchrl.objectives import ClipPPOLoss, ValueEstimators

    from .policy import make_actor_critic

    set_composite_lp_aggregate(False).set()
    torch.manual_seed(seed)
    env_kw = {"observe_raster": False, **(env_kw or {})}
    env = make_marl_env(num_agents, seed, **env_kw)
    spec = env.observation_spec[GROUP, "observation"]
    actor, critic = make_actor_critic(int(env.full_action_spec[GROUP, "action"].space.n), int(spec["ego"].shape[-2]),
                                      with_raster="raster" in spec.keys(), width=width,
                                      obs_prefix=(GROUP, "observation"), out_prefix=(GROUP,))
    collector = Collector(env, actor, frames_per_batch=frames_per_batch, total_frames=frames,
                          auto_register_policy_transforms=False)
    loss = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_coeff=0.01, normalize_advantage=True)
    loss.set_keys(reward=(GROUP, "reward"), action=(GROUP, "action"), sample_log_prob=(GROUP, "action_log_prob"),
                  value=(GROUP, "state_value"), done=(GROUP, "done"), terminated=(GROUP, "terminated"))
    loss.make_value_estimator(ValueEstimators.GAE, gamma=0.99, lmbda=0.95)
    opt = torch.optim.Adam(loss.parameters(), lr=lr)
    rb = ReplayBuffer(storage=LazyTensorStorage(frames_per_batch), sampler=SamplerWithoutReplacement(),
                      batch_size=minibatch_size)
    rows = []
    t0 = time.perf_counter()
    for data in collector:
        done = data["next", GROUP, "done"].squeeze(-1)
        ret = data["next", GROUP, "episode_reward"].squeeze(-1)[done]
        for _ in range(ppo_epochs):
            with torch.no_grad():
                loss.value_estimator(data, params=loss.critic_network_params,
                                     target_params=loss.target_critic_network_params)
            rb.empty()
            rb.extend(data.reshape(-1))
            for _ in range(max(frames_per_batch // minibatch_size, 1)):
                ld = loss(rb.sample())
                total = ld["loss_objective"] + ld["loss_critic"] + ld["loss_entropy"]
                opt.zero_grad()
                total.backward()
                torch.nn.utils.clip_grad_norm_(loss.parameters(), 0.5)
                opt.step()
        collector.update_policy_weights_()
        row = {"frames": (len(rows) + 1) * frames_per_batch, "agent_episodes": int(done.sum()),
               "mean_agent_return": float(ret.mean()) if ret.numel() else float("nan"),
               "seconds": time.perf_counter() - t0}
        rows.append(row)
        log(json.dumps(row))
    collector.shutdown()
    if out is not None:
        Path(out).mkdir(parents=True, exist_ok=True)
        torch.save({"actor": actor.state_dict(), "critic": critic.state_dict(), "num_agents": num_agents},
                   Path(out) / "ippo.pt")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description="shared-parameter IPPO on jam/intersection-v1 (PettingZoo)")
    ap.add_argument("--agents", type=int, default=2)
    ap.add_argument("--frames", type=int, default=20_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    rows = train_ippo(args.frames, args.agents, seed=args.seed, out=args.out)
    print(f"mean agent return over the last batches: {np.nanmean([r['mean_agent_return'] for r in rows[-5:]]):.2f}")


if __name__ == "__main__":
    main()
