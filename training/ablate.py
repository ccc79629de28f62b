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

``variants`` (``--variants``) trains a subset of the variants (``mha-jam`` always among them); the
orderings and figures then cover the variants present.

One seed cannot rank these variants on this benchmark (their gaps are within the seed-to-seed
spread: ``results/nuscenes/ablation-20epochs-scene-scaled-bn/``). With ``seeds`` (``--seeds
0,1,2``) the whole ablation is trained and evaluated once per seed, each into ``OUT/seed<S>/`` (a
resumable ablation with its own report, as above), and pooled into ``OUT`` by
:mod:`training.seeds`: ``ablation.md`` / ``ablation.json`` give each variant's mean and sd over the
seeds, MHA-JAM head to head against each other variant (on the means, per seed, and the seed-by-seed
paired differences), Table II's means, and each ordering on the means with the number of seeds it
holds at; the figures are drawn from the seeds' mean curves.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from .config import TrainConfig, config_fields, train_config
from .datagen import _atomic_write_bytes

__all__ = ["VARIANTS", "HEADS", "ablation_runs", "ablate", "verdict"]

#: the variants MHA-JAM is set against in the paper's orderings, and the metrics they are checked on
ORDERED_AGAINST = ("mha-sam", "mha-jah", "mha-a", "mha-m")
ORDERING_METRICS = ("minADE_5", "minADE_10", "missrate_5_2", "offroad_rate")

VARIANTS = ("mha-a", "mha-m", "mha-sam", "mha-jah", "mha-jam", "mha-jam-offroad")
HEADS = (1, 4, 8, 12, 16, 20)
DEFAULT_HEADS = 16  # mha-jam's L: the sweep's L = 16 run is mha-jam itself
#: the paper's Table II on nuScenes (MinADE_L, MinFDE_L, MissRate_L,2 against L)
PAPER_TABLE2 = {"L": HEADS, "minADE_L": (3.48, 1.72, 1.26, 1.13, 1.02, 1.00),
                "minFDE_L": (8.01, 3.54, 2.29, 1.91, 1.64, 1.60), "missrate_L_2": (0.91, 0.76, 0.59, 0.50, 0.40, 0.40)}
FIGURES = {"ablation_cues.png": ("mha-a", "mha-m", "mha-jam"),
           "ablation_context.png": ("mha-sam", "mha-jah", "mha-jam"),
           "ablation_offroad.png": ("mha-jam", "mha-jam-offroad")}
#: each figure's alt text in ablation.md
FIGURE_TITLES = {"ablation_cues.png": "input cues", "ablation_context.png": "context",
                 "ablation_offroad.png": "off-road loss", "heads.png": "heads"}
#: Table II's rows: (key, title)
TABLE2_ROWS = (("minADE_L", "MinADE_L"), ("minFDE_L", "MinFDE_L"), ("missrate_L_2", "MissRate_L,2"))


def ablation_runs(heads: tuple[int, ...] = HEADS, variants: tuple[str, ...] = VARIANTS
                  ) -> list[tuple[str, str, dict[str, Any]]]:
    """The runs of the ablation: (run name, registered model, model overrides), each trained once."""
    runs = [(v, v, {}) for v in variants]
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
           heads: tuple[int, ...] = HEADS, variants: tuple[str, ...] = VARIANTS,
           seeds: tuple[int, ...] | None = None, workers: int = 2, max_instances: int = 0,
           progress: bool = True) -> dict[str, Any]:
    """Train (or resume, or keep) every ablation run under ``out/runs`` with the training preset
    ``config`` plus ``overrides`` (as ``jam train --set``), evaluate them on ``split`` and write the
    report into ``out``; returns the report dict. ``variants``: the variants trained (``mha-jam``
    among them). ``seeds``: do all that once per seed, into ``out/seed<S>/``, and write the pooled
    report into ``out`` (see the module docstring); returns the pooled report."""
    heads, variants, out = tuple(heads), tuple(variants), Path(out)
    if not heads or any(not isinstance(L, int) or isinstance(L, bool) or L < 1 for L in heads):
        raise ValueError(f"--heads must be positive integers, got {heads!r}")
    if len(set(heads)) != len(heads):
        raise ValueError(f"--heads names an L twice: {heads!r}")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown or len(set(variants)) != len(variants) or "mha-jam" not in variants:
        raise ValueError(f"--variants must be distinct names among {', '.join(VARIANTS)}, mha-jam among them "
                         f"(the model the others are set against), got {', '.join(map(repr, variants)) or 'none'}")
    overrides = dict(overrides or {})
    if seeds is None:
        if any(out.glob("seed*/ablation.json")):
            raise ValueError(f"{out} holds an ablation pooled over seeds ({out}/seed<S>/): run it with --seeds, "
                             "or give another --out")
        return _ablate_once(data, out, config, overrides, device, split, heads, variants, workers,
                            max_instances, progress)[0]
    seeds = tuple(seeds)
    if len(seeds) < 2 or len(set(seeds)) != len(seeds) or any(
            not isinstance(x, int) or isinstance(x, bool) or x < 0 for x in seeds):
        raise ValueError(f"--seeds must be 2 or more distinct integers >= 0 (pooling needs two), got {seeds!r}")
    for where, fields in (("--set", overrides), (f"--config {config}", config_fields(config, "mha-jam"))):
        if "seed" in fields:
            raise ValueError(f"seed is what --seeds varies: {where} sets seed={fields['seed']!r}; leave it out")
    if (out / "runs").is_dir():
        raise ValueError(f"{out} holds a single-seed ablation ({out}/runs); the seeds' runs go to {out}/seed<S>/: "
                         "give another --out")
    reports, evals = {}, {}
    for i, seed in enumerate(seeds):
        if progress:
            print(f"seed {seed} ({i + 1} of {len(seeds)}): {out / f'seed{seed}'}")
        reports[seed], evals[seed] = _ablate_once(data, out / f"seed{seed}", config, {**overrides, "seed": seed},
                                                  device, split, heads, variants, workers, max_instances,
                                                  progress)
    pooled = _pooled_report(reports, variants, heads)
    curves = {}
    for n in variants:  # each variant's curves, averaged over the seeds
        per = [evals[s]["curves"][_label(n, evals[s])] for s in seeds]
        curves[n] = {k: sum(c[k] for c in per) / len(per) for k in per[0]}
    _figures(out, curves, _means(pooled["heads"]), f"this benchmark, mean of {len(seeds)} seeds")
    _write_report(out, pooled, _pooled_markdown(pooled))
    return pooled


def _ablate_once(data, out: Path, config: str, overrides: dict[str, Any], device: str, split: str,
                 heads: tuple[int, ...], variants: tuple[str, ...], workers: int, max_instances: int,
                 progress: bool) -> tuple[dict[str, Any], dict[str, Any]]:
    """One seed's ablation into ``out``: (its report, the evaluation's report)."""
    from .evaluate import KS, evaluate
    from .train import train

    base = train_config(config, "mha-jam", **overrides)
    if "modes" in base.model:
        raise ValueError("model.modes is what the sweep varies: leave it out of --set (use --heads)")
    runs_dir = out / "runs"
    plan = ablation_runs(heads, variants)
    for i, (name, model, model_over) in enumerate(plan):
        cfg = train_config(config, model, **{**overrides, "model": {**base.model, **model_over}})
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
    report = _report(rep, names, heads)
    curves = {m: rep["curves"][_label(m, rep)] for m in names}
    _figures(out, curves, report["heads"], "this benchmark")
    _write_report(out, report, _markdown(report))
    return report, rep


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
    for L in sorted(heads):
        c = curves["mha-jam" if L == DEFAULT_HEADS else f"mha-jam-L{L}"]
        sweep[L] = {"minADE_L": c[f"minADE_{L}"], "minFDE_L": c[f"minFDE_{L}"], "missrate_L_2": c[f"missrate_{L}_2"]}
    return {"split": rep["split"], "instances": rep["instances"], "table1": table, "heads": sweep,
            "orderings": _orderings(table, sweep), "figures": _figure_names(table)}


def _orderings(table: dict[str, dict[str, float]], sweep: dict[int, dict[str, float]]) -> dict[str, bool]:
    """The paper's orderings that the variants in ``table`` (Table I rows) and the L of ``sweep``
    (Table II) can show: MHA-JAM below each other variant on :data:`ORDERING_METRICS`, minADE_L
    falling strictly from each L to the next larger one (with 2 L or more), and the off-road loss
    lowering the off-road rate."""
    jam = table["mha-jam"]
    out = {f"mha-jam better than {v} on {k}": bool(jam[k] < table[v][k])
           for v in ORDERED_AGAINST if v in table for k in ORDERING_METRICS}
    if len(sweep) > 1:
        ade = [sweep[L]["minADE_L"] for L in sorted(sweep)]
        out["minADE_L falls as L grows"] = bool(all(b < a for a, b in zip(ade, ade[1:], strict=False)))
    if "mha-jam-offroad" in table:
        out["off-road loss lowers the off-road rate"] = bool(table["mha-jam-offroad"]["offroad_rate"]
                                                              < jam["offroad_rate"])
    return out


def _figure_names(models) -> list[str]:
    """The comparison figures of :data:`FIGURES` with at least two of their models among ``models``."""
    return [f for f, ms in FIGURES.items() if sum(m in models for m in ms) >= 2]


def _pooled_report(reports: dict[int, dict], variants: tuple[str, ...], heads: tuple[int, ...]) -> dict[str, Any]:
    """The seeds' reports pooled: the variants' Table I rows (:func:`training.seeds.pool`, MHA-JAM
    head to head with the others), Table II's per-seed values, means and sds, and each ordering
    (:func:`_orderings`) on the means, with the number of seeds it holds at."""
    from .seeds import pool, summary

    seeds = sorted(reports)
    first = reports[seeds[0]]
    models = ["mha-jam", *[v for v in variants if v != "mha-jam"]]
    p = pool({s: reports[s]["table1"] for s in seeds}, models)
    sweep = {L: {k: summary({s: reports[s]["heads"][L][k] for s in seeds}) for k in first["heads"][L]}
             for L in sorted(heads)}
    # the pooled metrics hold every one the orderings read (ORDERING_METRICS and the off-road rate)
    on_means = _orderings(_means(p["models"]), _means(sweep))
    orderings = {what: {"on_means": ok, "holds_at": sum(reports[s]["orderings"][what] for s in seeds),
                        "n": len(seeds)} for what, ok in on_means.items()}
    return {"split": first["split"], "instances": first["instances"], "seeds": seeds, "pooled": p,
            "heads": sweep, "orderings": orderings, "figures": first["figures"]}


def _means(pooled: dict) -> dict:
    """``{row: {metric: mean}}`` from ``{row: {metric: summary}}`` (:func:`training.seeds.summary`)."""
    return {r: {k: d["mean"] for k, d in row.items()} for r, row in pooled.items()}


def verdict(ordering: bool | dict[str, Any], bold: bool = False) -> str:
    """How an ordering of a report came out: one seed's (a bool) or pooled over seeds (a dict)."""
    no = "**does not hold**" if bold else "does not hold"
    if not isinstance(ordering, dict):
        return "holds" if ordering else no
    o = ordering
    v = ("holds at every seed" if o["holds_at"] == o["n"] else
         "holds on the means" if o["on_means"] else f"{no} on the means")
    return f"{v} ({o['holds_at']} of {o['n']} seeds)"


def _table2(heads: dict, cell, title: str) -> list[str]:
    """Table II as Markdown lines: one column per L, a row per :data:`TABLE2_ROWS`, ``cell(L, key)``."""
    Ls = sorted(heads)
    return ["", title, "", "| L | " + " | ".join(map(str, Ls)) + " |", "|---|" + "---:|" * len(Ls),
            *[f"| {name} | " + " | ".join(cell(L, key) for L in Ls) + " |" for key, name in TABLE2_ROWS]]


def _tail(report: dict, title: str) -> list[str]:
    """The orderings and the figures' links, as Markdown lines."""
    lines = ["", title, ""]
    lines += [f"- {verdict(ok, bold=True)}: {what}" for what, ok in report["orderings"].items()] or [
        "- none: the variants trained hold no pair that the paper orders"]
    return lines + [""] + [f"![{FIGURE_TITLES[f]}]({f})\n" for f in [*report["figures"], "heads.png"]]


def _pooled_markdown(report: dict) -> str:
    from .seeds import markdown

    seeds, heads = report["seeds"], report["heads"]
    lines = [f"# Ablations of MHA-JAM over {len(seeds)} seeds: {report['split']} split "
             f"({report['instances']} instances)", "",
             "Each seed's own report: " + ", ".join(f"[seed {s}](seed{s}/ablation.md)" for s in seeds)
             + ". Values per seed in seed order, then the mean and the sample sd over the seeds.", "",
             markdown(report["pooled"]).rstrip("\n")]
    lines += _table2(heads, lambda L, k: f"{heads[L][k]['mean']:.2f} ({heads[L][k]['sd']:.2f})",
                     "## Table II: the number of attention heads L, mean (sd) over the seeds")
    return "\n".join(lines + _tail(report, "## The paper's orderings: on the means, and at how many seeds"))


def _markdown(report: dict) -> str:
    from .evaluate import _HEADERS, TABLE1_METRICS

    lines = [f"# Ablations of MHA-JAM: {report['split']} split ({report['instances']} instances)", "",
             "| model | " + " | ".join(_HEADERS) + " |", "|---|" + "---:|" * len(_HEADERS)]
    for name, v in report["table1"].items():
        lines.append(f"| {name} | " + " | ".join(f"{v[m]:.2f}" for m in TABLE1_METRICS) + " |")
    heads = report["heads"]
    lines += _table2(heads, lambda L, k: f"{heads[L][k]:.2f}", "## Table II: the number of attention heads L")
    paper = {L: i for i, L in enumerate(PAPER_TABLE2["L"])}
    if all(L in paper for L in heads):
        lines += _table2(heads, lambda L, k: f"{PAPER_TABLE2[k][paper[L]]:.2f}", "The paper's, on nuScenes:")
    return "\n".join(lines + _tail(report, "## The paper's orderings"))


def _figures(out: Path, curves: dict[str, dict[str, float]], heads: dict[int, dict[str, float]], label: str) -> None:
    """The comparison figures of the variants present (``curves``: run name -> curve; a figure of
    another run's variants left in ``out`` is removed) and heads.png (``heads``: L -> minADE_L,
    minFDE_L, missrate_L_2), as ``label``, beside the paper's Table II."""
    from .evaluate import KS
    from .media import write_png
    from .plots import line_panels

    out.mkdir(parents=True, exist_ok=True)
    panels = [("MinADE_k (m)", "minADE_{}"), ("MissRate_k,2", "missrate_{}_2"), ("Off-road rate (top k)", "offroad_{}")]
    drawn = _figure_names(curves)
    for fname, models in FIGURES.items():
        if fname in drawn:
            write_png(out / fname, line_panels(panels, {m: curves[m] for m in models if m in curves}, KS))
        else:  # this tool's own figure of an earlier run with other variants: it would contradict the report
            (out / fname).unlink(missing_ok=True)
    Ls = sorted(int(L) for L in heads)
    keys = [k for k, _ in TABLE2_ROWS]
    series = {label: {f"{k}_{L}": heads[L][k] for L in Ls for k in keys}}
    if all(L in PAPER_TABLE2["L"] for L in Ls):
        series["paper (nuScenes)"] = {f"{k}_{L}": PAPER_TABLE2[k][PAPER_TABLE2["L"].index(L)] for L in Ls for k in keys}
    img = line_panels([(f"{name} (m)" if k != "missrate_L_2" else name, f"{k}_{{}}") for k, name in TABLE2_ROWS],
                      series, Ls, xlabel="L")
    write_png(out / "heads.png", img)


def _write_report(out: Path, report: dict, md: str) -> None:
    """``ablation.json`` (Table II's L as strings, as JSON keys are) and ``ablation.md``."""
    as_json = {**report, "heads": {str(L): v for L, v in report["heads"].items()}}
    _atomic_write_bytes(out / "ablation.json", (json.dumps(as_json, indent=2) + "\n").encode())
    _atomic_write_bytes(out / "ablation.md", md.encode())
