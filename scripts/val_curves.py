"""Draw the validation curves of several training runs: each run's ``metrics.jsonl`` (one line per
epoch, as ``jam train`` writes it), a metric per panel against the epoch, the runs of one name (its
seeds) in one colour. Writes a PNG.

    python scripts/val_curves.py OUT.png NAME=RUN[,RUN...] [NAME=RUN[,RUN...] ...] \
        [--metrics minADE_5,minADE_1]

Each RUN is a run folder (its ``metrics.jsonl``) or a ``metrics.jsonl``-style file itself (the
``train_*.jsonl`` copies under ``results/``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from training.media import write_png  # noqa: E402
from training.plots import curve_panels  # noqa: E402


def _number(x) -> bool:
    """A JSON number that fits a float (not a bool; NaN and infinities are allowed, and the plot skips them)."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return False
    try:
        float(x)
    except OverflowError:
        return False
    return True


def read_log(path: Path, metrics: list[str]) -> tuple[list[float], list[list[float]]]:
    """(epochs, [values per metric]) of one run's log; every line must hold ``epoch`` and each metric."""
    path = path / "metrics.jsonl" if path.is_dir() else path
    try:
        text = path.read_text()
    except OSError as e:
        raise SystemExit(f"val_curves: cannot read {path} ({e.strerror or e})") from e
    except UnicodeDecodeError as e:
        raise SystemExit(f"val_curves: {path} is not text ({e.reason} at byte {e.start})") from e
    epochs: list[float] = []
    values: list[list[float]] = [[] for _ in metrics]
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            raise SystemExit(f"val_curves: {path} line {n} is not JSON ({e.msg})") from e
        if not isinstance(row, dict):
            raise SystemExit(f"val_curves: {path} line {n} is not a JSON object (one epoch's metrics)")
        missing = [k for k in ("epoch", *metrics) if not _number(row.get(k))]
        if missing:
            raise SystemExit(f"val_curves: {path} line {n} has no number for {', '.join(missing)}")
        epochs.append(float(row["epoch"]))
        for v, k in zip(values, metrics, strict=True):
            v.append(float(row[k]))  # curve_panels skips non-finite values
    if not epochs:
        raise SystemExit(f"val_curves: {path} holds no epoch")
    return epochs, values


def parse(specs: list[str]) -> dict[str, list[Path]]:
    """NAME -> run paths, from ``NAME=RUN[,RUN...]`` arguments (each name once)."""
    runs: dict[str, list[Path]] = {}
    for spec in specs:
        name, sep, paths = spec.partition("=")
        if not sep or not name.strip() or not paths.strip():
            raise SystemExit(f"val_curves: {spec!r} is not NAME=RUN[,RUN...]")
        if name in runs:
            raise SystemExit(f"val_curves: {name!r} is given twice (list its runs in one NAME=RUN,RUN)")
        runs[name] = [Path(p) for p in paths.split(",") if p]
        if not runs[name]:
            raise SystemExit(f"val_curves: {spec!r} is not NAME=RUN[,RUN...] (it names no run)")
    return runs


def figure(runs: dict[str, list[Path]], metrics: list[str]):
    curves = {name: [read_log(p, metrics) for p in paths] for name, paths in runs.items()}
    return curve_panels([f"validation {m}" for m in metrics], curves, xlabel="epoch", from_zero=False)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("png", type=Path)
    ap.add_argument("runs", nargs="+", help="NAME=RUN[,RUN...]")
    ap.add_argument("--metrics", default="minADE_5,minADE_1", help="comma-separated keys of the logs")
    args = ap.parse_args(argv)
    metrics = [m for m in args.metrics.split(",") if m]
    if not metrics:
        raise SystemExit("val_curves: --metrics names no metric")
    if args.png.suffix.lower() != ".png":
        raise SystemExit(f"val_curves: the output {str(args.png)!r} must end in .png")
    img = figure(parse(args.runs), metrics)
    write_png(args.png, img)
    print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
