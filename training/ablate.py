"""`jam ablate`: the paper's ablations of MHA-JAM, trained and evaluated through `jam train` and
`jam evaluate`, resumable.

Runs (under ``OUT/runs/``): the variants ``mha-a`` (agents only), ``mha-m`` (map only), ``mha-sam``
(separate agent and map attention), ``mha-jah`` (joint attention heads), ``mha-jam`` and
``mha-jam-offroad``, and the sweep of the number of heads L in {1, 4, 8, 12, 16, 20} (``mha-jam-L<L>``;
L = 16 is ``mha-jam`` itself, trained once). Every run uses the same training config. A run that
finished is kept; one that was interrupted resumes from its ``last.pt``; so a half-done sweep
continues where it stopped. Then every run is evaluated in one pass over the split, and the
report is written:

* ``ablation.md`` / ``ablation.json``: the variants' Table I rows, the paper's Table II (MinADE_L,
  MinFDE_L and MissRate_L,2 against L) and the orderings the paper reports, checked;
* ``ablation_cues.png`` (MHA-A, MHA-M, MHA-JAM), ``ablation_context.png`` (MHA-SAM, MHA-JAM (JAH),
  MHA-JAM) and ``ablation_offroad.png`` (with and without the off-road loss): MinADE_k, MissRate_k,2
  and off-road rate against k, the layout of the paper's Fig. 3; ``heads.png``: Table II as a figure.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from .config import TrainConfig, train_config
from .datagen import _atomic_write_bytes

__all__ = ["VARIANTS", "HEADS", "ablation_runs", "ablate"]

VARIANTS = ("mha-a", "mha-m", "mha-sam", "mha-jah", "mha-jam", "mha-jam-offroad")
HEADS = (1, 4, 8, 12, 16, 20)
DEFAULT_HEADS = 16  # mha-jam's L: the sweep's L = 16 run is mha-jam itself
#: the paper's Table II on nuScenes (MinADE_L, MinFDE_L, MissRate_L,2 against L)
PAPER_TABLE2 = {"L": HEADS, "minADE_L": (3.48, 1.72, 1.26, 1.13, 1.02, 1.00),
                "minFDE_L": (8.01, 3.54, 2.29, 1.91, 1.64, 1.60), "missrate_L_2": (0.91, 0.76, 0.59, 0.50, 0.40, 0.40)}
FIGURES = {"ablation_cues.png": ("mha-a", "mha-m", "mha-jam"),
           "ablation_context.png": ("mha-sam", "mha-jah", "mha-jam"),
           "ablation_offroad.png": ("mha-jam", "mha-jam-offroad")}


def ablation_runs(heads: tuple[int, ...] = HEADS) -> list[tuple[str, str, dict[str, Any]]]:
    """The runs of the ablation: (run name, registered model, model overrides), each trained once."""
    runs = [(v, v, {}) for v in VARIANTS]
    runs += [(f"mha-jam-L{L}", "mha-jam", {"modes": L}) for L in heads if L != DEFAULT_HEADS]
    return runs


def _finished(run: Path, config: TrainConfig) -> bool:
    import torch

    last = run / "last.pt"
    if not last.is_file():
        return False
    st = torch.load(last, map_location="cpu", weights_only=True)["state"]
    return st["epoch"] >= config.epochs or bool(config.patience and st["bad_epochs"] >= config.patience)


def ablate(data: str | os.PathLike, out: str | os.PathLike, *, config: str = "default",
           overrides: dict[str, Any] | None = None, device: str = "cpu", split: str = "test",
           heads: tuple[int, ...] = HEADS, workers: int = 2, max_instances: int = 0,
           progress: bool = True) -> dict[str, Any]:
    """Train (or resume, or keep) every ablation run under ``out/runs`` with the training preset
    ``config`` plus ``overrides`` (as ``jam train --set``), evaluate them on ``split`` and write the
    report into ``out``; returns the report dict."""
    from .evaluate import KS, evaluate
    from .train import train

    if not heads or any(not isinstance(L, int) or L < 1 for L in heads):
        raise ValueError(f"--heads must be positive integers, got {heads!r}")
    base = train_config(config, "mha-jam", **(overrides or {}))
    if "modes" in base.model:
        raise ValueError("model.modes is what the sweep varies: leave it out of --set (use --heads)")
    out = Path(out)
    runs_dir = out / "runs"
    plan = ablation_runs(tuple(heads))
    for i, (name, model, model_over) in enumerate(plan):
        cfg = train_config(config, model, **{**(overrides or {}), "model": {**base.model, **model_over}})
        run = runs_dir / name
        if _finished(run, cfg):
            if progress:
                print(f"[{i + 1}/{len(plan)}] {name}: finished, kept")
            continue
        resume = (run / "last.pt").is_file()
        if progress:
            print(f"[{i + 1}/{len(plan)}] {name}: {'resuming' if resume else 'training'} ({model}"
                  + (f", {model_over}" if model_over else "") + ")")
        train(data, model, cfg, run, device=device, resume=resume, progress=progress)
    names = [n for n, _, _ in plan]
    ks = tuple(sorted(set(KS) | set(heads)))
    rep = evaluate(data, ["cv", *[str(runs_dir / n) for n in names]], out / "evaluation", split=split,
                   device=device, workers=workers, max_instances=max_instances, progress=progress, ks=ks)
    report = _report(rep, names, tuple(heads))
    _write(out, report, rep)
    return report


def _label(run_name: str, rep: dict) -> str:
    """The evaluation's name of a run (``jam evaluate`` names runs by their model)."""
    for name in rep["curves"]:
        if name == run_name or name.endswith(f":{run_name}"):
            return name
    # a sweep run is named "mha-jam:<folder>", and mha-jam itself "mha-jam"
    raise KeyError(run_name)


def _report(rep: dict, names: list[str], heads: tuple[int, ...]) -> dict[str, Any]:
    curves = {n: rep["curves"][_label(n, rep)] for n in names}
    table = {n: rep["table1"][_label(n, rep)] for n in names}
    table["cv"] = rep["table1"]["cv"]
    sweep = {}
    for L in heads:
        c = curves["mha-jam" if L == DEFAULT_HEADS else f"mha-jam-L{L}"]
        sweep[L] = {"minADE_L": c[f"minADE_{L}"], "minFDE_L": c[f"minFDE_{L}"], "missrate_L_2": c[f"missrate_{L}_2"]}
    jam = table["mha-jam"]
    keys = ("minADE_5", "minADE_10", "missrate_5_2", "offroad_rate")
    orderings = {f"mha-jam better than {v} on {k}": bool(jam[k] < table[v][k])
                 for v in ("mha-sam", "mha-jah", "mha-a", "mha-m") for k in keys}
    ade = [sweep[L]["minADE_L"] for L in heads]
    orderings["minADE_L falls as L grows"] = bool(all(b < a for a, b in zip(ade, ade[1:], strict=False)))
    orderings["off-road loss lowers the off-road rate"] = bool(
        table["mha-jam-offroad"]["offroad_rate"] < jam["offroad_rate"])
    return {"split": rep["split"], "instances": rep["instances"], "table1": table, "heads": sweep,
            "orderings": orderings}


def _markdown(report: dict) -> str:
    from .evaluate import _HEADERS, TABLE1_METRICS

    lines = [f"# Ablations of MHA-JAM: {report['split']} split ({report['instances']} instances)", "",
             "| model | " + " | ".join(_HEADERS) + " |", "|---|" + "---:|" * len(_HEADERS)]
    for name, v in report["table1"].items():
        lines.append(f"| {name} | " + " | ".join(f"{v[m]:.2f}" for m in TABLE1_METRICS) + " |")
    heads = report["heads"]
    Ls = list(heads)
    lines += ["", "## Table II: the number of attention heads L", "", "| L | " + " | ".join(map(str, Ls)) + " |",
              "|---|" + "---:|" * len(Ls)]
    for key, title in (("minADE_L", "MinADE_L"), ("minFDE_L", "MinFDE_L"), ("missrate_L_2", "MissRate_L,2")):
        lines.append(f"| {title} | " + " | ".join(f"{heads[L][key]:.2f}" for L in Ls) + " |")
    paper = {L: i for i, L in enumerate(PAPER_TABLE2["L"])}
    if all(L in paper for L in Ls):
        lines += ["", "The paper's, on nuScenes:", "", "| L | " + " | ".join(map(str, Ls)) + " |",
                  "|---|" + "---:|" * len(Ls)]
        for key, title in (("minADE_L", "MinADE_L"), ("minFDE_L", "MinFDE_L"), ("missrate_L_2", "MissRate_L,2")):
            lines.append(f"| {title} | " + " | ".join(f"{PAPER_TABLE2[key][paper[L]]:.2f}" for L in Ls) + " |")
    lines += ["", "## The paper's orderings", ""]
    lines += [f"- {'holds' if ok else '**does not hold**'}: {what}" for what, ok in report["orderings"].items()]
    lines += ["", "![input cues](ablation_cues.png)", "", "![context](ablation_context.png)", "",
              "![off-road loss](ablation_offroad.png)", "", "![heads](heads.png)", ""]
    return "\n".join(lines)


def _write(out: Path, report: dict, rep: dict) -> None:
    from .evaluate import KS
    from .media import write_png
    from .plots import line_panels

    out.mkdir(parents=True, exist_ok=True)
    panels = [("MinADE_k (m)", "minADE_{}"), ("MissRate_k,2", "missrate_{}_2"), ("Off-road rate (top k)", "offroad_{}")]
    for fname, models in FIGURES.items():
        series = {m: rep["curves"][_label(m, rep)] for m in models}
        write_png(out / fname, line_panels(panels, series, KS))
    heads = report["heads"]
    Ls = [int(L) for L in heads]
    series = {"this benchmark": {f"{k}_{L}": heads[L][k] for L in Ls for k in heads[Ls[0]]}}
    if all(L in PAPER_TABLE2["L"] for L in Ls):
        series["paper (nuScenes)"] = {f"{k}_{L}": PAPER_TABLE2[k][PAPER_TABLE2["L"].index(L)]
                                      for L in Ls for k in ("minADE_L", "minFDE_L", "missrate_L_2")}
    img = line_panels([("MinADE_L (m)", "minADE_L_{}"), ("MinFDE_L (m)", "minFDE_L_{}"),
                       ("MissRate_L,2", "missrate_L_2_{}")], series, Ls, xlabel="L")
    write_png(out / "heads.png", img)
    as_json = {**report, "heads": {str(L): v for L, v in heads.items()}}
    _atomic_write_bytes(out / "ablation.json", (json.dumps(as_json, indent=2) + "\n").encode())
    _atomic_write_bytes(out / "ablation.md", _markdown(report).encode())

