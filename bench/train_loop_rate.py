"""MHA-JAM's and MTP's training rate inside ``jam train`` beside the synthetic-batch rate of
``bench/predictor_throughput.py``, measured in the same run. Last line: JSON.

    python bench/train_loop_rate.py [--data DIR] [--batches 150] [--threads 2]

Each model trains one epoch of ``--batches`` batches through :func:`training.train.train` (the real
loader with its 2 workers, channels_last, the training step, its progress bar off) with the
``default`` config and bf16 autocast where :func:`predictor.mha_jam.probe_bf16` finds it faster
(the same choice for the bench); the loop's own figure is ``train_samples_per_second`` of that epoch in its
``metrics.jsonl`` (the training phase only: validation is one batch and not counted). Then the same
model config is timed on the synthetic batch of ``predictor_throughput.py``. Models: MHA-JAM with
the paper's LSTM decoder (``mha-jam``), with ``model.decoder=mlp`` (``mha-jam-mlp``), and MTP.
Without ``--data`` the ``default`` dataset preset is generated into a temporary folder.

The issue's target: inside ``jam train`` each rate is within 15% of the bench's (``loop_over_bench``
>= 0.85), and MHA-JAM's rate is >= 0.8x MTP's in the loop too.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(__file__))

import torch  # noqa: E402
from predictor_throughput import MLP_DECODER, synthetic_batch, train_rate  # noqa: E402

from predictor.mha_jam import probe_bf16  # noqa: E402
from training.config import train_config  # noqa: E402
from training.datagen import generate, preset_config  # noqa: E402
from training.train import train  # noqa: E402

#: bench name -> (registered model, model overrides)
MODELS = {"mha-jam": ("mha-jam", {}), "mha-jam-mlp": ("mha-jam", MLP_DECODER), "mtp": ("mtp", {})}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", help="dataset folder (default: generate the default preset into a temp folder)")
    ap.add_argument("--batches", type=int, default=150, help="training batches in the loop")
    ap.add_argument("--blocks", type=int, default=5, help="synthetic bench: blocks of 3 steps")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if args.batches < 10:
        raise SystemExit(f"--batches must be at least 10, got {args.batches}")
    torch.set_num_threads(args.threads)
    bf16 = bool(probe_bf16()["use_bf16"])  # one decision for the loop and the bench, as the issue asks
    tmp = Path(tempfile.mkdtemp(prefix="jam-loop-"))
    try:
        data = args.data
        if data is None:
            data = tmp / "data"
            generate(preset_config("default"), data, progress=False)
        res: dict[str, float] = {}
        b32 = synthetic_batch(32, 100, 100)
        for name, (model, over) in MODELS.items():
            cfg = train_config("default", model, epochs=1, max_train_batches=args.batches, max_val_batches=1,
                               bf16=bf16, model=over)
            run = tmp / name
            train(data, model, cfg, run, progress=False)
            rec = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])
            loop = float(rec["train_samples_per_second"])
            bench = train_rate(model, over, b32, args.blocks, 3, bf16)
            res[f"{name}_loop_samples_per_second"] = loop
            res[f"{name}_bench_samples_per_second"] = bench
            res[f"{name}_loop_over_bench"] = loop / bench
            print(f"{name}: jam train {loop:.1f} samples/s, bench {bench:.1f} -> {loop / bench:.2f} (target >= 0.85)")
        for name in ("mha-jam", "mha-jam-mlp"):
            r = res[f"{name}_loop_samples_per_second"] / res["mtp_loop_samples_per_second"]
            res[f"{name}_over_mtp_in_loop"] = r
            print(f"{name} / mtp inside jam train: {r:.2f} (target >= 0.8)")
        print(json.dumps({k: round(v, 3) for k, v in res.items()}))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
