#!/usr/bin/env bash
# An experiment after finetune_bends.sh (not behind the shipped model unless the model card says
# so): fine-tune on the same data plus twelve drives on plain-arc random tracks
# (random:SEED:K:arcs, K 0.07-0.1: 10-14 m arcs entered with a step of curvature, as TORCS's corners
# are). In such arcs the shipped model loses the ego lane's lines on most frames while the true
# masks drive them (random:1-4:0.09:arcs and :0.1:arcs at 60 km/h: 4 of 8 laps with the model, 8 of
# 8 with the masks; README "TORCS road tracks"), and its training roads curve to 0.07 at most.
#   training/finetune_arcs.sh         # after the synth steps of make_model.sh, finetune_tight.sh
#                                     # and finetune_bends.sh (their logs in $DATA); resumes
# Starts from the shipped ONNX file (training/from_onnx.py, --freeze-bn). Only random: tracks are
# added; track-b and random:103 stay held out for Table V.
# Run once on 2026-12-24 (35 minutes, 2 threads, AVX-512 EPYC; 11 278 steps, 90 k images, 3.2
# epochs of 28 178 frames) and not shipped: Table V about the same (lane F1 0.898 against 0.897,
# pose heading 0.0110 against 0.0112 rad, road type 91.5 against 90.9 %); held-out offset MAE of
# the Kalman estimate A 0.0164 -> 0.0177 m, B 0.0177 -> 0.0148, C 0.0183 -> 0.0175, T 0.0173 ->
# 0.0166; random:1-4:0.09:arcs and :0.1:arcs at 60 km/h 5 of 8 against 4 of 8, but not the same
# laps (one gained only just, with a largest offset of 2.00 m, one lost). In those arcs the closed
# loop arrives at 48-60 km/h, running wide with a heading error, views that this pure-pursuit
# driver at 30-44 km/h does not make: the model still finds no line on most frames there.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
PY="${TRAIN_PY:-$VPD_TRAIN_VENV/bin/python}"
[ -x "$PY" ] || { echo "finetune_arcs: no training venv at $PY: run scripts/setup --training" >&2; exit 1; }
DATA="${DATA:-data}"
RUN="${RUN:-runs/model-arcs}"
MAX_MINUTES="${MAX_MINUTES-45}"
THREADS="${THREADS:-2}"
VPD="${VPD:-$VPD_BIN}"
[ -x "$VPD" ] || { echo "finetune_arcs: no vpd binary at $VPD: cargo build --release --bin vpd" >&2; exit 1; }
for d in logs2 logs-tight logs-bends; do
  ls "$DATA/$d"/*.mcap >/dev/null 2>&1 || { echo "finetune_arcs: no $DATA/$d logs: run the synth steps of make_model.sh, finetune_tight.sh and finetune_bends.sh" >&2; exit 1; }
done
INIT="runs/from-onnx/model.pt"
[ -f "$INIT" ] || OMP_WAIT_POLICY=PASSIVE "$PY" training/from_onnx.py --onnx models/mtunet-compact.onnx --out "$INIT"
mkdir -p "$DATA/logs-arcs"
# Speeds the driver holds in these arcs (30-44 km/h: at most 15 m/s^2 in a 10 m arc); weaving of
# 0.5-1.2 m, in half of them kept in the bends (running wide, as a late closed loop does).
curv=(0.07 0.08 0.09 0.1 0.085 0.095)
weave=(0.8 1.2 0.5 1.0 0.7 1.1)
for i in $(seq 1 12); do
  j=$(( (i - 1) % 6 ))
  out="$DATA/logs-arcs/a$((440 + i)).mcap"
  [ -f "$out" ] && continue
  damping=25; [ $((i % 2)) = 0 ] && damping=0
  "$VPD" synth -q --track "random:$((440 + i)):${curv[$j]}:arcs" --length 1500 --duration 60 \
    --speed $((30 + (i * 5) % 15)) --seed $((440 + i)) --weave "${weave[$j]}" --bend-damping "$damping" -o "$out"
done
[ -f "$DATA/model-arcs/manifest.json" ] || "$VPD" dataset export "$DATA"/logs2/*.mcap "$DATA"/logs-tight/*.mcap \
  "$DATA"/logs-bends/*.mcap "$DATA"/logs-arcs/*.mcap --out "$DATA/model-arcs" --every 3 \
  --test-track track-b --test-track random:103
OMP_WAIT_POLICY=PASSIVE "$PY" training/train.py --data "$DATA/model-arcs" --out "$RUN" --backbone unet1x \
  --width 0.125 --preset cpu --stages 3 --init "$INIT" --freeze-bn --epochs 8 --bs 8 --lr 3e-4 --threads "$THREADS" \
  --seed 3 --amp bf16 --pose-grid 4 --w-heading 40 --cache --resume \
  ${MAX_MINUTES:+--max-minutes $MAX_MINUTES --stage-share 0,0,1}
