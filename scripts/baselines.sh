#!/usr/bin/env bash
# Reproduce results/nuscenes: MHA-JAM and the paper's baselines on the nuscenes preset (32,186 / 8,560 / 9,041
# instances), Table I on test and on test_unseen (layouts never seen in training).
# About 31 hours on 2 idle CPU cores (each MHA-JAM ~1 hour, ~45 min with the mlp decoder; the 12-epoch pair
# ~1.5 hours, the 20-epoch default MHA-JAM ~1 hour, MHA-JAM (off-road) ~1.3 hours, MTP ~25 min: it stops early; the
# two scaled 20-epoch runs ~1 hour each, their classifier refits a few minutes each, the classifier-norm runs ~1, ~1.3,
# ~1.1, ~0.6-1.1 and ~1 hours, the twenty paper's-map 20-epoch runs ~45 min each);
# pass a device to use a GPU: bash scripts/baselines.sh cuda
set -euo pipefail
cd "$(dirname "$0")/.."
DEVICE=${1:-cpu}
DATA=${DATA:-data/nuscenes}
RUNS=${RUNS:-runs/nuscenes}
EPOCHS=${EPOCHS:-8}
OUT=${OUT:-results/nuscenes}
# float32 by default, as the committed runs most likely trained (their machines measured bf16 slower, so bf16=auto
# meant float32); BF16=auto lets each machine choose (bf16 autocast where it is faster: CUDA, AMX, avx512_bf16),
# at other rounding than the committed results: e.g. BF16=auto bash scripts/baselines.sh cuda
BF16=${BF16:-false}
bash scripts/setup.sh
.venv/bin/jam generate --preset nuscenes --out "$DATA"          # resumes; a finished dataset is kept
# train RUN (a folder under $RUNS) as MODEL with the given options unless it has finished
train_once() {
  local run=$1 model=$2
  shift 2
  if [ ! -f "$RUNS/$run/best.pt" ]; then
    .venv/bin/jam train --data "$DATA" --set bf16="$BF16" --model "$model" "$@" --out "$RUNS/$run" --device "$DEVICE"
  fi
}
for m in mha-jam mha-jam-offroad mtp multipath covernet; do train_once "$m" "$m" --set epochs="$EPOCHS"; done
# MHA-JAM and MHA-JAM (off-road) with the mlp decoder instead of the paper's LSTM (model.decoder)
for m in mha-jam mha-jam-offroad; do
  train_once "$m-mlp" "$m" --set epochs="$EPOCHS" --set model.decoder=mlp --set model.decoder_hidden=256
done
# 12 epochs: MHA-JAM (off-road, mlp decoder) and MTP at equal budget (results/nuscenes/epochs12)
train_once mha-jam-offroad-mlp-12 mha-jam-offroad --set epochs=12 --set model.decoder=mlp --set model.decoder_hidden=256
train_once mtp-12 mtp --set epochs=12
# the default training config as it stands (20 epochs, cosine, patience 5): the paper's MHA-JAM (results/nuscenes/default20)
# MHA-JAM (off-road) (results/nuscenes/default20/offroad) and MTP at that equal budget (results/nuscenes/default20/mtp)
for m in mha-jam mha-jam-offroad mtp; do train_once "$m-default" "$m"; done
# train RUN as MODEL with the given --set options unless it has finished (train_once), then refit its mode
# classifier on the frozen model into RUN-refit unless that has finished
train_and_refit() {
  train_once "$@"
  if [ ! -f "$RUNS/$1-refit/best.pt" ]; then
    .venv/bin/jam refit-classifier --run "$RUNS/$1" --data "$DATA" --out "$RUNS/$1-refit" --device "$DEVICE"
  fi
}
SCALED=(--set 'model.state_scale=[10,10,5,1,0.2]')
for m in mha-jam mha-jam-offroad; do
  # the default config with the encoder's states scaled (results/nuscenes/default20-scaled, refit/offroad), each
  # run's classifier refit (results/nuscenes/refit)
  train_and_refit "$m-scaled" "$m" "${SCALED[@]}"
  # the same with the classifier's input standardised (results/nuscenes/classifier-norm, classifier-norm/offroad)
  train_and_refit "$m-scaled-bn" "$m" "${SCALED[@]}" --set model.classifier_norm=batch
done
# MHA-JAM (off-road) with lambda_or = 0.5, the same way (results/nuscenes/classifier-norm/offroad-lambda05)
train_and_refit or05 mha-jam-offroad "${SCALED[@]}" --set model.classifier_norm=batch --set model.offroad_weight=0.5
# and its second seed (classifier-norm/offroad-lambda05/seed1)
train_and_refit or05-s1 mha-jam-offroad "${SCALED[@]}" --set model.classifier_norm=batch --set model.offroad_weight=0.5 \
  --set seed=1
# refit RUN's classifier to name the mode of least average displacement into RUN-refit-ade unless that has finished
refit_ade() {
  if [ ! -f "$RUNS/$1-refit-ade/best.pt" ]; then
    .venv/bin/jam refit-classifier --run "$RUNS/$1" --data "$DATA" --out "$RUNS/$1-refit-ade" --target ade --device "$DEVICE"
  fi
}
# seed 1's classifier refit that way (classifier-norm/offroad-lambda05/seed1-rerun, which came from a second training of
# this command on another machine: training is not reproducible across CPUs)
refit_ade or05-s1
# a third seed, refit both ways (classifier-norm/offroad-lambda05/seed2)
train_and_refit or05-s2 mha-jam-offroad "${SCALED[@]}" --set model.classifier_norm=batch --set model.offroad_weight=0.5 \
  --set seed=2
refit_ade or05-s2
# seed 0's classifier refit that way too (classifier-norm/offroad-lambda05/seed0-rerun: the or05 command trained again)
refit_ade or05
# the paper's map (model.map_layers=scene) at the default config's full 20 epochs, patience off, each run's best epoch
# on the first 1,280 val instances (results/nuscenes/ablation-20epochs-scene-scaled-bn: the four variants, and
# MHA-JAM (off-road) with lambda_or = 0.5 in offroad/)
SCENE=("${SCALED[@]}" --set model.classifier_norm=batch --set model.map_layers=scene --set max_val_batches=40 \
  --set patience=0)
for m in mha-jam mha-m mha-sam mha-jah; do train_once "scene-$m" "$m" "${SCENE[@]}"; done
train_once scene-or05 mha-jam-offroad "${SCENE[@]}" --set model.offroad_weight=0.5
refit_ade scene-or05
# their further seeds (seed1/, seed2/: runs scene-VARIANT-sN; seed 0's are scene-VARIANT)
SEEDS20=(0 1 2)
seed_suffix() { if [ "$1" = 0 ]; then echo ""; else echo "-s$1"; fi; }
for seed in "${SEEDS20[@]:1}"; do
  for m in mha-jam mha-m mha-sam mha-jah; do train_once "scene-$m-s$seed" "$m" "${SCENE[@]}" --set seed="$seed"; done
done
# MHA-JAM (off-road) at the class's own lambda_or = 1, seed 0 (offroad/lambda1/; the two weights compared on val in
# offroad/val/)
train_once scene-or1 mha-jam-offroad "${SCENE[@]}"
# a fourth seed of MHA-JAM and MHA-SAM only, the pair three seeds do not separate (seed3/; the two pooled over seeds 0-3
# in seeds4-jam-sam*)
for m in mha-jam mha-sam; do train_once "scene-$m-s3" "$m" "${SCENE[@]}" --set seed=3; done
# MHA-JAM (off-road) at lambda_or = 0.5, seed 1 (offroad/seed1/), and at 0.7, seed 0 (offroad/lambda07/, with its val
# row beside offroad/val/'s two weights)
train_once scene-or05-s1 mha-jam-offroad "${SCENE[@]}" --set model.offroad_weight=0.5 --set seed=1
train_once scene-or07 mha-jam-offroad "${SCENE[@]}" --set model.offroad_weight=0.7
# and at lambda_or = 0.5, seeds 2 and 3, each also with its classifier refit to --target ade (offroad/seed2/,
# offroad/seed3/; the four seeds pooled in offroad/seeds*)
for seed in 2 3; do
  train_once "scene-or05-s$seed" mha-jam-offroad "${SCENE[@]}" --set model.offroad_weight=0.5 --set seed="$seed"
  refit_ade "scene-or05-s$seed"
done
# and at lambda_or = 0.6, seeds 0 and 1 (offroad/lambda06/seed0/, seed1/)
for seed in 0 1; do
  train_once "scene-or06-s$seed" mha-jam-offroad "${SCENE[@]}" --set model.offroad_weight=0.6 --set seed="$seed"
done
MODELS=cv,oracle,mha-jam,mha-jam-offroad,mha-jam-mlp,mha-jam-offroad-mlp,mtp,multipath,covernet
.venv/bin/jam evaluate --data "$DATA" --split test --models "$MODELS" \
  --runs "$RUNS" --device "$DEVICE" --out "$OUT"
.venv/bin/jam evaluate --data "$DATA" --split test_unseen --models "$MODELS" \
  --runs "$RUNS" --device "$DEVICE" --out "$OUT/test_unseen"
# further evaluations of the same instances: OUTDIR MODELS, on test and test_unseen
eval_both() {
  .venv/bin/jam evaluate --data "$DATA" --split test --models "$2" --device "$DEVICE" --out "$1"
  .venv/bin/jam evaluate --data "$DATA" --split test_unseen --models "$2" --device "$DEVICE" --out "$1/test_unseen"
}
eval_both "$OUT/epochs12" "cv,$RUNS/mha-jam-offroad-mlp-12,$RUNS/mtp-12"
eval_both "$OUT/default20" "cv,$RUNS/mha-jam-default,$RUNS/mha-jam-offroad-mlp-12,$RUNS/mtp-12"
eval_both "$OUT/default20/offroad" "cv,$RUNS/mha-jam-offroad-default"
eval_both "$OUT/default20/mtp" "cv,$RUNS/mtp-default"
eval_both "$OUT/default20-scaled" "cv,$RUNS/mha-jam-scaled"
eval_both "$OUT/refit" "cv,$RUNS/mha-jam-scaled-refit"
eval_both "$OUT/refit/offroad" "cv,$RUNS/mha-jam-offroad-scaled,$RUNS/mha-jam-offroad-scaled-refit"
eval_both "$OUT/classifier-norm" "cv,$RUNS/mha-jam-scaled-bn,$RUNS/mha-jam-scaled-bn-refit"
eval_both "$OUT/classifier-norm/offroad" "cv,$RUNS/mha-jam-offroad-scaled-bn,$RUNS/mha-jam-offroad-scaled-bn-refit"
eval_both "$OUT/classifier-norm/offroad-lambda05" "cv,$RUNS/or05,$RUNS/or05-refit"
eval_both "$OUT/classifier-norm/offroad-lambda05/seed1" "cv,$RUNS/or05-s1,$RUNS/or05-s1-refit"
eval_both "$OUT/classifier-norm/offroad-lambda05/seed1-rerun" "cv,$RUNS/or05-s1,$RUNS/or05-s1-refit,$RUNS/or05-s1-refit-ade"
eval_both "$OUT/classifier-norm/offroad-lambda05/seed2" "cv,$RUNS/or05-s2,$RUNS/or05-s2-refit,$RUNS/or05-s2-refit-ade"
eval_both "$OUT/classifier-norm/offroad-lambda05/seed0-rerun" "cv,$RUNS/or05,$RUNS/or05-refit,$RUNS/or05-refit-ade"
cp "$RUNS/mha-jam-default/metrics.jsonl" "$OUT/default20/train_mha-jam.jsonl"
cp "$RUNS/mha-jam-offroad-default/metrics.jsonl" "$OUT/default20/train_mha-jam-offroad.jsonl"
cp "$RUNS/mtp-default/metrics.jsonl" "$OUT/default20/train_mtp.jsonl"
cp "$RUNS/mha-jam-offroad-mlp-12/metrics.jsonl" "$OUT/epochs12/train_mha-jam-offroad-mlp.jsonl"
cp "$RUNS/mtp-12/metrics.jsonl" "$OUT/epochs12/train_mtp.jsonl"
# the classifier-norm pages' training logs and refit summaries
for pair in "mha-jam-scaled-bn:classifier-norm:mha-jam" "mha-jam-offroad-scaled-bn:classifier-norm/offroad:mha-jam-offroad" \
            "or05:classifier-norm/offroad-lambda05:mha-jam-offroad" "or05-s1:classifier-norm/offroad-lambda05/seed1:mha-jam-offroad"; do
  IFS=: read -r run page model <<< "$pair"
  mkdir -p "$OUT/$page/refit"
  cp "$RUNS/$run/metrics.jsonl" "$OUT/$page/train_$model.jsonl"
  cp "$RUNS/$run-refit/refit.json" "$RUNS/$run-refit/metrics.jsonl" "$OUT/$page/refit/"
done
# the pages with both refits (refit-run/: the run's own target, refit-ade/: --target ade)
for pair in "or05-s1:seed1-rerun" "or05-s2:seed2" "or05:seed0-rerun"; do
  IFS=: read -r run page <<< "$pair"
  page="$OUT/classifier-norm/offroad-lambda05/$page"
  mkdir -p "$page/refit-run" "$page/refit-ade"
  cp "$RUNS/$run/metrics.jsonl" "$page/train_mha-jam-offroad.jsonl"
  cp "$RUNS/$run-refit/refit.json" "$RUNS/$run-refit/metrics.jsonl" "$page/refit-run/"
  cp "$RUNS/$run-refit-ade/refit.json" "$RUNS/$run-refit-ade/metrics.jsonl" "$page/refit-ade/"
done
P20="$OUT/ablation-20epochs-scene-scaled-bn"
# each seed's four runs on test, test_unseen and val; its MHA-JAM without the surrounding agents (MHA-M, which reads
# none, as the control) and its attention statistics on the first 2,000 test instances (agents/, agents/seedN/)
for seed in "${SEEDS20[@]}"; do
  suffix=$(seed_suffix "$seed")
  models=cv
  for m in mha-jam mha-m mha-sam mha-jah; do models+=",$RUNS/scene-$m$suffix"; done
  eval_both "$P20/seed$seed" "$models"
  .venv/bin/jam evaluate --data "$DATA" --split val --device "$DEVICE" --out "$P20/seed$seed/val" --models "$models"
  for m in mha-jam mha-m mha-sam mha-jah; do cp "$RUNS/scene-$m$suffix/metrics.jsonl" "$P20/seed$seed/train_$m.jsonl"; done
  sub=${suffix:+/seed$seed}
  mkdir -p "$P20/agents$sub"
  .venv/bin/python scripts/agent_reliance.py --data "$DATA" --out "$RUNS/scene-reliance$suffix" \
    --models "$RUNS/scene-mha-jam$suffix,$RUNS/scene-mha-m$suffix"
  cp "$RUNS/scene-reliance$suffix/agent_reliance.md" "$RUNS/scene-reliance$suffix/agent_reliance.json" "$P20/agents$sub/"
  .venv/bin/python scripts/attention_stats.py --data "$DATA" --runs "$RUNS/scene-mha-jam$suffix" --out "$P20/agents$sub"
done
eval_both "$P20/offroad" "cv,$RUNS/scene-or05,$RUNS/scene-or05-refit-ade"
for sub in "" /test_unseen /val; do
  reports=()
  for seed in "${SEEDS20[@]}"; do reports+=("$seed=$P20/seed$seed$sub/table1.json"); done
  .venv/bin/python scripts/ablation_seeds.py "$P20/seeds${sub//\//-}.md" "$P20/seeds${sub//\//-}.json" "${reports[@]}"
done
CURVES=()
for m in mha-jam mha-m mha-sam mha-jah; do
  logs=()
  for seed in "${SEEDS20[@]}"; do logs+=("$P20/seed$seed/train_$m.jsonl"); done
  CURVES+=("$m=$(IFS=,; echo "${logs[*]}")")
done
.venv/bin/python scripts/val_curves.py "$P20/val_curves.png" "${CURVES[@]}"
# the 4-epoch page's pooled seeds (committed; trained as that page says) beside these
.venv/bin/python scripts/ablation_budgets.py "$P20/budgets.png" "$P20/budgets.md" \
  "4024=$OUT/ablation-4epochs-scene-scaled-bn/seeds.json" "20120=$P20/seeds.json" --models mha-jam,mha-m,mha-sam,mha-jah
.venv/bin/jam evaluate --data "$DATA" --split val --device "$DEVICE" --out "$P20/offroad/val" \
  --models "cv,$RUNS/scene-or05,$RUNS/scene-or1"
eval_both "$P20/offroad/lambda1" "cv,$RUNS/scene-or1"
cp "$RUNS/scene-or1/metrics.jsonl" "$P20/offroad/lambda1/train_mha-jam-offroad.jsonl"
# offroad_page PAGE RUN [TEST_MODELS]: one MHA-JAM (off-road) run's page: test and test_unseen (TEST_MODELS, by
# default cv and the run), val (cv and the run) and its training log
offroad_page() {
  eval_both "$1" "${3:-cv,$RUNS/$2}"
  .venv/bin/jam evaluate --data "$DATA" --split val --device "$DEVICE" --out "$1/val" --models "cv,$RUNS/$2"
  cp "$RUNS/$2/metrics.jsonl" "$1/train_mha-jam-offroad.jsonl"
}
offroad_page "$P20/offroad/lambda07" scene-or07
offroad_page "$P20/offroad/seed1" scene-or05-s1
for seed in 2 3; do
  offroad_page "$P20/offroad/seed$seed" "scene-or05-s$seed" "cv,$RUNS/scene-or05-s$seed,$RUNS/scene-or05-s$seed-refit-ade"
  mkdir -p "$P20/offroad/seed$seed/refit-ade"
  cp "$RUNS/scene-or05-s$seed-refit-ade/refit.json" "$RUNS/scene-or05-s$seed-refit-ade/metrics.jsonl" \
    "$P20/offroad/seed$seed/refit-ade/"
done
# seed 3's MHA-JAM and MHA-SAM, and the two pooled over seeds 0-3
models=cv,$RUNS/scene-mha-jam-s3,$RUNS/scene-mha-sam-s3
eval_both "$P20/seed3" "$models"
.venv/bin/jam evaluate --data "$DATA" --split val --device "$DEVICE" --out "$P20/seed3/val" --models "$models"
for m in mha-jam mha-sam; do cp "$RUNS/scene-$m-s3/metrics.jsonl" "$P20/seed3/train_$m.jsonl"; done
for sub in "" /test_unseen /val; do
  reports=()
  for seed in "${SEEDS20[@]}" 3; do reports+=("$seed=$P20/seed$seed$sub/table1.json"); done
  .venv/bin/python scripts/ablation_seeds.py "$P20/seeds4-jam-sam${sub//\//-}.md" "$P20/seeds4-jam-sam${sub//\//-}.json" \
    "${reports[@]}" --models mha-jam,mha-sam
done
for seed in 0 1; do
  offroad_page "$P20/offroad/lambda06/seed$seed" "scene-or06-s$seed"
done
# MHA-JAM (off-road) at lambda_or = 0.5 beside MHA-JAM, both over seeds 0-3 (offroad/seeds*)
for sub in "" /test_unseen /val; do
  reports=()
  for seed in 0 1 2 3; do
    page="$P20/offroad/seed$seed"; [ "$seed" = 0 ] && page="$P20/offroad"
    reports+=("$seed=$page$sub/table1.json" "$seed=$P20/seed$seed$sub/table1.json")
  done
  .venv/bin/python scripts/ablation_seeds.py "$P20/offroad/seeds${sub//\//-}.md" "$P20/offroad/seeds${sub//\//-}.json" \
    "${reports[@]}" --models mha-jam-offroad,mha-jam
done
cp "$RUNS/scene-or05/metrics.jsonl" "$P20/offroad/train_mha-jam-offroad.jsonl"
mkdir -p "$P20/offroad/refit-ade"
cp "$RUNS/scene-or05-refit-ade/refit.json" "$RUNS/scene-or05-refit-ade/metrics.jsonl" "$P20/offroad/refit-ade/"
for m in mha-jam mha-jam-offroad mha-jam-mlp mha-jam-offroad-mlp mtp multipath covernet; do cp "$RUNS/$m/metrics.jsonl" "$OUT/train_$m.jsonl"; done
.venv/bin/jam visualize --run "$RUNS/mha-jam" --data "$DATA" --out "$OUT/attention" --max-instances 2000
.venv/bin/jam visualize --run "$RUNS/mha-jam-default" --data "$DATA" --out "$OUT/default20/attention" --max-instances 2000
.venv/bin/jam visualize --run "$RUNS/mha-jam-offroad-default" --data "$DATA" --out "$OUT/default20/offroad/attention" \
  --max-instances 2000
.venv/bin/jam visualize --run "$RUNS/mha-jam-offroad-mlp-12" --data "$DATA" --out "$OUT/epochs12/attention" --max-instances 2000
