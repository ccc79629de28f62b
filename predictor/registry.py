"""Learned predictors by name: ``build_model("mtp", {...})``. Every model takes a batch dict and
returns ``{"traj": [B, K, F, 2], "probs": [B, K], ...}`` and has ``loss(out, batch)``."""

from __future__ import annotations

import difflib
from typing import Any

from torch import nn

from .mha_jam import VARIANTS as _MHA_VARIANTS
from .raster_models import MTP, CoverNet, CoverNetConfig, MTPConfig, Multipath, MultipathConfig

__all__ = ["MODELS", "build_model", "model_config"]

#: name -> (config class, model class)
MODELS: dict[str, tuple[type, type[nn.Module]]] = {
    "mtp": (MTPConfig, MTP),
    "multipath": (MultipathConfig, Multipath),
    "covernet": (CoverNetConfig, CoverNet),
    **_MHA_VARIANTS,  # mha-jam, mha-a, mha-m, mha-sam, mha-jah, mha-jam-offroad
}


def _lookup(name: str) -> tuple[type, type[nn.Module]]:
    if name not in MODELS:
        close = difflib.get_close_matches(name, list(MODELS), n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"unknown model {name!r}{hint}; models: {', '.join(MODELS)}")
    return MODELS[name]


def model_config(name: str, config: dict[str, Any] | None = None):
    """The validated config of model ``name`` from a dict (unknown keys are errors)."""
    return _lookup(name)[0].from_dict(config or {})


def build_model(name: str, config: dict[str, Any] | Any | None = None) -> nn.Module:
    cfg_cls, model_cls = _lookup(name)
    cfg = config if isinstance(config, cfg_cls) else model_config(name, config)
    return model_cls(cfg)
