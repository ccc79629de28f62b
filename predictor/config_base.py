"""The base of every frozen, validated config dataclass in the project (envs, predictor, training).

Standard library only, and in ``predictor/`` (the lowest layer: pure functions of tensors, no env
imports) rather than ``envs/``: ``import envs.config`` runs ``envs/__init__``, which must import
gymnasium and pettingzoo to register the env ids, and its world loads pymunk and numba; a CNN's
config should cost none of that. ``envs.config`` re-exports both names, so its configs and the
old imports keep working. Keep this module free of any import beyond the standard library: the
env imports it (tests/test_config.py checks that it loads nothing beyond the standard library).

A subclass is a frozen dataclass validated in ``__post_init__``: a bad value raises ``ValueError``
naming ``Class.field``, and :meth:`ConfigBase.from_dict` rejects unknown keys (with a suggestion
for typos) and keys listed in ``_removed`` (with the reason they went) instead of ignoring them.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from typing import Any, ClassVar

__all__ = ["ConfigBase", "fail"]


def fail(cls_name: str, name: str, msg: str) -> None:
    """Raise the project's config error: ``ValueError("Class.field: msg")``."""
    raise ValueError(f"{cls_name}.{name}: {msg}")


class ConfigBase:
    """Shared helpers: checked construction from dicts, and conversion back."""

    _nested: ClassVar[dict[str, type]] = {}
    #: fields that existed once: key -> why it went (a config that sets one is refused with this)
    _removed: ClassVar[dict[str, str]] = {}

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None = None, **overrides: Any):
        """Build from a (possibly nested) dict; unknown keys raise ``ValueError``."""
        merged = dict(data or {})
        merged.update(overrides)
        for k in merged:
            if k in cls._removed:
                raise ValueError(f"{cls.__name__}.{k}: {cls._removed[k]}")
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = [k for k in merged if k not in names]
        if unknown:
            hints = []
            for k in unknown:
                close = difflib.get_close_matches(k, names, n=1)
                hints.append(f"{k!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
            raise ValueError(
                f"{cls.__name__}: unknown config key(s) {', '.join(hints)}; valid keys: {', '.join(names)}"
            )
        kwargs = {}
        for k, v in merged.items():
            sub = cls._nested.get(k)
            if sub is not None and isinstance(v, dict):
                v = sub.from_dict(v)
            kwargs[k] = v
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def replace(self, **changes: Any):
        """A copy with some fields changed (validated like a fresh config)."""
        return type(self).from_dict({**{f.name: getattr(self, f.name) for f in dataclasses.fields(self)}, **changes})

    # validation helpers -------------------------------------------------------------------------
    def _positive(self, *names: str) -> None:
        for n in names:
            v = getattr(self, n)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v <= 0:
                fail(type(self).__name__, n, f"must be a positive finite number, got {v!r}")

    def _nonneg(self, *names: str) -> None:
        for n in names:
            v = getattr(self, n)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
                fail(type(self).__name__, n, f"must be a non-negative finite number, got {v!r}")

    def _int_range(self, name: str, lo: int, hi: int | None = None, value: Any = None) -> None:
        v = getattr(self, name) if value is None else value
        if not isinstance(v, int) or isinstance(v, bool) or v < lo or (hi is not None and v > hi):
            rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
            fail(type(self).__name__, name, f"must be an integer {rng}, got {v!r}")

    def _range(self, name: str, lo: float, hi: float) -> None:
        v = getattr(self, name)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not (lo <= v <= hi):
            fail(type(self).__name__, name, f"must be in [{lo}, {hi}], got {v!r}")

    def _pair(self, name: str, lo: float = 0.0) -> None:
        v = getattr(self, name)
        ok = isinstance(v, (tuple, list)) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v)
        if not ok or not (lo <= v[0] <= v[1]) or not all(math.isfinite(x) for x in v):
            fail(type(self).__name__, name, f"must be a (low, high) pair with {lo} <= low <= high, got {v!r}")
        object.__setattr__(self, name, (float(v[0]), float(v[1])))

    def _weights(self, name: str, n: int) -> None:
        v = getattr(self, name)
        ok = isinstance(v, (tuple, list)) and len(v) == n and all(
            isinstance(x, (int, float)) and math.isfinite(x) and x >= 0 for x in v
        )
        if not ok or sum(v) <= 0:
            fail(type(self).__name__, name, f"must be {n} non-negative weights with a positive sum, got {v!r}")
        object.__setattr__(self, name, tuple(float(x) for x in v))
