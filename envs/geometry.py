"""Frame conventions and polyline helpers shared by the whole project.

World frame: x east, y north, heading counter-clockwise from +x (radians).
Target frame (the paper's): origin at the target's position at the prediction time, +y along its
heading, +x to its right. :func:`world_to_target` and :func:`target_to_world` are the one pair of
functions that convert between them; everything else calls these.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "world_to_target",
    "target_to_world",
    "wrap_angle",
    "resample_polyline",
    "polyline_headings",
    "chaikin",
    "cubic_bezier",
]


def wrap_angle(a):
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def world_to_target(points, origin, heading):
    """World points ``[..., 2]`` to the target frame of a target at ``origin`` [2] with ``heading`` (rad).

    ``x_t = d . right``, ``y_t = d . forward`` with ``forward = (cos h, sin h)``,
    ``right = (sin h, -cos h)`` and ``d = p - origin``.
    """
    p = np.asarray(points, dtype=np.float64)
    c, s = np.cos(heading), np.sin(heading)
    dx = p[..., 0] - origin[0]
    dy = p[..., 1] - origin[1]
    return np.stack((dx * s - dy * c, dx * c + dy * s), axis=-1)


def target_to_world(points, origin, heading):
    """Inverse of :func:`world_to_target`: ``p = origin + x_t * right + y_t * forward``."""
    p = np.asarray(points, dtype=np.float64)
    c, s = np.cos(heading), np.sin(heading)
    x, y = p[..., 0], p[..., 1]
    return np.stack((origin[0] + x * s + y * c, origin[1] - x * c + y * s), axis=-1)


def cubic_bezier(p0, p1, p2, p3, n: int) -> np.ndarray:
    """``n`` points of the cubic Bezier curve with control points ``p0..p3`` ([2] each)."""
    t = np.linspace(0.0, 1.0, n)[:, None]
    mt = 1.0 - t
    return (mt**3) * p0 + 3 * (mt**2) * t * p1 + 3 * mt * (t**2) * p2 + (t**3) * p3


def chaikin(points: np.ndarray, iterations: int = 2) -> np.ndarray:
    """Corner-cutting smoothing of an open polyline; keeps both end points."""
    pts = np.asarray(points, dtype=np.float64)
    for _ in range(iterations):
        if len(pts) < 3:
            return pts
        q = 0.75 * pts[:-1] + 0.25 * pts[1:]
        r = 0.25 * pts[:-1] + 0.75 * pts[1:]
        mid = np.empty((2 * len(q), 2))
        mid[0::2], mid[1::2] = q, r
        pts = np.vstack((pts[:1], mid[1:-1], pts[-1:]))
    return pts


def resample_polyline(points: np.ndarray, ds: float) -> tuple[np.ndarray, float]:
    """Resample a polyline at arc-length spacing ``ds``; returns (points [S, 2], length)."""
    pts = np.asarray(points, dtype=np.float64)
    seg = np.hypot(*np.diff(pts, axis=0).T)
    keep = np.concatenate(([True], seg > 1e-9))
    pts = pts[keep]
    cum = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))))
    length = float(cum[-1])
    s = np.arange(0.0, length + 1e-9, ds)
    if length - s[-1] > 1e-6:
        s = np.append(s, length)
    out = np.stack((np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])), axis=1)
    return out, length


def polyline_headings(points: np.ndarray) -> np.ndarray:
    """Heading (rad) of a dense polyline at each point, from central differences."""
    d = np.gradient(np.asarray(points, dtype=np.float64), axis=0)
    return np.arctan2(d[:, 1], d[:, 0])
