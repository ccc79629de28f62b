"""nuScenes prediction metrics: minADE_k, minFDE_k, MissRate_{k,d} and the off-road rate.

The definitions follow the nuScenes prediction devkit (``nuscenes/eval/prediction/metrics.py``) and
the MHA-JAM paper (:file:`shared/paper/mha-jam.tex`, "Evaluation metrics"); the devkit itself is no
dependency.

Shapes (``N`` instances, ``K`` modes, ``T`` future steps):

- ``traj``  ``[N, K, T, 2]`` predicted positions (target frame, m)
- ``probs`` ``[N, K]`` mode scores: probabilities, logits or any unnormalized values. Only their
  *ranking* is used, so ``probs``, ``log(probs)`` and ``softmax(logits)`` all give the same metrics
  (as long as the transformation is strictly increasing and does not create ties, e.g. by softmax
  underflow). NaN scores are rejected; ``-inf`` is allowed (such a mode ranks last).
- ``gt``    ``[N, T, 2]`` ground-truth future positions.

Ranking: modes are sorted by descending score; tied modes rank the HIGHER mode index first, as the
devkit's ``np.flip(probs.argsort(axis=-1), axis=-1)`` orders them (an ascending sort keeps ties in
index order and the flip reverses them). The devkit's default quicksort is not a stable sort: numpy's
classic introsort sorts rows of up to 16 by insertion, which keeps ties in index order, but the SIMD
sorts of newer numpy (x86-simd-sort on AVX2/AVX-512 machines) do not, so there its tie order depends
on the machine. We use a stable sort: the classic order, on every machine. The top-k modes are
the first ``min(k, K)`` of that order: a ``k`` larger than ``K`` uses all ``K`` modes. ``k`` must be a
positive int.

Inputs may be numpy arrays or torch tensors (any device / float dtype); everything is computed in
float64 numpy. The scalar metrics return Python floats (the mean over the N instances); the
per-instance functions return numpy arrays.

Metric definitions, with ``P_k`` the top-k modes of an instance and ``e_t = ||traj_t - gt_t||_2``:

- minADE_k  = mean_N  min_{P_k} mean_t e_t
- minFDE_k  = mean_N  min_{P_k} e_T
- MissRate_{k,d} = mean_N [ min_{P_k} max_t e_t >= d ]   (exactly ``d`` IS a miss, as in the paper's
  equation and the devkit)
- off-road rate = (number of top-k trajectories with any point off the drivable area) /
  (N * min(k, K)); the devkit's rate counts every mode (:func:`per_instance_offroad` gives both)

For evaluation over many ks use :func:`topk_metrics` (one sort, a cumulative min over the ranked
modes) or :func:`per_instance_topk` to accumulate sums over batches / processes.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable

import numpy as np
import torch

__all__ = [
    "rank_modes",
    "min_ade_k",
    "min_fde_k",
    "miss_rate_k",
    "offroad_points",
    "offroad_rate",
    "per_instance_offroad",
    "per_instance_topk",
    "topk_metrics",
    "metric_keys",
]


# --------------------------------------------------------------------------------------------------
# input handling


def _np(x, name: str) -> np.ndarray:
    """numpy view / copy of a numpy array, torch tensor or array-like."""
    if isinstance(x, torch.Tensor):
        x = x.detach()
        if x.dtype in (torch.bfloat16, torch.float16):
            x = x.float()
        return x.cpu().numpy()
    try:
        return np.asarray(x)
    except Exception as e:  # pragma: no cover - exotic inputs
        raise ValueError(f"{name}: cannot convert {type(x).__name__} to an array") from e


def _check_k(k, name: str = "k") -> int:
    if isinstance(k, bool) or not isinstance(k, numbers.Integral):
        raise ValueError(f"{name} must be a positive int, got {k!r} ({type(k).__name__})")
    k = int(k)
    if k < 1:
        raise ValueError(f"{name} must be a positive int, got {k}")
    return k


def _check_ks(ks) -> list[int]:
    if isinstance(ks, numbers.Integral) and not isinstance(ks, bool):
        ks = [ks]
    if not isinstance(ks, Iterable):
        raise ValueError(f"ks must be an int or a list of positive ints, got {ks!r}")
    ks = [_check_k(k, "each of ks") for k in ks]
    if not ks:
        raise ValueError("ks is empty")
    return ks


def _check_traj(traj) -> np.ndarray:
    t = _np(traj, "traj")
    if t.ndim != 4 or t.shape[-1] != 2:
        raise ValueError(f"traj must have shape [N, K, T, 2], got {tuple(t.shape)}")
    if t.shape[1] < 1 or t.shape[2] < 1:
        raise ValueError(f"traj needs K >= 1 modes and T >= 1 steps, got shape {tuple(t.shape)}")
    return t.astype(np.float64, copy=False)


def _check_probs(probs, traj: np.ndarray) -> np.ndarray:
    p = _np(probs, "probs")
    n, k = traj.shape[:2]
    if p.shape != (n, k):
        raise ValueError(f"probs must have shape [N, K] = {(n, k)} to match traj {tuple(traj.shape)}, "
                         f"got {tuple(p.shape)}")
    p = p.astype(np.float64, copy=False)
    if np.isnan(p).any():
        raise ValueError("probs contains NaN; mode scores must be comparable")
    return p


def _check_gt(gt, traj: np.ndarray) -> np.ndarray:
    g = _np(gt, "gt")
    n, _, t, _ = traj.shape
    if g.shape != (n, t, 2):
        raise ValueError(f"gt must have shape [N, T, 2] = {(n, t, 2)} to match traj {tuple(traj.shape)}, "
                         f"got {tuple(g.shape)}")
    return g.astype(np.float64, copy=False)


def _check_inputs(traj, probs, gt) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = _check_traj(traj)
    return t, _check_probs(probs, t), _check_gt(gt, t)


def _mean(x: np.ndarray) -> float:
    if x.size == 0:
        raise ValueError("no instances (N = 0): the mean over instances is undefined")
    return float(x.mean())


# --------------------------------------------------------------------------------------------------
# ranking


def rank_modes(probs) -> np.ndarray:
    """Mode indices by descending score, tied modes higher index first (the devkit's order).

    probs: ``[N, K]`` scores (numpy or torch; probabilities, logits, anything ordered).
    Returns int64 numpy ``[N, K]``: ``order[n, 0]`` is the most probable mode of instance ``n``.
    """
    p = _np(probs, "probs")
    if p.ndim != 2:
        raise ValueError(f"probs must have shape [N, K], got {tuple(p.shape)}")
    p = p.astype(np.float64, copy=False)
    if np.isnan(p).any():
        raise ValueError("probs contains NaN; mode scores must be comparable")
    # the devkit's flipped ascending argsort, made stable: equal scores end up in descending index order
    return np.ascontiguousarray(np.argsort(p, axis=1, kind="stable")[:, ::-1]).astype(np.int64, copy=False)


def _ranked_errors(traj: np.ndarray, probs: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per-mode ADE, FDE and max pointwise distance ``[N, K]`` each, modes in ranked order."""
    dist = np.linalg.norm(traj - gt[:, None], axis=-1)  # [N, K, T]
    order = rank_modes(probs)
    dist = np.take_along_axis(dist, order[:, :, None], axis=1)
    return dist.mean(axis=2), dist[:, :, -1], dist.max(axis=2)


def _topk_min(err: np.ndarray, k: int) -> np.ndarray:
    """min over the first ``min(k, K)`` ranked modes: ``[N, K] -> [N]``."""
    return err[:, : min(k, err.shape[1])].min(axis=1)


# --------------------------------------------------------------------------------------------------
# scalar metrics


def min_ade_k(traj, probs, gt, k: int) -> float:
    """minADE_k: mean over instances of the min over the top-k modes of the time-averaged L2 error.

    traj ``[N, K, T, 2]``, probs ``[N, K]``, gt ``[N, T, 2]``; k positive int (k > K uses all K).
    """
    k = _check_k(k)
    t, p, g = _check_inputs(traj, probs, gt)
    ade, _, _ = _ranked_errors(t, p, g)
    return _mean(_topk_min(ade, k))


def min_fde_k(traj, probs, gt, k: int) -> float:
    """minFDE_k: mean over instances of the min over the top-k modes of the last step's L2 error.

    traj ``[N, K, T, 2]``, probs ``[N, K]``, gt ``[N, T, 2]``; k positive int (k > K uses all K).
    """
    k = _check_k(k)
    t, p, g = _check_inputs(traj, probs, gt)
    _, fde, _ = _ranked_errors(t, p, g)
    return _mean(_topk_min(fde, k))


def miss_rate_k(traj, probs, gt, k: int, d: float = 2.0) -> float:
    """MissRate_{k,d}: fraction of instances with ``min_{top-k} max_t ||traj_t - gt_t|| >= d``.

    A top-k set whose best mode's largest deviation is exactly ``d`` is a miss.
    traj ``[N, K, T, 2]``, probs ``[N, K]``, gt ``[N, T, 2]``; k positive int (k > K uses all K).
    """
    k = _check_k(k)
    t, p, g = _check_inputs(traj, probs, gt)
    _, _, mx = _ranked_errors(t, p, g)
    return _mean((_topk_min(mx, k) >= d).astype(np.float64))


# --------------------------------------------------------------------------------------------------
# one pass over many ks


def metric_keys(k: int, d: float = 2.0) -> tuple[str, str, str]:
    """Dictionary keys used by :func:`topk_metrics`: ``("minADE_5", "minFDE_5", "missrate_5_2")``.

    ``d`` is written with ``format(d, "g")``: 2.0 -> ``"2"``, 1.5 -> ``"1.5"``.
    """
    return f"minADE_{k}", f"minFDE_{k}", f"missrate_{k}_{format(float(d), 'g')}"


def per_instance_topk(traj, probs, gt, ks, d: float = 2.0) -> dict[str, np.ndarray]:
    """Per-instance minADE / minFDE / miss for every k in ``ks``, from one sort of the modes.

    traj ``[N, K, T, 2]``, probs ``[N, K]``, gt ``[N, T, 2]``; ks an int or a list of positive ints.
    Returns ``{"minADE_k": [N], "minFDE_k": [N], "missrate_k_<d>": [N]}`` float64 numpy arrays for each
    k (miss is 0.0 / 1.0), keys as in :func:`metric_keys`. Sum them over batches and processes and
    divide by the instance count to get the dataset metrics.
    """
    ks = _check_ks(ks)
    t, p, g = _check_inputs(traj, probs, gt)
    ade, fde, mx = _ranked_errors(t, p, g)
    # cumulative min over ranked modes: column j = min over the top j+1 modes
    ade, fde, mx = (np.minimum.accumulate(e, axis=1) for e in (ade, fde, mx))
    kk = t.shape[1]
    out: dict[str, np.ndarray] = {}
    for k in ks:
        j = min(k, kk) - 1
        ka, kf, km = metric_keys(k, d)
        out[ka] = ade[:, j].copy()
        out[kf] = fde[:, j].copy()
        out[km] = (mx[:, j] >= d).astype(np.float64)
    return out


def topk_metrics(traj, probs, gt, ks, d: float = 2.0) -> dict[str, float]:
    """minADE_k, minFDE_k and MissRate_{k,d} for every k in ``ks`` in one pass (one sort).

    Same inputs as :func:`per_instance_topk`; returns the means over the N instances as Python floats,
    e.g. ``topk_metrics(traj, probs, gt, range(1, 16))["minADE_5"]``.
    """
    per = per_instance_topk(traj, probs, gt, ks, d)
    return {key: _mean(v) for key, v in per.items()}


# --------------------------------------------------------------------------------------------------
# off-road


def offroad_points(traj, drivable, *, meters_per_pixel: float, ahead_m: float, side_m: float) -> np.ndarray:
    """Which predicted points lie off the drivable area: bool numpy ``[N, K, T]``.

    traj ``[N, K, T, 2]`` target-frame positions (+y ahead, +x to the target's right); drivable
    ``[N, H, W]`` bool / uint8 (nonzero = drivable), one mask per instance on the project's raster
    grid: row 0 is farthest ahead, pixel (row, col) covers
    ``x in [-side_m + col*mpp, -side_m + (col+1)*mpp)`` and ``y in (ahead_m - (row+1)*mpp, ahead_m - row*mpp]``,
    i.e. ``col = floor((x + side_m) / mpp)``, ``row = floor((ahead_m - y) / mpp)``. W must equal
    ``2 * side_m / mpp``; H is free (``(ahead_m + behind_m) / mpp``).

    Points outside the mask's extent (and non-finite points) count as off-road: callers must pass a
    mask wide enough to cover the predictions.
    """
    t = _check_traj(traj)
    m = _np(drivable, "drivable")
    n = t.shape[0]
    if m.ndim != 3 or m.shape[0] != n:
        raise ValueError(f"drivable must have shape [N, H, W] with N = {n} (traj {tuple(t.shape)}), "
                         f"got {tuple(m.shape)}")
    mpp = float(meters_per_pixel)
    if not (mpp > 0 and math.isfinite(mpp)):
        raise ValueError(f"meters_per_pixel must be positive, got {meters_per_pixel}")
    h, w = m.shape[1:]
    w_expected = 2.0 * float(side_m) / mpp
    if abs(w - w_expected) > 1e-6 * max(1.0, w_expected):
        raise ValueError(f"drivable width W = {w} does not match 2 * side_m / meters_per_pixel = {w_expected:g}")
    col = np.floor((t[..., 0] + float(side_m)) / mpp)
    row = np.floor((float(ahead_m) - t[..., 1]) / mpp)
    inside = np.isfinite(col) & np.isfinite(row) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    ci = np.where(inside, col, 0).astype(np.int64)
    ri = np.where(inside, row, 0).astype(np.int64)
    ni = np.arange(n, dtype=np.int64)[:, None, None]
    on_road = m[ni, ri, ci] != 0
    return ~(inside & on_road)


def per_instance_offroad(offroad, probs, ks) -> dict[str, np.ndarray]:
    """Per-instance off-road fractions from per-trajectory flags, for every k in ``ks`` and over all modes.

    offroad ``[N, K]`` bool (does trajectory k of instance n leave the drivable area), probs ``[N, K]``;
    ks an int or a list of positive ints. Returns float64 numpy ``[N]`` arrays: ``"offroad_<k>"`` = the
    fraction of the top ``min(k, K)`` modes that leave the road, and ``"offroad_all"`` = the fraction of
    all K modes (the devkit's OffRoadRate per prediction). Average them over instances for the rates.
    """
    ks = _check_ks(ks)
    off = _np(offroad, "offroad")
    if off.ndim != 2 or off.shape[1] < 1:
        raise ValueError(f"offroad must have shape [N, K] with K >= 1, got {tuple(off.shape)}")
    if off.dtype != bool:
        raise ValueError(f"offroad must be bool (one flag per trajectory), got dtype {off.dtype}")
    p = _np(probs, "probs")
    if p.shape != off.shape:
        raise ValueError(f"probs must have shape [N, K] = {tuple(off.shape)} to match offroad, got {tuple(p.shape)}")
    kk = off.shape[1]
    ranked = np.take_along_axis(off, rank_modes(p), 1).cumsum(1, dtype=np.float64)
    out = {f"offroad_{k}": ranked[:, min(k, kk) - 1] / min(k, kk) for k in ks}
    out["offroad_all"] = ranked[:, -1] / kk
    return out


def offroad_rate(traj, probs, k: int, drivable, *, meters_per_pixel: float, ahead_m: float,
                 side_m: float) -> float:
    """Fraction of the top-k predicted trajectories with any point off the drivable area.

    traj ``[N, K, T, 2]``, probs ``[N, K]``, drivable ``[N, H, W]`` (see :func:`offroad_points`);
    counts ``min(k, K)`` trajectories per instance over all N instances.
    """
    k = _check_k(k)
    t = _check_traj(traj)
    p = _check_probs(probs, t)
    off = offroad_points(t, drivable, meters_per_pixel=meters_per_pixel, ahead_m=ahead_m, side_m=side_m)
    off_traj = off.any(axis=2)  # [N, K]
    top = rank_modes(p)[:, : min(k, t.shape[1])]
    return _mean(np.take_along_axis(off_traj, top, axis=1).astype(np.float64))
