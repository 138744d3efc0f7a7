"""What the controllers receive, against the ground truth: heading and offset MAE of the
/perception/lanes stream of logs written by `vpd infer` (synthetic logs, which carry
/ground_truth/state), joined on log_time.

    python training/eval_lanes.py OUT1.mcap [OUT2.mcap ...] [--json]

Reports, per log and over all frames: every heading and offset field of vpd.LaneEstimate
(`heading_rad`, the one the controllers get; `heading_lines_rad`, `heading_pose_rad`, the pose
head alone; `offset_m`; `offset_raw_m`), the share of valid frames, and the MAE of predicting 0
(the baseline a head that learnt nothing reaches).
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

FIELDS = ("heading_rad", "heading_lines_rad", "heading_pose_rad", "offset_m", "offset_raw_m")


def read(path: str) -> dict:
    """Per log_time: the ground truth's heading and offset, and the estimate's fields."""
    gt, est = {}, {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, msg in reader.iter_decoded_messages(
            topics=["/ground_truth/state", "/perception/lanes"]
        ):
            if channel.topic == "/ground_truth/state":
                gt[message.log_time] = (msg.heading_rad, msg.offset_m)
            else:
                est[message.log_time] = {k: getattr(msg, k) for k in FIELDS if hasattr(msg, k)} | {"valid": msg.valid}
    times = sorted(set(gt) & set(est))
    if not times:
        raise SystemExit(f"{path}: no frame has both /ground_truth/state and /perception/lanes (run `vpd infer` on a synthetic log)")
    out = {"gt_heading": np.array([gt[t][0] for t in times]), "gt_offset": np.array([gt[t][1] for t in times])}
    out["valid"] = np.array([est[t]["valid"] for t in times])
    for k in FIELDS:
        if k in est[times[0]]:
            out[k] = np.array([est[t][k] for t in times])
    return out


def summarise(d: dict) -> dict:
    r = {"frames": int(len(d["gt_heading"])), "valid_share": float(np.mean(d["valid"]))}
    for k in FIELDS:
        if k in d:
            ref = d["gt_heading"] if k.startswith("heading") else d["gt_offset"]
            r[f"{k}_mae"] = float(np.mean(np.abs(d[k] - ref)))
    r["zero_heading_mae"] = float(np.mean(np.abs(d["gt_heading"])))
    r["zero_offset_mae"] = float(np.mean(np.abs(d["gt_offset"])))
    return r


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("logs", nargs="+")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    per, allv = {}, {}
    for path in a.logs:
        d = read(path)
        per[path] = summarise(d)
        for k, v in d.items():
            allv.setdefault(k, []).append(v)
    total = summarise({k: np.concatenate(v) for k, v in allv.items()})
    if a.json:
        print(json.dumps({"logs": per, "all": total}, indent=1))
        return 0
    cols = [c for c in total if c != "frames"]
    print("log".ljust(40), "frames", *(c.replace("_mae", "").ljust(10) for c in cols))
    for name, r in list(per.items()) + [("all", total)]:
        print(name[-40:].ljust(40), str(r["frames"]).ljust(6), *(f"{r[c]:<10.4f}" for c in cols))
    return 0


if __name__ == "__main__":
    sys.exit(main())
