#!/usr/bin/env bash
# Ingest throughput on 1,000 camera frames, and reading every message back: vpd's reader against
# the Python `mcap` reader on the same file, in one run. Usage: benches/log_io.sh [N_FRAMES]
set -euo pipefail
source "$(dirname "$0")/../scripts/env.sh"
n="${1:-1000}"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
cargo build --release -q -p vpd -p vpd-log --example read_all --example write_small
"$VPD_PY" - "$work/frames" "$n" <<'PY'
import sys, pathlib, numpy as np
from PIL import Image
out = pathlib.Path(sys.argv[1]); out.mkdir()
rng = np.random.default_rng(0)
base = (rng.random((480, 640, 3)) * 255).astype(np.uint8)
for i in range(int(sys.argv[2])):
    img = np.roll(base, i, axis=1)
    Image.fromarray(img).save(out / f"{i:06d}.jpg", quality=90)
PY
du -sh "$work/frames"
"$VPD_BIN" ingest --images "$work/frames" --fps 20 -o "$work/log.mcap" --json | "$VPD_PY" -c 'import json,sys; r=json.load(sys.stdin); print(json.dumps({"ingest_frames": r["messages"]["/camera/front"], "input_mb": round(r["input_bytes"]/1e6,1), "seconds": round(r["seconds"],3), "mb_per_s": round(r["input_bytes"]/1e6/r["seconds"],1)}))'
for i in 1 2 3; do
  "$CARGO_TARGET_DIR/release/examples/read_all" "$work/log.mcap"
  "$VPD_PY" "$(dirname "$0")/log_read.py" "$work/log.mcap"
done
# Many small messages: per-message overhead dominates.
"$CARGO_TARGET_DIR/release/examples/write_small" "$work/small.mcap" 200000
for i in 1 2 3; do
  "$CARGO_TARGET_DIR/release/examples/read_all" "$work/small.mcap"
  "$VPD_PY" "$(dirname "$0")/log_read.py" "$work/small.mcap"
done
