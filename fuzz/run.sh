#!/usr/bin/env bash
# Runs each fuzz target for SECONDS (default 60), seeded from tests/fixtures (and
# ../shared/external where it is beside the clone), under a 3 GiB RSS limit and a 10 s limit per
# input. A crash, an abort, a leak of the limits or a hang stops the target and leaves its input
# in fuzz/artifacts/TARGET/; reproduce with `cargo +nightly fuzz run TARGET ARTIFACT`, and make
# it a regression test beside the code it broke.
# Usage: fuzz/run.sh [SECONDS] [TARGET...]     (nightly Rust and cargo-fuzz; installs the latter)
# VPD_FUZZ_SEED: libFuzzer's seed (0, the default: a new one each run; scripts/test fixes it so
# that a CI failure reproduces with the same command).
# Targets: mcap_reader cdr label_import ingest_files control_params
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(dirname "$here")"
secs="${1:-60}"
shift || true
# libFuzzer reads -max_total_time=0 as "no limit".
[[ "$secs" =~ ^[0-9]+$ && "$secs" -gt 0 ]] || { echo "fuzz/run.sh: SECONDS must be a whole number > 0, got '$secs'" >&2; exit 2; }
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(mcap_reader cdr label_import ingest_files control_params)
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --version 0.13.2 --locked
ext="$root/../shared/external"

# Seeds: files from the fixtures, with the picking byte the target reads first where it has one.
seeds="$here/seeds"
rm -rf "$seeds"
mkdir -p "$seeds"/{mcap_reader,cdr,label_import,ingest_files,control_params}
n=0
add() { # add TARGET PREFIX_BYTE_OR_EMPTY FILE
  n=$((n + 1))
  if [ -n "$2" ]; then
    { printf "\\x$2"; cat "$3"; } > "$seeds/$1/seed$n"
  else
    cp "$3" "$seeds/$1/seed$n"
  fi
}
while IFS= read -r f; do add mcap_reader "" "$f"; done < <(
  find "$root/tests/fixtures/mcap" "$root/sample_logs" -name '*.mcap' -size -2M
  [ -d "$ext" ] && find "$ext" -name '*.mcap' -size -512k | head -200)
ann="$root/tests/fixtures/annotations/datumaro/tests/assets"
while IFS= read -r f; do add label_import 00 "$f"; done < <(find "$ann/coco_dataset" -name 'instances_*.json')
while IFS= read -r f; do add label_import 01 "$f"; done < <(find "$ann/voc_dataset" -path '*Annotations/*.xml')
while IFS= read -r f; do add label_import 02 "$f"; done < <(find "$ann/cvat_dataset" -name '*.xml')
while IFS= read -r f; do add label_import 07 "$f"; done < <(find "$ann/yolo_dataset" -name '*.txt' -path '*labels*' | head -20)
while IFS= read -r f; do add label_import 03 "$f"; done < <(find "$ann/yolo_dataset" -name 'data.yaml')
while IFS= read -r f; do add control_params "" "$f"; done < <(find "$root/cli/tests/fixtures/hostile_params" -name '*.json')
tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT
printf 'timestamp_ns,target_id,range_m,range_rate_mps,azimuth_rad,strength\n1000,1,25.5,-1.2,0.01,12\n1000,2,40,0.5,-0.1,8\n2000,1,25.4,-1.2,0.01,12\n' > "$tmp/radar.csv"
printf 'file,timestamp_ns\n0.png,1000\n1.png,2000\n' > "$tmp/index.csv"
printf '{"width":228,"height":228,"fx":200,"fy":200,"cx":114,"cy":114,"camera_height_m":1.2,"pitch_rad":0.05}\n' > "$tmp/calib.json"
add ingest_files 00 "$tmp/radar.csv"
add ingest_files 01 "$tmp/index.csv"
add ingest_files 02 "$tmp/calib.json"
printf 'uint32 width\nuint8[] data\nstring frame_id\n\0\0\1\0\0\2\0\0\0\3\0\0\0\1\2\3\0\2\0\0\0a\0' > "$tmp/cdr1"
printf 'Point[] points\nfloat64[3] k\n================\nMSG: fuzz_msgs/Point\nfloat32 x\nfloat32 y\n\0\0\1\0\0\1\0\0\0\0\0\200\77\0\0\0\100' > "$tmp/cdr2"
cp "$tmp/cdr1" "$tmp/cdr2" "$seeds/cdr/"

cd "$here"
# Its own target folder: nightly and instrumented, nothing to share with the stable build.
export CARGO_TARGET_DIR="${VPD_FUZZ_TARGET:-$here/target}"
for t in "${targets[@]}"; do
  mkdir -p "corpus/$t"
  echo "== $t: ${secs} s"
  cargo +nightly fuzz run --release "$t" "corpus/$t" "seeds/$t" -- \
    -max_total_time="$secs" -rss_limit_mb=3072 -timeout=10 -seed="${VPD_FUZZ_SEED:-0}" \
    -print_final_stats=1 2>&1 | tail -n 25
done
