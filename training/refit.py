"""``jam refit-classifier``: fit a trained MHA-JAM's (or MTP's) mode classifier again, alone, on the
frozen model.

The mode probabilities (the paper's two fully connected layers over the concatenated contexts z_l)
are trained jointly with everything else, against a moving target (l*, the mode of least NLL,
changes as the decoder learns). Measured on the 20-epoch ``results/nuscenes/default20-scaled`` run:
at its end 198 of the head's 256 ReLU units were dead (never active on any ``val`` instance), and
its ``train`` cross-entropy was 2.33 nats, against ln 16 = 2.77 for a uniform guess; a fresh head
fitted to the frozen model's contexts reaches 1.80 (``results/nuscenes/refit/``).

This refits that head with the paper's own L_cl (cross-entropy on l*, chosen as the run was
trained, ``MHAJAMConfig.best_mode``), with every other weight frozen: the contexts z and the
targets l* of the run's ``train`` split are computed once in eval mode, a freshly initialised head
is trained on them with Adam and a cosine schedule, and the epoch with the best ``val`` select
metric of the run's training config (minADE_5 by default) is kept; the trained head counts as
epoch 0, so a refit that never beats it keeps it (``kept_epoch`` 0). The trajectories are untouched:
only which modes rank first changes. ``--target`` (:data:`REFIT_TARGETS`) trains the head to name
another mode instead: the one of least NLL, average displacement or final displacement, whatever
the run trained on. Not the paper's procedure (it trains once, jointly); the
refit run records what it did, and its history is in ``metrics.jsonl``: per epoch the ``val``
metrics, the ``val`` L_cl and the ``train`` L_cl (on the first as many ``train`` instances as
``val`` has).

MTP's mode logits are the first L rows of its last linear layer over its hidden features; for an
MTP run those rows are refitted the same way (cross-entropy on the mode of least average
displacement, MTP's own target), as a control: the comparison of a refit MHA-JAM with MTP is fair
only if MTP may have the same stage.

The output is a run folder like ``jam train``'s (``best.pt``, ``config.json``, ``metrics.jsonl``,
plus ``refit.json``) that ``jam evaluate``, ``jam visualize`` and the RL feature load as any run;
it has no ``last.pt``, so it cannot be resumed as a training run. It is written under a temporary
name and renamed into place whole.

The contexts are kept in memory: ``L x (64 + context size)`` floats per ``train`` instance (8 KB
at the default sizes: 260 MB for the ``nuscenes`` preset's 32,186).
"""

from __future__ import annotations

import copy
import json
import math
import os
import shutil
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from predictor.losses import best_mode_losses, closest_mode
from predictor.metrics import topk_metrics
from predictor.mha_jam import MHAJAM

from .checkpoint import check_same_data, data_identity, load_checkpoint, model_from_checkpoint, save_checkpoint
from .config import VAL_KS, metric_names
from .dataset import PredictionDataset, collate
from .distributed import resolve_device

__all__ = ["refit_classifier", "classifier_features", "mode_targets", "REFIT_TARGETS"]

#: what the refit classifier is trained to predict (``--target``): ``run``, the mode the run's own L_cl
#: targets (MHA-JAM: ``MHAJAMConfig.best_mode``, the paper's least NLL by default; MTP: least average
#: displacement); or, whatever the run trained on, the mode of least summed NLL (``nll``, models with
#: Gaussian outputs only), of least average displacement (``ade``) or of least final displacement (``fde``)
REFIT_TARGETS = ("run", "nll", "ade", "fde")


def mode_targets(model: torch.nn.Module, out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor],
                 target: str = "run") -> torch.Tensor:
    """[B] the mode each instance's classifier target names (:data:`REFIT_TARGETS`)."""
    if target == "run":
        return model.classifier_targets(out, batch)
    future = batch["future"].float()
    if target == "nll":
        if "gauss" not in out:
            raise ValueError(f"refit-classifier: --target nll needs a model with Gaussian outputs (MHA-JAM); "
                             f"{getattr(model, 'name', type(model).__name__)!r} predicts none")
        return best_mode_losses(out["gauss"].float(), out["logits"].float(), future, select="nll")[2]
    if target in ("ade", "fde"):
        return closest_mode(out["traj"].float(), future, target)
    raise ValueError(f"refit-classifier: --target must be one of {', '.join(REFIT_TARGETS)}, got {target!r}")


def _check_args(epochs: int, lr: float, batch_size: int, workers: int) -> None:
    for name, v, lo in (("--epochs", epochs, 1), ("--batch-size", batch_size, 1), ("--workers", workers, 0)):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ValueError(f"refit-classifier: {name} must be an integer >= {lo}, got {v!r}")
    if not (isinstance(lr, (int, float)) and math.isfinite(lr) and lr > 0):
        raise ValueError(f"refit-classifier: --lr must be a positive number, got {lr!r}")


@torch.no_grad()
def classifier_features(model: torch.nn.Module, ds: PredictionDataset, *, batch_size: int = 128, workers: int = 0,
                        device: torch.device | str = "cpu", keep_traj: bool = False, progress: bool = False,
                        desc: str = "", target: str = "run") -> dict[str, torch.Tensor]:
    """Over the whole split ``ds``, in eval mode: ``z`` [n, L zdim] (the mode classifier's input),
    ``best`` [n] (l*, as the model's loss chooses it; or as ``target`` says, :func:`mode_targets`),
    ``logits`` [n, L] (the model's own) and, with
    ``keep_traj``, ``traj`` [n, L, F, 2] and ``future`` [n, F, 2] (all on the CPU, float32)."""
    from tqdm import tqdm

    model.eval()
    dl = torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=False, num_workers=workers,
                                     collate_fn=collate)
    parts: dict[str, list[torch.Tensor]] = {}
    for batch in tqdm(dl, desc=desc or "contexts", unit="batch", disable=not progress, dynamic_ncols=True):
        batch = {k: v.to(device) for k, v in batch.items()}
        o = model(batch, classifier_input=True)
        best = mode_targets(model, o, batch, target)
        got = {"z": o["classifier_input"].float(), "best": best, "logits": o["logits"].float()}
        if keep_traj:
            got |= {"traj": o["traj"].float(), "future": batch["future"].float()}
        for k, v in got.items():
            parts.setdefault(k, []).append(v.cpu())
    return {k: torch.cat(v) for k, v in parts.items()}


def _scores(head: torch.nn.Module, z: torch.Tensor, best: torch.Tensor,
            chunk: int = 4096) -> tuple[torch.Tensor, float]:
    """The head's logits over ``z`` (in chunks) and its mean cross-entropy against ``best``."""
    with torch.no_grad():
        lg = torch.cat([head(z[i:i + chunk]) for i in range(0, len(z), chunk)])
    return lg, float(F.cross_entropy(lg, best))


def _val_metrics(traj: torch.Tensor, logits: torch.Tensor, future: torch.Tensor) -> dict[str, float]:
    # ranked by the logits, as jam train's validation and jam evaluate rank (no softmax ties)
    return topk_metrics(traj.numpy(), logits.cpu().double().numpy(), future.numpy(), VAL_KS)


def refit_classifier(run: str | os.PathLike, data: str | os.PathLike, out: str | os.PathLike, *, epochs: int = 80,
                     lr: float = 1e-3, batch_size: int = 256, seed: int = 0, device: str = "cpu", workers: int = 2,
                     progress: bool = True, target: str = "run") -> dict[str, Any]:
    """Refit the mode classifier of the MHA-JAM or MTP run ``run`` (its ``best.pt``) on the dataset it was
    trained on (``data``: checked by its fingerprint) and write the refit run to ``out``; returns
    the summary written to ``out/refit.json``. ``target``: what the classifier learns to name
    (:data:`REFIT_TARGETS`; ``run``, the run's own L_cl target, by default)."""
    from tqdm import tqdm

    _check_args(epochs, lr, batch_size, workers)
    if target not in REFIT_TARGETS:
        raise ValueError(f"refit-classifier: --target must be one of {', '.join(REFIT_TARGETS)}, got {target!r}")
    run, out = Path(run), Path(out)
    if out.resolve() == run.resolve():
        raise ValueError(f"refit-classifier: --out {out} is the source run; write the refit run elsewhere")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"refit-classifier: --out {out} exists and is not an empty folder; choose another --out")
    ck = load_checkpoint(run / "best.pt")
    model = model_from_checkpoint(ck)
    if not all(hasattr(model, a) for a in ("mode_classifier", "set_mode_classifier", "classifier_targets")):
        raise ValueError(f"refit-classifier: {run} is a {ck['model_name']!r} run; only MHA-JAM (and its variants) "
                         "and MTP have a mode classifier to refit")
    if target == "nll" and not isinstance(model, MHAJAM):
        raise ValueError(f"refit-classifier: --target nll needs a model with Gaussian outputs (MHA-JAM); {run} is a "
                         f"{ck['model_name']!r} run")
    select = ck["train_config"].get("select_metric", "minADE_5")
    if select not in metric_names():  # before the passes over the data: val_loss has no refit analogue
        raise ValueError(f"refit-classifier: the run's select_metric {select!r} is not one of "
                         f"{', '.join(metric_names())}")
    dev = resolve_device(device)
    model.to(dev)
    from .train import _raster_config

    raster = _raster_config(data, ck["train_config"].get("raster") or {})
    train_ds = PredictionDataset(data, "train", raster=raster)
    check_same_data(ck["data"], data_identity(train_ds), data)
    val_ds = PredictionDataset(data, "val", raster=raster, verify=False)
    tr = classifier_features(model, train_ds, workers=workers, device=dev, progress=progress, desc="contexts train",
                             target=target)
    va = classifier_features(model, val_ds, workers=workers, device=dev, keep_traj=True, progress=progress,
                             desc="contexts val", target=target)
    if not len(tr["z"]) or not len(va["z"]):
        raise ValueError(f"refit-classifier: {data} has an empty train or val split; nothing to fit or select on")
    orig = _val_metrics(va["traj"], va["logits"], va["future"])
    dead = _dead_units(model.mode_classifier(), va["z"].to(dev))

    torch.manual_seed(seed)
    head = model.mode_classifier().to(dev).float()
    for m in head.modules():
        if isinstance(m, torch.nn.Linear):
            m.reset_parameters()
    opt = torch.optim.Adam(head.parameters(), lr=lr)
    n = len(tr["z"])
    steps = epochs * math.ceil(n / batch_size)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    g = torch.Generator().manual_seed(seed)
    z_tr, best_tr = tr["z"].to(dev), tr["best"].to(dev)
    z_va, best_va = va["z"].to(dev), va["best"].to(dev)
    n_check = len(z_va)  # the train L_cl each epoch is taken on as many train instances as val has
    original = model.mode_classifier().float()
    _, cl_tr0 = _scores(original, z_tr[:n_check], best_tr[:n_check])
    _, cl_va0 = _scores(original, z_va, best_va)
    before = {"train_cl": cl_tr0, "val_cl": cl_va0} | orig
    # the trained head is the candidate of epoch 0: a refit that never beats it on val keeps it
    history, kept = [], (orig[select], 0, copy.deepcopy(original.state_dict()))
    bar = tqdm(range(1, epochs + 1), desc="refit classifier", unit="epoch", disable=not progress, dynamic_ncols=True)
    for ep in bar:
        head.train()
        perm = torch.randperm(n, generator=g).to(dev)
        for i in range(0, n, batch_size):
            idx = perm[i:i + batch_size]
            loss = F.cross_entropy(head(z_tr[idx]), best_tr[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
        head.eval()
        lg_va, cl_va = _scores(head, z_va, best_va)
        _, cl_tr = _scores(head, z_tr[:n_check], best_tr[:n_check])
        rec = {"epoch": ep, "train_cl": cl_tr, "val_cl": cl_va} | _val_metrics(va["traj"], lg_va, va["future"])
        history.append(rec)
        if rec[select] < kept[0]:
            kept = (rec[select], ep, copy.deepcopy(head.state_dict()))
        bar.set_postfix({select: f"{rec[select]:.4f}", "best": f"{kept[0]:.4f}"})

    head.load_state_dict(kept[2])
    model.set_mode_classifier(head)
    run_target = getattr(model.config, "best_mode", "ade") if target == "run" else target
    state = {k: v.cpu() for k, v in model.state_dict().items()}
    summary = {"source": str(run), "source_model": ck["model_name"], "data": str(data), "epochs": epochs, "lr": lr,
               "batch_size": batch_size, "seed": seed, "select_metric": select, "kept_epoch": kept[1],
               "train_instances": n, "val_instances": len(z_va), "target": run_target,
               "dead_units_before": dead, "dead_units_after": _dead_units(head, z_va),
               "hidden_units": int(model.config.hidden),
               "val_before": before,
               "val_after": before if kept[1] == 0 else {k: v for k, v in history[kept[1] - 1].items() if k != "epoch"}}
    new_ck = {k: v for k, v in ck.items() if k not in ("model_state", "optimizer_state")}
    new_ck |= {"model_state": state, "optimizer_state": {},
               "state": {**ck["state"], "refit": {k: summary[k] for k in ("source", "epochs", "lr", "batch_size",
                                                                          "seed", "kept_epoch", "select_metric",
                                                                          "target")}}}
    run_cfg = json.loads((run / "config.json").read_text()) if (run / "config.json").is_file() else {
        k: ck[k] for k in ("model_name", "model_config", "train_config", "data", "device", "world_size", "versions")
        if k in ck}
    run_cfg["refit_classifier"] = {k: summary[k] for k in ("source", "epochs", "lr", "batch_size", "seed",
                                                           "kept_epoch", "select_metric", "target")}
    _write_run(out, new_ck, run_cfg, history, summary)
    return summary


def _dead_units(head: torch.nn.Module, z: torch.Tensor) -> int:
    """Units never positive over ``z``: of the input of the head's first ReLU (or LeakyReLU:
    ``scripts/classifier_units.py``'s variant; MHA-JAM's classifier), or, for a head without one
    (MTP's logit rows), of its input, the hidden features after MTP's ReLU."""
    seq = isinstance(head, torch.nn.Sequential)
    relu = [i for i, m in enumerate(head) if isinstance(m, (torch.nn.ReLU, torch.nn.LeakyReLU))] if seq else []
    part = head[:relu[0]] if relu else torch.nn.Identity()
    with torch.no_grad():
        pre = torch.cat([part(z[i:i + 4096]) for i in range(0, len(z), 4096)])
    return int((pre.amax(0) <= 0).sum()) if len(z) else 0


def _write_run(out: Path, ck: dict, run_cfg: dict, history: list[dict], summary: dict) -> None:
    """The whole run folder under a temporary sibling name, then renamed into place: an interrupted
    refit leaves no partial run behind."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.refit-tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        tmp.mkdir()
        save_checkpoint(ck, tmp / "best.pt")
        (tmp / "config.json").write_text(json.dumps(run_cfg, indent=2) + "\n")
        (tmp / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in history))
        (tmp / "refit.json").write_text(json.dumps(summary, indent=1) + "\n")
        if out.exists():
            out.rmdir()  # checked empty above
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def markdown(summary: dict) -> str:
    """A short before/after table of the refit's ``val`` metrics."""
    keys = [k for k in ("minADE_1", "minADE_5", "minADE_10", "minFDE_1", "minFDE_5", "missrate_5_2",
                        "missrate_10_2") if k in summary["val_before"]]
    rows = ["| | " + " | ".join(keys + ["train L_cl", "val L_cl"]) + " |", "|---" * (len(keys) + 3) + "|"]
    for name in ("before", "after"):
        v = summary[f"val_{name}"]
        rows.append(f"| {name} | " + " | ".join(f"{v[k]:.3f}" for k in keys + ["train_cl", "val_cl"]) + " |")
    return "\n".join(rows) + "\n"
