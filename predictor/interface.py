"""One interface for every trajectory predictor, physics baseline or learned model: :class:`Predictor`.

Evaluation (``jam evaluate``), figures and the policy's predictor feature (a TorchRL transform) call
only this. Training does not: it calls a learned model's ``forward`` and ``loss`` directly, under
its own autocast and with gradients. :func:`training.checkpoint.load_predictor` gives one by name
(``cv``, ``oracle``) or run folder; :class:`LearnedPredictor` wraps any model of
:mod:`predictor.registry`.

**Frame and units.** Everything is in the target frame of :mod:`envs.geometry` (the paper's): the
origin is the target's position at the prediction time t = 0, +y along its heading, +x to its right;
metres, seconds, m/s, rad.

**Input** ``batch``: a dict of tensors as :class:`training.dataset.PredictionDataset` yields them and
:func:`training.dataset.collate` stacks them (B instances, T history samples, F future steps):

* ``history`` ``[B, T, 5]`` float32: the target's states (x, y, v, a, yaw_rate), oldest first, the
  last row the current one (at the origin); every predictor reads it.
* ``raster`` ``[B, C, H, W]`` uint8 (C = 9, row 0 farthest ahead): read by predictors with
  ``needs_raster``, and it must be drawn with their ``raster`` config (RasterConfig fields; None:
  the dataset's own).
* ``future`` ``[B, F, 2]``: the ground truth; read only by the physics oracle (an upper bound, not a
  predictor).
* anything else a model reads (``neighbours``, ``distance``, ...); keys a predictor does not read
  are ignored. Tensors may be on any device: ``predict`` moves what it uses to the predictor's device.

**Output** of ``predict(batch)``: a dict of tensors on the predictor's ``device``, computed under
``torch.no_grad()`` (a learned model in eval mode), floating point as float32:

* ``traj`` ``[B, K, F, 2]``: K modes, each the positions at t = dt, 2 dt, ..., F dt (dt = 1 /
  history_hz of the data, 0.5 s by default), m.
* ``probs`` ``[B, K]``: the mode probabilities (each row sums to 1).
* ``logits`` ``[B, K]``, optional: unnormalised scores, where the model has them. Rank modes with
  :func:`mode_scores` (the logits where present: a float32 softmax over many modes can round
  distinct scores to ties; only the ranking matters to the metrics).
* any further outputs of the model, unchanged but for the float32 cast (MHA-JAM: the Gaussian
  parameters ``[B, K, F, 5]`` and attention maps ``[B, L, M, N]``).

**Attributes**: ``name`` (the report's label), ``needs_raster`` (bool), ``raster`` (dict or None),
``device`` (``torch.device``); ``to(device)`` moves the predictor and returns it.
"""

from __future__ import annotations

import copy
import inspect
from abc import ABC, abstractmethod
from typing import Any

import torch
from torch import nn

__all__ = ["Predictor", "LearnedPredictor", "mode_scores"]


def _device(device: str | torch.device) -> torch.device:
    """``device`` as tensors on it report it (``cuda`` -> ``cuda:N``, the current device)."""
    d = torch.device(device)
    if d.type == "cuda" and d.index is None:
        d = torch.device("cuda", torch.cuda.current_device())
    return d


def mode_scores(out: dict[str, torch.Tensor]) -> torch.Tensor:
    """``[B, K]`` scores that rank a prediction's modes: its ``logits`` where it has them, else ``probs``."""
    return out["logits"] if "logits" in out else out["probs"]


def top_modes(out: dict[str, torch.Tensor], m: int) -> dict[str, torch.Tensor]:
    """``traj``, ``probs`` (and ``logits`` if present) of the ``min(m, K)`` best-ranked modes of a
    prediction, most probable first."""
    m = min(m, out["traj"].shape[1])
    idx = mode_scores(out).topk(m, dim=-1).indices
    sel = {"traj": out["traj"].gather(1, idx[..., None, None].expand(-1, -1, *out["traj"].shape[2:])),
           "probs": out["probs"].gather(1, idx)}
    if "logits" in out:
        sel["logits"] = out["logits"].gather(1, idx)
    return sel


class Predictor(ABC):
    """A trajectory predictor (see the module docstring for the batch, the output, frames and units)."""

    name: str = "predictor"
    #: does ``predict`` read ``batch["raster"]``
    needs_raster: bool = False
    #: RasterConfig fields the rasters must be drawn with (None: the dataset's own, or no raster)
    raster: dict[str, Any] | None = None
    device: torch.device = torch.device("cpu")

    @abstractmethod
    def predict(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """``{"traj": [B, K, F, 2], "probs": [B, K], ...}`` float32 on :attr:`device`, without gradients."""

    def predict_top(self, batch: dict[str, torch.Tensor], m: int) -> dict[str, torch.Tensor]:
        """The ``min(m, K)`` most probable modes, most probable first: ``traj`` [B, m, F, 2] and
        ``probs`` [B, m] (their probabilities among all K modes), plus ``logits`` where the model has
        them. This default ranks :meth:`predict`'s output by :func:`mode_scores`; a model that can
        skip the other modes' work answers it faster (MHA-JAM decodes only the m it keeps)."""
        if not isinstance(m, int) or isinstance(m, bool) or m < 1:
            raise ValueError(f"{self.name}: predict_top needs m >= 1 modes, got {m!r}")
        return top_modes(self._predict_for_top(batch, m), m)

    def _predict_for_top(self, batch: dict[str, torch.Tensor], m: int) -> dict[str, torch.Tensor]:
        """A prediction holding at least the m best modes (default: all of them, :meth:`predict`)."""
        return self.predict(batch)

    def to(self, device: str | torch.device) -> Predictor:
        """Compute and answer on ``device`` from now on; returns ``self``."""
        self.device = _device(device)
        return self

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, device={str(self.device)!r})"


class LearnedPredictor(Predictor):
    """A learned model of :mod:`predictor.registry` behind the :class:`Predictor` interface.

    ``model``: an ``nn.Module`` whose ``forward(batch)`` returns at least ``traj [B, K, F, 2]`` and
    ``probs [B, K]`` (and ``logits [B, K]`` where it has them). ``predict`` runs it under
    ``torch.no_grad()`` in eval mode (restoring the mode it found) on the model's device, and casts
    floating outputs to float32 (a bf16 model answers like any other). ``name``: default the model's
    ``name``; ``raster``: the RasterConfig fields of the rasters it was trained on (a checkpoint's
    ``data.raster``); ``needs_raster`` is the model's attribute of that name, True where it has none
    (every raster CNN); ``run``: the run folder it came from, if any.
    """

    def __init__(self, model: nn.Module, *, name: str | None = None, raster: dict[str, Any] | None = None,
                 device: str | torch.device | None = None, run: Any = None):
        if not isinstance(model, nn.Module):
            raise TypeError(f"LearnedPredictor needs a torch nn.Module, got {type(model).__name__}")
        self.model = model
        self.name = name if name is not None else str(getattr(model, "name", type(model).__name__.lower()))
        self.needs_raster = bool(getattr(model, "needs_raster", True))
        self.raster = dict(raster) if raster is not None else None
        self.run = run
        self.channels_last = False  # rasters go in channels_last (frozen() copies)
        # L where the model's forward can decode only its top modes (MHAJAM.forward(top=)), else None
        modes = getattr(getattr(model, "config", None), "modes", None)
        self._modes = int(modes) if modes is not None and "top" in inspect.signature(model.forward).parameters else None
        first = next(iter(model.parameters()), None)
        if first is None:
            first = next(iter(model.buffers()), None)
        self.device = first.device if first is not None else torch.device("cpu")
        if device is not None:
            self.to(device)

    def to(self, device: str | torch.device) -> LearnedPredictor:
        self.device = _device(device)
        self.model.to(self.device)
        return self

    def frozen(self) -> LearnedPredictor:
        """A copy for serving (the RL feature): its own model in eval mode without gradients, every
        BatchNorm folded into the convolution before it and the convolutions in channels_last
        (:func:`predictor.backbone.fold_batchnorm`): the same outputs to float rounding, ~1.3x
        faster on a CPU. Not for training (folding freezes the running statistics)."""
        from .backbone import fold_batchnorm

        model = fold_batchnorm(copy.deepcopy(self.model).eval().requires_grad_(False))
        model.to(memory_format=torch.channels_last)
        out = LearnedPredictor(model, name=self.name, raster=self.raster, device=self.device, run=self.run)
        out.channels_last = True
        return out

    @torch.no_grad()
    def predict(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return self._run(batch)

    @torch.no_grad()
    def _predict_for_top(self, batch: dict[str, torch.Tensor], m: int) -> dict[str, torch.Tensor]:
        if self._modes is None:  # the model decodes every mode
            return self._run(batch)
        return self._run(batch, top=min(m, self._modes))  # already ranked: top_modes keeps the order

    def _run(self, batch: dict[str, torch.Tensor], **kw: Any) -> dict[str, torch.Tensor]:
        b = {k: v.to(self.device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        r = b.get("raster")
        if self.channels_last and isinstance(r, torch.Tensor) and r.ndim == 4:
            b["raster"] = r.contiguous(memory_format=torch.channels_last)  # the layout of frozen()'s convs
        was_training = self.model.training
        self.model.eval()
        try:
            out = self.model(b, **kw)
        finally:
            self.model.train(was_training)
        for key in ("traj", "probs"):
            if key not in out:
                raise KeyError(f"{self.name}: the model's forward returned no {key!r} (keys: {', '.join(out)}); "
                               "a predictor answers traj [B, K, F, 2] and probs [B, K]")
        t, p = out["traj"], out["probs"]
        if t.ndim != 4 or t.shape[-1] != 2 or p.shape != t.shape[:2]:
            raise ValueError(f"{self.name}: traj {tuple(t.shape)} and probs {tuple(p.shape)} are not "
                             "[B, K, F, 2] and [B, K]")
        return {k: v.float() if isinstance(v, torch.Tensor) and v.is_floating_point() else v for k, v in out.items()}
