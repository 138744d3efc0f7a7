#!/usr/bin/env bash
# The one command behind models/mtunet-compact.onnx (the default model): synthesise the training
# and held-out logs, export the dataset (split by track), train MTUNet_1x at width 0.125 in three
# stages (bf16 autocast on the CPU where it is supported), export to ONNX, evaluate (Table V / VI)
# and copy the model, its eval.json and its training log to models/.
#   training/make_model.sh                    # everything, in data/ and runs/model/ (git-ignored)
#   training/make_model.sh                    # again after an interruption: resumes from the checkpoint
#   EPOCHS=1,1,1 LIMIT=200 MAX_MINUTES= training/make_model.sh   # a quick rehearsal
# Deterministic logs and split; seeded training. Training only ever sees track-a, track-b and
# random: tracks (track-b and random:103 are held out for the model card's Table V); the other
# installed TORCS tracks are kept for the project's acceptance checks.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
PY="${TRAIN_PY:-$VPD_TRAIN_VENV/bin/python}"
[ -x "$PY" ] || { echo "make_model: no training venv at $PY: run scripts/setup --training" >&2; exit 1; }
DATA="${DATA:-data}"
RUN="${RUN:-runs/model}"
EPOCHS="${EPOCHS:-3,2,12}"
MAX_MINUTES="${MAX_MINUTES-120}"  # safety net on a busy machine (train.py --max-minutes); empty: none
WIDTH="${WIDTH:-0.125}"
EVERY="${EVERY:-3}"
THREADS="${THREADS:-1}"
[ -x "${VPD_BIN_FOR_DATA:-}" ] || cargo build --release -p vpd
mkdir -p "$DATA/logs2"
# A private copy: the target directory is shared, and another branch's build may replace the binary.
[ -x "$DATA/vpd" ] || cp "${VPD_BIN_FOR_DATA:-$VPD_BIN}" "$DATA/vpd"
VPD="$DATA/vpd"

synth() {  # name, then vpd synth flags
  local name="$1"; shift
  [ -f "$DATA/logs2/$name.mcap" ] || "$VPD" synth -q "$@" -o "$DATA/logs2/$name.mcap"
}
# Training roads: track-a (the paper's Track A geometry) and 24 seeded random tracks of 2-3 km with
# maximum curvature 0.015-0.06 1/m; lane keeping with weaving of 0.5-2 m (heading and offset spread
# beyond what a closed loop meets) at 45-95 km/h, and car following at several gaps (boxes of many
# sizes). Seeds also draw the lighting, colours and shadows.
synth a-free      --track track-a --duration 135 --speed 76 --seed 1 --weave 1.5
synth a-free2     --track track-a --duration 135 --speed 60 --seed 3 --weave 0.7
synth a-follow    --track track-a --duration 135 --speed 76 --seed 2 --scenario car-following --weave 1.0 --lead-gap 40
curv=(0.02 0.03 0.04 0.05 0.035 0.045 0.015 0.025 0.055 0.06 0.03 0.04)
weave=(1.5 0.8 2.0 1.2 0.5 1.8)
for i in $(seq 1 24); do
  c=${curv[$(( (i - 1) % 12 ))]}
  w=${weave[$(( (i - 1) % 6 ))]}
  len=$(( 2000 + 500 * (i % 3) ))
  if [ $((i % 3)) = 0 ]; then
    synth "r$i-follow" --track "random:$i" --length $len --max-curvature "$c" --duration 70 --speed 76 --seed $((20 + i)) \
          --scenario car-following --weave 1.0 --lead-gap $((20 + 5 * (i % 9))) --lead-speed $((50 + i))
  else
    synth "r$i-free" --track "random:$i" --length $len --max-curvature "$c" --duration 70 --speed $((45 + (i * 7) % 50)) \
          --seed $((100 + i)) --weave "$w"
  fi
done
# Held-out roads (never trained on): track-b (the paper's Track B geometry, curvature up to 0.05)
# and a random track, the same held-out set as the earlier model's card.
synth b-free      --track track-b --duration 120 --speed 70 --seed 7 --weave 1.5
synth b-follow    --track track-b --duration 60 --seed 8 --scenario car-following --weave 1.0
synth r103-follow --track random:103 --length 2000 --max-curvature 0.04 --duration 60 --seed 9 --scenario car-following --weave 1.0 --lead-gap 35

[ -f "$DATA/model/manifest.json" ] || "$VPD" dataset export "$DATA"/logs2/*.mcap --out "$DATA/model" --every "$EVERY" \
  --test-track track-b --test-track random:103
OMP_WAIT_POLICY=PASSIVE "$PY" training/train.py --data "$DATA/model" --out "$RUN" --backbone unet1x --width "$WIDTH" \
  --preset cpu --epochs "$EPOCHS" --bs 16,8,8 --lr 2e-3,1e-3,1e-3 --threads "$THREADS" --seed 0 --amp bf16 --pose-grid 4 \
  --w-heading 40 --cache --resume ${LIMIT:+--limit-train $LIMIT --limit-test $LIMIT} \
  ${MAX_MINUTES:+--max-minutes $MAX_MINUTES --stage-share 0.12,0.13,0.75} --onnx models/mtunet-compact.onnx
cp "$RUN/eval.json" models/mtunet-compact.eval.json
cp "$RUN/log.jsonl" models/mtunet-compact.train-log.jsonl
