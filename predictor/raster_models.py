"""The paper's learned baselines: MTP, Multipath and CoverNet, each a raster CNN plus the target's
state, behind the project's prediction interface.

Every model maps a batch (dict of tensors from :class:`training.dataset.PredictionDataset`) to
``{"traj": [B, K, F, 2], "logits": [B, K], "probs": [B, K]}`` in the target frame, and has
``loss(out, batch) -> {"loss": scalar, <named terms>}``. The target state fed next to the CNN
features is its current (speed, acceleration, yaw rate), as in MTP (Cui et al.); positions are 0
by construction of the target frame.

* **MTP**: L free modes; the mode with the lowest average displacement to the ground truth is
  regressed (smooth L1) and classified (cross entropy): the best-of-L loss of the paper.
* **Multipath**: L fixed anchors from k-means over the training futures; the anchor closest to the
  ground truth is classified and its residual regressed. The paper's Gaussian per step is reduced
  to a unit-variance one (an L2 residual loss): the evaluation uses the means only.
* **CoverNet**: classification over a fixed trajectory set covering the training futures (greedy
  farthest-point selection, the fixed-size form of CoverNet's epsilon cover); the target is the set
  member closest to the ground truth.

Multipath and CoverNet need the training futures before training: :meth:`fit_to_data` fills their
anchor/trajectory-set buffers (saved with the weights).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .backbone import BackboneConfig, RasterBackbone
from .config_base import ConfigBase, fail

__all__ = ["MTPConfig", "MTP", "MultipathConfig", "Multipath", "CoverNetConfig", "CoverNet",
           "kmeans_trajectories", "farthest_point_set"]


@dataclass(frozen=True)
class _RasterHeadConfig(ConfigBase):
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    """The raster CNN (see :class:`predictor.backbone.BackboneConfig`)."""
    modes: int = 16
    """Predicted modes L (the paper uses 16 for every implemented method)."""
    hidden: int = 256
    """Width of the fully connected layer after the pooled CNN features and the state."""
    future_steps: int = 12
    """Future positions per mode (6 s at 2 Hz)."""
    _nested = {"backbone": BackboneConfig}

    def __post_init__(self) -> None:
        if isinstance(self.backbone, dict):
            object.__setattr__(self, "backbone", BackboneConfig.from_dict(self.backbone))
        if not isinstance(self.backbone, BackboneConfig):
            fail(type(self).__name__, "backbone",
                  f"must be a BackboneConfig or dict, got {type(self.backbone).__name__}")
        self._int_range("modes", 1)
        self._int_range("hidden", 1)
        self._int_range("future_steps", 1)


class _RasterHead(nn.Module):
    """Backbone -> global average pool -> concat target state -> FC -> ``n_out`` values."""

    name = "raster"

    def __init__(self, config: _RasterHeadConfig, n_out: int):
        super().__init__()
        self.config = config
        self.backbone = RasterBackbone(config.backbone)
        self.fc = nn.Sequential(nn.Linear(self.backbone.out_channels + 3, config.hidden), nn.ReLU(inplace=True),
                                nn.Linear(config.hidden, n_out))

    def hidden(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The head's hidden features [B, hidden] (after its ReLU), of which every output is linear."""
        f = self.backbone(batch["raster"]).mean((2, 3))
        state = batch["history"][:, -1, 2:5].float()  # speed, acceleration, yaw rate
        return self.fc[1](self.fc[0](torch.cat((f, state), 1)))

    def features(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.fc[2](self.hidden(batch))

    def _check_future(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        gt = batch["future"]
        if gt.shape[1] != self.config.future_steps:
            raise ValueError(f"{type(self).__name__}: the data has {gt.shape[1]} future steps, the model predicts "
                             f"{self.config.future_steps} (set future_steps in the model config)")
        return gt


def _ade(traj: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """[B, K, F, 2] x [B, F, 2] -> [B, K] mean displacement."""
    return (traj - gt[:, None]).norm(dim=-1).mean(-1)


# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MTPConfig(_RasterHeadConfig):
    """MTP (Cui et al. 2019): free modes, best-mode regression plus mode classification."""

    cls_weight: float = 1.0
    """Weight of the classification loss next to the regression loss."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self._nonneg("cls_weight")


class MTP(_RasterHead):
    name = "mtp"

    def __init__(self, config: MTPConfig | None = None):
        config = config or MTPConfig()
        super().__init__(config, config.modes * (config.future_steps * 2 + 1))

    def forward(self, batch: dict[str, torch.Tensor], classifier_input: bool = False) -> dict[str, torch.Tensor]:
        """``classifier_input``: also return the hidden features [B, hidden] the mode logits are a
        linear function of (``jam refit-classifier``)."""
        c = self.config
        h = self.hidden(batch)
        y = self.fc[2](h)
        logits = y[:, : c.modes]
        traj = y[:, c.modes:].reshape(-1, c.modes, c.future_steps, 2)
        out = {"traj": traj, "logits": logits, "probs": logits.softmax(-1)}
        if classifier_input:
            out["classifier_input"] = h
        return out

    # the mode classifier, for jam refit-classifier: the logit rows of the last layer over ``h``
    def mode_classifier(self) -> nn.Module:
        """A copy of the mode classifier as its own module: ``classifier_input`` -> logits."""
        last = self.fc[2]
        head = nn.Linear(last.in_features, self.config.modes).to(last.weight.device, last.weight.dtype)
        with torch.no_grad():
            head.weight.copy_(last.weight[: self.config.modes])
            head.bias.copy_(last.bias[: self.config.modes])
        return head

    def set_mode_classifier(self, head: nn.Module) -> None:
        """Write a module of :meth:`mode_classifier`'s shape back as the mode logits' rows."""
        with torch.no_grad():
            self.fc[2].weight[: self.config.modes].copy_(head.weight)
            self.fc[2].bias[: self.config.modes].copy_(head.bias)

    def classifier_targets(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The mode the classification loss targets: the one of least average displacement."""
        return _ade(out["traj"].detach(), self._check_future(batch)).argmin(1)

    def loss(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        gt = self._check_future(batch)
        best = self.classifier_targets(out, batch)
        chosen = out["traj"][torch.arange(len(best)), best]
        reg = F.smooth_l1_loss(chosen, gt)
        cls = F.cross_entropy(out["logits"], best)
        return {"loss": reg + self.config.cls_weight * cls, "regression": reg, "classification": cls}


# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MultipathConfig(_RasterHeadConfig):
    """Multipath (Chai et al. 2019): anchors from k-means over the training futures, residuals."""

    cls_weight: float = 1.0
    kmeans_iterations: int = 50
    seed: int = 0
    """Seed of the k-means initialisation."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self._nonneg("cls_weight")
        self._int_range("kmeans_iterations", 1)
        self._int_range("seed", 0)


class _FittedSet(_RasterHead):
    """A head whose modes are a trajectory buffer fitted to the training futures."""

    def __init__(self, config, n_set: int, n_out: int):
        super().__init__(config, n_out)
        self.register_buffer("trajectory_set", torch.zeros(n_set, config.future_steps, 2))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    def fit_to_data(self, futures: np.ndarray) -> None:
        raise NotImplementedError

    def _check_fitted(self) -> None:
        if not bool(self.fitted):
            raise RuntimeError(f"{type(self).__name__}: call fit_to_data(train futures) or load a trained checkpoint "
                               "before predicting")

    def _check_futures(self, futures: np.ndarray, need: int) -> np.ndarray:
        f = np.asarray(futures, np.float64)
        c = self.config
        if f.ndim != 3 or f.shape[1:] != (c.future_steps, 2):
            raise ValueError(f"futures must have shape [N, {c.future_steps}, 2], got {f.shape}")
        if len(f) < need:
            raise ValueError(f"{type(self).__name__}: {len(f)} training futures are fewer than its {need} modes")
        return f


class Multipath(_FittedSet):
    name = "multipath"

    def __init__(self, config: MultipathConfig | None = None):
        config = config or MultipathConfig()
        super().__init__(config, config.modes, config.modes * (config.future_steps * 2 + 1))

    def fit_to_data(self, futures: np.ndarray) -> None:
        c = self.config
        f = self._check_futures(futures, c.modes)
        anchors = kmeans_trajectories(f, c.modes, c.kmeans_iterations, np.random.default_rng(c.seed))
        self.trajectory_set.copy_(torch.from_numpy(anchors).float())
        self.fitted.fill_(True)

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        self._check_fitted()
        c = self.config
        y = self.features(batch)
        logits = y[:, : c.modes]
        residual = y[:, c.modes:].reshape(-1, c.modes, c.future_steps, 2)
        return {"traj": self.trajectory_set + residual, "residual": residual, "logits": logits,
                "probs": logits.softmax(-1)}

    def loss(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        gt = self._check_future(batch)
        idx = _ade(self.trajectory_set[None].expand(len(gt), -1, -1, -1), gt).argmin(1)
        target = gt - self.trajectory_set[idx]
        reg = 0.5 * (out["residual"][torch.arange(len(idx)), idx] - target).square().sum(-1).mean()
        cls = F.cross_entropy(out["logits"], idx)
        return {"loss": reg + self.config.cls_weight * cls, "regression": reg, "classification": cls}


# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CoverNetConfig(_RasterHeadConfig):
    """CoverNet (Phan-Minh et al. 2020): classification over a fixed trajectory set."""

    modes: int = 64
    """Size of the trajectory set (CoverNet's smallest published set has 64 members)."""

    def __post_init__(self) -> None:
        super().__post_init__()


class CoverNet(_FittedSet):
    name = "covernet"

    def __init__(self, config: CoverNetConfig | None = None):
        config = config or CoverNetConfig()
        super().__init__(config, config.modes, config.modes)

    def fit_to_data(self, futures: np.ndarray) -> None:
        f = self._check_futures(futures, self.config.modes)
        self.trajectory_set.copy_(torch.from_numpy(farthest_point_set(f, self.config.modes)).float())
        self.fitted.fill_(True)

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        self._check_fitted()
        logits = self.features(batch)
        traj = self.trajectory_set[None].expand(len(logits), -1, -1, -1)
        return {"traj": traj, "logits": logits, "probs": logits.softmax(-1)}

    def loss(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        gt = self._check_future(batch)
        idx = _ade(out["traj"], gt).argmin(1)
        cls = F.cross_entropy(out["logits"], idx)
        return {"loss": cls, "classification": cls}


# ------------------------------------------------------------------------------------------------
def kmeans_trajectories(futures: np.ndarray, k: int, iterations: int, rng: np.random.Generator) -> np.ndarray:
    """k-means (k-means++ initialisation, Lloyd iterations) over trajectories [N, F, 2] with the
    squared Euclidean distance of the flattened trajectory; returns centres [k, F, 2]. An empty
    cluster is re-seeded with the point farthest from its centre."""
    X = futures.reshape(len(futures), -1)
    centres = np.empty((k, X.shape[1]))
    centres[0] = X[rng.integers(len(X))]
    d2 = ((X - centres[0]) ** 2).sum(1)
    for j in range(1, k):
        p = d2 / d2.sum() if d2.sum() > 0 else np.full(len(X), 1 / len(X))
        centres[j] = X[rng.choice(len(X), p=p)]
        d2 = np.minimum(d2, ((X - centres[j]) ** 2).sum(1))
    xx = (X ** 2).sum(1)
    for _ in range(iterations):
        dist = xx[:, None] - 2 * X @ centres.T + (centres ** 2).sum(1)[None]
        lab = dist.argmin(1)
        new = np.zeros_like(centres)
        np.add.at(new, lab, X)
        cnt = np.bincount(lab, minlength=k)
        near = dist[np.arange(len(X)), lab]
        for j in np.nonzero(cnt == 0)[0]:  # re-seed an empty cluster with the worst-fitted point
            far = np.where(cnt[lab] > 1, near, -np.inf).argmax()  # never empty its own cluster
            new[lab[far]] -= X[far]
            cnt[lab[far]] -= 1
            new[j], cnt[j] = X[far], 1
            lab[far], near[far] = j, -np.inf
        new /= cnt[:, None]
        if np.allclose(new, centres):
            break
        centres = new
    return centres.reshape(k, *futures.shape[1:])


def farthest_point_set(futures: np.ndarray, k: int) -> np.ndarray:
    """Greedy farthest-point selection of k trajectories [k, F, 2] from [N, F, 2] under the max
    pointwise distance (CoverNet's cover metric), starting from the trajectory nearest the mean.
    Each pick is the trajectory worst covered so far, so the achieved cover radius is within a
    factor 2 of the best possible for k members."""
    n = len(futures)
    start = int(np.linalg.norm(futures - futures.mean(0), axis=-1).max(-1).argmin())
    chosen = [start]
    d = np.linalg.norm(futures - futures[start], axis=-1).max(-1)
    for _ in range(1, min(k, n)):
        j = int(d.argmax())
        chosen.append(j)
        d = np.minimum(d, np.linalg.norm(futures - futures[j], axis=-1).max(-1))
    return futures[chosen]
