"""MHA-JAM's and MTP's training rate inside ``jam train`` beside the synthetic-batch rate of
``bench/predictor_throughput.py``, measured in the same run. Last line: JSON.

    python bench/train_loop_rate.py [--data DIR] [--batches 100] [--rounds 3] [--threads 2] [--workers N]

Each model is measured in its own subprocess (so no model's figures depend on the models timed
before it in the same process), in ``--rounds`` rounds; in each round every model in turn runs a
block of the synthetic bench (``predictor_throughput.py``'s batch and step) and then one ``jam
train`` epoch of ``--batches`` batches through :func:`training.train.train` (the real loader with
``--workers`` worker processes, by default the config's ``num_workers=auto`` (0 on a 2-core CPU:
:func:`training.distributed.loader_workers`), 0 to load in the training process;
channels_last, the training step, its progress bar off) with the ``default`` config.
The loop's figure is ``train_samples_per_second`` of that epoch in its ``metrics.jsonl`` (the
training phase only: validation is one batch and not counted). Rates are medians over rounds and
ratios medians of the per-round ratios, so a slow spell of this shared machine (its speed was seen
to change 2x within minutes) falls on the compared figures alike. bf16 autocast is on for both
where :func:`predictor.mha_jam.probe_bf16` finds it faster. Models: MHA-JAM with the paper's LSTM
decoder (``mha-jam``), with ``model.decoder=mlp`` (``mha-jam-mlp``), and MTP.
Without ``--data`` the ``default`` dataset preset is generated into a temporary folder.

The issue's target: inside ``jam train`` each rate is within 15% of the bench's (``loop_over_bench``
>= 0.85), and MHA-JAM's rate is >= 0.8x MTP's in the loop too.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
sys.path.insert(0, os.path.dirname(__file__))

import torch  # noqa: E402
from predictor_throughput import MLP_DECODER, _median_rate, synthetic_batch, train_step  # noqa: E402

from predictor.mha_jam import probe_bf16  # noqa: E402
from training.config import train_config  # noqa: E402
from training.datagen import generate, preset_config  # noqa: E402
from training.malloc import tune_malloc  # noqa: E402
from training.train import train  # noqa: E402

#: bench name -> (registered model, model overrides)
MODELS = {"mha-jam": ("mha-jam", {}), "mha-jam-mlp": ("mha-jam", MLP_DECODER), "mtp": ("mtp", {})}


def measure(name: str, data: str, batches: int, blocks: int, bf16: bool, tmp: Path,
            workers: int | None = None) -> dict[str, float]:
    """One round for one model: a bench block, then one loop epoch (samples/s of each)."""
    model, over = MODELS[name]
    bench = _median_rate(train_step(model, over, synthetic_batch(32, 100, 100), bf16), 32, blocks, 3)
    extra = {} if workers is None else {"num_workers": workers}
    cfg = train_config("default", model, epochs=1, max_train_batches=batches, max_val_batches=1, bf16=bf16,
                       model=over, **extra)
    train(data, model, cfg, tmp / name, progress=False)
    rec = json.loads((tmp / name / "metrics.jsonl").read_text().splitlines()[-1])
    return {"loop": float(rec["train_samples_per_second"]), "bench": bench}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", help="dataset folder (default: generate the default preset into a temp folder)")
    ap.add_argument("--batches", type=int, default=100, help="training batches per loop epoch")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of (bench block, loop epoch) per model")
    ap.add_argument("--blocks", type=int, default=3, help="synthetic bench: blocks of 3 steps per round")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--workers", type=int, help="loader worker processes (default: the config's auto; 0: in-process)")
    ap.add_argument("--only", choices=sorted(MODELS), help=argparse.SUPPRESS)  # the per-model subprocess
    ap.add_argument("--bf16", choices=("0", "1"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    tune_malloc()  # as the jam command line runs (training/malloc.py)
    if args.batches < 10:
        raise SystemExit(f"--batches must be at least 10, got {args.batches}")
    if args.rounds < 1:
        raise SystemExit(f"--rounds must be at least 1, got {args.rounds}")
    if args.workers is not None and args.workers < 0:
        raise SystemExit(f"--workers must be at least 0, got {args.workers}")
    torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp(prefix="jam-loop-"))
    try:
        if args.only:
            print(json.dumps(measure(args.only, args.data, args.batches, args.blocks, args.bf16 == "1", tmp,
                                     args.workers)))
            return
        bf16 = bool(probe_bf16()["use_bf16"])  # one decision for the loop and the bench, as the issue asks
        data = args.data
        if data is None:
            data = tmp / "data"
            generate(preset_config("default"), data, progress=False)
        per: dict[str, dict[str, list[float]]] = {n: {"loop": [], "bench": []} for n in MODELS}
        for r in range(args.rounds):  # rounds of all models in turn: a slow spell falls on all of them
            for name in MODELS:
                cmd = [sys.executable, __file__, "--only", name, "--data", str(data), "--batches", str(args.batches),
                       "--blocks", str(args.blocks), "--threads", str(args.threads),
                       "--bf16", str(int(bf16))] + ([] if args.workers is None else ["--workers", str(args.workers)])
                proc = subprocess.run(cmd, capture_output=True, text=True)
                if proc.returncode != 0:
                    raise SystemExit(f"{name}: the measuring subprocess failed:\n{proc.stderr[-3000:]}")
                m = json.loads(proc.stdout.strip().splitlines()[-1])
                per[name]["loop"].append(m["loop"])
                per[name]["bench"].append(m["bench"])
                print(f"round {r + 1}/{args.rounds} {name}: jam train {m['loop']:.1f} samples/s, "
                      f"bench {m['bench']:.1f}", flush=True)
        med = statistics.median
        res: dict[str, float] = {}
        for name, v in per.items():
            res[f"{name}_loop_samples_per_second"] = med(v["loop"])
            res[f"{name}_bench_samples_per_second"] = med(v["bench"])
            res[f"{name}_loop_over_bench"] = r_ = med([a / b for a, b in zip(v["loop"], v["bench"], strict=True)])
            print(f"{name}: jam train {med(v['loop']):.1f} samples/s, bench {med(v['bench']):.1f}; loop over bench, "
                  f"median of rounds: {r_:.2f} (target >= 0.85)")
        for name in ("mha-jam", "mha-jam-mlp"):
            r_ = med([a / b for a, b in zip(per[name]["loop"], per["mtp"]["loop"], strict=True)])
            res[f"{name}_over_mtp_in_loop"] = r_
            print(f"{name} / mtp inside jam train, median of rounds: {r_:.2f} (target >= 0.8)")
        print(json.dumps({k: round(v, 3) for k, v in res.items()}))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
