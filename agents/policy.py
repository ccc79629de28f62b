"""The PPO ego policy's networks: encoders for the raster, the histories and (when present) the
predictor's forecasts, a categorical actor over the env's discrete accelerations and a value head.

Every encoder reads the observation entries of :func:`envs.observations.observation_space` (and
:class:`agents.feature.PredictionFeature`'s ``forecast``); the policy is a TorchRL
``ProbabilisticActor`` and the critic a ``ValueOperator``, so Collector, GAE and ClipPPOLoss take
them as they are.
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded
from torchrl.envs import Transform
from torchrl.modules import ProbabilisticActor, ValueOperator

__all__ = ["ObservationEncoder", "PoolRaster", "make_actor_critic", "OBS_KEYS", "FORECAST_KEYS"]

OBS_KEYS = ("raster", "ego", "agents", "agents_mask", "agents_class", "route", "goal")
FORECAST_KEYS = (("forecast", "traj"), ("forecast", "probs"), ("forecast", "mask"))

#: metres and m/s scale of the inputs (positions of tens of metres, speeds of ~10 m/s)
POS_SCALE = 20.0


def _masked_max(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Max over dim -2 of ``x`` [..., N, C] where ``mask`` [..., N]; zeros where nothing is valid."""
    neg = torch.finfo(x.dtype).min
    out = x.masked_fill(~mask[..., None], neg).amax(-2)
    return torch.where(mask.any(-1, keepdim=True), out, torch.zeros_like(out))


class ObservationEncoder(nn.Module):
    """Observation entries -> one feature vector per env.

    ``raster`` [*, 9, H, W] uint8 -> a small strided CNN (global average pooled); ``ego`` [*, T, 5]
    and ``route``/``goal`` -> an MLP; ``agents`` [*, N, T, 5] with their mask and class -> a shared
    per-agent MLP, max-pooled over valid agents; with ``forecast=True``, the forecasts
    ``traj`` [*, K, m, F, 2] and ``probs`` [*, K, m] -> a per-vehicle MLP, max-pooled over
    ``mask``. ``width``: the feature size of each part.
    """

    def __init__(self, history_len: int, forecast_shape: tuple[int, int] | None = None, width: int = 64,
                 raster_channels: int = 9, with_raster: bool = True):
        super().__init__()
        T = history_len
        self.with_raster = with_raster
        self.with_forecast = forecast_shape is not None
        if with_raster:
            # the raster arrives max-pooled (RLConfig.raster_pool, PoolRaster: 25 x 25 cells of 2 m by
            # default): the PPO update runs this CNN forward and backward on every minibatch for both
            # heads, and on the full 100 x 100 raster that was ~90% of an iteration's CPU time (profiled;
            # reading and converting the uint8 input alone is memory-bound there)
            self.cnn = nn.Sequential(
                nn.Conv2d(raster_channels, 16, 3, stride=1, padding=1), nn.ReLU(),
                nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
                nn.Conv2d(32, width, 3, stride=2, padding=1), nn.ReLU(),
                nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.ego = nn.Sequential(nn.Linear(T * 5 + 3 + 2, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU())
        self.cls_embed = nn.Embedding(5, 8)  # classes 0..3 and padding (-1 -> 4)
        self.agent = nn.Sequential(nn.Linear(T * 6 + 8, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU())
        if self.with_forecast:
            m, F = forecast_shape
            self.fc = nn.Sequential(nn.Linear(m * (F * 2 + 1), width), nn.ReLU(), nn.Linear(width, width), nn.ReLU())
        self.out_features = width * (2 + int(with_raster) + int(self.with_forecast))

    @staticmethod
    def _scale(states: torch.Tensor) -> torch.Tensor:
        return torch.cat((states[..., :2] / POS_SCALE, states[..., 2:3] / 10.0, states[..., 3:] / 3.0), -1)

    def forward(self, *entries: torch.Tensor) -> torch.Tensor:
        it = iter(entries)
        raster = next(it) if self.with_raster else None
        ego, agents, agents_mask, agents_class, route, goal = (next(it) for _ in range(6))
        parts = []
        if raster is not None:
            lead = raster.shape[:-3]
            parts.append(self.cnn(raster.reshape(-1, *raster.shape[-3:]).float() / 255.0).reshape(*lead, -1))
        parts.append(self.ego(torch.cat((self._scale(ego).flatten(-2), route, goal / POS_SCALE), -1)))
        m = agents_mask.bool()
        a = torch.cat((self._scale(agents) * m[..., None], m[..., None].float()), -1).flatten(-2)
        cls = agents_class.long().clamp(min=-1) % 5  # -1 -> 4
        feats = self.agent(torch.cat((a, self.cls_embed(cls)), -1))
        parts.append(_masked_max(feats, m.any(-1)))
        if self.with_forecast:
            traj, probs, fmask = next(it), next(it), next(it)
            f = torch.cat(((traj / POS_SCALE).flatten(-2), probs[..., None]), -1).flatten(-2)  # [*, K, m (2F + 1)]
            parts.append(_masked_max(self.fc(f), fmask.bool()))
        return torch.cat(parts, -1)


class PoolRaster(Transform):
    """Max-pools the observation's uint8 ``raster`` [*, C, H, W] by ``factor`` in each direction
    (it stays uint8, so a collected batch is factor**2 times smaller). Max keeps the thin lines
    (lane markings, crosswalk edges, small agents) that average pooling or striding would drop.
    ``factor`` must divide H and W."""

    def __init__(self, factor: int, key: str | tuple[str, ...] = "raster"):
        if not isinstance(factor, int) or isinstance(factor, bool) or factor < 1:
            raise ValueError(f"PoolRaster: factor must be an int >= 1, got {factor!r}")
        super().__init__(in_keys=[key], out_keys=[key])
        self.factor, self.key = factor, key

    def _apply_transform(self, raster: torch.Tensor) -> torch.Tensor:
        k = self.factor
        *lead, C, H, W = raster.shape
        return raster.reshape(*lead, C, H // k, k, W // k, k).amax((-3, -1))

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        spec = observation_spec[self.key]
        *lead, C, H, W = spec.shape
        if H % self.factor or W % self.factor:
            raise ValueError(f"PoolRaster: factor {self.factor} does not divide the {H}x{W} raster "
                             f"(RLConfig.raster_pool)")
        observation_spec[self.key] = Bounded(0, 255, (*lead, C, H // self.factor, W // self.factor),
                                             dtype=spec.dtype, device=spec.device)
        return observation_spec


class _Head(nn.Module):
    def __init__(self, encoder: ObservationEncoder, out: int, hidden: int = 128):
        super().__init__()
        self.encoder = encoder
        self.mlp = nn.Sequential(nn.Linear(encoder.out_features, hidden), nn.Tanh(), nn.Linear(hidden, out))

    def forward(self, *entries: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.encoder(*entries))


def make_actor_critic(n_actions: int, history_len: int, forecast_shape: tuple[int, int] | None = None,
                      with_raster: bool = True, width: int = 64, obs_prefix: tuple[str, ...] = (),
                      out_prefix: tuple[str, ...] = ()) -> tuple[ProbabilisticActor, ValueOperator]:
    """The categorical actor over ``n_actions`` discrete actions and the value operator, each with
    its own encoder (no shared trunk: PPO's value loss then cannot disturb the policy's features).
    ``forecast_shape`` = (m, F) when the observation has the predictor feature. ``obs_prefix`` /
    ``out_prefix``: where the observation entries are read and ``logits``, ``action``,
    ``action_log_prob`` and ``state_value`` written (a PettingZoo group: ``("vehicle",
    "observation")`` and ``("vehicle",)``; the parameters are shared by every agent of the group)."""
    keys = list(OBS_KEYS if with_raster else OBS_KEYS[1:]) + (list(FORECAST_KEYS) if forecast_shape else [])
    keys = [(*obs_prefix, *((k,) if isinstance(k, str) else k)) if obs_prefix else k for k in keys]

    def out(k: str):
        return (*out_prefix, k) if out_prefix else k

    def enc():
        return ObservationEncoder(history_len, forecast_shape, width=width, with_raster=with_raster)

    actor_net = TensorDictModule(_Head(enc(), n_actions), in_keys=keys, out_keys=[out("logits")])
    actor = ProbabilisticActor(actor_net, in_keys={"logits": out("logits")}, out_keys=[out("action")],
                               distribution_class=torch.distributions.Categorical, return_log_prob=True,
                               log_prob_key=out("action_log_prob"))
    value = ValueOperator(_Head(enc(), 1), in_keys=keys, out_keys=[out("state_value")])
    # the last layers start small: a near-uniform policy and values near zero
    for head in (actor_net.module, value.module):
        nn.init.orthogonal_(head.mlp[-1].weight, 0.01)
        nn.init.zeros_(head.mlp[-1].bias)
    return actor, value
