"""Pool the Table I reports of one ablation trained with several seeds (:mod:`training.seeds`, which
``jam ablate --seeds`` runs too): for each variant and metric, every seed's value, the mean and the
sample standard deviation, and the variants ranked by mean; and the first of ``--models`` head to
head against each other one, on every Table I metric the pooled rows all have (lower is better on
each): on how many its mean over the seeds is lower (and which it is not), on how many per seed,
and per metric the paired difference (first minus other, seed by seed: its mean and sd over the
seeds, and at how many seeds the first is lower; in the JSON for every Table I metric, in the
Markdown for the pooled ones). Writes a Markdown table and a JSON file.

    python scripts/ablation_seeds.py OUT.md OUT.json SEED=REPORT.json [SEED=REPORT.json ...] \
        [--models mha-jam,mha-m,mha-sam,mha-jah]

Each REPORT.json is a ``table1.json`` of ``jam evaluate`` or the ``ablation.json`` of ``jam ablate``
(its ``table1``); one seed may come in several reports (its variants evaluated apart), but two
different rows of one variant for one seed are an error.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from training.datagen import _atomic_write_bytes  # noqa: E402
from training.seeds import METRICS, TABLE1, head_to_head, markdown, paired  # noqa: E402,F401 (this script's API)
from training.seeds import pool as _pool  # noqa: E402


def pool(seeds: dict[int, dict[str, dict[str, float]]], models: list[str]) -> dict:
    """:func:`training.seeds.pool`, its errors as this script's."""
    try:
        return _pool(seeds, models)
    except ValueError as e:
        raise SystemExit(f"ablation_seeds: {e}") from e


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
