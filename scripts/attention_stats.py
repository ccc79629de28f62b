"""How selective a trained MHA-JAM's attention is, and how much of it lands on the agents: over
the instances of one split, per attention map (one per instance and mode):

* the effective number of cells ``exp(H(alpha))`` (the grid's M N for a uniform map, 1 for one cell)
  and the largest weight (1 / (M N) when uniform);
* the attention mass on the cells that hold a counted neighbour (a class, valid at t_pred),
  weighted by the mode probabilities, against those cells' share of the grid (what a uniform map
  would put there), over the instances with at least one such neighbour.

    python scripts/attention_stats.py --data DIR --runs RUN[,RUN...] --out OUT [--split test] \
        [--max-instances 2000] [--batch-size 128]

Writes ``attention_stats.json`` and ``attention_stats.md`` into OUT. MHA-SAM's agent attention
(``attention_agents``) is reported beside its map attention.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from predictor.mha_jam import counted_neighbours  # noqa: E402
from training.checkpoint import load_run  # noqa: E402
from training.datagen import _atomic_write_bytes  # noqa: E402
from training.dataset import PredictionDataset  # noqa: E402

#: the attention outputs a model can have (MHA-SAM adds its agents' map)
KEYS = ("attention", "attention_agents")


def occupied_cells(batch: dict[str, torch.Tensor], grid: tuple[int, int]) -> torch.Tensor:
    """[B, M N] bool: the cells that hold a counted neighbour (:func:`counted_neighbours`: the
    social tensor's cells)."""
    M, N = grid
    valid = counted_neighbours(batch)
    bi, ni = valid.nonzero(as_tuple=True)
    cell = batch["neighbour_cell"][bi, ni]
    occ = torch.zeros(valid.shape[0], M * N, dtype=torch.bool)
    occ[bi, cell[:, 0] * N + cell[:, 1]] = True
    return occ


def map_stats(alpha: torch.Tensor, probs: torch.Tensor, occ: torch.Tensor) -> dict[str, np.ndarray]:
    """Per-map and per-instance figures of attention maps ``alpha`` [B, L, S] (each sums to 1), mode
    probabilities ``probs`` [B, L] and occupied cells ``occ`` [B, S]."""
    a = alpha.double()
    ent = torch.exp(-(a * a.clamp_min(1e-300).log()).sum(-1))  # [B, L]
    on_agents = (a * occ[:, None].double()).sum(-1)  # [B, L]
    has = occ.any(1)
    return {"effective_cells": ent.flatten().numpy(), "max_weight": a.amax(-1).flatten().numpy(),
            "agent_mass": (on_agents * probs.double()).sum(1)[has].numpy(),
            "agent_share": occ.double().mean(1)[has].numpy()}


def run_stats(run: str | Path, ds: PredictionDataset, n: int, batch_size: int, progress: bool) -> dict:
    model, _ = load_run(run)
    model.eval()
    grid = tuple(model.config.grid) if hasattr(model.config, "grid") else None
    if grid is None or not (hasattr(model, "attn") or hasattr(model, "attn_map")):
        raise ValueError(f"attention_stats: {run} is not an MHA-JAM run (no attention maps)")
    parts: dict[str, dict[str, list[np.ndarray]]] = {}
    starts = range(0, n, batch_size)
    if progress:
        from tqdm import tqdm
        starts = tqdm(starts, desc=f"attention {Path(run).name}", unit="batch")
    with torch.no_grad():
        for s in starts:
            b = ds.__getitems__(list(range(s, min(n, s + batch_size))))
            out = model(b)
            occ = occupied_cells(b, grid)
            for k in KEYS:
                if k in out:
                    for name, v in map_stats(out[k].flatten(2), out["probs"], occ).items():
                        parts.setdefault(k, {}).setdefault(name, []).append(v)
    res = {"model": model.name, "grid": list(grid), "cells": grid[0] * grid[1]}
    for k, d in parts.items():
        v = {name: np.concatenate(x) for name, x in d.items()}
        res[k] = {"maps": int(v["effective_cells"].size), "instances_with_an_agent": int(v["agent_mass"].size),
                  "effective_cells": _quantiles(v["effective_cells"]), "max_weight": _quantiles(v["max_weight"]),
                  "agent_mass_mean": float(v["agent_mass"].mean()) if v["agent_mass"].size else None,
                  "agent_mass_median": float(np.median(v["agent_mass"])) if v["agent_mass"].size else None,
                  "agent_share_mean": float(v["agent_share"].mean()) if v["agent_share"].size else None}
    return res


def _quantiles(x: np.ndarray) -> dict[str, float]:
    return {"p10": float(np.quantile(x, 0.1)), "median": float(np.median(x)), "p90": float(np.quantile(x, 0.9)),
            "mean": float(x.mean())}


def stats(data: str | Path, runs: list[str], out: str | Path, *, split: str = "test", max_instances: int = 2000,
          batch_size: int = 128, progress: bool = True) -> dict:
    if max_instances < 0 or batch_size < 1:
        raise ValueError(f"attention_stats: --max-instances must be >= 0 and --batch-size >= 1, got "
                         f"{max_instances} and {batch_size}")
    if not runs:
        raise ValueError("attention_stats: --runs names no run")
    ds = PredictionDataset(data, split, verify=False)
    n = len(ds) if max_instances == 0 else min(len(ds), max_instances)
    rep = {"dataset": str(data), "split": split, "instances": n,
           "runs": {str(r): run_stats(r, ds, n, batch_size, progress) for r in runs}}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _atomic_write_bytes(out / "attention_stats.json", (json.dumps(rep, indent=1) + "\n").encode())
    _atomic_write_bytes(out / "attention_stats.md", markdown(rep).encode())
    return rep


def markdown(rep: dict) -> str:
    lines = [f"# Attention statistics: {rep['split']} split, first {rep['instances']} instances", "",
             "Effective cells = exp(entropy) of each mode's map (all cells when uniform); the agent mass is "
             "the probability-weighted attention on the cells holding a counted neighbour, beside those "
             "cells' share of the grid (a uniform map's mass).", "",
             "| run | model | map | effective cells, median (p10-p90) of | max weight, median (uniform) | "
             "agent mass, mean / median | agent cells' share |", "|---|---|---|---|---|---|---|"]
    for run, r in rep["runs"].items():
        for k in KEYS:
            if k not in r:
                continue
            s = r[k]
            e, w = s["effective_cells"], s["max_weight"]
            mass = (f"{s['agent_mass_mean']:.4f} / {s['agent_mass_median']:.4f}" if s["agent_mass_mean"] is not None
                    else "-")
            share = f"{s['agent_share_mean']:.4f}" if s["agent_share_mean"] is not None else "-"
            lines.append(f"| `{Path(run).name}` | {r['model']} | {k} | {e['median']:.1f} "
                         f"({e['p10']:.1f}-{e['p90']:.1f}) of {r['cells']} | {w['median']:.4f} "
                         f"({1 / r['cells']:.4f}) | {mass} | {share} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--runs", required=True, help="comma-separated run folders")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--split", default="test")
    ap.add_argument("--max-instances", type=int, default=2000, help="0: all")
    ap.add_argument("--batch-size", type=int, default=128)
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args()
    try:
        rep = stats(args.data, [r for r in args.runs.split(",") if r], args.out, split=args.split,
                    max_instances=args.max_instances, batch_size=args.batch_size, progress=not args.quiet)
    except (ValueError, OSError) as e:
        raise SystemExit(f"attention_stats: {e}") from e
    print(markdown(rep), end="")


if __name__ == "__main__":
    main()
