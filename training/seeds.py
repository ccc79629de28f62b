"""Pooling the Table I rows of one ablation trained at several seeds (``jam ablate --seeds`` and
``scripts/ablation_seeds.py``): for each variant and metric, every seed's value, the mean and the
sample standard deviation, and the variants ranked by mean; and the first model head to head
against each other one, on every Table I metric the pooled rows all have (lower is better on each):
on how many its mean over the seeds is lower (and which it is not), on how many per seed, and per
metric the paired difference (first minus other, seed by seed: its mean and sd over the seeds, and
at how many seeds the first is lower).

At one seed the variants of an ablation see the training data in the same order (the loader's
shuffle follows the seed), so noise they share cancels in the paired difference, and a difference
of one sign at every seed can stand out where the two means' sds overlap.
"""

from __future__ import annotations

import statistics

__all__ = ["METRICS", "TABLE1", "pool", "summary", "head_to_head", "paired", "markdown"]

#: the metrics pooled per variant (mean, sd, ranking)
METRICS = ("minADE_1", "minADE_5", "minADE_10", "missrate_5_2", "offroad_rate")
#: the head-to-head counts run over these (Table I's 11), as far as every pooled row has them
TABLE1 = ("minADE_1", "minADE_5", "minADE_10", "minADE_15", "minFDE_1", "minFDE_5", "minFDE_10", "minFDE_15",
          "missrate_5_2", "missrate_10_2", "offroad_rate")


def pool(seeds: dict[int, dict[str, dict[str, float]]], models: list[str]) -> dict:
    """``seeds``: seed -> variant -> Table I metrics. Each of ``models`` must be in 2 seeds or more
    and have every :data:`METRICS` metric; ``models[0]`` is the one set head to head against the rest."""
    if not models:
        raise ValueError("pool: no model given")
    if len(set(models)) != len(models):
        raise ValueError(f"pool: a model is named twice in {models}")
    out: dict = {"seeds": sorted(seeds), "metrics": list(METRICS), "models": {}, "ranking": {}}
    for m in models:
        have = [s for s in sorted(seeds) if m in seeds[s]]
        if len(have) < 2:
            raise ValueError(f"{m!r} is in {len(have)} seed(s); pooling needs 2 or more")
        for s in have:
            missing = [k for k in METRICS if k not in seeds[s][m]]
            if missing:
                raise ValueError(f"{m!r} at seed {s} has no {', '.join(missing)}")
        out["models"][m] = {k: summary({s: seeds[s][m][k] for s in have}) for k in METRICS}
    for k in METRICS:
        out["ranking"][k] = sorted(models, key=lambda m: out["models"][m][k]["mean"])
    out["head_to_head"] = head_to_head(seeds, models)
    return out


def summary(per_seed: dict[int, float]) -> dict:
    """One metric over the seeds: ``per_seed`` (keyed by the seed as a string, as in JSON), ``mean``
    and the sample ``sd`` (2 seeds or more)."""
    vals = list(per_seed.values())
    return {"per_seed": {str(s): v for s, v in per_seed.items()}, "mean": statistics.mean(vals),
            "sd": statistics.stdev(vals)}


def head_to_head(seeds: dict[int, dict[str, dict[str, float]]], models: list[str]) -> dict:
    """``models[0]`` against each other model: over the seeds both have, on every :data:`TABLE1`
    metric all their rows have, the metrics where its mean is lower ("wins", and "not": the rest),
    per seed how many it wins there, and per metric the paired difference ``models[0] - other``
    ("paired": the mean and sd of the per-seed differences, "lower_at", the number of seeds where
    ``models[0]`` is lower, and "n", the number of seeds compared)."""
    first, out = models[0], {"model": models[0], "against": {}}
    for other in models[1:]:
        have = [s for s in sorted(seeds) if first in seeds[s] and other in seeds[s]]
        if len(have) < 2:
            raise ValueError(f"{first!r} and {other!r} share {len(have)} seed(s); comparing them needs 2 or more")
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
    """The pooled table (each seed's value, mean and sd per metric), the ranking by mean, and the head
    to head: wins on the means and per seed, and the paired differences on the pooled metrics."""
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
