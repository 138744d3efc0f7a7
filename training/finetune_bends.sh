#!/usr/bin/env bash
# The third step behind models/mtunet-compact.onnx (after make_model.sh and finetune_tight.sh):
# fine-tune on the same data plus twelve drives that run wide in tight bends. The data driver
# weaves less in bends (pure pursuit cuts them), so no training frame had the car 0.5-1.5 m off
# centre with 0.1-0.3 rad of heading in a 20 m bend; a closed loop that under-steers into Track
# B's hairpin meets exactly that, and there the model's masks read the offset 0.06-0.13 m for
# 0.4-0.7 m (crates/vpd-replay/results/model-in-the-loop.md). These drives keep the full weave in
# bends (--bend-damping 0) and weave three times as sharply (--weave-wavelength 0.3-0.6: headings
# to 0.15-0.2 rad).
#   training/finetune_bends.sh            # after finetune_tight.sh; resumes when interrupted
# Only random: tracks are added; track-b and random:103 stay held out for Table V.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
PY="${TRAIN_PY:-$VPD_TRAIN_VENV/bin/python}"
[ -x "$PY" ] || { echo "finetune_bends: no training venv at $PY: run scripts/setup --training" >&2; exit 1; }
DATA="${DATA:-data}"
BASE="${BASE:-runs/model-tight}"
RUN="${RUN:-runs/model-bends}"
MAX_MINUTES="${MAX_MINUTES-60}"
THREADS="${THREADS:-1}"
# The driver's --weave-wavelength / --bend-damping are newer than make_model.sh's binary.
VPD="${VPD:-$VPD_BIN}"
# The tight fine-tune's checkpoint, else one rebuilt from the shipped ONNX file (training/from_onnx.py:
# its BatchNorms are folded, so they stay in eval mode while training, --freeze-bn).
INIT="$BASE/model.pt"
FREEZE=()
if [ ! -f "$INIT" ]; then
  INIT="runs/from-onnx/model.pt"
  [ -f "$INIT" ] || OMP_WAIT_POLICY=PASSIVE "$PY" training/from_onnx.py --onnx models/mtunet-compact.onnx --out "$INIT"
  FREEZE=(--freeze-bn)
fi
for d in logs2 logs-tight; do
  ls "$DATA/$d"/*.mcap >/dev/null 2>&1 || { echo "finetune_bends: no $DATA/$d logs: run the synth steps of training/make_model.sh and finetune_tight.sh" >&2; exit 1; }
done
[ -x "$VPD" ] || { echo "finetune_bends: no vpd binary at $VPD: cargo build --release --bin vpd" >&2; exit 1; }
mkdir -p "$DATA/logs-bends"
curv=(0.05 0.06 0.07 0.045 0.065 0.055)
weave=(1.5 1.2 1.8 1.0 1.4 1.6)
wavelength=(0.3 0.4 0.5 0.35 0.6 0.45)
for i in $(seq 1 12); do
  j=$(( (i - 1) % 6 ))
  out="$DATA/logs-bends/w$((420 + i)).mcap"
  [ -f "$out" ] && continue
  "$VPD" synth -q --track "random:$((420 + i))" --length 1800 --max-curvature "${curv[$j]}" --duration 60 \
    --speed $((35 + (i * 5) % 26)) --seed $((420 + i)) --weave "${weave[$j]}" \
    --weave-wavelength "${wavelength[$j]}" --bend-damping 0 -o "$out"
done
[ -f "$DATA/model-bends/manifest.json" ] || "$VPD" dataset export "$DATA"/logs2/*.mcap "$DATA"/logs-tight/*.mcap \
  "$DATA"/logs-bends/*.mcap --out "$DATA/model-bends" --every 3 --test-track track-b --test-track random:103
# Stage 3 only (every head), from the tight fine-tune, at its rate.
OMP_WAIT_POLICY=PASSIVE "$PY" training/train.py --data "$DATA/model-bends" --out "$RUN" --backbone unet1x \
  --width 0.125 --preset cpu --stages 3 --init "$INIT" "${FREEZE[@]}" --epochs 8 --bs 8 --lr 3e-4 --threads "$THREADS" \
  --seed 2 --amp bf16 --pose-grid 4 --w-heading 40 --cache --resume \
  ${MAX_MINUTES:+--max-minutes $MAX_MINUTES --stage-share 0,0,1}
