"""MHA-JAM training and inference speed next to MTP's, measured in the same run. Last line: JSON.

    python bench/predictor_throughput.py [--blocks 5] [--steps 3] [--no-paper] [--threads 2]

A synthetic batch of 32 with the dataset's shapes (T = 5 history samples, 24 neighbour slots of which
a random 0..24 are filled per sample, 12 future steps, 9-channel uint8 rasters, drivable distance
map), as the training loop sees it (channels_last raster and model). Training = forward, loss,
backward, gradient clipping, Adam step; inference = ``model(batch)`` of 16 targets in eval mode
under ``no_grad``. Each figure is the median of ``--blocks`` blocks of ``--steps`` steps after a
warm-up, on ``--threads`` threads.

* default: MHA-JAM (light CNN, 100x100 raster at 0.5 m/px, 28x28 grid, L = 16) vs MTP (same CNN);
  also MHA-JAM with ``model.decoder=mlp`` (``mlp_*`` keys), the non-paper decoder.
* paper: MHA-JAM's paper config (500x500 raster at 0.1 m/px, resized to 224x224, ResNet-50 cut
  after conv3_x: 28x28x512) vs MTP on the same trunk fed 224x224 directly (MTP has no resize; the
  resize is MHA-JAM's cost, counted in its figure).

bf16 autocast is used for the model figures only where :func:`predictor.mha_jam.probe_bf16` finds
bf16 matmuls at least 1.2x faster than fp32; both matmul rates are reported.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import torch  # noqa: E402

from predictor.mha_jam import probe_bf16  # noqa: E402
from predictor.registry import build_model  # noqa: E402

#: MHA-JAM's non-paper decoder, as in the mlp rows of results/nuscenes
MLP_DECODER = {"decoder": "mlp", "decoder_hidden": 256}


def synthetic_batch(B: int, H: int, W: int, seed: int = 0, N: int = 24, T: int = 5, F: int = 12,
                    grid: tuple[int, int] = (28, 28)) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    present = torch.arange(N)[None] < torch.randint(0, N + 1, (B, 1), generator=g)
    mask = present[..., None].expand(-1, -1, T).clone()
    cell = torch.stack((torch.randint(0, grid[0], (B, N), generator=g),
                        torch.randint(0, grid[1], (B, N), generator=g)), -1)
    return {"history": torch.randn(B, T, 5, generator=g),
            "neighbours": torch.randn(B, N, T, 5, generator=g) * mask[..., None],
            "neighbour_mask": mask, "neighbour_class": torch.where(present, 0, -1),
            "neighbour_cell": torch.where(present[..., None], cell, -1),
            "future": torch.cumsum(torch.randn(B, F, 2, generator=g), 1),
            "raster": torch.randint(0, 256, (B, 9, H, W), generator=g, dtype=torch.uint8).contiguous(
                memory_format=torch.channels_last),
            "distance": torch.rand(B, H, W, generator=g) * 5, "maneuver": torch.zeros(B, dtype=torch.int64),
            "agent_class": torch.zeros(B, dtype=torch.int64)}


def _median_rate(fn, n_items: int, blocks: int, steps: int) -> float:
    fn()  # warm-up
    rates = []
    for _ in range(blocks):
        t0 = time.perf_counter()
        for _ in range(steps):
            fn()
        rates.append(n_items * steps / (time.perf_counter() - t0))
    return statistics.median(rates)


def train_rate(name: str, cfg: dict, batch: dict, blocks: int, steps: int, bf16: bool) -> float:
    torch.manual_seed(0)
    model = build_model(name, cfg).to(memory_format=torch.channels_last).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    amp = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if bf16 else contextlib.nullcontext

    def step():
        with amp():
            o = model(batch)
        o = {k: v.float() for k, v in o.items()}  # as the training loop does
        loss = model.loss(o, batch)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()

    return _median_rate(step, len(batch["future"]), blocks, steps)


def infer_ms(name: str, cfg: dict, batch: dict, blocks: int, steps: int, bf16: bool) -> float:
    torch.manual_seed(0)
    model = build_model(name, cfg).to(memory_format=torch.channels_last).eval()
    amp = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if bf16 else contextlib.nullcontext

    def call():
        with torch.no_grad(), amp():
            model(batch)

    return 1000.0 / _median_rate(call, 1, blocks, steps)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--blocks", type=int, default=5)
    ap.add_argument("--steps", type=int, default=3, help="steps per block (paper configs: 1)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-paper", action="store_true", help="skip the (slow) ResNet-50 paper configs")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    probe = probe_bf16()
    bf16 = probe["use_bf16"]
    print(f"threads {torch.get_num_threads()}; matmul 512^3: fp32 {probe['fp32_gflops']:.0f} GFLOP/s, "
          f"bf16 {probe['bf16_gflops']:.0f} GFLOP/s -> bf16 autocast {'on' if bf16 else 'off'}")
    res: dict[str, float | bool | None] = {}
    b32, b16 = synthetic_batch(32, 100, 100), synthetic_batch(16, 100, 100, seed=1)
    n_nb = int(b32["neighbour_class"].ge(0).sum())
    print(f"default: batch 32, 100x100 raster, {n_nb} neighbours in the batch")
    res["train_samples_per_second"] = train_rate("mha-jam", {}, b32, args.blocks, args.steps, bf16)
    res["mtp_train_samples_per_second"] = train_rate("mtp", {}, b32, args.blocks, args.steps, bf16)
    res["infer_ms_16_targets"] = infer_ms("mha-jam", {}, b16, args.blocks, 3 * args.steps, bf16)
    res["mtp_infer_ms_16_targets"] = infer_ms("mtp", {}, b16, args.blocks, 3 * args.steps, bf16)
    mlp = MLP_DECODER
    res["mlp_train_samples_per_second"] = train_rate("mha-jam", mlp, b32, args.blocks, args.steps, bf16)
    res["mlp_infer_ms_16_targets"] = infer_ms("mha-jam", mlp, b16, args.blocks, 3 * args.steps, bf16)
    tr, it = res["train_samples_per_second"], res["infer_ms_16_targets"]
    mtr, mit = res["mtp_train_samples_per_second"], res["mtp_infer_ms_16_targets"]
    print(f"  train: MHA-JAM {tr:.1f} samples/s, MTP {mtr:.1f} -> ratio {tr / mtr:.2f} (target >= 0.8)")
    print(f"  infer 16 targets: MHA-JAM {it:.1f} ms, MTP {mit:.1f} ms -> ratio {it / mit:.2f} (target <= 1.5)")
    mtr_, mit_ = res["mlp_train_samples_per_second"], res["mlp_infer_ms_16_targets"]
    print(f"  mlp decoder: train {mtr_:.1f} samples/s ({mtr_ / mtr:.2f}x MTP), "
          f"infer {mit_:.1f} ms ({mit_ / mit:.2f}x MTP)")
    if args.no_paper:
        res["paper_train_samples_per_second"] = res["mtp_paper_train_samples_per_second"] = None
    else:
        pb = synthetic_batch(32, 500, 500, seed=2)
        mb = dict(pb, raster=torch.randint(0, 256, (32, 9, 224, 224), dtype=torch.uint8).contiguous(
            memory_format=torch.channels_last))
        trunk = {"kind": "resnet50", "resnet_stages": 2}
        print("paper: batch 32, MHA-JAM 500x500 raster resized to 224x224, MTP 224x224; ResNet-50 to conv3_x")
        blocks = max(3, args.blocks - 2)
        res["paper_train_samples_per_second"] = train_rate(
            "mha-jam", {"backbone": trunk, "input_size": (224, 224)}, pb, blocks, 1, bf16)
        res["mtp_paper_train_samples_per_second"] = train_rate("mtp", {"backbone": trunk}, mb, blocks, 1, bf16)
        ptr, mptr = res["paper_train_samples_per_second"], res["mtp_paper_train_samples_per_second"]
        print(f"  train: MHA-JAM {ptr:.2f} samples/s, MTP {mptr:.2f} -> ratio {ptr / mptr:.2f} (target >= 0.8)")
    res["matmul_gflops_fp32"] = probe["fp32_gflops"]
    res["matmul_gflops_bf16"] = probe["bf16_gflops"]
    res["bf16_autocast"] = bf16
    print(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in res.items()}))


if __name__ == "__main__":
    main()
