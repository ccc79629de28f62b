#!/usr/bin/env bash
# Reproduce results/rl.md: rule-based ego vs PPO vs PPO + MHA-JAM's forecasts on the unprotected left
# turn, 3 training seeds per PPO arm at equal frames (100k each), 100 evaluation episodes per policy.
# Needs a trained MHA-JAM (scripts/baselines.sh trains the baselines; jam train --model mha-jam).
# Many hours on 2 CPU cores (the feature arm collects ~15 frames/s there); pass a device to use a GPU.
set -euo pipefail
cd "$(dirname "$0")/.."
DEVICE=${1:-cpu}
PREDICTOR=${PREDICTOR:-runs/nuscenes/mha-jam}
FRAMES=${FRAMES:-100000}
bash scripts/setup.sh
.venv/bin/jam rl experiment --predictor "$PREDICTOR" --frames "$FRAMES" --seeds 0,1,2 --episodes 100 \
  --runs runs/rl --out results --set device="$DEVICE" --set predictor_device="$DEVICE"
