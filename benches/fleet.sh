#!/usr/bin/env bash
# The fleet runner (python -m vpd_fleet) against plain vpd on the same work, in one run:
# infer (two `vpd infer` processes at a time), sweep (`vpd sweep -j 2`) and the per-task
# overhead; benches/fleet.py says what each row is.
# Usage: benches/fleet.sh [RUNS] [LOGS] [SECONDS_PER_LOG]   (defaults 2, 4, 10: 800 frames)
set -euo pipefail
source "$(dirname "$0")/../scripts/env.sh"
cargo build --release -q -p vpd
"$VPD_PY" "$(dirname "$0")/fleet.py" --runs "${1:-2}" --logs "${2:-4}" --seconds "${3:-10}" "${@:4}"
