"""Physics baselines: constant velocity / acceleration with constant yaw / yaw rate, and the oracle.

Target frame (see :mod:`envs.geometry`): at t = 0 the target is at (0, 0) heading +y, +x to its
right; the heading angle in this frame is pi/2 and a positive yaw rate turns counter-clockwise, i.e.
to the left, toward -x.

``history`` is ``[B, T_h, 5]`` with columns (x, y, v, a, yaw_rate) in m, m/s, m/s^2, rad/s; only the
last row (the current state, at the origin) is used. The future is sampled at ``dt, 2 dt, ..., steps * dt``.

All four models are one closed form. With speed ``v(s) = v0 + a s`` and heading
``theta(s) = pi/2 + w s``, the displacement after time ``tau`` is, along the initial heading (forward)
and to its left,

    forward = v0 * int_0^tau cos(w s) ds + a * int_0^tau s cos(w s) ds
    left    = v0 * int_0^tau sin(w s) ds + a * int_0^tau s sin(w s) ds

and (x, y) = (-left, forward). The integrals are written as ``tau * f(w tau)`` / ``tau^2 * g(w tau)``
with f, g evaluated by their Taylor series for ``|w tau| < 1e-2`` (no cancellation, so there is no
separate straight-line branch: w = 0 gives exactly the straight line), in float64. Accuracy: ~1e-12
relative in float64 before the final cast to float32 (so the float32 rounding, ~1e-7 relative, dominates).

Speed is clamped at >= 0: vehicles do not reverse. A negative current speed is treated as 0; with
a < 0 the target stops at ``t_stop = v0 / -a`` and stays there (``tau = min(t, t_stop)``), while the
yaw rate no longer matters once stopped.
"""

from __future__ import annotations

import numpy as np
import torch

from .interface import Predictor

__all__ = [
    "constant_velocity_yaw",
    "constant_velocity_yaw_rate",
    "constant_acceleration_yaw",
    "constant_acceleration_yaw_rate",
    "MODELS",
    "physics_oracle",
    "ConstantVelocity",
    "PhysicsOracle",
]

_SERIES = 1e-2  # |w tau| below which the Taylor series is used


def _state(history) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(v, a, yaw_rate) of the current state, float64 ``[B]`` each."""
    h = history.detach().float().cpu().numpy() if isinstance(history, torch.Tensor) else np.asarray(history)
    if h.ndim != 3 or h.shape[-1] != 5 or h.shape[1] < 1:
        raise ValueError(f"history must have shape [B, T_h, 5] (x, y, v, a, yaw_rate), got {tuple(h.shape)}")
    cur = h[:, -1].astype(np.float64)
    return cur[:, 2], cur[:, 3], cur[:, 4]


def _times(steps: int, dt: float) -> np.ndarray:
    if isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 1:
        raise ValueError(f"steps must be a positive int, got {steps!r}")
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    return float(dt) * np.arange(1, int(steps) + 1, dtype=np.float64)


def _c0(phi: np.ndarray) -> np.ndarray:
    """int_0^1 cos(phi u) du = sin(phi) / phi."""
    return np.sinc(phi / np.pi)


def _s0(phi: np.ndarray) -> np.ndarray:
    """int_0^1 sin(phi u) du = (1 - cos phi) / phi = 2 sin^2(phi/2) / phi."""
    return np.sin(phi / 2) * np.sinc(phi / (2 * np.pi))


def _c1(phi: np.ndarray) -> np.ndarray:
    """int_0^1 u cos(phi u) du = (phi sin phi + cos phi - 1) / phi^2."""
    small = np.abs(phi) < _SERIES
    ps = np.where(small, 1.0, phi)
    direct = (ps * np.sin(ps) + np.cos(ps) - 1.0) / ps**2
    p2 = phi * phi
    series = 0.5 - p2 / 8.0 + p2 * p2 / 144.0 - p2**3 / 5760.0
    return np.where(small, series, direct)


def _s1(phi: np.ndarray) -> np.ndarray:
    """int_0^1 u sin(phi u) du = (sin phi - phi cos phi) / phi^2."""
    small = np.abs(phi) < _SERIES
    ps = np.where(small, 1.0, phi)
    direct = (np.sin(ps) - ps * np.cos(ps)) / ps**2
    p2 = phi * phi
    series = phi * (1.0 / 3.0 - p2 / 30.0 + p2 * p2 / 840.0 - p2**3 / 45360.0)
    return np.where(small, series, direct)


def _rollout(v: np.ndarray, a: np.ndarray, w: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Exact positions ``[B, F, 2]`` (float64) for speed v + a s (clamped >= 0), yaw rate w, times t."""
    v = np.maximum(v, 0.0)[:, None]
    a = a[:, None]
    w = w[:, None]
    t = t[None, :]
    decel = a < 0
    t_stop = np.where(decel, v / np.where(decel, -a, 1.0), np.inf)
    tau = np.minimum(t, t_stop)  # [B, F]
    phi = w * tau
    forward = v * tau * _c0(phi) + a * tau**2 * _c1(phi)
    left = v * tau * _s0(phi) + a * tau**2 * _s1(phi)
    return np.stack((-left, forward), axis=-1)


def _out(xy: np.ndarray, like) -> np.ndarray | torch.Tensor:
    xy = xy.astype(np.float32)
    if isinstance(like, torch.Tensor):
        return torch.from_numpy(xy).to(like.device)
    return xy


def constant_velocity_yaw(history, steps: int = 12, dt: float = 0.5):
    """Straight line at the current speed: ``history [B, T_h, 5] -> [B, steps, 2]`` float32."""
    v, _, _ = _state(history)
    return _out(_rollout(v, np.zeros_like(v), np.zeros_like(v), _times(steps, dt)), history)


def constant_velocity_yaw_rate(history, steps: int = 12, dt: float = 0.5):
    """Circular arc at the current speed and yaw rate (exact): ``[B, T_h, 5] -> [B, steps, 2]`` float32."""
    v, _, w = _state(history)
    return _out(_rollout(v, np.zeros_like(v), w, _times(steps, dt)), history)


def constant_acceleration_yaw(history, steps: int = 12, dt: float = 0.5):
    """Straight line, s = v t + a t^2 / 2 until the speed reaches 0: ``[B, T_h, 5] -> [B, steps, 2]``."""
    v, a, _ = _state(history)
    return _out(_rollout(v, a, np.zeros_like(v), _times(steps, dt)), history)


def constant_acceleration_yaw_rate(history, steps: int = 12, dt: float = 0.5):
    """Constant acceleration (speed clamped >= 0) and yaw rate, exact: ``[B, T_h, 5] -> [B, steps, 2]``."""
    v, a, w = _state(history)
    return _out(_rollout(v, a, w, _times(steps, dt)), history)


#: the oracle's four models, in this order (index = ``physics_oracle``'s choice)
MODELS = (
    ("cv_yaw", constant_velocity_yaw),
    ("cv_yaw_rate", constant_velocity_yaw_rate),
    ("ca_yaw", constant_acceleration_yaw),
    ("ca_yaw_rate", constant_acceleration_yaw_rate),
)


def physics_oracle(history, future, steps: int | None = None, dt: float = 0.5):
    """Per instance, the one of the four :data:`MODELS` with the least ADE to ``future``.

    history ``[B, T_h, 5]``, future ``[B, F, 2]`` (F = steps; defaults to ``future.shape[1]``).
    Returns ``(traj [B, F, 2] float32, choice [B] int64)`` as numpy (or torch if history is torch);
    ties go to the lower model index.
    """
    fut = future.detach().float().cpu().numpy() if isinstance(future, torch.Tensor) else np.asarray(future)
    if fut.ndim != 3 or fut.shape[-1] != 2:
        raise ValueError(f"future must have shape [B, F, 2], got {tuple(fut.shape)}")
    steps = fut.shape[1] if steps is None else steps
    v, a, w = _state(history)
    if fut.shape[:2] != (v.shape[0], steps):
        raise ValueError(f"future must have shape [B, F, 2] = {(v.shape[0], steps, 2)}, got {tuple(fut.shape)}")
    t = _times(steps, dt)
    zero = np.zeros_like(v)
    cand = np.stack([_rollout(v, zero, zero, t), _rollout(v, zero, w, t), _rollout(v, a, zero, t),
                     _rollout(v, a, w, t)], axis=1)  # [B, 4, F, 2]
    ade = np.linalg.norm(cand - fut[:, None].astype(np.float64), axis=-1).mean(axis=-1)  # [B, 4]
    choice = np.argmin(ade, axis=1)
    best = cand[np.arange(len(choice)), choice]
    if isinstance(history, torch.Tensor):
        return _out(best, history), torch.from_numpy(choice.astype(np.int64)).to(history.device)
    return _out(best, history), choice.astype(np.int64)


def _one_mode(traj: np.ndarray | torch.Tensor, device: torch.device) -> dict[str, torch.Tensor]:
    """``[B, F, 2]`` -> the :class:`~predictor.interface.Predictor` answer: one mode of probability 1."""
    traj = torch.as_tensor(traj).to(device)[:, None]
    return {"traj": traj, "probs": torch.ones(traj.shape[0], 1, dtype=torch.float32, device=device)}


class ConstantVelocity(Predictor):
    """Constant velocity and yaw baseline, a :class:`~predictor.interface.Predictor`: ``predict(batch)``
    gives K = 1 with probability 1, ``steps`` positions ``dt`` s apart; it reads no raster."""

    name = "cv"

    def __init__(self, dt: float = 0.5, steps: int = 12):
        _times(steps, dt)
        self.dt, self.steps = float(dt), int(steps)

    def predict(self, batch: dict) -> dict:
        """batch["history"] ``[B, T_h, 5]`` -> ``{"traj": [B, 1, steps, 2], "probs": [B, 1]}`` torch float32
        on :attr:`device`."""
        if "history" not in batch:
            raise KeyError(f"{type(self).__name__}.predict needs batch['history'] [B, T_h, 5]")
        h = torch.as_tensor(batch["history"])
        return _one_mode(constant_velocity_yaw(h, self.steps, self.dt), self.device)


class PhysicsOracle(Predictor):
    """The paper's physics oracle: per instance the best of the four physics models by ADE to the
    ground-truth future (it looks at ``batch["future"]``, so it is an upper bound, not a predictor,
    though it answers the :class:`~predictor.interface.Predictor` interface)."""

    name = "oracle"

    def __init__(self, dt: float = 0.5, steps: int = 12):
        _times(steps, dt)
        self.dt, self.steps = float(dt), int(steps)

    def predict(self, batch: dict) -> dict:
        """batch["history"] ``[B, T_h, 5]``, batch["future"] ``[B, steps, 2]`` ->
        ``{"traj": [B, 1, steps, 2], "probs": [B, 1]}`` torch float32 on :attr:`device`."""
        if "history" not in batch:
            raise KeyError(f"{type(self).__name__}.predict needs batch['history'] [B, T_h, 5]")
        if "future" not in batch:
            raise KeyError("PhysicsOracle.predict needs the ground truth batch['future'] [B, F, 2]: the oracle "
                           "picks the physics model closest to it")
        h = torch.as_tensor(batch["history"])
        traj, _ = physics_oracle(h, torch.as_tensor(batch["future"]), self.steps, self.dt)
        return _one_mode(traj, self.device)
