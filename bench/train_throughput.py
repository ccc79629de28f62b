"""Training throughput of the learned predictors on one harness (issue: metrics, baselines, training).
Last line: JSON.

    python bench/train_throughput.py [--data DIR] [--steps 60] [--models mtp,multipath,covernet]

Each model trains with its default config (``jam train --config default``: batch 32, Adam, 0.5 m/px
rasters) on the train split read through the real loader (DataLoader with ``jam train``'s workers,
``num_workers=auto``: :func:`training.distributed.loader_workers`; rasters rebuilt on the fly),
exactly as ``training.train`` runs it: batch to device, forward, loss, backward, clipping, step.
The figure is the median of blocks of ``--steps // 3`` steps after a warm-up. The same models are
also timed on one fixed in-memory batch (no loader) to show what the loader costs. Without
``--data`` the ``default`` preset is generated into a temporary folder.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import torch  # noqa: E402

from predictor.registry import build_model  # noqa: E402
from training.datagen import generate, preset_config  # noqa: E402
from training.dataset import PredictionDataset, collate  # noqa: E402
from training.distributed import loader_workers  # noqa: E402
from training.malloc import tune_malloc  # noqa: E402
from training.train import _to, train_config  # noqa: E402


def _step(model, opt, batch, cfg) -> None:
    out = model(batch)
    loss = model.loss(out, batch)["loss"]
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    opt.step()


def rate(name: str, ds: PredictionDataset, steps: int, loader: bool, workers: int) -> float:
    cfg = train_config("default")
    torch.manual_seed(0)
    model = build_model(name, {**cfg.model, "future_steps": int(ds.inst["future"].shape[1])})
    if hasattr(model, "fit_to_data"):
        model.fit_to_data(ds.inst["future"])
    model.to(memory_format=torch.channels_last).train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    dev = torch.device("cpu")
    workers = workers if loader else 0  # the fixed-batch path takes one batch: no worker pool for it
    dl = torch.utils.data.DataLoader(ds, batch_size=cfg.batch_size, shuffle=True, num_workers=workers,
                                     collate_fn=collate, generator=torch.Generator().manual_seed(0),
                                     persistent_workers=workers > 0)
    it = iter(dl)
    fixed = _to(next(it), dev, True)
    for _ in range(3):  # warm-up: workers started, allocator and kernels warm
        _step(model, opt, _to(next(it), dev, True) if loader else fixed, cfg)
    block = max(steps // 3, 1)
    rates = []
    for _ in range(3):
        t0, n = time.perf_counter(), 0
        for _ in range(block):
            b = _to(next(it), dev, True) if loader else fixed
            _step(model, opt, b, cfg)
            n += len(b["future"])
        rates.append(n / (time.perf_counter() - t0))
    del it
    return statistics.median(rates)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", help="dataset folder (default: generate the default preset into a temp folder)")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--models", default="mtp,multipath,covernet")
    args = ap.parse_args()
    tune_malloc()  # as the jam command line runs (training/malloc.py)
    tmp = None
    root = Path(args.data) if args.data else Path(tmp := tempfile.mkdtemp(prefix="jam-train-bench-"))
    try:
        if not args.data:
            generate(preset_config("default"), root, workers=2, progress=True)
        ds = PredictionDataset(root, "train")
        workers = loader_workers(train_config("default").num_workers, torch.device("cpu"))[0]  # as jam train's
        res = {"threads": torch.get_num_threads(), "batch_size": 32, "loader_workers": workers}
        for name in args.models.split(","):
            r_loader = rate(name, ds, args.steps, loader=True, workers=workers)
            r_fixed = rate(name, ds, args.steps, loader=False, workers=workers)
            print(f"{name}: {r_loader:.0f} samples/s through the loader ({workers} workers), "
                  f"{r_fixed:.0f} samples/s on a fixed in-memory batch")
            res[f"{name}_train_samples_per_second"] = r_loader
            res[f"{name}_train_samples_per_second_fixed_batch"] = r_fixed
        print(json.dumps(res))
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
