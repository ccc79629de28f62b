#!/usr/bin/env bash
# Quick start, command 1: set up, then run the main job on built-in defaults.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT=${1:-results/demo}
.venv/bin/jam simulate --random-layout --seed 0 --seconds 30 --out "$OUT/episode.mp4" --picture "$OUT/episode.png"
echo "wrote $OUT/episode.mp4 and $OUT/episode.png"
