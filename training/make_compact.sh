#!/usr/bin/env bash
# The one command behind models/mtunet-compact.onnx: synthesise the logs, export the dataset (split by
# track: track-b and random:103 are held out), train MTUNet_1x at width 0.125 in three stages on one CPU
# thread, export to ONNX, evaluate (Table V / VI) and copy the model and its eval.json to models/.
#   training/make_compact.sh                 # everything, in data/ and runs/compact/ (both git-ignored)
#   EPOCHS=1,1,1 LIMIT=200 training/make_compact.sh   # a quick rehearsal
# Deterministic for the seeds below (same logs, same split, same shuffling and initial weights).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
PY="$VPD_VENV/bin/python"
DATA="${DATA:-data}"
RUN="${RUN:-runs/compact}"
EPOCHS="${EPOCHS:-2,1,4}"
MAX_MINUTES="${MAX_MINUTES-70}"   # safety net on a busy machine (see train.py --max-minutes); empty: none
WIDTH="${WIDTH:-0.125}"
EVERY="${EVERY:-3}"
cargo build --release -p vpd
mkdir -p "$DATA/logs"
# A private copy: the target directory is shared, and another branch's build may replace the binary.
cp "$VPD_BIN" "$DATA/vpd"
VPD_BIN="$DATA/vpd"

synth() {  # name, then vpd synth flags
  local name="$1"; shift
  [ -f "$DATA/logs/$name.mcap" ] || "$VPD_BIN" synth -q "$@" -o "$DATA/logs/$name.mcap"
}
# Training roads: track-a (the paper's Track A geometry) and seeded random tracks of 2 km with maximum
# curvature 0.02-0.05 1/m; lane keeping with weaving (heading and offset variety) and car following with
# a lead car at different gaps (boxes of many sizes).
synth a-free      --track track-a --duration 135 --speed 76 --seed 1 --weave 1.5
synth a-follow    --track track-a --duration 135 --speed 76 --seed 2 --scenario car-following --weave 1.0 --lead-gap 40
i=0
for spec in "1 0.02" "2 0.03" "3 0.04" "4 0.05" "5 0.035" "6 0.045"; do
  set -- $spec
  i=$((i + 1))
  synth "r$1-free"   --track "random:$1" --length 2000 --max-curvature "$2" --duration 95 --speed $((55 + 4 * i)) --seed $((10 + i)) --weave 1.5
  synth "r$1-follow" --track "random:$1" --length 2000 --max-curvature "$2" --duration 95 --speed 76 --seed $((20 + i)) \
        --scenario car-following --weave 1.0 --lead-gap $((25 + 8 * i)) --lead-speed $((58 + i))
done
# Held-out roads: track-b (the paper's Track B geometry, curvature up to 0.05) and a random track.
synth b-free      --track track-b --duration 120 --speed 70 --seed 7 --weave 1.5
synth b-follow    --track track-b --duration 60 --seed 8 --scenario car-following --weave 1.0
synth r103-follow --track random:103 --length 2000 --max-curvature 0.04 --duration 60 --seed 9 --scenario car-following --weave 1.0 --lead-gap 35

"$VPD_BIN" dataset export "$DATA"/logs/*.mcap --out "$DATA/compact" --every "$EVERY" \
  --test-track track-b --test-track random:103 --force
"$PY" training/train.py --data "$DATA/compact" --out "$RUN" --backbone unet1x --width "$WIDTH" \
  --preset cpu --epochs "$EPOCHS" --threads 1 --seed 0 ${LIMIT:+--limit-train $LIMIT --limit-test $LIMIT} \
  ${MAX_MINUTES:+--max-minutes $MAX_MINUTES} --onnx models/mtunet-compact.onnx
cp "$RUN/eval.json" models/mtunet-compact.eval.json
