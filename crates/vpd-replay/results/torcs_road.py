"""One lap of every installed TORCS road track with the defaults: the acceptance check of the
closed loop on roads that nothing was tuned on (Tracks A and B aside, these are evaluation tracks:
never tune or choose settings on them).

    python crates/vpd-replay/results/torcs_road.py [--perception oracle|model|mask] [--speed 76]
        [--controllers vpc-cilqr,cilqr] [--jobs 2] [--out FILE] [-- more vpd replay flags]

The tracks come from $TORCS_TRACKS (default /usr/share/games/torcs/tracks/road, Debian's
torcs-data); g-track-3 is Track A and is left out.
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import os
import sys
import tempfile

import polars as pl

from closed_loop import ReplayFailed, replay_closed, write_table

TRACKS = os.environ.get("TORCS_TRACKS", "/usr/share/games/torcs/tracks/road")


def tracks() -> list[tuple[str, str]]:
    out = []
    for name in sorted(os.listdir(TRACKS)):
        xml = os.path.join(TRACKS, name, f"{name}.xml")
        if name != "g-track-3" and os.path.isfile(xml):
            out.append((name, xml))
    return out


def run(controller: str, name: str, xml: str, a, tmp: str) -> dict:
    out = os.path.join(tmp, f"{controller}-{name}.parquet")
    try:
        st, df = replay_closed(controller, f"torcs:{xml}", a.speed, a.perception, out, a.extra)
    except ReplayFailed as e:
        return {"cell": f"error: {e}", "finish": False}
    o = st["outcome"]
    finish = o["end"] == "finish"
    if finish:
        cell = (f"{df['true_offset_m'].abs().mean():.3f}, max {df['true_offset_m'].abs().max():.2f} m, "
                f"min {df['speed_mps'].min() * 3.6:.0f} km/h")
    else:
        tail = df.filter(pl.col("s_m") > o["s_m"] - 40)
        k = tail["true_curvature_0"].abs().max()
        cell = f"left at {o['s_m']:.0f} m ({1 / k:.0f} m radius, {tail['speed_mps'].min() * 3.6:.0f} km/h)" if k > 0 \
            else f"left at {o['s_m']:.0f} m"
    return {"cell": cell, "finish": finish, "rtf": st["real_time_factor"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--perception", choices=["oracle", "model", "mask"], default="oracle")
    ap.add_argument("--speed", type=float, default=76)
    ap.add_argument("--controllers", default="vpc-cilqr,cilqr")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default=None, help="markdown table (default results/torcs-road-PERCEPTION-SPEED.md)")
    ap.add_argument("extra", nargs="*", help="more vpd replay flags (after --)")
    a = ap.parse_args(argv)
    if not os.path.isdir(TRACKS):
        print(f"no TORCS road tracks at {TRACKS} (apt install torcs-data, or set TORCS_TRACKS)", file=sys.stderr)
        return 2
    ctl = a.controllers.split(",")
    speed = f"{a.speed:g}"
    out_md = a.out or os.path.join(os.path.dirname(__file__), f"torcs-road-{a.perception}-{speed}.md")
    tr = tracks()
    with tempfile.TemporaryDirectory() as tmp, cf.ThreadPoolExecutor(a.jobs) as ex:
        jobs = {(c, n): ex.submit(run, c, n, x, a, tmp) for c in ctl for n, x in tr}
        res = {k: f.result() for k, f in jobs.items()}
    flags = " ".join(["--perception", a.perception, "--speed", speed, *a.extra])
    lines = [f"# TORCS road tracks, {a.perception} perception, {speed} km/h", "",
             f"`python crates/vpd-replay/results/torcs_road.py --perception {a.perception} --speed {speed}"
             f"{' -- ' + ' '.join(a.extra) if a.extra else ''}`: one lap of each installed TORCS road track but "
             f"g-track-3 (Track A), `vpd replay --mode closed {flags}` with every other setting at its default, "
             "seed 0. Nothing was tuned on these tracks. Cells: offset MAE, the largest offset and the lowest speed "
             "of a finished lap, or where the car left the lane (the radius and speed there).", "",
             "| track | " + " | ".join(c.upper() for c in ctl) + " |", "|---|" + "---|" * len(ctl)]
    for n, _ in tr:
        lines.append(f"| {n} | " + " | ".join(res[(c, n)]["cell"] for c in ctl) + " |")
    lines.append("| **laps finished** | " + " | ".join(
        f"**{sum(res[(c, n)]['finish'] for n, _ in tr)} of {len(tr)}**" for c in ctl) + " |")
    rtf = [r["rtf"] for r in res.values() if "rtf" in r]
    if rtf:
        lines += ["", f"Real-time factor ({a.jobs} runs in parallel on this machine's 2 cores): "
                      f"{min(rtf):.1f}-{max(rtf):.1f}x."]
    write_table(out_md, "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
