"""`jam train`: one training loop for every learned predictor.

Adam with a learning-rate schedule and gradient clipping; validation with the project's metrics
after every epoch; the best checkpoint is kept by ``select_metric`` and training stops early after
``patience`` epochs without improvement; ``--resume`` continues exactly (weights, optimizer,
schedule, random state and epoch order) from the last checkpoint; TensorBoard logs and a progress
bar with the live loss. Runs on CPU or CUDA (``device``), and data-parallel over processes and
machines when started by ``torchrun`` (gloo on CPU, nccl on CUDA): the loop reads the
``torch.distributed`` environment, shards the epoch with a ``DistributedSampler`` and averages the
gradients with ``DistributedDataParallel``; rank 0 writes the logs and checkpoints.

A run folder holds ``config.json``, ``last.pt``, ``best.pt``, ``metrics.jsonl`` (one line per
epoch) and ``tb/`` (TensorBoard events). Checkpoints hold only tensors and plain containers, so they
load with ``torch.load(weights_only=True)``; they carry the model name and config, the training
config, the dataset they were trained on and the package versions.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from envs.config import ConfigBase, RasterConfig, _fail
from predictor.metrics import per_instance_topk
from predictor.registry import MODELS, build_model, model_config

from .datagen import _atomic_write_bytes, load_manifest
from .dataset import FLIP_REMOVED, PredictionDataset, collate

__all__ = ["TrainConfig", "TRAIN_PRESETS", "train_config", "train", "load_checkpoint", "load_run", "CheckpointError",
           "CHECKPOINT_FORMAT", "VAL_KS", "RESUMABLE_CHANGES", "dataset_fingerprint"]

CHECKPOINT_FORMAT = "intersection-jam-predictor"
CHECKPOINT_VERSION = 1
#: the k of the validation metrics (the report covers 1..15)
VAL_KS = (1, 5, 10, 15)
_SCHEDULES = ("cosine", "step", "constant")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used for what was asked (wrong model, incompatible config)."""


@dataclass(frozen=True)
class TrainConfig(ConfigBase):
    """How a predictor is trained (the model's own config is separate: ``model``)."""

    _removed: ClassVar[dict[str, str]] = {"augment_flip": FLIP_REMOVED}

    model: dict = field(default_factory=dict)
    """Fields of the model's config (e.g. ``{"modes": 16, "backbone": {"kind": "resnet50"}}``)."""
    epochs: int = 20
    batch_size: int = 32
    """Per process (the paper's 32)."""
    lr: float = 1e-3
    """Adam learning rate (the peak of the schedule)."""
    weight_decay: float = 0.0
    schedule: str = "cosine"
    """``cosine`` (to 1% of lr over ``epochs``), ``step`` (x0.1 every ``step_epochs``) or ``constant``."""
    step_epochs: int = 10
    warmup_steps: int = 100
    """Linear warm-up of the learning rate over the first optimizer steps (0: none)."""
    grad_clip: float = 5.0
    """Maximum gradient norm (0: no clipping)."""
    patience: int = 5
    """Stop after this many epochs without a better ``select_metric`` (0: never stop early)."""
    select_metric: str = "minADE_5"
    """Validation metric (lower is better) that picks ``best.pt``: ``val_loss`` or minADE/minFDE/missrate at
    k in 1, 5, 10, 15 (e.g. ``minFDE_1``, ``missrate_5_2``)."""
    num_workers: int = 2
    """DataLoader worker processes per training process (0: load in the main process)."""
    raster: dict = field(default_factory=dict)
    """RasterConfig fields merged over the dataset's raster config (e.g. ``{"meters_per_pixel": 0.1}``
    keeps the dataset's extents)."""
    max_train_batches: int = 0
    """Per epoch, at most this many batches (0: the whole split); for quick runs."""
    max_val_batches: int = 0
    channels_last: bool = True
    """Channels-last memory format for the CNN (faster convolutions on CPU and CUDA)."""
    bf16: bool = False
    """bfloat16 autocast for the forward pass (the loss stays float32)."""
    seed: int = 0
    log_every: int = 25
    """Optimizer steps between TensorBoard training scalars."""

    def __post_init__(self) -> None:
        cn = type(self).__name__
        if not isinstance(self.model, dict):
            _fail(cn, "model", f"must be a dict of model config fields, got {type(self.model).__name__}")
        if not isinstance(self.raster, dict):
            _fail(cn, "raster", f"must be a dict of RasterConfig fields, got {type(self.raster).__name__}")
        if self.raster:
            RasterConfig.from_dict(self.raster)  # validate now, not at the first batch
        for n in ("epochs", "batch_size", "step_epochs", "log_every"):
            self._int_range(n, 1)
        for n in ("warmup_steps", "patience", "num_workers", "max_train_batches", "max_val_batches", "seed"):
            self._int_range(n, 0)
        self._positive("lr")
        self._nonneg("weight_decay", "grad_clip")
        if self.schedule not in _SCHEDULES:
            _fail(cn, "schedule", f"{self.schedule!r} is not one of {', '.join(_SCHEDULES)}")
        if self.select_metric not in _metric_names() + ["val_loss"]:
            _fail(cn, "select_metric", f"{self.select_metric!r} is not one of val_loss, {', '.join(_metric_names())}")
        if self.schedule != "step" and self.step_epochs != 10:
            _fail(cn, "step_epochs", f"applies to schedule 'step' only (schedule is {self.schedule!r})")
        for n in ("channels_last", "bf16"):
            if not isinstance(getattr(self, n), bool):
                _fail(cn, n, f"must be true or false, got {getattr(self, n)!r}")


def _metric_names() -> list[str]:
    return [f"{m}_{k}" for m in ("minADE", "minFDE") for k in VAL_KS] + [f"missrate_{k}_2" for k in VAL_KS]


#: named training configs (``jam train --config NAME``); a JSON file path works too
TRAIN_PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    # seconds on a CPU: the smoke tests and the README's first command
    "tiny": {"epochs": 2, "batch_size": 16, "max_train_batches": 20, "max_val_batches": 5, "warmup_steps": 5,
             "num_workers": 0, "model": {"hidden": 32, "backbone": {"widths": [8, 16, 32]}}},
    # the README's first command: a few minutes per model on 2 CPU cores (the default preset)
    "quick": {"epochs": 3, "patience": 0, "warmup_steps": 50},
    # the paper's setting: 0.1 m/px rasters into a ResNet-50 (slow on a CPU)
    "paper": {"raster": {"meters_per_pixel": 0.1}, "model": {"backbone": {"kind": "resnet50"}}},
}


def train_config(name_or_path: str, **overrides: Any) -> TrainConfig:
    """A preset by name, or a JSON file of TrainConfig fields, with ``overrides`` on top. A dict
    override merges into the config's dict field (recursively): ``--config paper --set
    raster.fade_history=false`` keeps the paper's 0.1 m/px."""
    if name_or_path in TRAIN_PRESETS:
        data = json.loads(json.dumps(TRAIN_PRESETS[name_or_path]))
    elif name_or_path.endswith(".json") or os.path.sep in name_or_path:
        p = Path(name_or_path)
        if not p.is_file():
            raise ValueError(f"--config {name_or_path!r}: no such file")
        try:
            data = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"--config {name_or_path!r}: not valid JSON ({e})") from e
        if not isinstance(data, dict):
            raise ValueError(f"--config {name_or_path!r}: must hold a JSON object of TrainConfig fields")
    else:
        raise ValueError(f"unknown training config {name_or_path!r}; presets: {', '.join(TRAIN_PRESETS)} "
                         "(or a path to a JSON file)")
    return TrainConfig.from_dict(_deep_merge(data, overrides))


def _deep_merge(a: dict, b: dict) -> dict:
    """``b`` over ``a``: dicts under the same key merge (recursively), anything else replaces."""
    out = dict(a)
    for k, v in b.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


# ------------------------------------------------------------------------------------------------
# distributed setup
@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(dev: torch.device) -> _Dist:
    """Join the process group torchrun describes (nothing to do for a single process): nccl for
    CUDA devices, gloo for CPU."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    import torch.distributed as dist

    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return _Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def resolve_device(device: str, local_rank: int = 0) -> torch.device:
    """``cpu``, ``cuda``, ``cuda:N`` or ``auto`` (CUDA when available). Under torchrun, ``cuda``
    means this process's local GPU."""
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r}: CUDA is not available on this machine (use --device cpu)")
        if device == "cuda":
            device = f"cuda:{local_rank}"
    elif device != "cpu":
        raise ValueError(f"device {device!r}: use cpu, cuda, cuda:N or auto")
    return torch.device(device)


# ------------------------------------------------------------------------------------------------
def _versions() -> dict[str, str]:
    from importlib import metadata

    out = {"python": platform.python_version(), "torch": str(torch.__version__)}
    try:
        out["intersection-jam"] = metadata.version("intersection-jam")
    except metadata.PackageNotFoundError:
        out["intersection-jam"] = "unknown"
    return out


def _lr_factor(cfg: TrainConfig, step: int, steps_per_epoch: int, horizon: int) -> float:
    """Learning-rate multiplier at optimizer step ``step``; ``horizon`` is the epoch budget the run
    started with (a resumed run with more epochs continues at the schedule's final rate)."""
    warm = min(1.0, (step + 1) / cfg.warmup_steps) if cfg.warmup_steps else 1.0
    epoch = step / max(steps_per_epoch, 1)
    if cfg.schedule == "cosine":
        t = min(epoch / horizon, 1.0)
        sched = 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * t))
    elif cfg.schedule == "step":
        sched = 0.1 ** int(epoch // cfg.step_epochs)
    else:
        sched = 1.0
    return warm * sched


def _to(batch: dict[str, torch.Tensor], device: torch.device, channels_last: bool) -> dict[str, torch.Tensor]:
    out = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
    if channels_last and "raster" in out:
        out["raster"] = out["raster"].contiguous(memory_format=torch.channels_last)
    return out


def _atomic_save(obj: Any, path: Path) -> None:
    """Written whole under a temporary name, then renamed: a crash leaves the old file or the new."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _atomic_write_text(path: Path, text: str) -> None:
    _atomic_write_bytes(path, text.encode())


def dataset_fingerprint(manifest: dict[str, Any]) -> str:
    """SHA-256 of what a dataset holds, from its manifest: the generation config and every shard's
    hash, per split. Where the folder lies plays no part: a moved or copied dataset keeps it."""
    import hashlib

    shards = {s: {k: sh["sha256"] for k, sh in sp["shards"].items()} for s, sp in manifest["splits"].items()}
    blob = json.dumps({"config": manifest["config"], "schema": manifest.get("schema_version"), "shards": shards},
                      sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def _data_identity(ds: PredictionDataset) -> dict[str, Any]:
    m = ds.manifest
    return {"fingerprint": dataset_fingerprint(m), "root": str(ds.root.resolve()), "preset": m["config"].get("preset"),
            "schema": m.get("schema_version"), "raster": ds.raster_config.to_dict(), "history_steps": int(ds.T),
            "future_steps": int(ds.inst["future"].shape[1]), "history_hz": m["config"]["world"]["history_hz"]}


#: what must match between a checkpoint's dataset and the one a resumed run opens (``root``, the
#: folder, is recorded but not compared: the fingerprint identifies the data wherever they lie)
_DATA_KEYS = ("fingerprint", "preset", "schema", "raster", "history_steps", "future_steps", "history_hz")


def _check_same_data(saved: dict[str, Any], ident: dict[str, Any], data) -> None:
    keys = _DATA_KEYS if "fingerprint" in saved else ("root",) + _DATA_KEYS[1:]  # a checkpoint from before
    for key in keys:
        if saved.get(key) != ident[key]:
            what = "contents (config and shard hashes)" if key == "fingerprint" else key
            raise CheckpointError(f"--data {data}: its {what} ({ident[key]}) do not match the checkpoint's "
                                  f"({saved.get(key)}); resume on the dataset the run was trained on")


def _raster_config(data, override: dict[str, Any]) -> RasterConfig | None:
    """The dataset's raster config with ``TrainConfig.raster`` merged on top (None: the dataset's own).
    The dataset's ``image_size`` check is dropped when the override does not restate it."""
    if not override:
        return None
    base = dict(load_manifest(data)["config"]["world"]["raster"])
    if "image_size" not in override:
        base.pop("image_size", None)
    try:
        return RasterConfig.from_dict(_deep_merge(base, override))
    except ValueError as e:
        raise ValueError(f"TrainConfig.raster {override} on the dataset's raster {base}: {e}") from e


# ------------------------------------------------------------------------------------------------
def load_checkpoint(path: str | os.PathLike, model_name: str | None = None) -> dict[str, Any]:
    """Read a checkpoint (``weights_only=True``) and check that it is one of ours and, when
    ``model_name`` is given, of that model."""
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: no such checkpoint")
    try:
        ck = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated or foreign files raise many different errors
        raise CheckpointError(f"{p}: not a readable checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{p}: not an intersection-jam predictor checkpoint")
    if ck.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{p}: checkpoint version {ck.get('version')}, this code reads {CHECKPOINT_VERSION}")
    if model_name is not None and ck["model_name"] != model_name:
        raise CheckpointError(f"{p}: a checkpoint of model {ck['model_name']!r}, not {model_name!r}")
    if ck["model_name"] not in MODELS:
        raise CheckpointError(f"{p}: model {ck['model_name']!r} is not known to this version")
    return ck


def model_from_checkpoint(ck: dict[str, Any]) -> torch.nn.Module:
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


# ------------------------------------------------------------------------------------------------
class _Validator:
    """Sums of per-instance metrics (and the loss) over this process's share of the validation
    split, all-reduced over processes: the means are exact, with no padding."""

    def __init__(self) -> None:
        # every key from the start: a process with an empty share still sends a full vector
        self.sums: dict[str, float] = dict.fromkeys(_metric_names() + ["val_loss"], 0.0)
        self.n = 0

    def add(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], loss: float) -> None:
        scores = out.get("logits", out["probs"])  # ranks like probs, without softmax ties
        per = per_instance_topk(out["traj"].float().cpu().numpy(), scores.float().cpu().numpy(),
                                batch["future"].cpu().numpy(), VAL_KS)
        B = len(batch["future"])
        for k, v in per.items():
            self.sums[k] = self.sums.get(k, 0.0) + float(np.sum(v))
        self.sums["val_loss"] = self.sums.get("val_loss", 0.0) + loss * B
        self.n += B

    def result(self, dist: _Dist, dev: torch.device) -> dict[str, float]:
        keys = sorted(self.sums)
        vec = torch.tensor([self.sums[k] for k in keys] + [float(self.n)], dtype=torch.float64, device=dev)
        if dist.world > 1:
            import torch.distributed as tdist

            tdist.all_reduce(vec)
        n = max(vec[-1].item(), 1.0)
        return {k: vec[i].item() / n for i, k in enumerate(keys)} | {"val_instances": int(vec[-1].item())}


def train(data: str | os.PathLike, model_name: str, config: TrainConfig, out: str | os.PathLike, *,
          device: str = "cpu", resume: bool | str = False, progress: bool = True) -> dict[str, Any]:
    """Train ``model_name`` on the dataset at ``data`` into the run folder ``out``; returns the
    final summary (best metric, epochs run). ``resume``: True for ``out/last.pt`` or a checkpoint path."""
    from tqdm import tqdm

    mcfg = model_config(model_name, config.model)  # an unknown model is an error with a hint
    dev = resolve_device(device, int(os.environ.get("LOCAL_RANK", "0")))
    dist = _init_distributed(dev)
    out = Path(out)
    ck = None
    if resume:
        ck_path = out / "last.pt" if resume is True else Path(resume)
        ck = load_checkpoint(ck_path, model_name)
        _check_compatible(ck, mcfg, config, ck_path)
    elif (out / "last.pt").exists():
        raise ValueError(f"{out} holds a run already (last.pt); pass --resume to continue it or choose another --out")
    raster = _raster_config(data, config.raster)
    train_ds = PredictionDataset(data, "train", raster=raster)
    val_ds = PredictionDataset(data, "val", raster=raster, verify=False)
    ident = _data_identity(train_ds)
    if ck is not None:
        _check_same_data(ck["data"], ident, data)
        if ck["world_size"] != dist.world:
            raise CheckpointError(f"the run was trained by {ck['world_size']} process(es), this is {dist.world}: "
                                  "resume with the same number, so the epoch order and schedule stay exact")
    if ident["future_steps"] != mcfg.future_steps:
        if "future_steps" in config.model:
            raise ValueError(f"model.future_steps is {mcfg.future_steps}, but {data} has "
                             f"{ident['future_steps']} future steps per instance")
        mcfg = mcfg.replace(future_steps=ident["future_steps"])  # unset: the data decides the horizon
    if mcfg.backbone.in_channels != 9:
        raise ValueError(f"model backbone.in_channels is {mcfg.backbone.in_channels}; the rasters have 9 channels")

    torch.manual_seed(config.seed)
    model = build_model(model_name, mcfg)
    if hasattr(model, "fit_to_data") and ck is None:
        model.fit_to_data(train_ds.inst["future"])
    if ck is not None:
        model.load_state_dict(ck["model_state"])
    model.to(dev)
    if config.channels_last:
        model.to(memory_format=torch.channels_last)
    ddp = model
    if dist.world > 1:
        ddp = torch.nn.parallel.DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    state = {"epoch": 0, "step": 0, "best": math.inf, "best_epoch": -1, "bad_epochs": 0, "history": [],
             "schedule_epochs": config.epochs}
    if ck is not None:
        opt.load_state_dict(ck["optimizer_state"])
        state.update({k: ck["state"][k] for k in state})
        torch.set_rng_state(ck["rng_torch"])

    sampler = torch.utils.data.DistributedSampler(train_ds, num_replicas=dist.world, rank=dist.rank, shuffle=True,
                                                  seed=config.seed, drop_last=False)
    # the loaders draw their worker seeds from their own generator, so the global torch RNG (saved in the
    # checkpoint) advances the same whatever num_workers is: a resume may change it
    loader_kw = {"num_workers": config.num_workers, "collate_fn": collate, "pin_memory": dev.type == "cuda",
                 "generator": torch.Generator().manual_seed(config.seed),
                 "persistent_workers": config.num_workers > 0}
    train_dl = torch.utils.data.DataLoader(train_ds, batch_size=config.batch_size, sampler=sampler, **loader_kw)
    val_idx = list(range(dist.rank, len(val_ds), dist.world))
    val_dl = torch.utils.data.DataLoader(torch.utils.data.Subset(val_ds, val_idx), batch_size=config.batch_size,
                                         shuffle=False, **loader_kw)
    steps_per_epoch = min(len(train_dl), config.max_train_batches or len(train_dl))

    run_cfg = {"model_name": model_name, "model_config": mcfg.to_dict(), "train_config": config.to_dict(),
               "data": ident, "device": str(dev), "world_size": dist.world, "versions": _versions()}
    writer = None
    if dist.main:
        out.mkdir(parents=True, exist_ok=True)
        _atomic_write_text(out / "config.json", json.dumps(run_cfg, indent=2) + "\n")
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tb"), purge_step=state["step"] + 1 if ck is not None else None)
    def amp():
        return torch.autocast(dev.type, dtype=torch.bfloat16) if config.bf16 else contextlib.nullcontext()

    t_start = time.perf_counter()
    try:
        for epoch in range(state["epoch"], config.epochs):
            if config.patience and state["bad_epochs"] >= config.patience:
                break
            sampler.set_epoch(epoch)
            ddp.train()
            bar = tqdm(total=steps_per_epoch, desc=f"{model_name} epoch {epoch + 1}/{config.epochs}", unit="batch",
                       disable=not (progress and dist.main), dynamic_ncols=True, leave=False)
            run_loss, n_loss, seen, t0 = 0.0, 0, 0, time.perf_counter()
            for b, batch in enumerate(train_dl):
                if b >= steps_per_epoch:
                    break
                batch = _to(batch, dev, config.channels_last)
                for g in opt.param_groups:
                    g["lr"] = config.lr * _lr_factor(config, state["step"], steps_per_epoch,
                                                          state["schedule_epochs"])
                with amp():
                    o = ddp(batch)
                o = {k: v.float() for k, v in o.items()}
                terms = model.loss(o, batch)
                opt.zero_grad(set_to_none=True)
                terms["loss"].backward()
                gnorm = None
                if config.grad_clip:
                    gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
                opt.step()
                state["step"] += 1
                lv = float(terms["loss"].detach())
                if not math.isfinite(lv):
                    raise FloatingPointError(f"{model_name}: the training loss became {lv} at epoch {epoch + 1}, "
                                             f"step {state['step']} (lower lr, or keep grad_clip on)")
                run_loss += lv
                n_loss += 1
                seen += len(batch["future"])
                bar.update()
                bar.set_postfix(loss=f"{run_loss / n_loss:.3f}", lr=f"{opt.param_groups[0]['lr']:.2e}")
                if writer is not None and state["step"] % config.log_every == 0:
                    for k, v in terms.items():
                        writer.add_scalar(f"train/{k}", float(v.detach()), state["step"])
                    writer.add_scalar("train/lr", opt.param_groups[0]["lr"], state["step"])
                    if gnorm is not None:
                        writer.add_scalar("train/grad_norm", float(gnorm), state["step"])
            bar.close()
            train_s = time.perf_counter() - t0
            val = _validate(ddp, model, val_dl, dev, config, dist, progress, epoch, amp)
            rec = {"epoch": epoch + 1, "step": state["step"], "train_loss": run_loss / max(n_loss, 1),
                   "train_samples_per_second": seen * dist.world / max(train_s, 1e-9), **val}
            state["history"].append(rec)
            score = val[config.select_metric]
            improved = score < state["best"]
            if improved:
                state["best"], state["best_epoch"], state["bad_epochs"] = score, epoch + 1, 0
            else:
                state["bad_epochs"] += 1
            state["epoch"] = epoch + 1
            if dist.main:
                for k, v in val.items():
                    writer.add_scalar(f"val/{k}", v, state["step"])
                ckpt = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **run_cfg,
                        "model_state": model.state_dict(), "optimizer_state": opt.state_dict(),
                        "state": state, "rng_torch": torch.get_rng_state()}
                _atomic_save(ckpt, out / "last.pt")
                if improved:
                    _atomic_save(ckpt, out / "best.pt")
                _atomic_write_text(out / "metrics.jsonl", "".join(json.dumps(r) + "\n" for r in state["history"]))
                if progress:
                    shown = [m for m in ("minADE_1", "minADE_5", "minFDE_1", "missrate_5_2")
                             if m != config.select_metric]
                    tqdm.write(f"{model_name} epoch {epoch + 1}: loss {rec['train_loss']:.3f}, "
                               f"{config.select_metric} {score:.3f}{' (best)' if improved else ''}, "
                               + ", ".join(f"{m} {val[m]:.2f}" for m in shown)
                               + f", {rec['train_samples_per_second']:.0f} samples/s")
    finally:
        if writer is not None:
            writer.close()
    return {"model": model_name, "out": str(out), "epochs": state["epoch"], "best_epoch": state["best_epoch"],
            config.select_metric: state["best"], "seconds": time.perf_counter() - t_start}


@torch.no_grad()
def _validate(ddp, model, dl, dev, config: TrainConfig, dist: _Dist, progress: bool, epoch: int, amp) -> dict:
    from tqdm import tqdm

    ddp.eval()
    v = _Validator()
    n = min(len(dl), config.max_val_batches or len(dl))
    for b, batch in enumerate(tqdm(dl, total=n, desc=f"validate {epoch + 1}", unit="batch", leave=False,
                                   disable=not (progress and dist.main), dynamic_ncols=True)):
        if b >= n:
            break
        batch = _to(batch, dev, config.channels_last)
        with amp():
            o = model(batch)  # no gradient sync needed: the unwrapped module
        o = {k: x.float() for k, x in o.items()}
        v.add(o, batch, float(model.loss(o, batch)["loss"]))
    return v.result(dist, dev)


#: TrainConfig fields a resumed run may change: the epoch budget and patience (extended), and what
#: cannot change the weights: loader processes, logging interval, validation batches (which only
#: change what validation measures)
RESUMABLE_CHANGES = ("epochs", "patience", "num_workers", "log_every", "max_val_batches")


def _check_compatible(ck: dict[str, Any], mcfg, config: TrainConfig, path: Path) -> None:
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

