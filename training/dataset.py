"""Loading prediction datasets for training: a torch ``Dataset`` that rebuilds each instance's raster
and drivable-area distance map from its shard's stored geometry and tracks."""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from envs.config import LayoutConfig, RasterConfig
from envs.layout import cached_layout
from envs.raster import CHANNELS, Rasterizer

from .datagen import SPLITS, ManifestError, _sha256, load_manifest

__all__ = ["PredictionDataset", "collate", "drop_agents", "grid_cells", "render_from_tracks", "FLIP_REMOVED"]

#: the error for the removed flip augmentation (also for a training config that still sets it)
FLIP_REMOVED = ("augment_flip was removed: mirroring a keep-right world gives keep-left traffic, a sample this "
                "world cannot produce (the mirror also left lane-direction codes and left/right maneuver labels "
                "unmirrored); drop the setting")


class PredictionDataset(torch.utils.data.Dataset):
    """Instances of one split of a generated dataset.

    Each item is a dict of tensors (shapes for T = history samples, F = future steps, N = max
    neighbours): ``history`` [T, 5], ``neighbours`` [N, T, 5], ``neighbour_mask`` [N, T] bool,
    ``neighbour_class`` [N] (-1 padding), ``neighbour_cell`` [N, 2] (row, col on the ``grid`` over the
    interaction space, -1 padding), ``future`` [F, 2], ``raster`` [9, H, W] uint8, ``distance``
    [H, W] float32 (m to the drivable area), ``maneuver``, ``agent_class``; all in the target frame.

    Arguments: ``root`` (a folder written by :func:`training.datagen.generate`), ``split``,
    ``raster`` (a :class:`RasterConfig` or dict; default: the dataset's), ``grid`` (M, N),
    ``verify`` (check every shard's hash on opening) and ``with_raster``.

    There is no augmentation. ``augment_flip`` (a left/right mirror) was removed: mirroring a
    keep-right world gives keep-left traffic, a sample this world cannot produce (and the mirror also
    left the lane-direction codes and the maneuver labels unmirrored); passing it is an error.
    """

    def __init__(self, root: str | os.PathLike, split: str, *, raster: RasterConfig | dict | None = None,
                 grid: tuple[int, int] = (28, 28), verify: bool = True, with_raster: bool = True,
                 **removed: Any):
        if "augment_flip" in removed:
            raise ValueError(f"PredictionDataset: {FLIP_REMOVED}")
        if removed:
            raise TypeError(f"PredictionDataset() got unexpected keyword argument(s): {', '.join(removed)}")
        if split not in SPLITS:
            raise ValueError(f"split {split!r} does not exist; splits: {', '.join(SPLITS)}")
        self.root = Path(root)
        man = load_manifest(self.root)
        if not man.get("complete"):
            raise ManifestError(f"{self.root}: generation has not finished (rerun `jam generate` to resume)")
        self.manifest = man
        cfg = man["config"]
        if raster is None:
            raster = RasterConfig.from_dict(cfg["world"]["raster"])
        elif isinstance(raster, dict):
            raster = RasterConfig.from_dict(raster)
        self.raster_config = raster
        if not (isinstance(grid, (tuple, list)) and len(grid) == 2 and all(isinstance(g, int) and g > 0 for g in grid)):
            raise ValueError(f"grid must be two positive integers (M, N), got {grid!r}")
        self.grid = tuple(grid)
        self.with_raster = with_raster
        self._load(man["splits"][split], split, verify)
        self._rasterizers: dict[int, Rasterizer] = {}
        self._by_layout: dict[LayoutConfig, Rasterizer] = {}
        if with_raster and raster.meters_per_pixel >= 0.25:
            # build every layout's static layers now (~1 MB each at 0.5 m/px), so DataLoader
            # workers inherit them instead of each rebuilding them; finer rasters are built lazily
            for ep in range(len(self.layouts)):
                self._rasterizer(ep)
            self._prewarm_signals()

    # ------------------------------------------------------------------------------------------
    def _load(self, sp: dict, split: str, verify: bool) -> None:
        inst: dict[str, list] = {}
        tracks: dict[str, list] = {}
        self.layouts: list[LayoutConfig] = []
        samples_per_episode: list[int] = []
        sample_base = 0
        for key in sorted(sp["shards"], key=int):
            sh = sp["shards"][key]
            path = self.root / split / sh["file"]
            if not path.exists():
                raise ManifestError(f"{path}: shard listed in the manifest is missing")
            if verify and _sha256(path) != sh["sha256"]:
                raise ManifestError(f"{path}: contents do not match the manifest's hash (altered or truncated)")
            try:
                with np.load(path, allow_pickle=False) as z:
                    a = {k: z[k] for k in z.files}
            except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
                raise ManifestError(f"{path}: unreadable shard ({e})") from e
            use = sh["used"]
            n_samples = a["trk_id"].shape[0]
            ep_off = len(self.layouts)
            self.layouts += [LayoutConfig.from_dict(json.loads(s)) for s in a["ep_layout"]]
            samples_per_episode.extend(a["ep_samples"].tolist())
            for k, v in a.items():
                if k.startswith("inst_"):
                    inst.setdefault(k[5:], []).append(v[:use])
                elif k.startswith("trk_"):
                    tracks.setdefault(k[4:], []).append(v)
            inst.setdefault("_sample_base", []).append(np.full(use, sample_base, np.int64))
            inst.setdefault("_ep_base", []).append(np.full(use, ep_off, np.int64))
            sample_base += n_samples
        if not inst:
            raise ManifestError(f"{self.root}: split {split!r} has no shards")
        K = max(t.shape[1] for t in tracks["vsig"])
        for key in ("vsig", "psig"):
            tracks[key] = [np.pad(t, ((0, 0), (0, K - t.shape[1]))) for t in tracks[key]]
        self.inst = {k: np.concatenate(v) for k, v in inst.items()}
        self.tracks = {k: np.concatenate(v) for k, v in tracks.items()}
        for k in ("heading", "length", "width"):  # the rasterizer's dtypes, converted once
            self.tracks[k] = self.tracks[k].astype(np.float64)
        for k in ("vsig", "psig"):  # checked once here for Rasterizer.set_signals_trusted: uint8 states 0..3
            t = self.tracks[k]
            if t.dtype != np.uint8 or (t.size and t.max() > 3):
                raise ManifestError(f"{self.root}: split {split!r} holds invalid signal states in {k!r}")
        self.sample_index = self.inst["k"] + self.inst["_sample_base"]
        self.episode_index = self.inst["episode"] + self.inst["_ep_base"]
        self.T = self.inst["hist"].shape[1]
        self._samples_per_episode = np.asarray(samples_per_episode, np.int64)

    def _prewarm_signals(self) -> None:
        """Draw every signal state that occurs in this split once, in this process, so DataLoader
        workers start with the rasterizers' signal caches full."""
        tr = self.tracks
        ep_of_sample = np.repeat(np.arange(len(self.layouts)), self._samples_per_episode)
        seen = set()
        for k in range(len(ep_of_sample)):
            ep = int(ep_of_sample[k])
            key = (self.layouts[ep], tr["vsig"][k].tobytes(), tr["psig"][k].tobytes())
            if key in seen:
                continue
            seen.add(key)
            narm = len(self.layouts[ep].arm_angles_deg)
            self._rasterizer(ep).set_signals(tr["vsig"][k, :narm], tr["psig"][k, :narm])

    def __len__(self) -> int:
        return len(self.sample_index)

    def _rasterizer(self, ep: int) -> Rasterizer:
        r = self._rasterizers.get(ep)
        if r is None:
            lay = self.layouts[ep]
            r = self._by_layout.get(lay)  # episodes share layouts: share rasterizers
            if r is None:
                r = self._by_layout[lay] = Rasterizer(cached_layout(lay), self.raster_config)
            self._rasterizers[ep] = r
        return r

    def cells(self, xy: np.ndarray) -> np.ndarray:
        """Grid cell (row, col) of target-frame points [..., 2] on the dataset's ``grid``
        (:func:`grid_cells`)."""
        return grid_cells(xy, self.raster_config, self.grid)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if not 0 <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} instances")
        I = self.inst
        hist = I["hist"][i].copy()
        nb = I["nb_hist"][i].copy()
        fut = I["future"][i].copy()
        mask = I["nb_mask"][i]
        cls = I["nb_cls"][i]
        cell = np.where((cls >= 0)[:, None], self.cells(nb[:, -1, :2]), -1)
        item = {
            "history": torch.from_numpy(hist), "neighbours": torch.from_numpy(nb),
            "neighbour_mask": torch.from_numpy(mask.copy()), "neighbour_class": torch.from_numpy(cls.astype(np.int64)),
            "neighbour_cell": torch.from_numpy(cell), "future": torch.from_numpy(fut),
            "maneuver": torch.tensor(int(I["maneuver"][i])), "agent_class": torch.tensor(int(I["cls"][i])),
        }
        if self.with_raster:
            ras, dist = self.raster(i)
            item["raster"] = torch.from_numpy(ras)
            item["distance"] = torch.from_numpy(dist)
        return item

    def __getitems__(self, indices: list[int]) -> dict[str, torch.Tensor]:
        """A whole batch at once (the DataLoader calls this when it exists): the same fields as
        :meth:`__getitem__` stacked on a leading batch dimension, built with array indexing so the
        per-sample Python work is only the raster.

        Every field is a view into one buffer, allocated in shared memory inside a DataLoader
        worker: the batch then crosses to the main process as a single shared-memory segment,
        rasters written in place, instead of one segment and one copy per field (4x faster hand-over
        measured by ``bench/dataset_throughput.py``)."""
        idx = np.asarray(indices, dtype=np.int64)
        if len(idx) and (idx.min() < 0 or idx.max() >= len(self)):
            raise IndexError(f"indices out of range for {len(self)} instances")
        I, B = self.inst, len(idx)
        T, Nn = self.T, I["nb_hist"].shape[1]
        fields = {"history": ((B, T, 5), torch.float32), "neighbours": ((B, Nn, T, 5), torch.float32),
                  "neighbour_mask": ((B, Nn, T), torch.bool), "neighbour_class": ((B, Nn), torch.int64),
                  "neighbour_cell": ((B, Nn, 2), torch.int64), "future": ((B,) + I["future"].shape[1:], torch.float32),
                  "maneuver": ((B,), torch.int64), "agent_class": ((B,), torch.int64)}
        if self.with_raster:
            rc = self.raster_config
            fields["raster"] = ((B, 9, rc.height, rc.width), torch.uint8)
            fields["distance"] = ((B, rc.height, rc.width), torch.float32)
        batch = _batch_buffer(fields, shared=torch.utils.data.get_worker_info() is not None)
        a = {k: v.numpy() for k, v in batch.items()}
        hist, nb, fut = a["history"], a["neighbours"], a["future"]
        np.take(I["hist"], idx, 0, hist)
        np.take(I["nb_hist"], idx, 0, nb)
        np.take(I["future"], idx, 0, fut)
        np.take(I["nb_mask"], idx, 0, a["neighbour_mask"])
        cls = I["nb_cls"][idx]
        a["neighbour_class"][...] = cls
        a["maneuver"][...] = I["maneuver"][idx]
        a["agent_class"][...] = I["cls"][idx]
        a["neighbour_cell"][...] = np.where((cls >= 0)[..., None], self.cells(nb[:, :, -1, :2]), -1)
        if self.with_raster:
            ras, dist = a["raster"], a["distance"]
            # by layout, so consecutive samples warp the same (cache-warm) static layers
            for b in np.argsort(self.episode_index[idx], kind="stable"):
                i = idx[b]
                self.raster(int(i), out=ras[b], distance_out=dist[b])
        return batch

    def raster(self, i: int, out: np.ndarray | None = None,
               distance_out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The raster [9, H, W] and drivable distance map [H, W] of instance ``i``, rebuilt from the
        stored geometry (the layout) and tracks (agents with faded history, signals)."""
        ep = int(self.episode_index[i])
        r = self._rasterizer(ep)
        origin = self.inst["origin"][i]
        heading = float(self.inst["heading"][i])
        ras = render_from_tracks(r, self.tracks, int(self.sample_index[i]), self.T, int(self.inst["slot"][i]), origin,
                                 heading, len(self.layouts[ep].arm_angles_deg), out)
        return ras, r.drivable_distance(origin, heading, out=distance_out)


def render_from_tracks(r: Rasterizer, tracks: dict[str, np.ndarray], k: int, T: int, slot: int, origin: np.ndarray,
                       heading: float, num_arms: int, out: np.ndarray | None = None) -> np.ndarray:
    """The raster [9, H, W] of target ``slot`` at sample ``k`` of stored ``tracks`` (the T samples
    up to ``k`` drawn as its history), as the datasets rebuild it; signal states were checked on
    loading (:meth:`PredictionDataset._load`)."""
    sl = slice(k - T + 1, k + 1)
    ids = tracks["id"][sl]
    valid = (ids == ids[-1][None, :]) & (ids[-1] >= 0)[None, :]
    r.set_signals_trusted(tracks["vsig"][k, :num_arms], tracks["psig"][k, :num_arms])
    ras = np.empty((9, r.height, r.width), np.uint8) if out is None else out
    f64 = np.float64  # the rasterizer's dtypes (no copy where they are already)
    return r.render_trusted(origin, heading, tracks["pos"][sl], np.asarray(tracks["heading"][sl], f64), valid,
                            np.asarray(tracks["length"][k], f64), np.asarray(tracks["width"][k], f64),
                            tracks["cls"][k], slot, ras)


def grid_cells(xy: np.ndarray, rc: RasterConfig, grid: tuple[int, int]) -> np.ndarray:
    """Grid cell (row, col) int64 of target-frame points [..., 2] on the (M, N) ``grid`` over the
    interaction space of raster config ``rc`` (row 0 farthest ahead, like the raster; points
    outside fall into the border cells)."""
    M, N = grid
    row = np.floor((rc.ahead_m - xy[..., 1]) / ((rc.ahead_m + rc.behind_m) / M))
    col = np.floor((xy[..., 0] + rc.side_m) / (2 * rc.side_m / N))
    return np.stack((np.clip(row, 0, M - 1), np.clip(col, 0, N - 1)), -1).astype(np.int64)


def _batch_buffer(fields: dict[str, tuple[tuple[int, ...], torch.dtype]], shared: bool) -> dict[str, torch.Tensor]:
    """Tensors of the given shapes and dtypes, all views into one (optionally shared-memory)
    byte buffer, each 64-byte aligned. Pickling them for another process sends the buffer once."""
    offsets, total = {}, 0
    for k, (shape, dtype) in fields.items():
        total = -(-total // 64) * 64
        offsets[k] = total
        total += int(np.prod(shape)) * dtype.itemsize
    total = max(total, 1)
    if shared:
        # allocated in shared memory from the start, as torch's default_collate does in workers:
        # share_memory_() on a fresh tensor would allocate twice and copy (~6x slower for 4 MB)
        buf = torch.empty(0, dtype=torch.uint8).set_(torch.UntypedStorage._new_shared(total))
    else:
        buf = torch.empty(total, dtype=torch.uint8)
    return {k: buf[offsets[k]:offsets[k] + int(np.prod(shape)) * dtype.itemsize].view(dtype).view(shape)
            for k, (shape, dtype) in fields.items()}


def drop_agents(batch: dict[str, torch.Tensor], *, tracks: bool = True, raster: bool = True) -> dict[str, torch.Tensor]:
    """A copy of ``batch`` with every surrounding agent removed from the models' inputs: with
    ``tracks``, no neighbour is valid (``neighbour_class`` -1, ``neighbour_mask`` and
    ``neighbour_cell`` cleared, their tracks zeroed: MHA-JAM's social tensor is empty); with
    ``raster``, the raster's ``vehicles`` and ``pedestrians`` layers are empty. The target (its
    history, its box in the ``target`` layer), the static scene, the signals and the ground truth
    are untouched, and so is ``batch``. A probe of how much a model relies on the agents: one that
    ignores them predicts the same from either batch; the two flags tell the two routes apart."""
    if not (tracks or raster):
        raise ValueError("drop_agents: tracks and raster are both False: nothing would be removed")
    missing = [k for k in ("neighbours", "neighbour_mask", "neighbour_class", "neighbour_cell") if k not in batch]
    if tracks and missing:
        raise KeyError(f"drop_agents: the batch has no {', '.join(missing)} (not a PredictionDataset batch)")
    if raster and not tracks and "raster" not in batch:
        raise KeyError("drop_agents: raster only was asked for, but the batch has no raster (nothing to remove)")
    out = dict(batch)
    if tracks:
        out["neighbours"] = torch.zeros_like(batch["neighbours"])
        out["neighbour_mask"] = torch.zeros_like(batch["neighbour_mask"])
        out["neighbour_class"] = torch.full_like(batch["neighbour_class"], -1)
        out["neighbour_cell"] = torch.full_like(batch["neighbour_cell"], -1)
    if raster and "raster" in batch:
        r = batch["raster"].clone()
        r[:, [CHANNELS.index("vehicles"), CHANNELS.index("pedestrians")]] = 0
        out["raster"] = r
    return out


def collate(items: list[dict[str, torch.Tensor]] | dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Stack a list of items into a batch (every field has a fixed shape); a batch made by
    :meth:`PredictionDataset.__getitems__` passes through."""
    if isinstance(items, dict):
        return items
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}

