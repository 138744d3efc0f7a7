"""Table VIII with model perception: the four controllers on Tracks A and B at the paper's speeds,
every setting at its default (`vpd replay --mode closed --perception model`: the shipped model,
the Kalman lane estimator), beside the paper's numbers.

    python crates/vpd-replay/results/model_in_the_loop.py [--jobs 2] [--out crates/vpd-replay/results/model-in-the-loop.md]
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import os
import sys
import tempfile

from closed_loop import ReplayFailed, replay_closed, write_table

CELLS = [("track-a", 76), ("track-a", 80), ("track-b", 50), ("track-b", 60)]
CONTROLLERS = ["vpc-cilqr", "cilqr", "vpc-sqp", "sqp"]
PAPER = {  # Table VIII: heading MAE (rad) / offset MAE (m), MTUNet_1x in TORCS
    ("vpc-cilqr", "track-a", 76): "0.0086 / 0.0980", ("cilqr", "track-a", 76): "0.0083 / 0.1058",
    ("vpc-sqp", "track-a", 76): "0.0122 / 0.1071", ("sqp", "track-a", 76): "0.0118 / 0.1187",
    ("vpc-cilqr", "track-a", 80): "0.0099 / 0.1091", ("cilqr", "track-a", 80): "0.0098 / 0.1097",
    ("vpc-sqp", "track-a", 80): "left", ("sqp", "track-a", 80): "left",
    ("vpc-cilqr", "track-b", 50): "0.0079 / 0.0748", ("cilqr", "track-b", 50): "0.0074 / 0.0775",
    ("vpc-sqp", "track-b", 50): "0.0099 / 0.1286", ("sqp", "track-b", 50): "0.0121 / 0.1470",
    ("vpc-cilqr", "track-b", 60): "0.0078 / 0.0779", ("cilqr", "track-b", 60): "0.0079 / 0.0783",
    ("vpc-sqp", "track-b", 60): "0.0099 / 0.1083", ("sqp", "track-b", 60): "0.0112 / 0.1147",
}


def run(controller: str, track: str, speed: int, tmp: str, extra: list) -> dict:
    out = os.path.join(tmp, f"{controller}-{track}-{speed}.parquet")
    try:
        st, df = replay_closed(controller, track, speed, "model", out, extra)
    except ReplayFailed as e:
        return {"cell": f"error: {e}"}
    o = st["outcome"]
    h, d = df["true_heading_rad"].abs().mean(), df["true_offset_m"].abs().mean()
    eh = (df["est_heading_rad"] - df["true_heading_rad"]).abs().mean()
    ed = (df["est_offset_m"] - df["true_offset_m"]).abs().mean()
    cell = f"{h:.4f} / {d:.4f}, max {df['true_offset_m'].abs().max():.2f} m" if o["end"] == "finish" \
        else f"left at {o['s_m']:.0f} m"
    return {"cell": cell, "est": f"{eh:.4f} / {ed:.4f}", "rtf": st["real_time_factor"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default="crates/vpd-replay/results/model-in-the-loop.md")
    ap.add_argument("extra", nargs="*", help="more vpd replay flags (after --)")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp, cf.ThreadPoolExecutor(a.jobs) as ex:
        jobs = {(c, t, v): ex.submit(run, c, t, v, tmp, a.extra) for c in CONTROLLERS for t, v in CELLS}
        res = {k: f.result() for k, f in jobs.items()}
    rtf = [r["rtf"] for r in res.values() if "rtf" in r]
    lines = ["# Table VIII with model perception", "",
             "`python crates/vpd-replay/results/model_in_the_loop.py` (defaults: sync timing, TORCS car1-trb1 steering "
             "and grip, the shipped model, the Kalman lane estimator; seed 0). Cells: ours, heading MAE (rad) / offset MAE "
             "(m) and the largest offset of a finished lap, or where the car left the lane; (the paper's, MTUNet_1x in "
             "TORCS); [the estimate's own error against the truth over the run, heading / offset].", "",
             "| track, km/h | " + " | ".join(c.upper() for c in CONTROLLERS) + " |", "|---|" + "---|" * len(CONTROLLERS)]
    for t, v in CELLS:
        cells = []
        for c in CONTROLLERS:
            r = res[(c, t, v)]
            cells.append(f"{r['cell']} ({PAPER[(c, t, v)]})" + (f" [{r['est']}]" if "est" in r else ""))
        lines.append(f"| {t.replace('track-', '')}, {v} | " + " | ".join(cells) + " |")
    if rtf:
        lines += ["", f"Real-time factor of these runs ({a.jobs} in parallel on the 2 cores): {min(rtf):.1f}-{max(rtf):.1f}x."]
    write_table(a.out, "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
