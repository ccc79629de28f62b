"""`jam visualize`: what MHA-JAM attends to, as the paper's Fig. 5 and Fig. 6 show it.

* ``instance_<i>.png`` (Fig. 5), one per chosen instance: the raster of the target's interaction
  space with its history (white), its ground-truth future (green) and the 5 most probable predicted
  trajectories (one colour each, probability in the legend), beside each of those 5 modes'
  attention map over the (M, N) grid, drawn over the raster with that mode's trajectory.
* ``mean_attention.png`` (Fig. 6): the attention maps averaged over every instance of the split and
  every mode, grouped by the maneuver of the mode's own predicted trajectory: going straight at low
  and at high speed (the target's speed at t_pred below or above ``SPEED_SPLIT_MPS``), turning left,
  turning right (the paper's four), and stopping. ``attention.json`` holds the counts and the maps.

Pixels follow the raster's convention (row 0 farthest ahead, column 0 the target's far left); a
target-frame point (x right, y ahead) lands at column ``(x + side) / mpp`` and row ``(ahead - y) / mpp``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .datagen import _atomic_write_bytes, maneuver_label

__all__ = ["visualize", "raster_rgb", "SPEED_SPLIT_MPS"]

SPEED_SPLIT_MPS = 6.0
GROUPS = ("straight (low speed)", "straight (high speed)", "left", "right", "stopped")
#: RGB colours of the top-5 modes, most probable first
MODE_COLOURS = ((230, 60, 60), (250, 160, 30), (240, 220, 40), (60, 160, 250), (190, 90, 230))


def raster_rgb(raster: np.ndarray) -> np.ndarray:
    """A colour picture [H, W, 3] uint8 of a raster [9, H, W] (channels of :mod:`envs.raster`):
    grass, road, sidewalks, crosswalks, other vehicles blue, pedestrians red, the target green."""
    from envs.raster import CH_CROSSWALK, CH_DRIVABLE, CH_PEDESTRIANS, CH_SIDEWALK, CH_TARGET, CH_VEHICLES

    r = np.asarray(raster)
    img = np.empty(r.shape[1:] + (3,), np.float32)
    img[:] = (118, 150, 96)
    img[r[CH_SIDEWALK] > 0] = (190, 186, 176)
    img[r[CH_DRIVABLE] > 0] = (70, 70, 74)
    img[r[CH_CROSSWALK] > 0] = (200, 200, 200)
    for ch, col in ((CH_VEHICLES, (66, 135, 245)), (CH_PEDESTRIANS, (235, 60, 60)), (CH_TARGET, (40, 200, 80))):
        a = r[ch].astype(np.float32)[..., None] / 255.0
        img = img * (1 - a) + np.asarray(col, np.float32) * a
    return img.clip(0, 255).astype(np.uint8)


def _to_px(xy: np.ndarray, extents: tuple[float, float, float], mpp: float, scale: int) -> np.ndarray:
    ahead, _, side = extents
    return np.stack(((xy[..., 0] + side) / mpp * scale, (ahead - xy[..., 1]) / mpp * scale), -1)


def _polyline(img, xy, extents, mpp, scale, colour, thickness=2):
    import cv2

    pts = np.round(_to_px(np.asarray(xy, np.float64), extents, mpp, scale)).astype(np.int32)
    cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, colour, thickness, cv2.LINE_AA)


def _heat(base: np.ndarray, att: np.ndarray, alpha: float = 0.6) -> np.ndarray:
    """``att`` [M, N] (any scale) over ``base`` [H, W, 3] as a heat map, nearest cells, stretched
    from its lowest to its highest cell (a uniform map shows no heat)."""
    import cv2

    lo, hi = float(att.min()), float(att.max())
    a = (att - lo) / (hi - lo) if hi - lo > 1e-12 * max(hi, 1e-30) else np.zeros_like(att)
    cells = cv2.resize((a * 255).astype(np.uint8), (base.shape[1], base.shape[0]), interpolation=cv2.INTER_NEAREST)
    col = cv2.applyColorMap(cells, cv2.COLORMAP_JET)[..., ::-1]  # BGR -> RGB
    w = (alpha * cells.astype(np.float32) / 255.0)[..., None] + 0.15
    return (base * (1 - w) + col * w).clip(0, 255).astype(np.uint8)


def _label(img, text, org, scale=0.45, colour=(255, 255, 255)):
    import cv2

    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def _instance_figure(raster, hist, fut, traj, probs, att, extents, mpp, top: int = 5) -> np.ndarray:
    base = raster_rgb(raster)
    H, W = base.shape[:2]
    scale = max(1, int(round(300 / max(H, W))))
    import cv2

    big = cv2.resize(base, (W * scale, H * scale), interpolation=cv2.INTER_NEAREST)
    order = np.argsort(-probs, kind="stable")[:top]
    main = big.copy()
    _polyline(main, hist[:, :2], extents, mpp, scale, (255, 255, 255), 2)
    _polyline(main, np.vstack(([0.0, 0.0], fut)), extents, mpp, scale, (40, 230, 80), 3)
    for r, m in enumerate(order):
        _polyline(main, np.vstack(([0.0, 0.0], traj[m])), extents, mpp, scale, MODE_COLOURS[r % 5], 2)
        _label(main, f"{r + 1}: p={probs[m]:.2f}", (6, 18 + 16 * r), colour=MODE_COLOURS[r % 5])
    _label(main, "history / ground truth / top 5", (6, main.shape[0] - 8))
    panels = [main]
    for r, m in enumerate(order):
        p = _heat(big, att[m])
        _polyline(p, np.vstack(([0.0, 0.0], traj[m])), extents, mpp, scale, MODE_COLOURS[r % 5], 3)
        _label(p, f"mode {r + 1} attention", (6, 18))
        panels.append(p)
    gap = np.full((main.shape[0], 6, 3), 255, np.uint8)
    row = [panels[0]]
    for p in panels[1:]:
        row += [gap, p]
    return np.concatenate(row, 1)


def _choose(maneuver: np.ndarray, count: int) -> list[int]:
    """``count`` instances, spread over the maneuvers (turns first: they show the most), in order."""
    picks: list[int] = []
    pools = [list(np.flatnonzero(maneuver == m)) for m in (0, 2, 1)]  # left, right, straight
    while len(picks) < count and any(pools):
        for pool in pools:
            if pool and len(picks) < count:
                picks.append(int(pool.pop(0)))
    return picks


def visualize(run: str | os.PathLike, data: str | os.PathLike, out: str | os.PathLike, *, split: str = "test",
              instances: list[int] | None = None, count: int = 4, device: str = "cpu", batch_size: int = 64,
              max_instances: int = 0, progress: bool = True) -> dict[str, Any]:
    """Draw Fig. 5 for ``instances`` (default: ``count`` chosen over the maneuvers) and Fig. 6 over
    the first ``max_instances`` of ``split`` (0: all) for the run at ``run``; returns the summary."""
    from tqdm import tqdm

    from .checkpoint import load_predictor
    from .dataset import PredictionDataset, collate
    from .media import write_png

    if count < 1 or batch_size < 1 or max_instances < 0:
        raise ValueError("--count and --batch-size must be >= 1, --max-instances >= 0")
    base = PredictionDataset(data, split, with_raster=False)
    dt = 1.0 / float(base.manifest["config"]["world"]["history_hz"])
    pred = load_predictor(run, device=device, dt=dt, steps=int(base.inst["future"].shape[1]))
    if not pred.needs_raster:
        raise ValueError(f"{run}: model {pred.name!r} reads no raster, so it has no map attention to draw")
    ds = PredictionDataset(data, split, raster=pred.raster, verify=False)
    rc = ds.raster_config
    extents, mpp = (rc.ahead_m, rc.behind_m, rc.side_m), rc.meters_per_pixel
    n = len(ds) if not max_instances else min(max_instances, len(ds))
    chosen = list(instances) if instances else _choose(ds.inst["maneuver"][:n], count)
    bad = [i for i in chosen if not 0 <= i < len(ds)]
    if bad:
        raise ValueError(f"--instances {bad}: the {split} split has {len(ds)} instances")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    def answer(idx: list[int]) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        batch = collate([ds[i] for i in idx])
        o = pred.predict(batch)
        if "attention" not in o:
            raise ValueError(f"{run}: model {pred.name!r} returns no attention maps (MHA-JAM and its variants do)")
        return batch, o

    figures = []
    for i in chosen:
        b, o = answer([i])
        att = o["attention"][0].float().cpu().numpy()
        img = _instance_figure(b["raster"][0].numpy(), b["history"][0].numpy(), b["future"][0].numpy(),
                               o["traj"][0].float().cpu().numpy(), o["probs"][0].float().cpu().numpy(), att,
                               extents, mpp)
        path = out / f"instance_{i}.png"
        write_png(path, img)
        figures.append(str(path))
    # Fig. 6: mean attention per maneuver of each mode's own trajectory
    sums, counts = None, np.zeros(len(GROUPS), np.int64)
    for start in tqdm(range(0, n, batch_size), desc=f"attention over {split}", unit="batch", disable=not progress):
        idx = list(range(start, min(start + batch_size, n)))
        b, o = answer(idx)
        att = o["attention"].float().cpu().numpy()  # [B, L, M, N]
        traj = o["traj"].float().cpu().numpy()
        speed = b["history"][:, -1, 2].numpy()
        if sums is None:
            sums = np.zeros((len(GROUPS),) + att.shape[2:])
        for k in range(len(idx)):
            for m in range(att.shape[1]):
                man = maneuver_label(traj[k, m])
                g = {0: 2, 2: 3, 3: 4}.get(man, 0 if speed[k] < SPEED_SPLIT_MPS else 1)
                sums[g] += att[k, m]
                counts[g] += 1
    means = sums / np.maximum(counts, 1)[:, None, None]
    import cv2

    tiles = []
    for g, name in enumerate(GROUPS):
        tile = _heat(np.full((224, 224, 3), 40, np.uint8), means[g], alpha=0.85)
        r = int(round(rc.ahead_m / (rc.ahead_m + rc.behind_m) * 224))
        cv2.circle(tile, (112, r), 4, (40, 230, 80), -1)  # the target at t_pred
        _label(tile, name, (6, 16), scale=0.42)
        _label(tile, f"{counts[g]} modes", (6, 214), scale=0.42)
        tiles.append(tile)
    write_png(out / "mean_attention.png", np.concatenate(tiles, 1))
    summary = {"run": str(run), "model": pred.name, "split": split, "instances": n, "figures": figures,
               "mean_attention": {name: {"modes": int(counts[g]), "map": means[g].round(6).tolist()}
                                  for g, name in enumerate(GROUPS)}, "speed_split_mps": SPEED_SPLIT_MPS}
    _atomic_write_bytes(out / "attention.json", (json.dumps(summary) + "\n").encode())
    return summary
