"""Loss terms of the Gaussian-mixture predictors (MHA-JAM): pure functions of tensors.

* :func:`gaussian_params`: raw network outputs -> bivariate Gaussian parameters with sigma floored
  and |rho| < 1 strictly.
* :func:`bivariate_nll`: the exact negative log-density of a bivariate Gaussian, ln(2 pi) included
  (so it may be negative).
* :func:`offroad_distance`: the distance to the drivable area of target-frame points, read
  differentiably (bilinear) from the batch's drivable distance map.
* :func:`best_mode_losses`: the paper's L_reg (min over modes of the summed NLL) and L_cl (cross
  entropy on that mode).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

__all__ = ["gaussian_params", "bivariate_nll", "offroad_distance", "best_mode_losses", "closest_mode", "BEST_MODES"]

_LOG_2PI = math.log(2.0 * math.pi)


def gaussian_params(raw: torch.Tensor, sigma_min: float, rho_limit: float, scale: float = 1.0) -> torch.Tensor:
    """``raw`` [..., 5] -> ``(mu_x, mu_y, sigma_x, sigma_y, rho)`` [..., 5], computed in float32
    (or float64 when ``raw`` is): ``mu = scale * raw``, ``sigma = scale * softplus(raw) + sigma_min``
    (m; strictly positive, softplus rather than exp so a large raw value cannot overflow),
    ``rho = rho_limit * tanh(raw)`` with ``rho_limit < 1`` so |rho| < 1 strictly. Sigma is a
    standard deviation, not its inverse. ``scale``: the unit (m) the network predicts in."""
    if raw.dtype not in (torch.float32, torch.float64):
        raw = raw.float()
    mu = raw[..., :2] * scale
    sigma = F.softplus(raw[..., 2:4]) * scale + sigma_min
    rho = rho_limit * torch.tanh(raw[..., 4:5])
    return torch.cat((mu, sigma, rho), -1)


def bivariate_nll(gauss: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Negative log-density of ``target`` [..., 2] under ``gauss`` [..., 5] (mu_x, mu_y, sigma_x,
    sigma_y, rho; broadcasting): ``ln 2pi + ln sx + ln sy + 0.5 ln(1 - rho^2) + q / (2 (1 - rho^2))``
    with ``q = dx^2/sx^2 + dy^2/sy^2 - 2 rho dx dy / (sx sy)``, ``dx = x - mu_x``. Shape [...]."""
    dx = (target[..., 0] - gauss[..., 0]) / gauss[..., 2]
    dy = (target[..., 1] - gauss[..., 1]) / gauss[..., 3]
    rho = gauss[..., 4]
    one_m = 1.0 - rho * rho
    q = dx * dx + dy * dy - 2.0 * rho * dx * dy
    return _LOG_2PI + gauss[..., 2].log() + gauss[..., 3].log() + 0.5 * one_m.log() + 0.5 * q / one_m


def offroad_distance(points: torch.Tensor, distance: torch.Tensor, ahead_m: float, behind_m: float,
                     side_m: float) -> torch.Tensor:
    """Metres from target-frame points ``points`` [B, ..., 2] (x right, y ahead) to the drivable
    area, read bilinearly (``grid_sample``, differentiable in the points) from ``distance`` [B, H, W]
    (the dataset's drivable distance map, 0 on the road, in the raster's pixel frame: row 0 at
    ``ahead_m``, column 0 at ``-side_m``; pixel centre (c, r) at ``x = -side + (c + 0.5) mpp``,
    ``y = ahead - (r + 0.5) mpp``). Returns [B, ...].

    With ``align_corners=False`` the normalised coordinates need no resolution: ``u = x / side``,
    ``v = 2 (ahead - y) / (ahead + behind) - 1``. Beyond the map (and within half a pixel of its
    edge) the nearest border pixel's value is used (``padding_mode="border"``), the same extension
    as the rasterizer's ``BORDER_REPLICATE`` warp of the map: a point that leaves the map along a
    road the map's edge cuts costs nothing (a vehicle at speed leaves the 40 m view within 6 s), one
    beyond an off-road edge costs that edge's distance, and no gradient pushes points outwards or
    inwards beyond the edge."""
    B = points.shape[0]
    if distance.ndim != 3 or distance.shape[0] != B:
        raise ValueError(f"distance must be [B={B}, H, W], got {tuple(distance.shape)}")
    p = points.reshape(B, 1, -1, 2)
    u = p[..., 0] / side_m
    v = (ahead_m - p[..., 1]) * (2.0 / (ahead_m + behind_m)) - 1.0
    grid = torch.stack((u, v), -1).to(distance.dtype)
    d = F.grid_sample(distance[:, None], grid, mode="bilinear", padding_mode="border", align_corners=False)
    return d.reshape(points.shape[:-1]).to(points.dtype)


BEST_MODES = ("nll", "ade", "fde")


def closest_mode(traj: torch.Tensor, future: torch.Tensor, by: str = "ade") -> torch.Tensor:
    """[B] the mode of ``traj`` [B, L, F, 2] closest to ``future`` [B, F, 2]: on average over the
    horizon (``ade``) or at its last step (``fde``); ties take the lowest index. No gradient."""
    d = (traj.detach() - future[:, None].to(traj.dtype)).norm(dim=-1)  # [B, L, F]
    if by == "ade":
        return d.mean(-1).argmin(1)
    if by == "fde":
        return d[..., -1].argmin(1)
    raise ValueError(f"closest_mode: by must be 'ade' or 'fde', got {by!r}")


def best_mode_losses(gauss: torch.Tensor, logits: torch.Tensor, future: torch.Tensor, unit_sigma: bool = False,
                     select: str = "nll") -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``gauss`` [B, L, F, 5], ``logits`` [B, L], ``future`` [B, F, 2] -> (L_reg, L_cl, best [B]):
    L_reg is the batch mean of the NLL summed over the horizon of the mode l*, L_cl the cross
    entropy of the logits against l* (ties take the lowest index).

    ``select``: how l* is chosen. ``nll`` (the paper): the mode of least summed NLL, so L_reg is
    the min over modes. ``ade`` (MTP's choice, not the paper's): the mode whose means are closest
    to the ground truth on average (the ADE the metrics rank by), so the classifier learns which
    mode is nearest rather than which one's sigmas fit best. ``fde`` (neither's): the mode whose
    mean at the last step is closest to the ground truth's endpoint (the FDE the metrics rank by).

    ``unit_sigma``: the same losses with every Gaussian's sigmas held at 1 m and rho at 0 (the
    predicted ones ignored): the NLL is then ``ln 2pi + |y - mu|^2 / 2`` per step, a squared error,
    and l* the mode of least summed squared error: a regression warm-up before the full NLL."""
    y = future[:, None].to(gauss.dtype)
    if unit_sigma:
        nll = (_LOG_2PI + 0.5 * (y - gauss[..., :2]).square().sum(-1)).sum(-1)  # [B, L]
    else:
        nll = bivariate_nll(gauss, y).sum(-1)  # [B, L]
    if select == "nll":
        best = nll.detach().argmin(1)
    elif select in ("ade", "fde"):
        best = closest_mode(gauss[..., :2], future, select)
    else:
        raise ValueError(f"best_mode_losses: select must be one of {', '.join(BEST_MODES)}, got {select!r}")
    reg = nll.gather(1, best[:, None]).mean()
    cls = F.cross_entropy(logits.to(nll.dtype), best)
    return reg, cls, best
