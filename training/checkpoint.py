"""The checkpoint format of ``jam train`` and everything that reads it: :func:`load_checkpoint`,
:func:`model_from_checkpoint`, :func:`load_run` (a run folder's model) and :func:`load_predictor`
(any predictor by name or run folder, behind :class:`predictor.interface.Predictor`), and the
checks a resumed run must pass (the same data, model and training settings).

A checkpoint holds only tensors and plain containers, so it loads with
``torch.load(weights_only=True)``: ``format`` and ``version``; ``model_name``, ``model_config`` and
``train_config``; ``data`` (the dataset's identity: manifest fingerprint, preset, schema, raster
config, history and future steps, sampling rate; its folder is recorded but not compared);
``device``, ``world_size`` and the package ``versions``; ``model_state``, ``optimizer_state``,
``state`` (epoch, step, best metric, history, ...) and ``rng_torch``.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from predictor.interface import LearnedPredictor, Predictor
from predictor.physics import ConstantVelocity, PhysicsOracle
from predictor.registry import MODELS, build_model

from .distributed import resolve_device

if TYPE_CHECKING:
    from .config import TrainConfig
    from .dataset import PredictionDataset

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "CheckpointError", "PHYSICS", "RESUMABLE_CHANGES",
           "make_checkpoint", "save_checkpoint", "load_checkpoint", "model_from_checkpoint", "load_run",
           "load_predictor", "dataset_fingerprint", "data_identity", "check_same_data", "check_resumable", "versions"]

CHECKPOINT_FORMAT = "intersection-jam-predictor"
CHECKPOINT_VERSION = 1
#: the predictors that need no run folder: name -> class
PHYSICS: dict[str, type[Predictor]] = {"cv": ConstantVelocity, "oracle": PhysicsOracle}


class CheckpointError(ValueError):
    """A checkpoint that cannot be used for what was asked (wrong model, incompatible config)."""


# ------------------------------------------------------------------------------------------------
# writing
def versions() -> dict[str, str]:
    """The versions a checkpoint records: Python, torch and this package."""
    from importlib import metadata

    out = {"python": platform.python_version(), "torch": str(torch.__version__)}
    try:
        out["intersection-jam"] = metadata.version("intersection-jam")
    except metadata.PackageNotFoundError:
        out["intersection-jam"] = "unknown"
    return out


def make_checkpoint(run_cfg: dict[str, Any], model: torch.nn.Module, opt: torch.optim.Optimizer,
                    state: dict[str, Any]) -> dict[str, Any]:
    """The checkpoint of a run at this moment: ``run_cfg`` (model name and config, training config,
    data identity, device, world size, versions), the weights, optimizer and loop state, and the
    global torch random state."""
    return {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **run_cfg,
            "model_state": model.state_dict(), "optimizer_state": opt.state_dict(),
            "state": state, "rng_torch": torch.get_rng_state()}


def save_checkpoint(ck: dict[str, Any], path: Path) -> None:
    """Written whole under a temporary name, then renamed: a crash leaves the old file or the new."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        torch.save(ck, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


# ------------------------------------------------------------------------------------------------
# the data a run was trained on
def dataset_fingerprint(manifest: dict[str, Any]) -> str:
    """SHA-256 of what a dataset holds, from its manifest: the generation config and every shard's
    hash, per split. Where the folder lies plays no part: a moved or copied dataset keeps it."""
    shards = {s: {k: sh["sha256"] for k, sh in sp["shards"].items()} for s, sp in manifest["splits"].items()}
    blob = json.dumps({"config": manifest["config"], "schema": manifest.get("schema_version"), "shards": shards},
                      sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def data_identity(ds: PredictionDataset) -> dict[str, Any]:
    """What a checkpoint records of its training split (``ck["data"]``)."""
    m = ds.manifest
    return {"fingerprint": dataset_fingerprint(m), "root": str(ds.root.resolve()), "preset": m["config"].get("preset"),
            "schema": m.get("schema_version"), "raster": ds.raster_config.to_dict(), "history_steps": int(ds.T),
            "future_steps": int(ds.inst["future"].shape[1]), "history_hz": m["config"]["world"]["history_hz"]}


#: what must match between a checkpoint's dataset and the one a resumed run opens (``root``, the
#: folder, is recorded but not compared: the fingerprint identifies the data wherever they lie)
_DATA_KEYS = ("fingerprint", "preset", "schema", "raster", "history_steps", "future_steps", "history_hz")


def check_same_data(saved: dict[str, Any], ident: dict[str, Any], data) -> None:
    """Refuse (``CheckpointError``) to resume on a dataset other than the checkpoint's ``saved`` one."""
    keys = _DATA_KEYS if "fingerprint" in saved else ("root",) + _DATA_KEYS[1:]  # a checkpoint from before
    for key in keys:
        if saved.get(key) != ident[key]:
            what = "contents (config and shard hashes)" if key == "fingerprint" else key
            raise CheckpointError(f"--data {data}: its {what} ({ident[key]}) do not match the checkpoint's "
                                  f"({saved.get(key)}); resume on the dataset the run was trained on")


#: TrainConfig fields a resumed run may change: the epoch budget and patience (extended), and what
#: cannot change the weights: loader processes, logging interval, validation batches (which only
#: change what validation measures)
RESUMABLE_CHANGES = ("epochs", "patience", "num_workers", "log_every", "max_val_batches")


def check_resumable(ck: dict[str, Any], mcfg, config: TrainConfig, path: Path) -> None:
    """A resumed run must keep the model and every training setting except :data:`RESUMABLE_CHANGES`."""
    saved_m = dict(ck["model_config"])
    now_m = mcfg.to_dict()
    saved_m.pop("future_steps", None)
    now_m.pop("future_steps", None)
    if saved_m != now_m:
        diff = sorted(k for k in set(saved_m) | set(now_m) if saved_m.get(k) != now_m.get(k))
        raise CheckpointError(f"{path}: the model config differs from the checkpoint's in {', '.join(diff)}; "
                              "resume with the same --config or start a new run")
    saved_t = dict(ck["train_config"])
    now_t = config.to_dict()
    for k in RESUMABLE_CHANGES:
        saved_t.pop(k, None)
        now_t.pop(k, None)
    if saved_t != now_t:
        diff = sorted(k for k in set(saved_t) | set(now_t) if saved_t.get(k) != now_t.get(k))
        raise CheckpointError(f"{path}: the training config differs from the checkpoint's in {', '.join(diff)}; "
                              f"only {', '.join(RESUMABLE_CHANGES)} may change on --resume")


# ------------------------------------------------------------------------------------------------
# reading
def read_tagged(path: str | os.PathLike, fmt: str, version: int, error: type[Exception] | None = None,
                what: str = "predictor checkpoint", missing_hint: str = "") -> dict[str, Any]:
    """Read a checkpoint file (``weights_only=True``) whose ``format`` must be ``fmt`` and
    ``version`` ``version``; anything else raises ``error`` (default :class:`CheckpointError`)
    naming the file (the predictor and the RL checkpoints share this)."""
    error = error or CheckpointError
    p = Path(path)
    if not p.is_file():
        raise error(f"{p}: no such checkpoint{missing_hint}")
    try:
        ck = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated or foreign files raise many different errors
        raise error(f"{p}: not a readable checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ck, dict) or ck.get("format") != fmt:
        raise error(f"{p}: not an intersection-jam {what}")
    if ck.get("version") != version:
        raise error(f"{p}: checkpoint version {ck.get('version')}, this code reads {version}")
    return ck


def load_checkpoint(path: str | os.PathLike, model_name: str | None = None) -> dict[str, Any]:
    """Read a checkpoint (``weights_only=True``) and check that it is one of ours and, when
    ``model_name`` is given, of that model."""
    p = Path(path)
    ck = read_tagged(p, CHECKPOINT_FORMAT, CHECKPOINT_VERSION)
    if model_name is not None and ck["model_name"] != model_name:
        raise CheckpointError(f"{p}: a checkpoint of model {ck['model_name']!r}, not {model_name!r}")
    if ck["model_name"] not in MODELS:
        raise CheckpointError(f"{p}: model {ck['model_name']!r} is not known to this version")
    return ck


def model_from_checkpoint(ck: dict[str, Any]) -> torch.nn.Module:
    """The checkpoint's model with its weights (in training mode, on the CPU)."""
    mc = dict(ck["model_config"])
    if isinstance(mc.get("backbone"), dict):  # the weights come from the checkpoint, not the pretrained file
        mc["backbone"] = {**mc["backbone"], "pretrained": None}
    try:
        model = build_model(ck["model_name"], mc)
        model.load_state_dict(ck["model_state"])
    except (ValueError, RuntimeError) as e:
        raise CheckpointError(f"checkpoint of {ck['model_name']!r} does not fit this version's model ({e})") from e
    return model


def load_run(run: str | os.PathLike, which: str = "best") -> tuple[torch.nn.Module, dict[str, Any]]:
    """The model of a run folder (``best`` or ``last`` checkpoint), in eval mode, and its checkpoint."""
    d = Path(run)
    if not d.is_dir():
        raise CheckpointError(f"{d}: no such run folder")
    ck = load_checkpoint(d / f"{which}.pt")
    model = model_from_checkpoint(ck)
    return model.eval(), ck


def load_predictor(spec: str | os.PathLike, *, runs: str | os.PathLike = "runs", device: str | torch.device = "cpu",
                   dt: float | None = None, steps: int | None = None, which: str = "best") -> Predictor:
    """A :class:`~predictor.interface.Predictor` by name: ``cv`` or ``oracle`` (the physics
    baselines, :data:`PHYSICS`), a run folder path, or a bare name resolved as ``<runs>/<name>``
    (a folder of that name here comes first). A run's predictor is its ``which`` checkpoint
    (``best`` or ``last``) named by its model, with the raster config it was trained on.

    ``dt`` (s) and ``steps``: the sampling interval and future steps of the data it will answer
    for; a run trained for others is refused (``ValueError``), and the physics baselines predict
    that horizon (default: theirs, 0.5 s and 12). ``device``: a ``torch.device`` or ``cpu``,
    ``cuda``, ``cuda:N``, ``auto``."""
    dev = device if isinstance(device, torch.device) else resolve_device(device)
    item = str(spec).strip()
    if not item:
        raise ValueError("empty predictor name (name cv, oracle or a run folder)")
    if item in PHYSICS:
        kw = {k: v for k, v in (("dt", dt), ("steps", steps)) if v is not None}
        return PHYSICS[item](**kw).to(dev)
    runs = Path(runs)
    path = Path(item)
    if not path.is_dir():
        if os.sep in item or not (runs / item).is_dir():
            raise ValueError(f"{item!r}: no run folder at {path if os.sep in item else runs / item} "
                             f"(train one with `jam train --model {path.name} --out {runs / path.name}`, "
                             f"or name {', '.join(PHYSICS)} or a run folder)")
        path = runs / item
    model, ck = load_run(path, which)
    data = ck["data"]
    if (steps is not None and data["future_steps"] != steps) or (
            dt is not None and abs(1.0 / data["history_hz"] - dt) > 1e-9):
        have = f"{steps if steps is not None else 'any number of'} steps at " + (
            f"{1.0 / dt:g} Hz" if dt is not None else "any rate")
        raise ValueError(f"{item!r}: trained for {data['future_steps']} future steps at {data['history_hz']} Hz, "
                         f"the data has {have}")
    return LearnedPredictor(model, name=ck["model_name"], raster=data["raster"], device=dev, run=path)
