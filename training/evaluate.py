"""`jam evaluate`: the paper's Table I for any set of predictors on one split of a dataset.

Models are the physics baselines ``cv`` and ``oracle``, or trained runs: a run folder path, or a
bare name (``mtp``, ``multipath``, ...) resolved as ``<runs>/<name>``. Every model answers through
the same interface (``traj [B, K, F, 2]``, ``probs [B, K]``) and is scored with
:mod:`predictor.metrics` for k = 1..15. Off-road: every predicted trajectory is taken to the world
frame (:func:`envs.geometry.target_to_world`) and checked against its layout's exact drivable area
(:mod:`envs.drivable`, rebuilt from the layout config the dataset stores; no raster, so no window
to fall out of) along its path linearly interpolated at most 0.1 m apart, so a trajectory that cuts
a corner between its samples counts. As in the devkit the path runs through the predicted points
(not from the target's current position), and Table I's off-road rate counts every predicted mode
(``offroad_all``); ``curves.json`` and the figure also give the rate over the top k modes.

Writes ``table1.md`` (the table, per-split counts, the maneuver mix and a per-maneuver breakdown),
``table1.json`` (model -> metric -> value), ``curves.json`` (every metric for k = 1..15) and
``metrics_vs_k.png`` (MinADE_k, MissRate_k,2 and off-road rate against k, as the paper's Fig. 4).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from envs.drivable import DENSE_SPACING_M, path_offroad
from envs.geometry import target_to_world
from predictor.interface import LearnedPredictor, Predictor, mode_scores
from predictor.metrics import per_instance_offroad, per_instance_topk

from .checkpoint import PHYSICS as _PHYSICS
from .checkpoint import CheckpointError, load_predictor
from .datagen import MANEUVERS, SPLITS, _atomic_write_bytes
from .dataset import PredictionDataset, collate
from .distributed import resolve_device

__all__ = ["evaluate", "TABLE1_METRICS", "OFFROAD_K", "KS"]

KS = tuple(range(1, 16))
TABLE1_METRICS = ("minADE_1", "minADE_5", "minADE_10", "minADE_15", "minFDE_1", "minFDE_5", "minFDE_10",
                  "minFDE_15", "missrate_5_2", "missrate_10_2", "offroad_rate")
#: the paper's Table I on the nuScenes prediction challenge split (Messaoud et al. 2020), the
#: benchmark this one stands in for; None where the paper reports no value
PAPER_TABLE1: dict[str, tuple[float | None, ...]] = {
    "cv": (4.61, 4.61, 4.61, 4.61, 11.21, 11.21, 11.21, 11.21, 0.91, 0.91, 0.14),
    "oracle": (3.69, 3.69, 3.69, 3.69, 9.06, 9.06, 9.06, 9.06, 0.88, 0.88, 0.12),
    "mtp": (4.42, 2.22, 1.74, 1.55, 10.36, 4.83, 3.54, 3.05, 0.74, 0.67, 0.25),
    "multipath": (4.43, 1.78, 1.55, 1.52, 10.16, 3.62, 2.93, 2.89, 0.78, 0.76, 0.36),
    "covernet": (None, 2.62, 1.92, None, 11.36, None, None, None, 0.76, 0.64, 0.13),
    "mha-jam": (3.77, 1.85, 1.24, 1.03, 8.65, 3.85, 2.23, 1.67, 0.60, 0.46, 0.10),
    "mha-jam-offroad": (3.69, 1.81, 1.24, 1.03, 8.57, 3.72, 2.21, 1.70, 0.59, 0.45, 0.07),
}
_HEADERS = ("MinADE_1", "MinADE_5", "MinADE_10", "MinADE_15", "MinFDE_1", "MinFDE_5", "MinFDE_10", "MinFDE_15",
            "MissRate_5,2", "MissRate_10,2", "Off-road rate")
#: the off-road entry Table I reports (``curves[model][f"offroad_{OFFROAD_K}"]``): ``"all"``, every
#: predicted mode, as the devkit's OffRoadRate counts them (``offroad_1`` .. ``offroad_15`` are the
#: rates over the top k modes, the paper's curve)
OFFROAD_K = "all"
#: the models that need no run folder
PHYSICS = tuple(_PHYSICS)


def _resolve_models(spec: list[str], runs: Path, device: torch.device, dt: float, steps: int) -> list[Predictor]:
    out: list[Predictor] = []
    seen = set()
    for item in spec:
        item = item.strip()
        if not item:
            raise ValueError("--models: empty model name in the list")
        try:
            p = load_predictor(item, runs=runs, device=device, dt=dt, steps=steps)
        except CheckpointError as e:
            raise CheckpointError(f"--models {e}") from e
        except ValueError as e:
            raise ValueError(f"--models {e}") from e
        if p.name in seen and isinstance(p, LearnedPredictor):  # a second run of a model: told apart by its folder
            p.name = f"{p.name}:{Path(p.run).name}"
        if p.name in seen:
            raise ValueError(f"--models: {p.name!r} appears twice")
        seen.add(p.name)
        out.append(p)
    return out


class _Offroad:
    """Which predicted trajectories leave the drivable area, from each instance's layout geometry
    (:func:`envs.drivable.path_offroad`: exact, cached per layout) in the world frame."""

    def __init__(self, ds: PredictionDataset):
        self.ds = ds
        ids: dict[Any, int] = {}
        self.layout_of_episode = np.array([ids.setdefault(lay, len(ids)) for lay in ds.layouts], np.int64)
        self.layouts = list(ids)

    def __call__(self, idx: np.ndarray, traj: np.ndarray) -> np.ndarray:
        """bool [B, K]: does trajectory ``traj [B, K, F, 2]`` (target frame) of instance ``idx [B]``
        leave the drivable area anywhere along its path."""
        ds = self.ds
        origin = ds.inst["origin"][idx].astype(np.float64)
        heading = ds.inst["heading"][idx].astype(np.float64)[:, None, None]
        world = target_to_world(traj, (origin[:, 0, None, None], origin[:, 1, None, None]), heading)
        lay = self.layout_of_episode[ds.episode_index[idx]]
        off = np.empty(traj.shape[:2], bool)
        for u in np.unique(lay):
            sel = lay == u
            off[sel] = path_offroad(self.layouts[u], world[sel], DENSE_SPACING_M)
        return off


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
             max_instances: int = 0, progress: bool = True, ks: tuple[int, ...] = KS,
             batch_transform: Callable[[dict[str, torch.Tensor]], dict[str, torch.Tensor]] | None = None,
             ) -> dict[str, Any]:
    """Score ``models`` on ``split`` and write the report into ``out``; returns the report dict.
    ``ks``: the k of the curves (default 1..15; Table I needs 1, 5, 10 and 15).
    ``batch_transform``: applied to every batch before the models see it (a probe such as
    :func:`training.dataset.drop_agents`); the ground truth and the off-road check keep the
    untransformed batch's instances."""
    from tqdm import tqdm

    if split not in SPLITS:
        raise ValueError(f"--split {split!r} does not exist; splits: {', '.join(SPLITS)}")
    if not models:
        raise ValueError("--models: name at least one model (cv, oracle, or a run)")
    if not (set(KS) <= set(ks) and all(isinstance(k, int) and k >= 1 for k in ks)):
        raise ValueError(f"ks must be positive integers including 1..15, got {ks!r}")
    ks = tuple(sorted(set(ks)))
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
    # key "": no raster; "null": the dataset's own raster; else the JSON of a raster config
    groups: dict[str, list[Predictor]] = {}
    for e in entries:
        key = json.dumps(e.raster, sort_keys=True) if e.needs_raster else ""
        groups.setdefault(key, []).append(e)
    if "" in groups and len(groups) > 1:
        first = next(k for k in groups if k)
        groups[first] = groups.pop("") + groups[first]
    per: dict[str, dict[str, np.ndarray]] = {}
    offroad = _Offroad(base)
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
            if batch_transform is not None:
                batch = batch_transform(batch)
            for e in group:
                o = e.predict(batch)
                # rank by logits where a model has them: a float32 softmax over many modes can round to ties
                traj, probs = o["traj"].cpu().numpy(), mode_scores(o).cpu().numpy()
                m = per_instance_topk(traj, probs, gt, ks) | per_instance_offroad(offroad(idx, traj), probs, ks)
                acc = per.setdefault(e.name, {})
                for k, v in m.items():
                    acc.setdefault(k, []).append(v)
    per = {name: {k: np.concatenate(v) for k, v in d.items()} for name, d in per.items()}
    maneuver = base.inst["maneuver"][:n]
    report = _report(base, split, n, [e.name for e in entries], per, maneuver)
    if batch_transform is not None:  # the report says its inputs were not the dataset's own
        report["batch_transform"] = getattr(batch_transform, "__name__", repr(batch_transform))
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
    lines = [f"# Table I: {rep['split']} split ({rep['instances']} instances, preset {rep['preset']})", ""]
    if rep.get("batch_transform"):
        lines += [f"Every batch went through `{rep['batch_transform']}` before the models saw it: these are not "
                  "the dataset's own inputs.", ""]
    lines += ["| model | " + " | ".join(_HEADERS) + " |", "|---|" + "---:|" * len(_HEADERS)]
    best = {m: min(v[m] for v in rep["table1"].values()) for m in TABLE1_METRICS}
    for name, v in rep["table1"].items():
        cells = [f"**{v[m]:.2f}**" if v[m] == best[m] and len(rep["table1"]) > 1 else f"{v[m]:.2f}"
                 for m in TABLE1_METRICS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    from .stats import describe_rule

    sp = rep["splits"]
    over = ("every mode" if OFFROAD_K == "all"
            else f"the {OFFROAD_K} most likely modes (all modes of a model with fewer)")
    lines += ["", f"Off-road rate over {over}. Best value per column in bold.", ""]
    lines += _paper_comparison(rep["table1"])
    lines += ["## Data", "", f"Targets: {describe_rule(next(iter(sp.values())))}.", "",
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


def _paper_comparison(table: dict[str, dict[str, float]]) -> list[str]:
    """How hard this benchmark is beside the one it stands in for: the paper's nuScenes rows of the
    models evaluated here, and every model's metrics as ratios to constant velocity in the same table
    (the paper's ratios beside ours: the comparison that holds across benchmarks)."""
    def fmt(x):
        return "-" if x is None else f"{x:.2f}"

    rows = [n for n in table if n in PAPER_TABLE1]
    if not rows:
        return []
    out = ["## Beside the paper's nuScenes Table I", "",
           "The paper's figures on the nuScenes prediction challenge split (its Table I) for the models here:", "",
           "| model (paper, nuScenes) | " + " | ".join(_HEADERS) + " |", "|---|" + "---:|" * len(_HEADERS)]
    out += [f"| {n} | " + " | ".join(fmt(x) for x in PAPER_TABLE1[n]) + " |" for n in rows]
    if "cv" in table:
        cv, pcv = table["cv"], PAPER_TABLE1["cv"]
        out += ["", "Each metric as a ratio to constant velocity in the same table, here / in the paper:", "",
                "| model | " + " | ".join(_HEADERS) + " |", "|---|" + "---:|" * len(_HEADERS)]
        for n, v in table.items():
            p = PAPER_TABLE1.get(n)
            cells = []
            for i, m in enumerate(TABLE1_METRICS):
                ours = f"{v[m] / cv[m]:.2f}" if cv[m] else "-"
                theirs = f"{p[i] / pcv[i]:.2f}" if p is not None and p[i] is not None else "-"
                cells.append(f"{ours} / {theirs}")
            out.append(f"| {n} | " + " | ".join(cells) + " |")
    return out + [""]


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
