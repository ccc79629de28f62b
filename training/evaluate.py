"""`jam evaluate`: the paper's Table I for any set of predictors on one split of a dataset.

Models are the physics baselines ``cv`` and ``oracle``, or trained runs: a run folder path, or a
bare name (``mtp``, ``multipath``, ...) resolved as ``<runs>/<name>``. Every model answers through
the same interface (``traj [B, K, F, 2]``, ``probs [B, K]``) and is scored with
:mod:`predictor.metrics` for k = 1..15. The off-road rate uses each instance's drivable mask over a
window wide enough for a 6 s prediction (``OFFROAD_WINDOW``: 100 m ahead, 40 m behind, 70 m to each
side at 0.5 m/px), cut from the layout like the rasters; points beyond it count as off-road. Each
path is checked at 5 points per 0.5 s segment (linear between the samples) so a cut corner counts,
as in the devkit.

Writes ``table1.md`` (the table, per-split counts, the maneuver mix and a per-maneuver breakdown),
``table1.json`` (model -> metric -> value), ``curves.json`` (every metric for k = 1..15) and
``metrics_vs_k.png`` (MinADE_k, MissRate_k,2 and off-road rate against k, as the paper's Fig. 4).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from envs.config import RasterConfig
from envs.layout import Layout
from envs.raster import Rasterizer
from predictor.metrics import offroad_points, per_instance_topk, rank_modes
from predictor.physics import ConstantVelocity, PhysicsOracle

from .datagen import MANEUVERS, SPLITS, _atomic_write_bytes
from .dataset import PredictionDataset, collate
from .train import load_run, resolve_device

__all__ = ["evaluate", "TABLE1_METRICS", "OFFROAD_WINDOW", "KS"]

KS = tuple(range(1, 16))
TABLE1_METRICS = ("minADE_1", "minADE_5", "minADE_10", "minADE_15", "minFDE_1", "minFDE_5", "minFDE_10",
                  "minFDE_15", "missrate_5_2", "missrate_10_2", "offroad_rate")
_HEADERS = ("MinADE_1", "MinADE_5", "MinADE_10", "MinADE_15", "MinFDE_1", "MinFDE_5", "MinFDE_10", "MinFDE_15",
            "MissRate_5,2", "MissRate_10,2", "Off-road rate")
OFFROAD_WINDOW = RasterConfig(meters_per_pixel=0.5, ahead_m=100.0, behind_m=40.0, side_m=70.0)
#: k of the off-road rate in Table I. The devkit counts every submitted mode; the paper plots the
#: rate against k and does not say which k its table uses: we take the 15 likeliest (its largest k),
#: so models with many modes (CoverNet: 64) are compared on the same number of trajectories
OFFROAD_K = 15
#: points checked per 0.5 s segment of a predicted path (linear interpolation between samples)
SUBSTEPS = 5
PHYSICS = ("cv", "oracle")


@dataclass
class _Entry:
    name: str
    predict: Any  # batch -> dict
    raster: dict | None  # the raster config its inputs need (None: physics, no raster)


def _resolve_models(spec: list[str], runs: Path, device: torch.device, dt: float, steps: int) -> list[_Entry]:
    out: list[_Entry] = []
    seen = set()
    for item in spec:
        item = item.strip()
        if not item:
            raise ValueError("--models: empty model name in the list")
        if item == "cv":
            m = ConstantVelocity(dt=dt, steps=steps)
            out.append(_Entry("cv", m.predict, None))
        elif item == "oracle":
            m = PhysicsOracle(dt=dt, steps=steps)
            out.append(_Entry("oracle", m.predict, None))
        else:
            path = Path(item)
            if not path.is_dir():
                if os.sep in item or not (runs / item).is_dir():
                    raise ValueError(f"--models {item!r}: no run folder at {path if os.sep in item else runs / item} "
                                     f"(train one with `jam train --model {path.name} --out {runs / path.name}`, "
                                     f"or name cv, oracle or a run folder)")
                path = runs / item
            model, ck = load_run(path)
            model.to(device)
            if ck["data"]["future_steps"] != steps or abs(1.0 / ck["data"]["history_hz"] - dt) > 1e-9:
                raise ValueError(f"--models {item!r}: trained for {ck['data']['future_steps']} future steps at "
                                 f"{ck['data']['history_hz']} Hz, the data has {steps} at {1.0 / dt:g} Hz")
            name = ck["model_name"]  # a second run of the same model is told apart by its folder
            if name in seen:
                name = f"{name}:{path.name}"
            out.append(_Entry(name, _learned(model, device), ck["data"]["raster"]))
        if out[-1].name in seen:
            raise ValueError(f"--models: {out[-1].name!r} appears twice")
        seen.add(out[-1].name)
    return out


def _learned(model: torch.nn.Module, device: torch.device):
    @torch.no_grad()
    def predict(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        b = {k: v.to(device) for k, v in batch.items()}
        o = model(b)
        # rank by logits where a model has them: a float32 softmax over many modes can round to ties
        return {"traj": o["traj"].float().cpu(), "probs": o.get("logits", o["probs"]).float().cpu()}

    return predict


class _OffroadMasks:
    """Wide drivable masks per instance, from each layout's geometry (one rasterizer per layout)."""

    def __init__(self, ds: PredictionDataset):
        self.ds = ds
        self.cache: dict[Any, Rasterizer] = {}
        self.mask = np.empty((OFFROAD_WINDOW.height, OFFROAD_WINDOW.width), np.uint8)

    def offroad(self, idx: np.ndarray, traj: np.ndarray) -> np.ndarray:
        """bool [B, K]: does each trajectory leave the drivable area at any point."""
        ds, w = self.ds, OFFROAD_WINDOW
        masks = np.empty((len(idx), w.height, w.width), np.uint8)
        for b, i in enumerate(idx):
            lay = ds.layouts[int(ds.episode_index[i])]
            r = self.cache.get(lay)
            if r is None:
                r = self.cache[lay] = Rasterizer(Layout(lay), w)
            r.drivable_mask(ds.inst["origin"][i], float(ds.inst["heading"][i]), out=masks[b])
        # the path between samples counts too (the devkit interpolates it): the origin, the samples and
        # SUBSTEPS - 1 linear points in between each pair, so a cut corner is seen
        path = np.concatenate((np.zeros_like(traj[:, :, :1]), traj), 2)
        a = np.arange(1, SUBSTEPS + 1) / SUBSTEPS
        dense = (path[:, :, :-1, None] * (1 - a)[:, None] + path[:, :, 1:, None] * a[:, None]).reshape(
            *traj.shape[:2], -1, 2)
        pts = offroad_points(dense, masks, meters_per_pixel=w.meters_per_pixel, ahead_m=w.ahead_m, side_m=w.side_m)
        return pts.any(-1)


class _Indexed(torch.utils.data.Dataset):
    """The dataset's batches with their indices (for the off-road masks)."""

    def __init__(self, ds: PredictionDataset):
        self.ds = ds

    def __len__(self) -> int:
        return len(self.ds)

    def __getitems__(self, indices: list[int]) -> dict[str, torch.Tensor]:
        b = self.ds.__getitems__(indices)
        b["index"] = torch.as_tensor(indices, dtype=torch.int64)
        return b


def evaluate(data: str | os.PathLike, models: list[str], out: str | os.PathLike, *, split: str = "test",
             runs: str | os.PathLike = "runs", device: str = "cpu", batch_size: int = 64, workers: int = 2,
             max_instances: int = 0, progress: bool = True) -> dict[str, Any]:
    """Score ``models`` on ``split`` and write the report into ``out``; returns the report dict."""
    from tqdm import tqdm

    if split not in SPLITS:
        raise ValueError(f"--split {split!r} does not exist; splits: {', '.join(SPLITS)}")
    if not models:
        raise ValueError("--models: name at least one model (cv, oracle, or a run)")
    if batch_size < 1 or workers < 0 or max_instances < 0:
        raise ValueError("--batch-size must be >= 1, --workers and --max-instances >= 0")
    dev = resolve_device(device)
    base = PredictionDataset(data, split, with_raster=False)
    F = int(base.inst["future"].shape[1])
    dt = 1.0 / float(base.manifest["config"]["world"]["history_hz"])
    entries = _resolve_models(models, Path(runs), dev, dt, F)
    n = len(base) if not max_instances else min(max_instances, len(base))
    idx_all = np.arange(n)
    # one pass over the split per raster config the models need (physics ride along on the first)
    groups: dict[str, list[_Entry]] = {}
    for e in entries:
        key = json.dumps(e.raster, sort_keys=True) if e.raster is not None else ""
        groups.setdefault(key, []).append(e)
    if "" in groups and len(groups) > 1:
        first = next(k for k in groups if k)
        groups[first] = groups.pop("") + groups[first]
    per: dict[str, dict[str, np.ndarray]] = {}
    masks = _OffroadMasks(base)
    for key, group in groups.items():
        ds = base if not key else PredictionDataset(data, split, raster=json.loads(key), verify=False)
        sub = torch.utils.data.Subset(_Indexed(ds), idx_all.tolist()) if n < len(ds) else _Indexed(ds)
        dl = torch.utils.data.DataLoader(sub, batch_size=batch_size, shuffle=False, num_workers=workers,
                                         collate_fn=collate)
        names = ", ".join(e.name for e in group)
        for batch in tqdm(dl, desc=f"evaluate {names} on {split}", unit="batch", disable=not progress,
                          dynamic_ncols=True):
            gt = batch["future"].numpy()
            idx = batch["index"].numpy()
            for e in group:
                o = e.predict(batch)
                traj, probs = o["traj"].numpy(), o["probs"].numpy()
                m = per_instance_topk(traj, probs, gt, KS)
                off = masks.offroad(idx, traj)  # [B, K]
                ranked = np.take_along_axis(off, rank_modes(probs), 1).cumsum(1)
                K = traj.shape[1]
                for k in KS:
                    m[f"offroad_{k}"] = ranked[:, min(k, K) - 1] / min(k, K)
                acc = per.setdefault(e.name, {})
                for k, v in m.items():
                    acc.setdefault(k, []).append(v)
    per = {name: {k: np.concatenate(v) for k, v in d.items()} for name, d in per.items()}
    maneuver = base.inst["maneuver"][:n]
    report = _report(base, split, n, [e.name for e in entries], per, maneuver)
    _write(Path(out), report)
    return report


def _report(ds: PredictionDataset, split: str, n: int, names: list[str], per: dict, maneuver: np.ndarray) -> dict:
    curves = {name: {k: float(np.mean(v)) for k, v in per[name].items()} for name in names}
    table = {}
    for name in names:
        c = curves[name]
        table[name] = {m: c[m] for m in TABLE1_METRICS if m != "offroad_rate"} | {
            "offroad_rate": c[f"offroad_{OFFROAD_K}"]}
    by_man = {}
    for name in names:
        by_man[name] = {}
        for j, man in enumerate(MANEUVERS):
            sel = maneuver == j
            if sel.any():
                by_man[name][man] = {m: float(per[name][m][sel].mean())
                                     for m in ("minADE_5", "minFDE_5", "missrate_5_2")}
    from .stats import selection

    counts = {s: ds.manifest["splits"][s]["instances"] for s in SPLITS}
    # per split: the target selection (rule, candidates, dropped) and the maneuver mix, from the manifest
    splits = {s: {**selection(ds.manifest, s), "instances": counts[s], "maneuver": ds.manifest["splits"][s]["maneuver"]}
              for s in SPLITS}
    mix = {man: int((maneuver == j).sum()) for j, man in enumerate(MANEUVERS)}
    return {"split": split, "instances": n, "dataset": str(ds.root), "preset": ds.manifest["config"].get("preset"),
            "split_counts": counts, "splits": splits, "maneuver_mix": mix, "table1": table, "curves": curves,
            "by_maneuver": by_man}


def _markdown(rep: dict) -> str:
    lines = [f"# Table I: {rep['split']} split ({rep['instances']} instances, preset {rep['preset']})", "",
             "| model | " + " | ".join(_HEADERS) + " |", "|---|" + "---:|" * len(_HEADERS)]
    best = {m: min(v[m] for v in rep["table1"].values()) for m in TABLE1_METRICS}
    for name, v in rep["table1"].items():
        cells = [f"**{v[m]:.2f}**" if v[m] == best[m] and len(rep["table1"]) > 1 else f"{v[m]:.2f}"
                 for m in TABLE1_METRICS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    from .stats import describe_rule

    sp = rep["splits"]
    over = ("every mode" if OFFROAD_K == "all"
            else f"the {OFFROAD_K} most likely modes (all modes of a model with fewer)")
    lines += ["", f"Off-road rate over {over}. Best value per column in bold.", "",
              "## Data", "", f"Targets: {describe_rule(next(iter(sp.values())))}.", "",
              "| split | selection | instances | candidates | dropped | " + " | ".join(MANEUVERS) + " |",
              "|---|---|" + "---:|" * (3 + len(MANEUVERS))]
    for s, v in sp.items():
        n_s = max(v["instances"], 1)
        lines.append(f"| {s} | {v['rule']} | {v['instances']} | {v['candidates']} | {v['dropped']} "
                     f"({v['dropped'] / max(v['candidates'], 1):.0%}) | "
                     + " | ".join(f"{v['maneuver'][m]} ({v['maneuver'][m] / n_s:.0%})" for m in MANEUVERS) + " |")
    lines += ["", f"Maneuver mix of the evaluated {rep['split']} instances: "
              + ", ".join(f"{k} {v} ({v / max(rep['instances'], 1):.0%})" for k, v in rep["maneuver_mix"].items()),
              "", "## By maneuver (minADE_5 / minFDE_5 / MissRate_5,2)", "",
              "| model | " + " | ".join(rep["maneuver_mix"]) + " |", "|---|" + "---:|" * len(rep["maneuver_mix"])]
    for name, d in rep["by_maneuver"].items():
        cells = [(f"{d[m]['minADE_5']:.2f} / {d[m]['minFDE_5']:.2f} / {d[m]['missrate_5_2']:.2f}" if m in d else "-")
                 for m in rep["maneuver_mix"]]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "![metrics against k](metrics_vs_k.png)", ""]
    return "\n".join(lines)


def _write(out: Path, rep: dict) -> None:
    from .media import write_png
    from .plots import line_panels

    out.mkdir(parents=True, exist_ok=True)
    files = {"table1.md": _markdown(rep), "table1.json": json.dumps(rep["table1"], indent=2) + "\n",
             "curves.json": json.dumps({k: rep[k] for k in ("split", "instances", "split_counts", "maneuver_mix",
                                                             "curves", "by_maneuver")}, indent=2) + "\n"}
    img = line_panels(
        [("MinADE_k (m)", "minADE_{}"), ("MissRate_k,2", "missrate_{}_2"), ("Off-road rate (top k)", "offroad_{}")],
        rep["curves"], KS)
    write_png(out / "metrics_vs_k.png", img)
    for name, text in files.items():  # each written whole under a temporary name, then renamed
        _atomic_write_bytes(out / name, text.encode())
