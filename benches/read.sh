#!/usr/bin/env bash
# `vpd.read` of every numeric topic of a log against the Python `mcap` + protobuf loop on the same
# file, in one run, with a check that both give equal values (benches/read_python.py).
# Usage: benches/read.sh [LOG] [RUNS]
# Default log: `vpd synth --track track-b --duration 8400` (168,000 frames, 1.02 GB, 10.1 GB of
# chunk data once decompressed; 16 minutes to make on this machine), kept in $VPD_CACHE/bench-logs.
set -euo pipefail
source "$(dirname "$0")/../scripts/env.sh"
log="${1:-$VPD_CACHE/bench-logs/track-b-8400s.mcap}"
runs="${2:-3}"
cargo build --release -q -p vpd
cargo build --release -q -p vpd-py --features extension-module
export VPD_PY_MODULE="$CARGO_TARGET_DIR/release/lib_vpd.so"
if [ ! -f "$log" ]; then
  mkdir -p "$(dirname "$log")"
  "$VPD_BIN" -q synth --track track-b --duration 8400 -o "$log"
fi
"$VPD_PY" "$(dirname "$0")/read_python.py" "$log" "$runs"
