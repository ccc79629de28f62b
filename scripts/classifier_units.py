"""When do the units of MHA-JAM's mode classifier die? Short training runs of the scaled default
config (``model.state_scale``), one per classifier variant, that count the classifier's dead
units along the way.

    python scripts/classifier_units.py --data DIR --out OUT.json [--steps 800] [--seed 0]
        [--variants paper,batch,first-layer-lr,layernorm,leaky] [--val-every 8] [--workers 2]

Each run is ``jam train``'s loop (its Adam, warm-up and cosine schedule over the default 20
epochs, gradient clipping) for ``--steps`` steps of 32, on the same seed. At step 0, 25, 50, 100,
200, every 200 after and the last, on every ``--val-every``-th ``val`` instance in evaluation mode it
records:

* ``dead``: the classifier's first-layer units (of ``hidden``) that are never positive;
* ``val_cl``: L_cl, the cross-entropy of the classifier against l* (the least-NLL mode);
* ``val_minADE_5``: of the 5 most probable modes.

Variants: ``paper`` (the paper's two layers, ReLU), ``batch`` (``model.classifier_norm=batch``),
``first-layer-lr`` (the paper's layers, the first trained at Adam lr x1/16: 128 / 2048, the decoder's
fan-in over the classifier's, a muP-style step size for a 2,048-wide input), ``layernorm``
(a LayerNorm with affine parameters before the first layer) and ``leaky`` (LeakyReLU 0.01 in place of
the ReLU). Only ``paper`` and ``batch`` are model options; the other three are built here, for
this probe only. Writes ``--out`` (JSON: per variant, the records) and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from predictor.mha_jam import STATE_SCALE  # noqa: E402
from predictor.registry import build_model, model_config  # noqa: E402
from training.config import TrainConfig  # noqa: E402
from training.datagen import _atomic_write_bytes  # noqa: E402
from training.dataset import PredictionDataset, collate  # noqa: E402
from training.malloc import tune_malloc  # noqa: E402
from training.refit import _dead_units, _scores, _val_metrics  # noqa: E402
from training.train import _lr_factor, _to, make_optimizer  # noqa: E402

VARIANTS = ("paper", "batch", "first-layer-lr", "layernorm", "leaky")
#: the first layer's lr multiplier of ``first-layer-lr``: the decoder's fan-in (128) over the classifier's (2,048)
FIRST_LAYER_LR = 1 / 16


def _probe_steps(steps: int) -> list[int]:
    return sorted({s for s in (0, 25, 50, 100, 200) if s <= steps} | set(range(200, steps + 1, 200)) | {steps})


def build(variant: str, seed: int) -> tuple[torch.nn.Module, torch.optim.Optimizer, TrainConfig]:
    """The model and optimizer of one variant (``jam train``'s for ``paper`` and ``batch``)."""
    if variant not in VARIANTS:
        raise SystemExit(f"classifier_units: unknown variant {variant!r}; choose from {', '.join(VARIANTS)}")
    cfg = TrainConfig(seed=seed)
    extra = {"classifier_norm": "batch"} if variant == "batch" else {}
    torch.manual_seed(seed)
    model = build_model("mha-jam", model_config("mha-jam", {"state_scale": list(STATE_SCALE), **extra}))
    if variant == "layernorm":
        model.prob = torch.nn.Sequential(torch.nn.LayerNorm(model.prob[0].in_features), *model.prob)
    elif variant == "leaky":
        model.prob[1] = torch.nn.LeakyReLU(0.01)
    model = model.to(memory_format=torch.channels_last)
    if variant == "first-layer-lr":
        first = {id(p) for p in model.prob[0].parameters()}
        rest = [p for p in model.parameters() if id(p) not in first]
        opt = torch.optim.Adam([{"params": rest, "scale": 1.0},
                                {"params": list(model.prob[0].parameters()), "scale": FIRST_LAYER_LR}],
                               lr=cfg.lr, fused=True)
    else:
        opt = make_optimizer(model, cfg)
    return model, opt, cfg


@torch.no_grad()
def probe(model: torch.nn.Module, batches: list[dict]) -> dict:
    """Dead units, L_cl and minADE_5 over ``batches``, scored as ``jam refit-classifier`` scores a
    head (``training.refit``)."""
    was = model.training
    model.eval()
    outs = [(model(b, classifier_input=True), b) for b in batches]
    z = torch.cat([o["classifier_input"] for o, _ in outs])
    # the head in evaluation mode too: a batch-normalised one must not read (or update) batch statistics
    _, val_cl = _scores(model.prob, z, torch.cat([model.classifier_targets(o, b) for o, b in outs]))
    dead = _dead_units(model.prob, z)
    model.train(was)
    cat = {k: torch.cat([o[k] for o, _ in outs]) for k in ("traj", "logits")}
    val = _val_metrics(cat["traj"], cat["logits"], torch.cat([b["future"] for _, b in outs]))
    return {"dead": dead, "val_cl": val_cl, "val_minADE_5": val["minADE_5"]}


def run(variant: str, data: str, steps: int, seed: int, val_every: int, workers: int) -> list[dict]:
    model, opt, cfg = build(variant, seed)
    tr = PredictionDataset(data, "train")
    va = PredictionDataset(data, "val", verify=False)
    dl = torch.utils.data.DataLoader(tr, batch_size=cfg.batch_size, shuffle=True, collate_fn=collate,
                                     num_workers=workers, generator=torch.Generator().manual_seed(seed),
                                     persistent_workers=workers > 0)
    sub = torch.utils.data.Subset(va, range(0, len(va), val_every))
    cpu = torch.device("cpu")
    vb = [_to(b, cpu, True) for b in torch.utils.data.DataLoader(sub, batch_size=64, collate_fn=collate)]
    per_epoch = len(dl)
    marks = set(_probe_steps(steps))
    recs = [{"step": 0, **probe(model, vb)}] if 0 in marks else []
    step, t0 = 0, time.perf_counter()
    model.train()
    while step < steps:
        for batch in dl:
            if step >= steps:
                break
            batch = _to(batch, cpu, True)
            f = _lr_factor(cfg, step, per_epoch, cfg.epochs)
            for g in opt.param_groups:
                g["lr"] = cfg.lr * f * g.get("scale", 1.0)
            loss = model.loss(model(batch), batch)["loss"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            step += 1
            if step in marks:
                recs.append({"step": step, **probe(model, vb)})
                r = recs[-1]
                print(f"{variant} step {step}: dead {r['dead']}, val L_cl {r['val_cl']:.3f}, "
                      f"val minADE_5 {r['val_minADE_5']:.3f} ({time.perf_counter() - t0:.0f} s)", flush=True)
    return recs


def markdown(res: dict, hidden: int) -> str:
    steps = [r["step"] for r in next(iter(res["runs"].values()))]
    lines = [f"Dead units of {hidden} (val L_cl) by training step, {res['val_instances']} `val` instances:", "",
             "| variant | " + " | ".join(str(s) for s in steps) + " |", "|---|" + "---:|" * len(steps)]
    for v, recs in res["runs"].items():
        lines.append(f"| {v} | " + " | ".join(f"{r['dead']} ({r['val_cl']:.2f})" for r in recs) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True, help="JSON file to write")
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--val-every", type=int, default=8)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    variants = [v for v in a.variants.split(",") if v]
    for v in variants:
        if v not in VARIANTS:
            raise SystemExit(f"classifier_units: unknown variant {v!r}; choose from {', '.join(VARIANTS)}")
    if a.steps < 1 or a.val_every < 1 or a.workers < 0:
        raise SystemExit("classifier_units: --steps and --val-every must be >= 1, --workers >= 0")
    tune_malloc()
    n_val = len(range(0, len(PredictionDataset(a.data, "val", verify=False)), a.val_every))
    res = {"data": a.data, "steps": a.steps, "seed": a.seed, "val_instances": n_val, "first_layer_lr": FIRST_LAYER_LR,
           "runs": {v: run(v, a.data, a.steps, a.seed, a.val_every, a.workers) for v in variants}}
    _atomic_write_bytes(Path(a.out), (json.dumps(res, indent=1) + "\n").encode())
    print(markdown(res, model_config("mha-jam", {}).hidden))
    return 0


if __name__ == "__main__":
    sys.exit(main())
