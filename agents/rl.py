"""PPO for the ego vehicle, from TorchRL components (Collector, GAE, ClipPPOLoss, a replay buffer),
with or without the predictor feature (:class:`agents.feature.PredictionFeature`).

``jam rl train`` and ``jam rl evaluate`` call :func:`train` and :func:`evaluate`. A run folder
holds ``config.json``, ``last.pt`` (written atomically after every PPO iteration), ``metrics.jsonl``
(one line per iteration) and ``tb/`` (TensorBoard). Resuming continues from ``last.pt`` and gives
the run an uninterrupted one would have (direct collection): every iteration's collection and
updates are seeded from (seed, iteration), and the envs are reset at each batch.

Tasks (:data:`TASKS`) are env configs where prediction matters:

* ``unprotected-left``: a left turn from a stop-controlled minor arm of an unsignalized junction,
  across the major road's traffic in both directions, with pedestrians on the crosswalks (both left
  tasks cost 0.05 per second, so that never entering the junction is not free);
* ``permitted-left``: a left turn at a two-phase signal, yielding to oncoming traffic;
* ``default``: the env's defaults with discrete actions (any route).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from envs.config import ConfigBase, _fail

__all__ = ["RLConfig", "TASKS", "task_env_config", "make_env", "train", "evaluate", "load_policy", "RLRunError",
           "RULE_BASED", "EVAL_SEED_BASE"]

#: the rule-based ego of the baselines: the traffic's scripted driver model in the ego seat
RULE_BASED = "rule-based"
#: evaluation episodes use seeds EVAL_SEED_BASE + i (training seeds never reach them)
EVAL_SEED_BASE = 10_000_000
RL_FORMAT = "intersection-jam-rl"
RL_VERSION = 2  # 2: the policy reads the max-pooled raster (raster_pool)

TASKS: dict[str, dict[str, Any]] = {
    "unprotected-left": {
        "action_mode": "discrete", "ego_route": "left", "ego_arm": "minor", "ego_start_distance_m": 25.0,
        "ego_start_speed_mps": 4.0, "max_episode_s": 40.0, "reward_time_per_s": -0.05,
        "world": {"layout": {"signalized": False},
                  "traffic": {"vehicle_demand_vphpl": 200.0, "pedestrian_rate_per_arm": 0.08}},
    },
    "permitted-left": {
        "action_mode": "discrete", "ego_route": "left", "ego_arm": "random", "ego_start_distance_m": 25.0,
        "ego_start_speed_mps": 4.0, "max_episode_s": 40.0, "reward_time_per_s": -0.05,
        "world": {"layout": {"signalized": True, "signal_plan": "two_phase"},
                  "traffic": {"pedestrian_rate_per_arm": 0.08}},
    },
    "default": {"action_mode": "discrete"},
}


class RLRunError(ValueError):
    """A run folder or checkpoint that cannot be used as asked."""


@dataclass(frozen=True)
class RLConfig(ConfigBase):
    """Configuration of a PPO run (``jam rl train --set KEY=VALUE`` sets any field)."""

    task: str = "unprotected-left"
    """One of :data:`TASKS`."""
    env: dict = field(default_factory=dict)
    """IntersectionConfig fields merged over the task's (nested dicts merge)."""
    predictor: str = "none"
    """"none", or a predictor run folder (any project checkpoint) or "cv", served by the feature."""
    neighbour_inputs: int = 6
    """K, the vehicles forecast by the feature (with a predictor)."""
    top_m: int = 3
    """Modes per forecast vehicle."""
    predictor_device: str = "cpu"
    predictor_bf16: bool = False
    frames: int = 100_000
    """Environment frames (policy steps) to train for."""
    frames_per_batch: int = 1024
    envs_per_collector: int = 4
    """Envs stepped together (a SerialEnv), whose vehicles the feature forecasts in one call."""
    collectors: int = 1
    """> 1: that many collector processes (TorchRL's multi-process Collector)."""
    backend: str = "auto"
    """"auto" (direct for 1 collector, else processes), "direct", "process" or "ray"
    (``torchrl.collectors.distributed.RayCollector``; needs ``pip install -e .[ray]``)."""
    ppo_epochs: int = 4
    minibatch_size: int = 256
    lr: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_epsilon: float = 0.2
    entropy_coef: float = 0.01
    critic_coef: float = 0.5
    max_grad_norm: float = 0.5
    width: int = 64
    """Feature size of each encoder."""
    raster_pool: int = 4
    """The policy sees the ego's raster max-pooled by this factor (:class:`agents.policy.PoolRaster`;
    4: the 100 x 100 raster as 25 x 25 cells of 2 m); 1 keeps it whole. It must divide the raster's sides."""
    seed: int = 0
    device: str = "cpu"
    """Where the policy trains."""

    def __post_init__(self) -> None:
        cn = type(self).__name__
        if self.task not in TASKS:
            _fail(cn, "task", f"must be one of {', '.join(TASKS)}, got {self.task!r}")
        if not isinstance(self.env, dict):
            _fail(cn, "env", f"must be a dict of IntersectionConfig fields, got {type(self.env).__name__}")
        if not isinstance(self.predictor, str) or not self.predictor.strip():
            _fail(cn, "predictor", f"must be 'none', 'cv' or a run folder, got {self.predictor!r}")
        self._int_range("neighbour_inputs", 1, 64)
        self._int_range("top_m", 1, 64)
        self._int_range("frames", 1)
        self._int_range("frames_per_batch", 2)
        self._int_range("envs_per_collector", 1, 256)
        self._int_range("collectors", 1, 256)
        self._int_range("ppo_epochs", 1)
        self._int_range("minibatch_size", 1)
        self._int_range("width", 4, 4096)
        self._int_range("raster_pool", 1, 64)
        self._int_range("seed", 0)
        if self.backend not in ("auto", "direct", "process", "ray"):
            _fail(cn, "backend", f"must be 'auto', 'direct', 'process' or 'ray', got {self.backend!r}")
        if self.backend == "direct" and self.collectors > 1:
            _fail(cn, "backend", f"'direct' runs one collector, but collectors = {self.collectors}")
        per = self.envs_per_collector * self.collectors
        if self.frames_per_batch % per:
            _fail(cn, "frames_per_batch", f"{self.frames_per_batch} must be a multiple of envs_per_collector x "
                  f"collectors = {per}")
        if self.minibatch_size > self.frames_per_batch:
            _fail(cn, "minibatch_size", f"{self.minibatch_size} exceeds frames_per_batch = {self.frames_per_batch}")
        for n, lo, hi in (("lr", 0.0, 1.0), ("gamma", 0.0, 1.0), ("gae_lambda", 0.0, 1.0), ("clip_epsilon", 0.0, 1.0)):
            v = getattr(self, n)
            if not isinstance(v, (int, float)) or not lo < v <= hi:
                _fail(cn, n, f"must be in ({lo:g}, {hi:g}], got {v!r}")
        for n in ("entropy_coef", "critic_coef", "max_grad_norm"):
            v = getattr(self, n)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                _fail(cn, n, f"must be a finite number >= 0, got {v!r}")
        if not isinstance(self.predictor_bf16, bool):
            _fail(cn, "predictor_bf16", f"must be a bool, got {self.predictor_bf16!r}")
        task_env_config(self)  # the env config must be valid too

    @property
    def feature(self) -> bool:
        return self.predictor.strip().lower() != "none"

    @property
    def iterations(self) -> int:
        return -(-self.frames // self.frames_per_batch)

    @property
    def resolved_backend(self) -> str:
        if self.backend != "auto":
            return self.backend
        return "direct" if self.collectors == 1 else "process"


def task_env_config(cfg: RLConfig, raster: dict | None = None, driver: str = "policy"):
    """The :class:`~envs.intersection_env.IntersectionConfig` of ``cfg``'s task, with ``cfg.env``
    merged over it; with the feature, ``neighbour_inputs`` set and the world's raster drawn with
    ``raster`` (the predictor's training raster config)."""
    from envs.intersection_env import IntersectionConfig
    from training.config import deep_merge

    kw = deep_merge(TASKS[cfg.task], cfg.env)
    if kw.get("action_mode", "continuous") != "discrete":
        raise ValueError("RLConfig.env: the PPO ego policy takes discrete actions (action_mode='discrete')")
    if cfg.feature:
        kw["neighbour_inputs"] = cfg.neighbour_inputs
        if raster is not None:
            kw = deep_merge(kw, {"world": {"raster": dict(raster)}})
    kw["ego_driver"] = driver
    try:
        return IntersectionConfig.from_dict(kw)
    except (ValueError, TypeError) as e:
        raise ValueError(f"RLConfig.env / task {cfg.task!r}: {e}") from e


def predictor_raster(cfg: RLConfig) -> dict | None:
    """The raster config of ``cfg.predictor`` (checked to exist and to load: a missing or
    incompatible checkpoint is an error here, before any env is built)."""
    if not cfg.feature:
        return None
    from training.checkpoint import CheckpointError, load_predictor

    try:
        pred = load_predictor(cfg.predictor, device="cpu")
    except (CheckpointError, ValueError) as e:
        raise RLRunError(f"predictor {cfg.predictor!r}: {e}") from e
    return pred.raster


class _EnvFactory:
    """A picklable env constructor (collector processes and Ray workers call it)."""

    def __init__(self, cfg: RLConfig, raster: dict | None, driver: str = "policy", render: bool = False):
        self.cfg, self.raster, self.driver, self.render = cfg, raster, driver, render

    def __call__(self):
        return make_env(self.cfg, self.raster, driver=self.driver, render=self.render)


def make_env(cfg: RLConfig, raster: dict | None = None, *, driver: str = "policy", render: bool = False,
             n_envs: int | None = None, predictor=None):
    """The TorchRL env of a run: ``envs_per_collector`` IntersectionEnvs in a SerialEnv (batch
    [n]), each reporting its outcome keys (``arrived``, ``collided``, ``collided_vehicle``,
    ``collided_pedestrian``, ``offroad``), with the feature transform when ``cfg.predictor`` is
    set (``raster``: the predictor's raster config, see :func:`predictor_raster`; ``predictor``: a
    loaded :class:`~predictor.interface.Predictor` to serve instead of loading ``cfg.predictor``)."""
    from torchrl.envs import GymWrapper, SerialEnv, TransformedEnv
    from torchrl.envs.transforms import Compose, RewardSum, StepCounter

    from envs.intersection_env import IntersectionEnv

    from .feature import PredictionFeature
    from .policy import PoolRaster

    ec = task_env_config(cfg, raster, driver)
    n = cfg.envs_per_collector if n_envs is None else n_envs
    rc = ec.world.raster
    if ec.observe_raster and (rc.height % cfg.raster_pool or rc.width % cfg.raster_pool):
        raise ValueError(f"RLConfig: raster_pool {cfg.raster_pool} does not divide the env's "
                         f"{rc.height}x{rc.width} raster")

    def one():
        e = GymWrapper(IntersectionEnv(render_mode="rgb_array" if render else None, **ec.to_dict()),
                       categorical_action_encoding=True)
        e.set_info_dict_reader(outcome_reader())
        return e

    base = SerialEnv(n, one) if n > 1 else one()
    ts = [StepCounter(), RewardSum()]
    if cfg.raster_pool > 1:
        ts.insert(0, PoolRaster(cfg.raster_pool))
    if cfg.feature:
        ts.insert(0, PredictionFeature(predictor or cfg.predictor, top_m=cfg.top_m, device=cfg.predictor_device,
                                       bf16=cfg.predictor_bf16))
    return TransformedEnv(base, Compose(*ts))


OUTCOME_KEYS = ("arrived", "collided", "collided_vehicle", "collided_pedestrian", "offroad")


def _outcome_reader_class():
    from torchrl.data import Bounded
    from torchrl.envs.gym_like import default_info_dict_reader

    class OutcomeReader(default_info_dict_reader):
        """The env's outcome flags into the tensordict (TorchRL's reader wants numpy values; the
        env's info holds Python bools)."""

        def __init__(self):
            super().__init__(list(OUTCOME_KEYS), spec={k: Bounded(0, 1, (), dtype=torch.bool) for k in OUTCOME_KEYS})

        def __call__(self, info_dict, tensordict):
            return super().__call__({k: np.asarray(info_dict[k]) for k in OUTCOME_KEYS if k in info_dict}, tensordict)

    return OutcomeReader


def outcome_reader():
    """A fresh info reader of the outcome flags (OUTCOME_KEYS) for a GymWrapper."""
    return _outcome_reader_class()()


def build_modules(cfg: RLConfig, env):
    """Actor and value operator for ``env``'s specs."""
    from .policy import make_actor_critic

    spec = env.observation_spec
    T = int(spec["ego"].shape[-2])
    n_actions = int(env.action_spec.space.n)
    fshape = None
    if cfg.feature:
        tr = spec["forecast", "traj"].shape
        fshape = (int(tr[-3]), int(tr[-2]))
    return make_actor_critic(n_actions, T, fshape, with_raster="raster" in spec.keys(), width=cfg.width)


# ------------------------------------------------------------------------------------------------
# checkpoints
def load_rl_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """An RL run's ``last.pt`` (``path``: the run folder or the file), checked to be one."""
    from training.checkpoint import read_tagged

    p = Path(path)
    return read_tagged(p / "last.pt" if p.is_dir() else p, RL_FORMAT, RL_VERSION, RLRunError,
                       what="RL checkpoint", missing_hint=" (train one with `jam rl train`)")


# ------------------------------------------------------------------------------------------------
# training
def _iteration_seed(seed: int, it: int) -> int:
    return (seed * 1_000_003 + it * 7919) % (2**31 - 1)


def _make_collector(cfg: RLConfig, raster, actor, total_frames: int):
    from torchrl.collectors import Collector

    factory = _EnvFactory(cfg, raster)
    # the env's transforms are all the policy needs (no InitTracker: the policy is not recurrent)
    kw: dict[str, Any] = {"frames_per_batch": cfg.frames_per_batch, "total_frames": total_frames,
                          "reset_at_each_iter": True,
                          "auto_register_policy_transforms": False}
    backend = cfg.resolved_backend
    if backend == "direct":
        return Collector(factory, actor, **kw)
    if backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError as e:
            raise RLRunError("backend 'ray' needs ray: pip install -e '.[ray]'") from e
        from torchrl.collectors.distributed import RayCollector

        # a cluster named by RAY_ADDRESS (multi-machine) is joined; else a local Ray starts here
        addr = os.environ.get("RAY_ADDRESS")
        init = {"address": addr} if addr else {"num_cpus": cfg.collectors, "include_dashboard": False}
        return RayCollector([factory] * cfg.collectors, actor, frames_per_batch=cfg.frames_per_batch,
                            total_frames=total_frames,
                            sync=True, num_collectors=cfg.collectors, reset_at_each_iter=True,
                            collector_kwargs={"auto_register_policy_transforms": False}, ray_init_config=init,
                            remote_configs={"num_cpus": 1})
    return Collector(factory, actor, num_collectors=cfg.collectors, sync=True, **kw)


def _batch_stats(data) -> dict[str, float]:
    """Episode outcomes finished inside a collected batch."""
    nxt = data["next"]
    done = nxt["done"].squeeze(-1)
    n = int(done.sum())
    out = {"episodes": n}
    if n:
        out["episode_return"] = float(nxt["episode_reward"].squeeze(-1)[done].mean())
        out["episode_steps"] = float(nxt["step_count"].squeeze(-1)[done].float().mean())
        for k in OUTCOME_KEYS:
            out[k] = float(nxt[k].squeeze(-1)[done].float().mean())
    return out


def train(cfg: RLConfig, out: str | os.PathLike, *, resume: bool = False, progress: bool = True,
          log=print) -> dict[str, Any]:
    """Train the PPO ego policy into run folder ``out``; returns the last iteration's metrics."""
    from tensordict.nn import set_composite_lp_aggregate
    from torch.utils.tensorboard import SummaryWriter
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE
    from tqdm import tqdm

    from training.checkpoint import save_checkpoint

    set_composite_lp_aggregate(False).set()
    out = Path(out)
    ck = None
    if resume:
        ck = load_rl_checkpoint(out)
        saved = RLConfig.from_dict(ck["config"])
        diff = [k for k in RLConfig.__dataclass_fields__ if k not in ("frames",) and
                getattr(saved, k) != getattr(cfg, k)]
        if diff:
            raise RLRunError(f"{out}: the config differs from the checkpoint's in {', '.join(diff)}; "
                             "only frames may change on resume")
    elif (out / "last.pt").exists():
        raise RLRunError(f"{out} already holds a run: pass --resume to continue it, or choose another --out")
    raster = predictor_raster(cfg)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps({"rl_config": cfg.to_dict(), "predictor_raster": raster}, indent=2))

    torch.manual_seed(cfg.seed)
    probe = make_env(cfg, raster, n_envs=1)
    actor, value = build_modules(cfg, probe)
    probe.close()
    dev = torch.device(cfg.device)
    actor.to(dev)
    value.to(dev)
    params = list(actor.parameters()) + list(value.parameters())
    opt = torch.optim.Adam(params, lr=cfg.lr)
    start_it, frames, history = 0, 0, []
    if ck is not None:
        actor.load_state_dict(ck["actor"])
        value.load_state_dict(ck["value"])
        opt.load_state_dict(ck["optim"])
        start_it, frames = int(ck["iteration"]), int(ck["frames"])
        metrics_path = out / "metrics.jsonl"
        if metrics_path.exists():  # drop lines of iterations after the checkpoint (a crash between writes)
            history = [json.loads(x) for x in metrics_path.read_text().splitlines() if x.strip()]
            history = [h for h in history if h["iteration"] < start_it]
            metrics_path.write_text("".join(json.dumps(h) + "\n" for h in history))
    elif (out / "metrics.jsonl").exists():
        (out / "metrics.jsonl").unlink()

    gae = GAE(gamma=cfg.gamma, lmbda=cfg.gae_lambda, value_network=value, average_gae=True)
    loss_fn = ClipPPOLoss(actor, value, clip_epsilon=cfg.clip_epsilon, entropy_coeff=cfg.entropy_coef,
                          critic_coeff=cfg.critic_coef, loss_critic_type="smooth_l1", normalize_advantage=True)
    rb = ReplayBuffer(storage=LazyTensorStorage(cfg.frames_per_batch), sampler=SamplerWithoutReplacement(),
                      batch_size=cfg.minibatch_size)
    collector = _make_collector(cfg, raster, actor, max(cfg.iterations - start_it, 1) * cfg.frames_per_batch)
    writer = SummaryWriter(str(out / "tb"))
    bar = tqdm(total=cfg.iterations * cfg.frames_per_batch, initial=frames, unit="frame", disable=not progress,
               desc=f"rl {out.name}")
    last: dict[str, Any] = {}
    try:
        it_collect = iter(collector)
        for it in range(start_it, cfg.iterations):
            s = _iteration_seed(cfg.seed, it)
            torch.manual_seed(s)
            collector.set_seed(s)
            t0 = time.perf_counter()
            data = next(it_collect)
            t_collect = time.perf_counter() - t0
            data = data.to(dev)
            stats = _batch_stats(data)
            losses = []
            # advantages once per batch, from the values of the policy that collected it (as SB3 and
            # CleanRL do); recomputing them every epoch ran the critic over every frame ppo_epochs times
            with torch.no_grad():
                gae(data)
            rb.empty()
            rb.extend(data.reshape(-1))
            for _ in range(cfg.ppo_epochs):
                for _ in range(cfg.frames_per_batch // cfg.minibatch_size):
                    sub = rb.sample()
                    ld = loss_fn(sub)
                    loss = ld["loss_objective"] + ld["loss_critic"] + ld["loss_entropy"]
                    opt.zero_grad()
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                    opt.step()
                    losses.append([ld[k].detach().item() for k in ("loss_objective", "loss_critic", "loss_entropy")])
            collector.update_policy_weights_()
            frames += int(data.numel())
            lo = np.mean(losses, 0)
            last = {"iteration": it, "frames": frames, **stats, "loss_objective": float(lo[0]),
                    "loss_critic": float(lo[1]), "loss_entropy": float(lo[2]),
                    "collect_fps": data.numel() / max(t_collect, 1e-9),
                    "iteration_s": time.perf_counter() - t0}
            history.append(last)
            for k, v in last.items():
                if k not in ("iteration", "frames"):
                    writer.add_scalar(f"rl/{k}", v, frames)
            save_checkpoint({"format": RL_FORMAT, "version": RL_VERSION, "config": cfg.to_dict(), "raster": raster,
                          "actor": actor.state_dict(), "value": value.state_dict(), "optim": opt.state_dict(),
                          "iteration": it + 1, "frames": frames}, out / "last.pt")
            with open(out / "metrics.jsonl", "a") as f:
                f.write(json.dumps(last) + "\n")
            bar.update(int(data.numel()))
            if "arrived" in stats:
                bar.set_postfix(success=f"{stats['arrived']:.2f}", collision=f"{stats['collided']:.2f}")
    finally:
        bar.close()
        writer.close()
        collector.shutdown()
    return last


# ------------------------------------------------------------------------------------------------
# evaluation
def load_policy(run: str | os.PathLike):
    """The actor of an RL run (deterministic evaluation takes its most probable action) and its config."""
    ck = load_rl_checkpoint(run)
    cfg = RLConfig.from_dict(ck["config"])
    raster = ck.get("raster")
    if cfg.feature:
        predictor_raster(cfg)  # the predictor must still be there
    env = make_env(cfg, raster, n_envs=1)
    actor, _ = build_modules(cfg, env)
    env.close()
    actor.load_state_dict(ck["actor"])
    return actor.eval(), cfg, raster


def evaluate(policy: str | os.PathLike, episodes: int, *, task: str | None = None, video_dir: str | None = None,
             videos: int = 2, progress: bool = True, env_overrides: dict | None = None) -> dict[str, Any]:
    """Outcomes of ``episodes`` episodes at seeds ``EVAL_SEED_BASE + i`` (the same for every
    policy), acting deterministically: ``policy`` is an RL run folder or :data:`RULE_BASED` (then
    ``task`` names the task). Returns rates with 95% Wilson intervals and time to goal; with
    ``video_dir``, the first ``videos`` episodes as MP4s with the forecasts drawn in."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
    from tqdm import tqdm

    if not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an int >= 1, got {episodes!r}")
    if str(policy) == RULE_BASED:
        cfg = RLConfig(task=task or "unprotected-left", env=env_overrides or {})
        actor, raster, driver = None, None, "scripted"
    else:
        actor, cfg, raster = load_policy(policy)
        if task is not None and task != cfg.task:
            raise ValueError(f"{policy}: trained on task {cfg.task!r}, not {task!r}")
        driver = "policy"
    env = make_env(cfg, raster, driver=driver, n_envs=1, render=video_dir is not None)
    gym_env = env.base_env._env  # the IntersectionEnv, for the outcome bookkeeping and the frames
    rows = []
    for i in tqdm(range(episodes), disable=not progress, desc=f"evaluate {Path(str(policy)).name}"):
        env.set_seed(EVAL_SEED_BASE + i)
        td = env.reset()
        frames = []
        steps = 0
        while True:
            if actor is None:
                td.set("action", torch.zeros((), dtype=torch.int64))
            else:
                with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                    td = actor(td)
            if video_dir is not None and i < videos:
                frames.append(_frame_with_forecast(gym_env, td if cfg.feature else None))
            td = env.step(td)
            steps += 1
            nxt = td["next"]
            if bool(nxt["done"]):
                row = {k: bool(nxt[k]) for k in OUTCOME_KEYS}
                row["steps"] = steps
                row["time_s"] = steps / gym_env.config.policy_hz
                row["seed"] = EVAL_SEED_BASE + i
                rows.append(row)
                break
            td = step_mdp(td)
        if frames:
            from training.media import write_video

            Path(video_dir).mkdir(parents=True, exist_ok=True)
            write_video(Path(video_dir) / f"episode_{i:03d}.mp4", frames, gym_env.metadata["render_fps"])
    env.close()
    return summarize(rows, policy=str(policy), task=cfg.task)


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a rate k / n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def rate_difference(k1: int, n1: int, k2: int, n2: int) -> tuple[float, float, float]:
    """k1/n1 - k2/n2 with its 95% interval (Newcombe's hybrid score interval from the two Wilson
    intervals: better coverage than the normal approximation at small counts and rates near 0)."""
    p1, p2 = k1 / max(n1, 1), k2 / max(n2, 1)
    (l1, u1), (l2, u2) = wilson(k1, n1), wilson(k2, n2)
    d = p1 - p2
    return d, d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2), d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2)


def timed_out(row: dict) -> bool:
    """An evaluation episode (a row of ``evaluate(...)["per_episode"]``) that ended in none of
    :data:`OUTCOME_KEYS`: the ego neither arrived, collided nor left the road before the limit."""
    return not any(row[k] for k in OUTCOME_KEYS)


def summarize(rows: list[dict], **meta) -> dict[str, Any]:
    n = len(rows)
    out: dict[str, Any] = {**meta, "episodes": n}
    names = {"arrived": "success", "collided": "collision", "collided_vehicle": "collision_vehicle",
             "collided_pedestrian": "collision_pedestrian", "offroad": "offroad"}
    for k, name in names.items():
        c = sum(r[k] for r in rows)
        out[name] = c / n
        out[f"{name}_ci95"] = list(wilson(c, n))
    t = [r["time_s"] for r in rows if r["arrived"]]
    out["time_to_goal_s"] = float(np.median(t)) if t else None
    out["timeout"] = sum(timed_out(r) for r in rows) / n
    out["per_episode"] = rows
    return out


def _frame_with_forecast(gym_env, td) -> np.ndarray:
    """The env's frame with the forecasts (ego frame, in ``td["forecast"]``) drawn in the world."""
    import cv2

    from envs.geometry import target_to_world

    frame = gym_env.render()
    if td is None or "forecast" not in td.keys():
        return frame
    w = gym_env.world
    slot = gym_env._learner.slot
    if not w.active[slot]:
        return frame
    origin, heading = w.target_pose(slot)
    rend = gym_env._renderer
    traj = td["forecast", "traj"].cpu().numpy()
    probs = td["forecast", "probs"].cpu().numpy()
    mask = td["forecast", "mask"].cpu().numpy()
    for k in np.flatnonzero(mask):
        for j in range(traj.shape[1]):
            if probs[k, j] <= 0:
                continue
            pts = target_to_world(traj[k, j], origin, heading)
            shade = int(120 + 135 * float(probs[k, j]))
            cv2.polylines(frame, [rend.px(pts)], False, (shade, 60, 255 - shade // 2), 2, cv2.LINE_AA, 4)
    return frame
