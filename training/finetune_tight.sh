#!/usr/bin/env bash
# The second step behind models/mtunet-compact.onnx: fine-tune make_model.sh's model on its data
# plus ten drives on tight random tracks (maximum curvature 0.05-0.07 1/m, 16-20 m corners, at
# 35-65 km/h). make_model.sh's roads have few corners that tight, and on them the model's lane mask
# breaks up: on random tracks of maximum curvature 0.05-0.065 (random:301-304, not trained on) the
# Kalman heading error was 0.0093 rad with the model's masks against 0.0037 with the true masks.
#   training/finetune_tight.sh            # after training/make_model.sh; resumes when interrupted
# Only random: tracks are added; track-b and random:103 stay held out for Table V.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
PY="${TRAIN_PY:-$VPD_TRAIN_VENV/bin/python}"
[ -x "$PY" ] || { echo "finetune_tight: no training venv at $PY: run scripts/setup --training" >&2; exit 1; }
DATA="${DATA:-data}"
BASE="${BASE:-runs/model}"
RUN="${RUN:-runs/model-tight}"
MAX_MINUTES="${MAX_MINUTES-70}"
THREADS="${THREADS:-1}"
[ -f "$BASE/model.pt" ] || { echo "finetune_tight: no $BASE/model.pt: run training/make_model.sh first" >&2; exit 1; }
[ -x "$DATA/vpd" ] || { echo "finetune_tight: no $DATA/vpd: run training/make_model.sh first" >&2; exit 1; }
VPD="$DATA/vpd"
mkdir -p "$DATA/logs-tight"
curv=(0.05 0.055 0.06 0.065 0.07)
weave=(1.0 0.6 1.4 0.8 1.2)
for i in $(seq 1 10); do
  c=${curv[$(( (i - 1) % 5 ))]}
  w=${weave[$(( (i - 1) % 5 ))]}
  out="$DATA/logs-tight/t$((400 + i)).mcap"
  [ -f "$out" ] && continue
  if [ $((i % 4)) = 0 ]; then
    "$VPD" synth -q --track "random:$((400 + i))" --length 1800 --max-curvature "$c" --duration 70 --speed 55 \
      --seed $((400 + i)) --scenario car-following --weave 0.8 --lead-gap 30 --lead-speed 45 -o "$out"
  else
    "$VPD" synth -q --track "random:$((400 + i))" --length 1800 --max-curvature "$c" --duration 70 \
      --speed $((35 + (i * 7) % 31)) --seed $((400 + i)) --weave "$w" -o "$out"
  fi
done
[ -f "$DATA/model-tight/manifest.json" ] || "$VPD" dataset export "$DATA"/logs2/*.mcap "$DATA"/logs-tight/*.mcap \
  --out "$DATA/model-tight" --every 3 --test-track track-b --test-track random:103
# Stage 3 only (every head), from the base model, at a third of make_model.sh's stage-3 rate.
OMP_WAIT_POLICY=PASSIVE "$PY" training/train.py --data "$DATA/model-tight" --out "$RUN" --backbone unet1x \
  --width 0.125 --preset cpu --stages 3 --init "$BASE/model.pt" --epochs 8 --bs 8 --lr 3e-4 --threads "$THREADS" \
  --seed 1 --amp bf16 --pose-grid 4 --w-heading 40 --cache --resume \
  ${MAX_MINUTES:+--max-minutes $MAX_MINUTES --stage-share 0,0,1}
