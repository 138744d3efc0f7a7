"""The latency study of issue 14: why VPC-CILQR and CILQR behave as they do under the paper's
latency chain, one factor at a time from the closed loop's defaults.

    python crates/vpd-replay/results/latency_study.py [--out crates/vpd-replay/results/latency-study.md]
        [--perception oracle|model] [--jobs 2]

Each row changes one setting (or one named pair) from the defaults of `vpd replay --mode closed`
(sync timing, the paper's zero rates, TORCS car1-trb1 steering, eq. 34 as printed); each cell is
one closed-loop run: "finish" with heading MAE (rad) / offset MAE (m), or where the car left the
lane. Runs only the built-in roads (track-a, track-b): nothing here is tuned on TORCS tracks.
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import os
import sys
import tempfile

from closed_loop import ReplayFailed, replay_closed, write_table

CELLS = [("track-a", 76), ("track-b", 50), ("track-b", 60)]
CONTROLLERS = ["vpc-cilqr", "cilqr", "vpc-sqp", "sqp"]
FACTORS = [
    ("defaults (sync, zero rates, TORCS steering, eq. 34 as printed)", []),
    ("asynchronous: physical timing (estimate waits for perception + lane fit, command for its solve)", ["--timing", "physical"]),
    ("asynchronous: chain timing (whole chain on the command)", ["--timing", "chain"]),
    ("physical + measured rates", ["--timing", "physical", "--measured-rates"]),
    ("physical + VPC sign of the curvature", ["--timing", "physical", "--vpc-sign", "curvature"]),
    ("physical + measured rates + VPC curvature sign", ["--timing", "physical", "--measured-rates", "--vpc-sign", "curvature"]),
    ("sync + VPC curvature sign", ["--vpc-sign", "curvature"]),
    ("sync + vpd-sim's slow actuator (1.5 rad/s)", ["--steer-rate", "1.5"]),
    ("sync + steer lock pi/6 (wheels turn by delta*)", ["--steer-lock", "0.5235987755982988"]),
    ("physical + steer lock pi/6", ["--timing", "physical", "--steer-lock", "0.5235987755982988"]),
]


def run(track: str, speed: float, controller: str, extra: list, perception: str, tmp: str) -> str:
    out = os.path.join(tmp, f"{controller}-{track}-{speed}-{abs(hash(tuple(extra)))}.parquet")
    try:
        st, df = replay_closed(controller, track, speed, perception, out, extra)
    except ReplayFailed as e:
        return f"error: {e}"
    o = st["outcome"]
    h = df["true_heading_rad"].abs().mean()
    d = df["true_offset_m"].abs().mean()
    if o["end"] == "finish":
        return f"{h:.4f} / {d:.4f}"
    return f"left at {o['s_m']:.0f} m"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="crates/vpd-replay/results/latency-study.md")
    ap.add_argument("--perception", default="oracle", choices=["oracle", "model"])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--controllers", default=",".join(CONTROLLERS))
    a = ap.parse_args(argv)
    ctrls = a.controllers.split(",")
    jobs = {}
    with tempfile.TemporaryDirectory() as tmp, cf.ThreadPoolExecutor(a.jobs) as ex:
        for fi, (_, extra) in enumerate(FACTORS):
            for c in ctrls:
                for (t, v) in CELLS:
                    jobs[(fi, c, t, v)] = ex.submit(run, t, v, c, extra, a.perception, tmp)
        res = {k: f.result() for k, f in jobs.items()}
    lines = [f"# Latency study ({a.perception} perception)", "",
             f"`python crates/vpd-replay/results/latency_study.py --perception {a.perception}`; cells: heading MAE (rad) / "
             "offset MAE (m) of a finished lap, or where the car left the lane (|offset| > 2 m). Seed 0.", ""]
    for c in ctrls:
        lines += [f"## {c}", "", "| factor | " + " | ".join(f"{t} {v} km/h" for t, v in CELLS) + " |",
                  "|---|" + "---|" * len(CELLS)]
        for fi, (name, extra) in enumerate(FACTORS):
            flags = " ".join(extra) or "-"
            lines.append(f"| {name} (`{flags}`) | " + " | ".join(res[(fi, c, t, v)] for t, v in CELLS) + " |")
        lines.append("")
    write_table(a.out, "\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
