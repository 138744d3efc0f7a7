#!/usr/bin/env bash
# The fourth step behind models/mtunet-compact.onnx (after make_model.sh, finetune_tight.sh and
# finetune_bends.sh; its data also takes finetune_arcs.sh's export): fine-tune on the states the
# closed loop itself reaches, DAgger-style. The model drives 36 laps of plain-arc random tracks
# (random:601-636:K:arcs, K 0.08-0.1, 60 and 66 km/h, VPC-CILQR, every other setting at its
# default) with `vpd replay --record`; the recorded logs carry the true lane masks and poses of the
# frames the model saw as it ran wide, heading errors to 0.3-0.5 rad that no scripted drive makes.
# Their hard frames (|heading| > 0.1 rad or |offset| > 0.5 m) and every tenth of the rest join the
# arcs fine-tune's data (training/merge_datasets.py).
#   training/finetune_closed.sh      # after finetune_arcs.sh's export ($DATA/model-arcs); resumes
# The laps are driven by, and the fine-tune starts from, $DRIVER (default the shipped model). The
# run behind the shipped model used the bends model, now in git only; to repeat it:
#   git show 24d2f83:models/mtunet-compact.onnx > bends.onnx; DRIVER=bends.onnx training/finetune_closed.sh
# Run once on 2026-12-24 (40 minutes, 2 threads, AVX-512 EPYC): 7 of 8 arcs tuning
# laps against 4 of 8, held-out offset MAE lower on every set, every model-in-the-loop cell lower;
# shipped (models/mtunet-compact.md).
# The checkpoint is rebuilt from that ONNX file (training/from_onnx.py, --freeze-bn). Only random: tracks are
# added; track-b and random:103 stay held out for Table V, random:1-4 (the arcs tuning tracks) are
# not driven here.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
VPD="${VPD:-$VPD_BIN}"
DATA="${DATA:-data}"
LAPS="$DATA/logs-closed"
if [ "${1:-}" = lap ]; then
  # One lap: $DRIVER (or the shipped model) drives; the run is recorded (kept only when complete).
  i=$2
  curv=(0.08 0.09 0.1 0.085 0.095 0.1)
  k=${curv[$(( (i - 1) % 6 ))]}; speed=$(( i % 2 == 0 ? 60 : 66 ))
  out="$LAPS/c$((600 + i))"
  [ -f "$out.mcap" ] && exit 0
  "$VPD" replay --mode closed --controller vpc-cilqr --track "random:$((600 + i)):$k:arcs" --speed "$speed" \
    --perception model ${DRIVER:+--model "$DRIVER"} --record "$out.mcap.part" -o "$out.parquet" --force -q --json > "$out.json"
  mv "$out.mcap.part" "$out.mcap"
  exit 0
fi
PY="${TRAIN_PY:-$VPD_TRAIN_VENV/bin/python}"
[ -x "$PY" ] || { echo "finetune_closed: no training venv at $PY: run scripts/setup --training" >&2; exit 1; }
RUN="${RUN:-runs/model-closed}"
MAX_MINUTES="${MAX_MINUTES-40}"
THREADS="${THREADS:-2}"
[ -x "$VPD" ] || { echo "finetune_closed: no vpd binary at $VPD: cargo build --release --bin vpd" >&2; exit 1; }
[ -f "$DATA/model-arcs/manifest.json" ] || { echo "finetune_closed: no $DATA/model-arcs: run finetune_arcs.sh's export" >&2; exit 1; }
mkdir -p "$LAPS"
seq 1 36 | xargs -P 2 -I{} env VPD="$VPD" DATA="$DATA" DRIVER="${DRIVER:-}" "$0" lap {}
[ -f "$DATA/closed/manifest.json" ] || "$VPD" dataset export "$LAPS"/*.mcap --out "$DATA/closed" --every 2 -q
[ -f "$DATA/model-closed/manifest.json" ] || "$PY" training/merge_datasets.py --out "$DATA/model-closed" \
  --keep "$DATA/model-arcs" --hard "$DATA/closed" --heading 0.1 --offset 0.5 --easy-every 10
INIT="$RUN.init.pt"
[ -f "$INIT" ] || OMP_WAIT_POLICY=PASSIVE "$PY" training/from_onnx.py --onnx "${DRIVER:-models/mtunet-compact.onnx}" --out "$INIT"
OMP_WAIT_POLICY=PASSIVE "$PY" training/train.py --data "$DATA/model-closed" --out "$RUN" --backbone unet1x \
  --width 0.125 --preset cpu --stages 3 --init "$INIT" --freeze-bn --epochs 8 --bs 8 --lr 3e-4 --threads "$THREADS" \
  --seed 3 --amp bf16 --pose-grid 4 --w-heading 40 --cache --resume \
  ${MAX_MINUTES:+--max-minutes $MAX_MINUTES --stage-share 0,0,1}
