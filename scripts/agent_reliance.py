"""How much each model relies on the surrounding agents: its Table I metrics on one split as given,
and again with every surrounding agent removed from its input (:func:`training.dataset.drop_agents`:
the neighbours' tracks, so the social tensor is empty, and the raster's vehicle and pedestrian
layers; the target's history and box, the static scene and the signals stay). A model that ignores
the agents scores the same both ways, so the change is what the agents are worth to it.
``--remove tracks`` or ``--remove raster`` removes the agents from one of the two routes only.

    python scripts/agent_reliance.py --data DIR --models RUN[,RUN...] --out OUT [--split test] \
        [--remove all|tracks|raster] [--max-instances N] [--workers 2]

Writes into OUT the two ``jam evaluate`` reports (``as_given/``, ``without_agents/``) and
``agent_reliance.md`` / ``agent_reliance.json`` (per model and metric: both values and the change).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from training.datagen import _atomic_write_bytes  # noqa: E402
from training.dataset import PredictionDataset, drop_agents  # noqa: E402
from training.evaluate import TABLE1_METRICS, evaluate  # noqa: E402

#: the columns of the Markdown table (the JSON has all of Table I's)
SHOWN = ("minADE_1", "minADE_5", "minADE_10", "minFDE_1", "missrate_5_2", "offroad_rate")
#: --remove: which of drop_agents' routes are emptied
REMOVALS = {"all": {"tracks": True, "raster": True}, "tracks": {"tracks": True, "raster": False},
            "raster": {"tracks": False, "raster": True}}


def reliance(data: str | Path, models: list[str], out: str | Path, *, split: str = "test", max_instances: int = 0,
             workers: int = 2, progress: bool = True, remove: str = "all", **evaluate_kw) -> dict:
    """Evaluate ``models`` with and without the agents (``remove``: a key of :data:`REMOVALS`) and
    write the comparison; returns it."""
    if remove not in REMOVALS:
        raise ValueError(f"agent_reliance: --remove must be one of {', '.join(REMOVALS)}, got {remove!r}")
    out = Path(out)
    kw = dict(split=split, max_instances=max_instances, workers=workers, progress=progress, **evaluate_kw)
    given = evaluate(data, models, out / "as_given", **kw)
    transform = drop_agents
    if remove != "all":
        def transform(batch):
            return drop_agents(batch, **REMOVALS[remove])

        # the reports name the route that was emptied
        transform.__name__ = f"drop_agents({', '.join(f'{k}={v}' for k, v in REMOVALS[remove].items())})"
    without = evaluate(data, models, out / "without_agents", batch_transform=transform, **kw)
    ds = PredictionDataset(data, split, with_raster=False, verify=False)
    n = given["instances"]
    with_neighbours = float((ds.inst["nb_cls"][:n] >= 0).any(1).mean())
    table = {name: {k: {"as_given": row[k], "without_agents": without["table1"][name][k],
                        "change": without["table1"][name][k] - row[k]} for k in TABLE1_METRICS}
             for name, row in given["table1"].items()}
    rep = {"split": split, "instances": n, "dataset": str(Path(data)), "removed": remove,
           "instances_with_a_neighbour": with_neighbours, "table": table}
    _atomic_write_bytes(out / "agent_reliance.json", (json.dumps(rep, indent=2) + "\n").encode())
    _atomic_write_bytes(out / "agent_reliance.md", markdown(rep).encode())
    return rep


def markdown(rep: dict) -> str:
    lines = [f"# Agent reliance: {rep['split']} split ({rep['instances']} instances, "
             f"{100 * rep['instances_with_a_neighbour']:.1f}% with at least one surrounding agent)", "",
             "Each cell: as given -> without the surrounding agents (change). Lower is better for every "
             "metric, so a positive change is what the agents were worth. Removed: "
             + {"all": "the neighbours' tracks and the raster's agent layers",
                "tracks": "the neighbours' tracks only (the raster still draws the agents)",
                "raster": "the raster's agent layers only (the neighbours' tracks stay)"}[rep.get("removed", "all")]
             + ".", "",
             "| model | " + " | ".join(SHOWN) + " |", "|---|" + "---|" * len(SHOWN)]
    for name, row in rep["table"].items():
        cells = [f"{row[k]['as_given']:.3f} -> {row[k]['without_agents']:.3f} ({row[k]['change']:+.3f})"
                 for k in SHOWN]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    same = [name for name, row in rep["table"].items() if all(np.isclose(v["change"], 0.0, atol=1e-9)
                                                               for v in row.values())]
    lines += ["", "Unchanged on every metric (the model reads no agent): " + (", ".join(same) if same else "none")]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--models", required=True, help="comma-separated: cv, oracle, run folders")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--split", default="test")
    ap.add_argument("--remove", choices=tuple(REMOVALS), default="all",
                    help="the agents' routes to empty: tracks and raster (all), or one of them")
    ap.add_argument("--max-instances", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args()
    try:
        rep = reliance(args.data, args.models.split(","), args.out, split=args.split,
                       max_instances=args.max_instances, workers=args.workers, progress=not args.quiet,
                       remove=args.remove)
    except (ValueError, OSError) as e:
        raise SystemExit(f"agent_reliance: {e}") from e
    print(markdown(rep), end="")


if __name__ == "__main__":
    main()
