"""Pool the Table I reports of one ablation trained with several seeds: for each variant and metric,
every seed's value, the mean and the sample standard deviation, and the variants ranked by mean;
and the first of ``--models`` head to head against each other one, on every Table I metric the
pooled rows all have (lower is better on each): on how many its mean over the seeds is lower
(and which it is not), on how many per seed, and per metric the paired difference (first minus
other, seed by seed: its mean and sd over the seeds, and at how many seeds the first is lower; in
the JSON for every Table I metric, in the Markdown for the pooled ones). Writes a Markdown table
and a JSON file.

    python scripts/ablation_seeds.py OUT.md OUT.json SEED=REPORT.json [SEED=REPORT.json ...] \
        [--models mha-jam,mha-m,mha-sam,mha-jah]

Each REPORT.json is a ``table1.json`` of ``jam evaluate`` or the ``ablation.json`` of ``jam ablate``
(its ``table1``); one seed may come in several reports (its variants evaluated apart), but two
different rows of one variant for one seed are an error.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from training.datagen import _atomic_write_bytes  # noqa: E402

METRICS = ("minADE_1", "minADE_5", "minADE_10", "missrate_5_2", "offroad_rate")
#: the head-to-head counts run over these (Table I's 11), as far as every pooled row has them
TABLE1 = ("minADE_1", "minADE_5", "minADE_10", "minADE_15", "minFDE_1", "minFDE_5", "minFDE_10", "minFDE_15",
          "missrate_5_2", "missrate_10_2", "offroad_rate")


def load(specs: list[str]) -> dict[int, dict[str, dict[str, float]]]:
    """seed -> variant -> metrics, from ``SEED=PATH`` arguments."""
    seeds: dict[int, dict[str, dict[str, float]]] = {}
    for spec in specs:
        seed, sep, path = spec.partition("=")
        if not sep or not seed.strip().isdigit():
            raise SystemExit(f"ablation_seeds: {spec!r} is not SEED=REPORT.json")
        try:
            rep = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise SystemExit(f"ablation_seeds: cannot read {path!r}: {e}") from e
        table = rep.get("table1", rep)
        got = seeds.setdefault(int(seed), {})
        for name, metrics in table.items():
            missing = [k for k in METRICS if k not in metrics]
            if missing:
                raise SystemExit(f"ablation_seeds: {path!r}: row {name!r} has no {', '.join(missing)}")
            if name in got and got[name] != metrics:  # the same row twice (cv in each report) is fine
                raise SystemExit(f"ablation_seeds: seed {seed} has two different {name!r} rows ({path})")
            got[name] = metrics
    return seeds


def pool(seeds: dict[int, dict[str, dict[str, float]]], models: list[str]) -> dict:
    out: dict = {"seeds": sorted(seeds), "metrics": list(METRICS), "models": {}, "ranking": {}}
    for m in models:
        have = [s for s in sorted(seeds) if m in seeds[s]]
        if len(have) < 2:
            raise SystemExit(f"ablation_seeds: {m!r} is in {len(have)} seed(s); pooling needs 2 or more")
        out["models"][m] = {k: {"per_seed": {str(s): seeds[s][m][k] for s in have},
                                "mean": statistics.mean(seeds[s][m][k] for s in have),
                                "sd": statistics.stdev(seeds[s][m][k] for s in have)} for k in METRICS}
    for k in METRICS:
        out["ranking"][k] = sorted(models, key=lambda m: out["models"][m][k]["mean"])
    out["head_to_head"] = head_to_head(seeds, models)
    return out


def head_to_head(seeds: dict[int, dict[str, dict[str, float]]], models: list[str]) -> dict:
    """``models[0]`` against each other model: over the seeds both have, on every :data:`TABLE1`
    metric all their rows have, the metrics where its mean is lower ("wins", and "not": the rest),
    per seed how many it wins there, and per metric the paired difference ``models[0] - other``
    ("paired": the mean and sd of the per-seed differences, "lower_at", the number of seeds where
    ``models[0]`` is lower, and "n", the number of seeds compared): seed-to-seed noise common to
    both cancels there, so a difference of one sign at every seed can stand out where the two
    means' sds overlap."""
    first, out = models[0], {"model": models[0], "against": {}}
    for other in models[1:]:
        have = [s for s in sorted(seeds) if first in seeds[s] and other in seeds[s]]
        if len(have) < 2:
            raise SystemExit(f"ablation_seeds: {first!r} and {other!r} share {len(have)} seed(s); "
                             "comparing them needs 2 or more")
        rows = [seeds[s][m] for s in have for m in (first, other)]
        ks = [k for k in TABLE1 if all(k in r for r in rows)]
        mean = {m: {k: statistics.mean(seeds[s][m][k] for s in have) for k in ks} for m in (first, other)}
        out["against"][other] = {
            "seeds": have, "metrics": ks, "wins": sum(mean[first][k] < mean[other][k] for k in ks),
            "not": [k for k in ks if not mean[first][k] < mean[other][k]],
            "wins_per_seed": {str(s): sum(seeds[s][first][k] < seeds[s][other][k] for k in ks) for s in have},
            "paired": {k: paired([seeds[s][first][k] - seeds[s][other][k] for s in have]) for k in ks}}
    return out


def paired(diffs: list[float]) -> dict:
    """The per-seed differences' mean, sample sd and how many are below zero."""
    return {"mean": statistics.mean(diffs), "sd": statistics.stdev(diffs), "lower_at": sum(d < 0 for d in diffs),
            "n": len(diffs)}


def markdown(p: dict) -> str:
    lines = ["| variant | seeds | " + " | ".join(p["metrics"]) + " |", "|---|---:|" + "---|" * len(p["metrics"])]
    for m, d in p["models"].items():
        cells = []
        for k in p["metrics"]:
            vals = " / ".join(f"{v:.2f}" for v in d[k]["per_seed"].values())
            cells.append(f"{vals} (mean {d[k]['mean']:.2f}, sd {d[k]['sd']:.2f})")
        n = len(next(iter(d.values()))["per_seed"])
        lines.append(f"| {m} | {n} | " + " | ".join(cells) + " |")
    have = {tuple(next(iter(d.values()))["per_seed"]) for d in p["models"].values()}
    # a mean over other seeds is not comparable at the seeds' spread: say so where the sets differ
    own = " (each over its own seeds, which differ: see the seeds column)" if len(have) > 1 else ""
    lines += ["", f"Ranked by mean{own}, best first:", ""]
    lines += [f"- {k}: " + ", ".join(r) for k, r in p["ranking"].items()]
    h = p["head_to_head"]
    if h["against"]:
        lines += ["", f"{h['model']} head to head (lower is better on every metric):", "",
                  f"| {h['model']} against | better on the means | per seed |", "|---|---|---|"]
        for other, d in h["against"].items():
            lost = f" (not {', '.join(d['not'])})" if d["not"] else ""
            per = ", ".join(f"{v}" for v in d["wins_per_seed"].values())
            lines.append(f"| {other} | {d['wins']} of {len(d['metrics'])}{lost} | {per} |")
        ks = [k for k in p["metrics"] if all(k in d["paired"] for d in h["against"].values())]
        lines += ["", f"{h['model']} minus each, seed by seed: mean (sd) of the differences; at how many seeds "
                  f"{h['model']} is lower:", "", f"| {h['model']} minus | " + " | ".join(ks) + " |",
                  "|---|" + "---|" * len(ks)]
        for other, d in h["against"].items():
            cells = [f"{d['paired'][k]['mean']:+.3f} ({d['paired'][k]['sd']:.3f}); "
                     f"{d['paired'][k]['lower_at']} of {d['paired'][k]['n']}" for k in ks]
            lines.append(f"| {other} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("md", type=Path)
    ap.add_argument("json", type=Path)
    ap.add_argument("reports", nargs="+", help="SEED=REPORT.json")
    ap.add_argument("--models", default="mha-jam,mha-m,mha-sam,mha-jah")
    args = ap.parse_args()
    p = pool(load(args.reports), [m for m in args.models.split(",") if m])
    md = markdown(p)
    _atomic_write_bytes(args.json, (json.dumps(p, indent=2) + "\n").encode())
    _atomic_write_bytes(args.md, md.encode())
    print(md, end="")


if __name__ == "__main__":
    main()
