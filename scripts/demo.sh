#!/usr/bin/env bash
# Quick start, command 1: set up, then run the main job on built-in defaults, about 10 minutes on
# 2 CPU cores: simulate an episode, generate the `default` prediction dataset from rollouts, train the
# paper's learned baselines briefly (`quick` config), and evaluate them with the physics baselines:
# Table I and the metrics-vs-k figure land in results/demo/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT=${1:-results/demo}
DATA=${DATA:-data/default}
RUNS="$OUT/runs"
.venv/bin/jam simulate --random-layout --seed 0 --seconds 30 --out "$OUT/episode.mp4" --picture "$OUT/episode.png"
.venv/bin/jam generate --preset default --out "$DATA"
for m in mtp multipath covernet; do
  rm -rf "$RUNS/$m"
  .venv/bin/jam train --data "$DATA" --model "$m" --config quick --out "$RUNS/$m"
done
.venv/bin/jam evaluate --data "$DATA" --split test --models cv,oracle,mtp,multipath,covernet --runs "$RUNS" --out "$OUT"
echo "wrote $OUT: episode.mp4, episode.png, table1.md, table1.json, metrics_vs_k.png (runs in $RUNS)"
