#!/usr/bin/env bash
# `vpd export` throughput, the Python package's vpd.read, and both against the Python `mcap` +
# protobuf loop to Polars DataFrames on the same log in one run (benches/export_python.py).
# Usage: benches/export.sh [DURATION_S] [RUNS]
# The log: `vpd synth --track track-b --duration DURATION_S` (default 600 s: 12,000 frames, 96,000
# messages, 73 MB), kept in $VPD_CACHE/bench-logs.
set -euo pipefail
source "$(dirname "$0")/../scripts/env.sh"
dur="${1:-600}"
runs="${2:-3}"
cargo build --release -q -p vpd
cargo build --release -q -p vpd-py --features extension-module
export VPD_PY_MODULE="$CARGO_TARGET_DIR/release/lib_vpd.so"
log="$VPD_CACHE/bench-logs/track-b-${dur}s.mcap"
if [ ! -f "$log" ]; then
  mkdir -p "$(dirname "$log")"
  "$VPD_BIN" -q synth --track track-b --duration "$dur" -o "$log"
fi
for _ in $(seq "$runs"); do
  "$VPD_PY" "$(dirname "$0")/export_python.py" "$log" "$VPD_BIN"
done
