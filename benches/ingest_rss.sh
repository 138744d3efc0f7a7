#!/usr/bin/env bash
# Peak memory of `vpd ingest --radar` on three 100 MB radar CSVs (issue 20): valid rows (4
# targets per scan), rows that are all skipped (negative range), and one line of 100 MB. The
# peak should not grow with the file. Needs GNU time (/usr/bin/time -v).
# Usage: benches/ingest_rss.sh [MB]   (default 100; the CSVs are kept in $VPD_CACHE/bench-logs)
set -euo pipefail
source "$(dirname "$0")/../scripts/env.sh"
mb="${1:-100}"
cargo build --release -q --bin vpd
dir="$VPD_CACHE/bench-logs/radar-csv-${mb}mb"
mkdir -p "$dir"
if [ ! -f "$dir/longrow.csv" ]; then
  python3 - "$dir" "$mb" <<'PY'
import random, sys
d, size = sys.argv[1], int(sys.argv[2]) * 1_000_000
head = "timestamp_ns,target_id,range_m,range_rate_mps,azimuth_rad,strength\n"
random.seed(1)
with open(f"{d}/good.csv", "w") as f:
    f.write(head)
    t = 0
    while f.tell() < size:
        t += 50_000_000
        for k in range(4):
            f.write(f"{t},{k},{random.uniform(1, 150):.4f},{random.uniform(-5, 5):.4f},"
                    f"{random.uniform(-0.3, 0.3):.5f},{random.uniform(0, 40):.3f}\n")
with open(f"{d}/bad.csv", "w") as f:
    f.write(head)
    t = 0
    while f.tell() < size:
        t += 1
        f.write(f"{t},1,-{random.uniform(1, 150):.4f},0.0,0.0,1.0\n")
with open(f"{d}/longrow.csv", "w") as f:
    f.write(head + "1,1," + "9" * size + ",0,0,1\n2,1,5,0,0,1\n")
PY
fi
for f in good bad longrow; do
  /usr/bin/time -v -o "$dir/$f.time" "$VPD_BIN" -q ingest --radar "$dir/$f.csv" -o "$dir/$f.mcap" --force \
    >/dev/null 2>&1 || true
  rss=$(sed -n 's/.*Maximum resident set size (kbytes): //p' "$dir/$f.time")
  printf '%-8s %6s MB csv  peak RSS %s kB\n' "$f" "$(( $(stat -c %s "$dir/$f.csv") / 1000000 ))" "$rss"
done
