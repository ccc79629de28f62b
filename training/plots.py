"""Small line charts drawn with OpenCV (already a dependency), so reports need no plotting library."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["line_panels", "PALETTE"]

#: RGB colours, one per series (Tableau 10)
PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]


def _nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        hi = lo + 1.0
    step = (hi - lo) / n
    mag = 10 ** math.floor(math.log10(step))
    step = min((m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= step), default=10 * mag)
    start = math.floor(lo / step) * step
    return [start + i * step for i in range(int(math.ceil((hi - start) / step)) + 1)]


def _y_ticks(vals: Sequence[float], from_zero: bool) -> list[float]:
    """A panel's y ticks: from 0 (or the lowest value, if below) to 5% above the highest, or with
    ``from_zero=False`` fitted to the values with 5% of their range either side."""
    if not vals:
        return _nice_ticks(0.0, 1.0)
    if from_zero:
        return _nice_ticks(min(0.0, min(vals)), max(vals) * 1.05 if max(vals) > 0 else 1.0)
    pad = 0.05 * (max(vals) - min(vals)) or 0.05 * abs(max(vals)) or 1.0
    return _nice_ticks(min(vals) - pad, max(vals) + pad)


def line_panels(panels: Sequence[tuple[str, str]], series: dict[str, dict[str, float]], xs: Sequence[int],
                panel_size: tuple[int, int] = (420, 320), xlabel: str = "k", from_zero: bool = True) -> np.ndarray:
    """RGB uint8 image of side-by-side panels. ``panels``: (title, key pattern with ``{}`` for x);
    ``series``: name -> {key: value}; each panel plots ``series[name][pattern.format(x)]`` against x,
    with a shared legend below. Every x is labelled where there are at most 8, else the ends and
    the multiples of 5. Each y axis starts at 0 unless ``from_zero=False``, which fits it to the
    panel's values (for series whose differences are small beside their level)."""
    import cv2

    W, H = panel_size
    legend_h = 24 * ((len(series) + 3) // 4) + 10
    img = np.full((H + legend_h, W * len(panels), 3), 255, np.uint8)
    font, black, grey = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0), (200, 200, 200)
    left, right, top, bottom = 55, 15, 30, 40
    for p, (title, pattern) in enumerate(panels):
        x0 = p * W
        vals = [series[s][pattern.format(x)] for s in series for x in xs]
        ticks = _y_ticks(vals, from_zero)
        ylo, yhi = ticks[0], ticks[-1]

        def px(x, y, x0=x0, ylo=ylo, yhi=yhi):
            u = x0 + left + (x - xs[0]) / max(xs[-1] - xs[0], 1) * (W - left - right)
            v = top + (1 - (y - ylo) / (yhi - ylo)) * (H - top - bottom)
            return int(round(u)), int(round(v))

        cv2.putText(img, title, (x0 + left, 20), font, 0.5, black, 1, cv2.LINE_AA)
        for t in ticks:
            a, b = px(xs[0], t), px(xs[-1], t)
            cv2.line(img, a, b, grey, 1)
            cv2.putText(img, f"{t:g}", (x0 + 5, a[1] + 4), font, 0.38, black, 1, cv2.LINE_AA)
        for x in xs:
            if len(xs) <= 8 or x in (xs[0], xs[-1]) or x % 5 == 0:
                u, v = px(x, ylo)
                tw = cv2.getTextSize(str(x), font, 0.38, 1)[0][0]  # centred under its tick, inside the panel
                u = min(max(u - tw // 2, x0 + 2), x0 + W - tw - 2)
                cv2.putText(img, str(x), (u, v + 16), font, 0.38, black, 1, cv2.LINE_AA)
        cv2.putText(img, xlabel, (x0 + W // 2, H - 8), font, 0.45, black, 1, cv2.LINE_AA)
        for i, s in enumerate(series):
            pts = np.array([px(x, series[s][pattern.format(x)]) for x in xs], np.int32)
            colour = PALETTE[i % len(PALETTE)]
            cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA)
            for q in pts:
                cv2.circle(img, (int(q[0]), int(q[1])), 3, colour, -1, cv2.LINE_AA)
    for i, s in enumerate(series):
        u = 20 + (i % 4) * (img.shape[1] // 4)
        v = H + 18 + 24 * (i // 4)
        colour = PALETTE[i % len(PALETTE)]
        cv2.line(img, (u, v - 4), (u + 25, v - 4), colour, 3)
        cv2.putText(img, s, (u + 32, v), font, 0.45, black, 1, cv2.LINE_AA)
    return img


def curve_panels(panels: Sequence[str], curves: dict[str, list[tuple[Sequence[float], Sequence[Sequence[float]]]]],
                 hlines: dict[str, Sequence[float]] | None = None, xlabel: str = "x",
                 panel_size: tuple[int, int] = (460, 320), from_zero: bool = True) -> np.ndarray:
    """RGB uint8 image of side-by-side panels of curves over a float x axis. ``curves``: name ->
    list of (xs, [ys per panel]) (several curves per name share its colour, e.g. training seeds);
    ``hlines``: name -> one level per panel (dashed reference lines). Each y axis starts at 0 unless
    ``from_zero=False``, which fits it to the panel's values."""
    import cv2

    hlines = hlines or {}
    names = list(curves) + [n for n in hlines if n not in curves]
    W, H = panel_size
    legend_h = 24 * ((len(names) + 2) // 3) + 10
    img = np.full((H + legend_h, W * len(panels), 3), 255, np.uint8)
    font, black, grey = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0), (200, 200, 200)
    left, right, top, bottom = 55, 15, 30, 40
    all_x = [x for c in curves.values() for xs, _ in c for x in xs] or [0.0, 1.0]
    xlo, xhi = min(all_x), max(all_x) if max(all_x) > min(all_x) else min(all_x) + 1
    colour = {n: PALETTE[i % len(PALETTE)] for i, n in enumerate(names)}
    for p, title in enumerate(panels):
        x0 = p * W
        vals = [y for c in curves.values() for _, ys in c for y in ys[p] if math.isfinite(y)]
        vals += [h[p] for h in hlines.values()]
        ticks = _y_ticks(vals, from_zero)
        ylo, yhi = ticks[0], ticks[-1]

        def px(x, y, x0=x0, ylo=ylo, yhi=yhi):
            u = x0 + left + (x - xlo) / (xhi - xlo) * (W - left - right)
            v = top + (1 - (y - ylo) / (yhi - ylo)) * (H - top - bottom)
            return int(round(u)), int(round(v))

        cv2.putText(img, title, (x0 + left, 20), font, 0.5, black, 1, cv2.LINE_AA)
        for t in ticks:
            a, b = px(xlo, t), px(xhi, t)
            cv2.line(img, a, b, grey, 1)
            cv2.putText(img, f"{t:g}", (x0 + 5, a[1] + 4), font, 0.38, black, 1, cv2.LINE_AA)
        for t in _nice_ticks(xlo, xhi, 4):
            if xlo <= t <= xhi:
                u, v = px(t, ylo)
                label = f"{t:g}"
                tw = cv2.getTextSize(label, font, 0.38, 1)[0][0]  # centred under its tick, kept inside the panel
                tu = min(max(u - tw // 2, x0 + 2), x0 + W - tw - 2)
                cv2.putText(img, label, (tu, v + 16), font, 0.38, black, 1, cv2.LINE_AA)
        cv2.putText(img, xlabel, (x0 + W // 2 - 20, H - 8), font, 0.45, black, 1, cv2.LINE_AA)
        for n, c in curves.items():
            for xs, ys in c:
                pts = np.array([px(x, y) for x, y in zip(xs, ys[p], strict=True) if math.isfinite(y)], np.int32)
                if len(pts) > 1:
                    cv2.polylines(img, [pts], False, colour[n], 2, cv2.LINE_AA)
        for n, h in hlines.items():
            a, b = px(xlo, h[p]), px(xhi, h[p])
            for u in range(a[0], b[0], 12):
                cv2.line(img, (u, a[1]), (min(u + 6, b[0]), a[1]), colour[n], 2)
    for i, n in enumerate(names):
        u = 20 + (i % 3) * (img.shape[1] // 3)
        v = H + 18 + 24 * (i // 3)
        cv2.line(img, (u, v - 4), (u + 25, v - 4), colour[n], 3)
        cv2.putText(img, n, (u + 32, v), font, 0.45, black, 1, cv2.LINE_AA)
    return img
