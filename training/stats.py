"""`jam dataset stats`: counts by split, maneuver and class, the target selection (its rule, the
candidates it examined and dropped), speed and curvature distributions, and a figure of them (drawn
with OpenCV, so no plotting library is needed)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from .datagen import MANEUVERS, SPLITS
from .dataset import PredictionDataset

CLASS_NAMES = ("car", "van", "truck", "pedestrian")


def selection(manifest: dict[str, Any], split: str) -> dict[str, Any]:
    """The target selection of one split, from its manifest: ``rule`` (``target_selection``), its
    ``stationary_radius_m`` (None for ``all``), ``candidates`` examined, ``dropped`` of them."""
    cfg, sp = manifest["config"], manifest["splits"][split]
    rule = cfg["target_selection"]
    return {"rule": rule, "stationary_radius_m": cfg["stationary_radius_m"] if rule == "challenge" else None,
            "candidates": sp["candidates"], "dropped": sp["dropped"]}


def describe_rule(sel: dict[str, Any]) -> str:
    """One line on a selection rule, for reports."""
    if sel["rule"] == "challenge":
        r = sel["stationary_radius_m"]
        return (f"challenge (as the nuScenes prediction challenge: a target that stays within {r:g} m of its start "
                "over its whole history and future is dropped)")
    return f"{sel['rule']} (every agent with a full history and future)"


def dataset_traffic(manifest: dict[str, Any], layouts: int = 4, duration_s: float = 300.0) -> dict[str, Any]:
    """The traffic its episodes were made of: the dataset's world run on its first ``layouts`` seen
    layouts for ``duration_s`` each (:func:`envs.traffic.measure_traffic`): per layout the HCM
    figures, and over them the median control delay and the mean share of vehicles standing."""
    from envs.traffic import measure_traffic

    from .datagen import DatasetConfig, layout_pools

    cfg = DatasetConfig.from_dict(manifest["config"])
    seen, _ = layout_pools(cfg)
    reps = [measure_traffic(cfg.world.replace(layout=lay), seed=i, duration_s=duration_s)
            for i, lay in enumerate(seen[:layouts])]
    return {"layouts": len(reps), "duration_s": duration_s, "per_layout": [r.to_dict() for r in reps],
            "median_delay_s": float(np.median([r.mean_delay_s for r in reps])),
            "standing_share": float(np.mean([r.standing_share for r in reps])),
            "los": [r.los for r in reps], "summaries": [r.summary() for r in reps]}


def dataset_stats(root: str | os.PathLike) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for s in SPLITS:
        ds = PredictionDataset(root, s, with_raster=False)
        I = ds.inst
        speed = I["hist"][:, -1, 2]
        # curvature of the ground-truth future: heading change over path length
        fut = np.concatenate((np.zeros((len(speed), 1, 2), np.float32), I["future"]), 1)
        d = np.diff(fut, axis=1)
        length = np.hypot(d[..., 0], d[..., 1]).sum(1)
        h0 = np.arctan2(d[:, 0, 0], d[:, 0, 1])
        h1 = np.arctan2(d[:, -1, 0], d[:, -1, 1])
        turn = (h1 - h0 + np.pi) % (2 * np.pi) - np.pi
        curv = np.where(length > 2.0, np.abs(turn) / np.maximum(length, 1e-6), np.nan)
        out[s] = {
            "instances": len(ds),
            "layouts": len(set(ds.layouts)),
            "selection": selection(ds.manifest, s),
            "maneuver": dict(zip(MANEUVERS, np.bincount(I["maneuver"], minlength=4).tolist(), strict=True)),
            "class": dict(zip(CLASS_NAMES, np.bincount(I["cls"], minlength=4).tolist(), strict=True)),
            "speed_mps": _hist(speed, 0.0, 16.0, 16),
            "curvature_per_m": _hist(curv[np.isfinite(curv)], 0.0, 0.2, 10),
        }
    return out


def _hist(x: np.ndarray, lo: float, hi: float, bins: int) -> dict[str, Any]:
    counts, edges = np.histogram(np.clip(x, lo, hi), bins=bins, range=(lo, hi))
    q = np.percentile(x, [5, 50, 95]).tolist() if len(x) else [float("nan")] * 3
    return {"edges": edges.tolist(), "counts": counts.tolist(), "p5_p50_p95": q}


def write_figure(stats: dict[str, Any], path: str | os.PathLike) -> Path:
    """Bar charts of maneuvers, classes, speeds and curvatures per split, as a PNG."""
    import cv2

    from .media import write_png

    panels = [("maneuver", None), ("class", None), ("speed_mps", "m/s"), ("curvature_per_m", "1/m")]
    colours = [(66, 135, 245), (230, 140, 40), (40, 170, 90), (200, 60, 160)]
    W, H = 300, 200
    img = np.full((H * len(panels) + 30, W * len(SPLITS), 3), 255, np.uint8)
    for c, s in enumerate(SPLITS):
        cv2.putText(img, f"{s} ({stats[s]['instances']})", (c * W + 10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (0, 0, 0), 1, cv2.LINE_AA)
        for r, (key, unit) in enumerate(panels):
            v = stats[s][key]
            if unit is None:
                labels, counts = list(v), list(v.values())
            else:
                counts = v["counts"]
                e = v["edges"]
                labels = [f"{e[0]:g}"] + [""] * (len(counts) - 2) + [f"{e[-1]:g} {unit}"]
            x0, y0 = c * W + 10, 30 + r * H
            cv2.putText(img, key, (x0, y0 + 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
            top = max(max(counts), 1)
            bw = (W - 30) / len(counts)
            for i, n in enumerate(counts):
                h = int((H - 60) * n / top)
                a = (int(x0 + i * bw), y0 + H - 30 - h)
                b = (int(x0 + (i + 1) * bw) - 2, y0 + H - 30)
                cv2.rectangle(img, a, b, colours[r], -1)
                if labels[i]:
                    cv2.putText(img, labels[i][:10], (a[0], y0 + H - 14), cv2.FONT_HERSHEY_SIMPLEX, 0.33,
                                (0, 0, 0), 1, cv2.LINE_AA)
    return write_png(path, img)
