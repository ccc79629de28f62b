"""Set the seed-pooled ablation reports of several training budgets side by side: for each metric, every
variant's mean (and seed standard deviation) at each budget, the variants ranked at each budget, and
a figure of the means against the budget. Writes a PNG and a Markdown file.

    python scripts/ablation_budgets.py OUT.png OUT.md STEPS=SEEDS.json [STEPS=SEEDS.json ...] [--models A,B]

Each SEEDS.json is the pooled report of ``scripts/ablation_seeds.py``; STEPS is the optimizer steps
each of its runs was trained for. Every budget must hold the same metrics, and the same variants;
with ``--models``, every budget must hold those variants, and only they are compared (a longer
budget trained for a few variants only sets beside the shorter budgets' full sweeps).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from training.datagen import _atomic_write_bytes  # noqa: E402
from training.media import write_png  # noqa: E402
from training.plots import line_panels  # noqa: E402


def load(specs: list[str], models: list[str] | None = None) -> dict[int, dict]:
    """steps -> pooled report, from ``STEPS=PATH`` arguments; the budgets must match in variants and metrics.
    ``models``: compare only these variants (each budget must hold every one; the others are dropped
    from the reports returned, their rankings included)."""
    out: dict[int, dict] = {}
    for spec in specs:
        steps, sep, path = spec.partition("=")
        if not sep or not steps.strip().isdigit() or int(steps) < 1:
            raise SystemExit(f"ablation_budgets: {spec!r} is not STEPS=SEEDS.json (STEPS a positive integer)")
        if int(steps) in out:
            raise SystemExit(f"ablation_budgets: budget {int(steps)} is given twice")
        try:
            rep = json.loads(Path(path).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise SystemExit(f"ablation_budgets: cannot read {path!r}: {e}") from e
        if not isinstance(rep, dict) or not {"models", "metrics"} <= set(rep):
            raise SystemExit(f"ablation_budgets: {path!r} is not a report of scripts/ablation_seeds.py")
        if models is not None:
            missing = [m for m in models if m not in rep["models"]]
            if missing:
                raise SystemExit(f"ablation_budgets: {path!r} (budget {int(steps)}) has no variant "
                                 f"{', '.join(missing)}; it has {', '.join(rep['models'])}")
            rep = {**rep, "models": {m: rep["models"][m] for m in models},
                   "ranking": {k: [m for m in r if m in models] for k, r in rep.get("ranking", {}).items()}}
        out[int(steps)] = rep
    if not out:
        raise SystemExit("ablation_budgets: no budget given")
    first_steps, first = min(out.items())
    for steps, rep in out.items():
        for key in ("models", "metrics"):
            a, b = list(first[key]), list(rep[key])
            if sorted(a) != sorted(b):
                raise SystemExit(f"ablation_budgets: budget {steps} has {key} {', '.join(b)}; budget {first_steps} "
                                 f"has {', '.join(a)}")
    return dict(sorted(out.items()))


def markdown(budgets: dict[int, dict]) -> str:
    first = next(iter(budgets.values()))
    models, metrics = list(first["models"]), list(first["metrics"])
    lines = []
    for k in metrics:
        lines += [f"### {k}", "", "| variant | " + " | ".join(f"{s} steps" for s in budgets) + " |",
                  "|---|" + "---:|" * len(budgets)]
        best = {s: min(models, key=lambda m, r=r: r["models"][m][k]["mean"]) for s, r in budgets.items()}
        for m in models:
            cells = []
            for s, r in budgets.items():
                d = r["models"][m][k]
                cell = f"{d['mean']:.3f} ({d['sd']:.3f})"
                cells.append(f"**{cell}**" if best[s] == m else cell)
            lines.append(f"| {m} | " + " | ".join(cells) + " |")
        lines += [""] + [f"- ranked at {s} steps: " + ", ".join(r["ranking"][k]) for s, r in budgets.items()] + [""]
    seeds = {s: len(r["seeds"]) for s, r in budgets.items()}
    lines.append("Mean over seeds (seed standard deviation); seeds per budget: "
                 + ", ".join(f"{s} steps: {n}" for s, n in seeds.items()) + ". Bold: the best mean at that budget.")
    return "\n".join(lines) + "\n"


def figure(budgets: dict[int, dict]):
    first = next(iter(budgets.values()))
    series = {m: {f"{k}@{s}": r["models"][m][k]["mean"] for s, r in budgets.items() for k in first["metrics"]}
              for m in first["models"]}
    panels = [(k, f"{k}@{{}}") for k in first["metrics"]]
    # fitted y axes: the variants differ by a few percent of their level
    return line_panels(panels, series, list(budgets), panel_size=(300, 300), xlabel="training steps", from_zero=False)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("png", type=Path)
    ap.add_argument("md", type=Path)
    ap.add_argument("reports", nargs="+", help="STEPS=SEEDS.json")
    ap.add_argument("--models", help="comma-separated variants to compare (default: all, the same at every budget)")
    args = ap.parse_args()
    models = None
    if args.models is not None:
        models = [m.strip() for m in args.models.split(",") if m.strip()]
        if not models or len(set(models)) != len(models):
            raise SystemExit(f"ablation_budgets: --models {args.models!r} must name distinct variants")
    budgets = load(args.reports, models)
    md = markdown(budgets)
    write_png(args.png, figure(budgets))
    _atomic_write_bytes(args.md, md.encode())
    print(md, end="")


if __name__ == "__main__":
    main()
