"""Dataset generation and loading throughput (issue: prediction datasets). Last line: JSON.

    python bench/dataset_throughput.py [--preset nuscenes|default|small] [--keep DIR] [--compare-all]

Generates the preset with 2 worker processes into a temporary folder (or ``--keep DIR``), then
reads the train split through a DataLoader with 2 workers, batch 32, rasters rebuilt on the fly at
the dataset's resolution (0.5 m/px) and at 0.1 m/px. Targets: nuscenes generates in <= 5 min on 2
cores and takes <= 1 GB; the loader delivers >= 5,000 samples/s at the default resolution.
``--compare-all`` first generates the same preset keeping every target (``target_selection`` "all")
in the same run, and reports what the challenge's selection costs: target <= 2x.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import torch  # noqa: E402

from training.datagen import generate, preset_config  # noqa: E402
from training.dataset import PredictionDataset, collate  # noqa: E402


def loader_rate(root: Path, batches: int, workers: int = 2, **kwargs) -> float:
    ds = PredictionDataset(root, "train", **kwargs)
    dl = torch.utils.data.DataLoader(ds, batch_size=32, shuffle=True, num_workers=workers, collate_fn=collate,
                                     generator=torch.Generator().manual_seed(0), persistent_workers=False)
    it = iter(dl)
    next(it)  # start the workers, build the rasterizers
    n, t0 = 0, time.perf_counter()
    for _ in range(batches):
        try:
            b = next(it)
        except StopIteration:
            it = iter(dl)
            b = next(it)
        n += len(b["future"])
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="nuscenes")
    ap.add_argument("--keep", help="generate into this folder and keep it")
    ap.add_argument("--batches", type=int, default=300)
    ap.add_argument("--compare-all", action="store_true",
                    help="also time the preset with target_selection 'all', side by side")
    args = ap.parse_args()
    cfg = preset_config(args.preset)
    tmp = None
    root = Path(args.keep) if args.keep else Path(tmp := tempfile.mkdtemp(prefix="jam-ds-"))
    extra = {}
    try:
        if args.compare_all:
            with tempfile.TemporaryDirectory(prefix="jam-ds-all-") as d:
                t0 = time.perf_counter()
                generate(preset_config(args.preset, target_selection="all"), d, workers=2,
                         progress=True)
                extra["generation_s_all_targets"] = time.perf_counter() - t0
            print(f"generated {args.preset} keeping every target in {extra['generation_s_all_targets']:.1f} s")
        t0 = time.perf_counter()
        man = generate(cfg, root, workers=2, progress=True)
        gen_s = time.perf_counter() - t0
        n = sum(sp["instances"] for sp in man["splits"].values())
        size = sum(p.stat().st_size for p in root.rglob("*.npz"))
        print(f"generated {n} instances ({args.preset}) in {gen_s:.1f} s with 2 processes: "
              f"{n / gen_s:.0f} instances/s; {size / 1e6:.1f} MB on disk, {size / n:.0f} bytes/instance")
        if extra:
            extra["selection_cost_ratio"] = gen_s / extra["generation_s_all_targets"]
            print(f"the challenge's target selection costs {extra['selection_cost_ratio']:.2f}x (target <= 2)")
        r05 = loader_rate(root, args.batches)
        print(f"loader, 2 workers, batch 32, 0.5 m/px rasters: {r05:.0f} samples/s")
        r01 = loader_rate(root, max(20, args.batches // 10), raster={"meters_per_pixel": 0.1})
        print(f"loader, 2 workers, batch 32, 0.1 m/px rasters: {r01:.0f} samples/s")
        r0 = loader_rate(root, args.batches, workers=0)
        print(f"loader in the main process (batched fetch), batch 32, 0.5 m/px: {r0:.0f} samples/s")
        ipc = loader_rate(root, args.batches, with_raster=False)
        print(f"loader, 2 workers, no rasters (the worker hand-over alone): {ipc:.0f} samples/s")
        print(json.dumps({"preset": args.preset, "instances": n, "generation_s": gen_s,
                          "instances_per_second": n / gen_s, "bytes_on_disk": size, "bytes_per_instance": size / n,
                          "loader_samples_per_second": r05, "loader_samples_per_second_0p1": r01,
                          "loader_samples_per_second_in_process": r0, "loader_samples_per_second_no_raster": ipc,
                          **extra,
                          "targets": {"nuscenes_generation_s": 300, "nuscenes_bytes": 1e9,
                                      "loader_samples_per_second": 5000, "selection_cost_ratio": 2.0}}))
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
