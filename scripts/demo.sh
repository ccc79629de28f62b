#!/usr/bin/env bash
# Quick start, command 1: set up, then run the main job on built-in defaults, 5-11 minutes on
# 2 CPU cores: simulate an episode (and report its traffic), generate the `default` prediction
# dataset from rollouts, train MHA-JAM and the paper's learned baselines briefly (`quick` config),
# evaluate them with the physics baselines, and draw MHA-JAM's attention: Table I, the metrics-vs-k
# figure and the attention figures land in results/demo/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT=${1:-results/demo}
DATA=${DATA:-data/default}
RUNS="$OUT/runs"
.venv/bin/jam simulate --random-layout --seed 0 --seconds 30 --out "$OUT/episode.mp4" --picture "$OUT/episode.png" \
  --traffic-json "$OUT/traffic.json"
.venv/bin/jam generate --preset default --out "$DATA"
for m in mha-jam mtp multipath covernet; do
  rm -rf "${RUNS:?}/$m"
  .venv/bin/jam train --data "$DATA" --model "$m" --config quick --out "$RUNS/$m"
done
.venv/bin/jam evaluate --data "$DATA" --split test --models cv,oracle,mha-jam,mtp,multipath,covernet --runs "$RUNS" \
  --out "$OUT"
.venv/bin/jam visualize --run "$RUNS/mha-jam" --data "$DATA" --out "$OUT/attention" --max-instances 500
echo "wrote $OUT: episode.mp4, episode.png, traffic.json, table1.md, table1.json, metrics_vs_k.png, attention/ (runs in $RUNS)"
