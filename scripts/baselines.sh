#!/usr/bin/env bash
# Reproduce results/nuscenes: the paper's baselines on the nuscenes preset (32,186 / 8,560 / 9,041
# instances), Table I on test and on test_unseen (layouts never seen in training).
# About 2 hours on 2 idle CPU cores; pass a device to use a GPU: bash scripts/baselines.sh cuda
set -euo pipefail
cd "$(dirname "$0")/.."
DEVICE=${1:-cpu}
DATA=${DATA:-data/nuscenes}
RUNS=${RUNS:-runs/nuscenes}
EPOCHS=${EPOCHS:-8}
OUT=${OUT:-results/nuscenes}
bash scripts/setup.sh
.venv/bin/jam generate --preset nuscenes --out "$DATA"          # resumes; a finished dataset is kept
for m in mtp multipath covernet; do
  if [ ! -f "$RUNS/$m/best.pt" ]; then
    .venv/bin/jam train --data "$DATA" --model "$m" --set epochs="$EPOCHS" --out "$RUNS/$m" --device "$DEVICE"
  fi
done
.venv/bin/jam evaluate --data "$DATA" --split test --models cv,oracle,mtp,multipath,covernet --runs "$RUNS" \
  --device "$DEVICE" --out "$OUT"
.venv/bin/jam evaluate --data "$DATA" --split test_unseen --models cv,oracle,mtp,multipath,covernet \
  --runs "$RUNS" --device "$DEVICE" --out "$OUT/test_unseen"
for m in mtp multipath covernet; do cp "$RUNS/$m/metrics.jsonl" "$OUT/train_$m.jsonl"; done
