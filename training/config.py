"""The training config of ``jam train``: :class:`TrainConfig`, its named presets and
:func:`train_config` (a preset or JSON file with overrides merged in).

The model's own config is separate (``TrainConfig.model``, validated by
:func:`predictor.registry.model_config`).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from envs.config import RasterConfig
from predictor.config_base import ConfigBase, fail

from .dataset import FLIP_REMOVED

__all__ = ["TrainConfig", "TRAIN_PRESETS", "train_config", "deep_merge", "metric_names", "VAL_KS"]

#: the k of the validation metrics (the report covers 1..15)
VAL_KS = (1, 5, 10, 15)
_SCHEDULES = ("cosine", "step", "constant")


@dataclass(frozen=True)
class TrainConfig(ConfigBase):
    """How a predictor is trained (the model's own config is separate: ``model``)."""

    _removed: ClassVar[dict[str, str]] = {"augment_flip": FLIP_REMOVED}

    model: dict = field(default_factory=dict)
    """Fields of the model's config (e.g. ``{"modes": 16, "backbone": {"kind": "resnet50"}}``)."""
    epochs: int = 20
    batch_size: int = 32
    """Per process (the paper's 32)."""
    lr: float = 1e-3
    """Adam learning rate (the peak of the schedule)."""
    weight_decay: float = 0.0
    schedule: str = "cosine"
    """``cosine`` (to 1% of lr over ``epochs``), ``step`` (x0.1 every ``step_epochs``) or ``constant``."""
    step_epochs: int = 10
    warmup_steps: int = 100
    """Linear warm-up of the learning rate over the first optimizer steps (0: none)."""
    grad_clip: float = 5.0
    """Maximum gradient norm (0: no clipping)."""
    patience: int = 5
    """Stop after this many epochs without a better ``select_metric`` (0: never stop early)."""
    select_metric: str = "minADE_5"
    """Validation metric (lower is better) that picks ``best.pt``: ``val_loss`` or minADE/minFDE/missrate at
    k in 1, 5, 10, 15 (e.g. ``minFDE_1``, ``missrate_5_2``)."""
    num_workers: int | str = "auto"
    """DataLoader worker processes per training process (0: load in the main process), or "auto":
    2 on CUDA; on a CPU, as many as there are cores left over by this machine's training processes'
    compute threads, at most 2, and 0 (loading in the training process) when none is left
    (:func:`training.distributed.loader_workers`). Why: workers on the cores the step's threads use
    preempt one of those threads, and the whole step waits for it. On the 2-core AMD EPYC of
    2026-12-25 (``python bench/train_loop_rate.py --workers 2`` and ``--workers 0``, alternating, two
    runs each), loading in the training process trained MHA-JAM at 441-466 samples/s against 318
    with 2 workers, and MTP at 538-560 against 494-506. The loss and the checkpoints do not depend
    on it."""
    raster: dict = field(default_factory=dict)
    """RasterConfig fields merged over the dataset's raster config (e.g. ``{"meters_per_pixel": 0.1}``
    keeps the dataset's extents)."""
    max_train_batches: int = 0
    """Per epoch, at most this many batches (0: the whole split); for quick runs."""
    max_val_batches: int = 0
    channels_last: bool = True
    """Channels-last memory format for the CNN (faster convolutions on CPU and CUDA)."""
    bf16: bool | str = "auto"
    """bfloat16 autocast for the forward pass (the loss stays float32): true, false, or "auto": on
    where this machine runs it faster (CUDA with bf16 support; on a CPU, when a measured bf16 matmul
    beats fp32 by 1.2x, as with AMX: :func:`training.distributed.use_bf16`)."""
    seed: int = 0
    log_every: int = 25
    """Optimizer steps between TensorBoard training scalars."""

    def __post_init__(self) -> None:
        cn = type(self).__name__
        if not isinstance(self.model, dict):
            fail(cn, "model", f"must be a dict of model config fields, got {type(self.model).__name__}")
        if not isinstance(self.raster, dict):
            fail(cn, "raster", f"must be a dict of RasterConfig fields, got {type(self.raster).__name__}")
        if self.raster:
            RasterConfig.from_dict(self.raster)  # validate now, not at the first batch
        for n in ("epochs", "batch_size", "step_epochs", "log_every"):
            self._int_range(n, 1)
        for n in ("warmup_steps", "patience", "max_train_batches", "max_val_batches", "seed"):
            self._int_range(n, 0)
        nw = self.num_workers
        if nw != "auto" and (not isinstance(nw, int) or isinstance(nw, bool) or nw < 0):
            fail(cn, "num_workers", f"must be an integer >= 0 or \"auto\", got {nw!r}")
        self._positive("lr")
        self._nonneg("weight_decay", "grad_clip")
        if self.schedule not in _SCHEDULES:
            fail(cn, "schedule", f"{self.schedule!r} is not one of {', '.join(_SCHEDULES)}")
        if self.select_metric not in metric_names() + ["val_loss"]:
            fail(cn, "select_metric", f"{self.select_metric!r} is not one of val_loss, {', '.join(metric_names())}")
        if self.schedule != "step" and self.step_epochs != 10:
            fail(cn, "step_epochs", f"applies to schedule 'step' only (schedule is {self.schedule!r})")
        if not isinstance(self.channels_last, bool):
            fail(cn, "channels_last", f"must be true or false, got {self.channels_last!r}")
        if not (isinstance(self.bf16, bool) or self.bf16 == "auto"):
            fail(cn, "bf16", f"must be true, false or \"auto\", got {self.bf16!r}")


def metric_names() -> list[str]:
    """The validation metrics ``select_metric`` may name (besides ``val_loss``)."""
    return [f"{m}_{k}" for m in ("minADE", "minFDE") for k in VAL_KS] + [f"missrate_{k}_2" for k in VAL_KS]


#: named training configs (``jam train --config NAME``); a JSON file path works too
TRAIN_PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    # seconds on a CPU: the smoke tests and the README's first command
    "tiny": {"epochs": 2, "batch_size": 16, "max_train_batches": 20, "max_val_batches": 5, "warmup_steps": 5,
             "num_workers": 0, "model": {"hidden": 32, "backbone": {"widths": [8, 16, 32]}}},
    # the README's first command: a few minutes per model on 2 CPU cores (the default preset)
    "quick": {"epochs": 3, "patience": 0, "warmup_steps": 50},
    # the paper's setting: 0.1 m/px rasters into a ResNet-50 (slow on a CPU)
    "paper": {"raster": {"meters_per_pixel": 0.1}, "model": {"backbone": {"kind": "resnet50"}}},
}


#: model settings a preset implies for a family of models (registered names starting with the key):
#: the paper's MHA-JAM cuts ResNet-50 after conv3_x on a 224x224 resize of the 0.1 m/px raster
PRESET_MODEL_OVERRIDES: dict[str, dict[str, dict[str, Any]]] = {
    "paper": {"mha-": {"backbone": {"kind": "resnet50", "resnet_stages": 2}, "input_size": [224, 224]}},
}


def train_config(name_or_path: str, model_name: str | None = None, **overrides: Any) -> TrainConfig:
    """A preset by name, or a JSON file of TrainConfig fields, with ``overrides`` on top. A dict
    override merges into the config's dict field (recursively): ``--config paper --set
    raster.fade_history=false`` keeps the paper's 0.1 m/px. With ``model_name``, a preset's settings
    for that model's family come in too (:data:`PRESET_MODEL_OVERRIDES`: ``--config paper`` gives
    MHA-JAM the paper's trunk and input), under the overrides."""
    return TrainConfig.from_dict(deep_merge(config_fields(name_or_path, model_name), overrides))


def config_fields(name_or_path: str, model_name: str | None = None) -> dict[str, Any]:
    """The TrainConfig fields that a preset or a JSON file sets (before any override; see
    :func:`train_config`), as a dict."""
    if name_or_path in TRAIN_PRESETS:
        data = json.loads(json.dumps(TRAIN_PRESETS[name_or_path]))
        for prefix, model in PRESET_MODEL_OVERRIDES.get(name_or_path, {}).items():
            if model_name is not None and model_name.startswith(prefix):
                data = deep_merge(data, {"model": json.loads(json.dumps(model))})
    elif name_or_path.endswith(".json") or os.path.sep in name_or_path:
        p = Path(name_or_path)
        if not p.is_file():
            raise ValueError(f"--config {name_or_path!r}: no such file")
        try:
            data = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"--config {name_or_path!r}: not valid JSON ({e})") from e
        if not isinstance(data, dict):
            raise ValueError(f"--config {name_or_path!r}: must hold a JSON object of TrainConfig fields")
    else:
        raise ValueError(f"unknown training config {name_or_path!r}; presets: {', '.join(TRAIN_PRESETS)} "
                         "(or a path to a JSON file)")
    return data


def deep_merge(a: dict, b: dict) -> dict:
    """``b`` over ``a``: dicts under the same key merge (recursively), anything else replaces."""
    out = dict(a)
    for k, v in b.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out
