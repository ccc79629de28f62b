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
epoch) and ``tb/`` (TensorBoard events).

The parts live beside it: the config and presets in :mod:`training.config`, the checkpoint format,
loading and resume checks in :mod:`training.checkpoint`, the device and process group in
:mod:`training.distributed`; this module is the loop (:func:`train`, validation). It re-exports
the names scripts import from it (``train_config``, ``TrainConfig``, ``load_run``, ...).

Where a model's own needs go: the whole batch (every dataset field, e.g. ``distance``, the
drivable-area distance map) reaches both ``model(batch)`` and ``model.loss(out, batch)``; the
forward pass runs under :func:`_autocast` (bf16 when ``TrainConfig.bf16``), and every floating
output is cast to float32 before the loss, which runs outside autocast.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from envs.config import RasterConfig
from predictor.interface import mode_scores
from predictor.metrics import per_instance_topk
from predictor.registry import build_model, model_config

from .checkpoint import (
    CHECKPOINT_FORMAT,
    RESUMABLE_CHANGES,
    CheckpointError,
    check_resumable,
    check_same_data,
    data_identity,
    dataset_fingerprint,
    load_checkpoint,
    load_run,
    make_checkpoint,
    save_checkpoint,
    versions,
)
from .config import TRAIN_PRESETS, VAL_KS, TrainConfig, deep_merge, metric_names, train_config
from .datagen import _atomic_write_bytes, load_manifest
from .dataset import PredictionDataset, collate
from .distributed import Dist, bf16_choice, init_distributed, loader_workers, resolve_device

__all__ = ["train", "TrainConfig", "TRAIN_PRESETS", "train_config", "load_checkpoint", "load_run", "CheckpointError",
           "CHECKPOINT_FORMAT", "VAL_KS", "RESUMABLE_CHANGES", "dataset_fingerprint", "resolve_device",
           "make_optimizer", "load_optimizer_state"]


def make_optimizer(model: torch.nn.Module, config: TrainConfig) -> torch.optim.Adam:
    """Adam as ``jam train`` builds it, with the fused kernel where the parameters' device has one
    (CPU and CUDA): one update over all parameter tensors. On the CPU, measured on 2 threads, a
    step of MHA-JAM's 48 tensors (1.46M parameters) takes 1.2 ms fused, 3.8 ms with ``foreach`` and
    6.7 ms in the per-tensor loop; MTP's 31 tensors 0.5 / 1.5 / 2.1 ms. The same update as the
    loop, equal to float rounding (parameters differ by ~1e-8 after a few steps, so a run is not
    bit for bit the earlier code's). A resumed run keeps the kernel chosen here for its own device
    (:func:`load_optimizer_state`), so a checkpoint of either loads anywhere."""
    params = list(model.parameters())
    try:
        return torch.optim.Adam(params, lr=config.lr, weight_decay=config.weight_decay, fused=True)
    except RuntimeError:  # a device without the fused kernel
        return torch.optim.Adam(params, lr=config.lr, weight_decay=config.weight_decay, foreach=True)


def load_optimizer_state(opt: torch.optim.Optimizer, saved: dict) -> None:
    """``opt.load_state_dict(saved)``, keeping ``opt``'s own kernel flags (``fused``, ``foreach``).
    A plain ``load_state_dict`` restores the saved parameter groups' flags, so a checkpoint written
    with the fused Adam (CUDA, or the CPU from torch 2.4) would fail at its first step where this
    device or torch has no fused kernel. The flags choose the implementation, not the update: the
    moments, the step counts and the hyperparameters all come from ``saved``. The flags are
    replaced before loading, so the step counts are placed as this kernel needs them."""
    groups = saved.get("param_groups") if isinstance(saved, dict) else None
    if not isinstance(groups, list):
        raise CheckpointError("the checkpoint's optimizer_state has no param_groups list")
    if len(groups) != len(opt.param_groups):
        raise CheckpointError(f"the checkpoint's optimizer_state has {len(groups)} parameter groups, the "
                              f"optimizer {len(opt.param_groups)}")
    own = [{k: g[k] for k in ("fused", "foreach") if k in g} for g in opt.param_groups]
    opt.load_state_dict(dict(saved, param_groups=[dict(g, **f) for g, f in zip(groups, own, strict=True)]))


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


def _autocast(dev: torch.device, bf16: bool):
    """The precision of the forward pass (training and validation alike): bf16 autocast when
    ``bf16`` (``TrainConfig.bf16`` resolved by :func:`training.distributed.use_bf16`), else float32.
    The loss always runs outside it, on float32 outputs."""
    return torch.autocast(dev.type, dtype=torch.bfloat16) if bf16 else contextlib.nullcontext()


def _atomic_write_text(path: Path, text: str) -> None:
    _atomic_write_bytes(path, text.encode())


def _raster_config(data, override: dict[str, Any]) -> RasterConfig | None:
    """The dataset's raster config with ``TrainConfig.raster`` merged on top (None: the dataset's own).
    The dataset's ``image_size`` check is dropped when the override does not restate it."""
    if not override:
        return None
    base = dict(load_manifest(data)["config"]["world"]["raster"])
    if "image_size" not in override:
        base.pop("image_size", None)
    try:
        return RasterConfig.from_dict(deep_merge(base, override))
    except ValueError as e:
        raise ValueError(f"TrainConfig.raster {override} on the dataset's raster {base}: {e}") from e


# ------------------------------------------------------------------------------------------------
class _Validator:
    """Sums of per-instance metrics (and the loss) over this process's share of the validation
    split, all-reduced over processes: the means are exact, with no padding."""

    def __init__(self) -> None:
        # every key from the start: a process with an empty share still sends a full vector
        self.sums: dict[str, float] = dict.fromkeys(metric_names() + ["val_loss"], 0.0)
        self.n = 0

    def add(self, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], loss: float) -> None:
        scores = mode_scores(out)  # the logits where a model has them: ranks like probs, without softmax ties
        per = per_instance_topk(out["traj"].float().cpu().numpy(), scores.float().cpu().numpy(),
                                batch["future"].cpu().numpy(), VAL_KS)
        B = len(batch["future"])
        for k, v in per.items():
            self.sums[k] = self.sums.get(k, 0.0) + float(np.sum(v))
        self.sums["val_loss"] = self.sums.get("val_loss", 0.0) + loss * B
        self.n += B

    def result(self, dist: Dist, dev: torch.device) -> dict[str, float]:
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

    from .malloc import tune_malloc

    tune_malloc()  # freed activations stay in the heap, not re-faulted every step (training/malloc.py)
    mcfg = model_config(model_name, config.model)  # an unknown model is an error with a hint
    dev = resolve_device(device, int(os.environ.get("LOCAL_RANK", "0")))
    dist = init_distributed(dev)
    out = Path(out)
    ck = None
    if resume:
        ck_path = out / "last.pt" if resume is True else Path(resume)
        ck = load_checkpoint(ck_path, model_name)
        check_resumable(ck, mcfg, config, ck_path)
    elif (out / "last.pt").exists():
        raise ValueError(f"{out} holds a run already (last.pt); pass --resume to continue it or choose another --out")
    raster = _raster_config(data, config.raster)
    train_ds = PredictionDataset(data, "train", raster=raster)
    val_ds = PredictionDataset(data, "val", raster=raster, verify=False)
    ident = data_identity(train_ds)
    if ck is not None:
        check_same_data(ck["data"], ident, data)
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
    opt = make_optimizer(model, config)
    bf16, bf16_why = bf16_choice(config.bf16, dev)
    state = {"epoch": 0, "step": 0, "best": math.inf, "best_epoch": -1, "bad_epochs": 0, "history": [],
             "schedule_epochs": config.epochs}
    if ck is not None:
        load_optimizer_state(opt, ck["optimizer_state"])
        state.update({k: ck["state"][k] for k in state})
        torch.set_rng_state(ck["rng_torch"])

    sampler = torch.utils.data.DistributedSampler(train_ds, num_replicas=dist.world, rank=dist.rank, shuffle=True,
                                                  seed=config.seed, drop_last=False)
    # the loaders draw their worker seeds from their own generator, so the global torch RNG (saved in the
    # checkpoint) advances the same whatever num_workers is: a resume may change it
    workers, workers_why = loader_workers(config.num_workers, dev)
    loader_kw = {"num_workers": workers, "collate_fn": collate, "pin_memory": dev.type == "cuda",
                 "generator": torch.Generator().manual_seed(config.seed),
                 "persistent_workers": workers > 0}
    train_dl = torch.utils.data.DataLoader(train_ds, batch_size=config.batch_size, sampler=sampler, **loader_kw)
    val_idx = list(range(dist.rank, len(val_ds), dist.world))
    val_dl = torch.utils.data.DataLoader(torch.utils.data.Subset(val_ds, val_idx), batch_size=config.batch_size,
                                         shuffle=False, **loader_kw)
    steps_per_epoch = min(len(train_dl), config.max_train_batches or len(train_dl))

    run_cfg = {"model_name": model_name, "model_config": mcfg.to_dict(), "train_config": config.to_dict(),
               "data": ident, "device": str(dev), "world_size": dist.world, "bf16": bf16, "num_workers": workers,
               "versions": versions()}
    writer = None
    if dist.main:
        out.mkdir(parents=True, exist_ok=True)
        _atomic_write_text(out / "config.json", json.dumps(run_cfg, indent=2) + "\n")
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tb"), purge_step=state["step"] + 1 if ck is not None else None)
    if progress and dist.main:
        tqdm.write(f"{model_name}: forward pass in {'bf16 autocast' if bf16 else 'float32'} on {dev} ({bf16_why}); "
                   f"{workers} loader workers ({workers_why})")

    def amp():
        return _autocast(dev, bf16)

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
                ckpt = make_checkpoint(run_cfg, model, opt, state)
                save_checkpoint(ckpt, out / "last.pt")
                if improved:
                    save_checkpoint(ckpt, out / "best.pt")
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
def _validate(ddp, model, dl, dev, config: TrainConfig, dist: Dist, progress: bool, epoch: int, amp) -> dict:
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
