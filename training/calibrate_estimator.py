"""Measure a model's lane-estimator parameters on its own training roads and store them in the
model: the gain and noise of each per-frame measurement the Kalman estimator uses (lane-fit
offset, line heading, pose-head heading), as JSON under the ONNX metadata `vpd.lane_estimator`
(read by vpd-perception's KalmanParams; missing keys keep the defaults).

    python training/calibrate_estimator.py --model runs/model/model.onnx --out runs/model/model.cal.onnx \\
        data/logs2/a-free.mcap data/logs2/r1-free.mcap ...

For each log (synthetic, with /ground_truth/state) it runs `vpd infer --lane-estimator paper`, then
fits z = gain * truth by least squares with the residuals beyond 3 MADs left out (lines fitted to
the wrong marking), and takes the noise as 1.4826 MAD of the residuals, times --inflate: a model's
errors are correlated from frame to frame, so a filter that took them as independent would trust
them too much (the factor is chosen on held-out roads; see models/mtunet-compact.md).
Give training logs only: the held-out roads are for measuring the result.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np
import onnx

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import eval_lanes  # noqa: E402

MEASUREMENTS = [  # (LaneEstimate field, truth, gain key, noise key, only frames with two lines)
    ("offset_raw_m", "gt_offset", "gain_offset", "r_offset", True),
    ("heading_lines_rad", "gt_heading", "gain_heading_lines", "r_heading_lines", True),
    ("heading_pose_rad", "gt_heading", "gain_heading_pose", "r_heading_pose", False),
]


def robust_gain(z: np.ndarray, x: np.ndarray) -> tuple[float, float, float]:
    """(gain, noise sd, share of frames kept) of z = gain x + noise."""
    keep = np.isfinite(z) & np.isfinite(x)
    g = 1.0
    for _ in range(5):
        g = float(np.sum(z[keep] * x[keep]) / max(np.sum(x[keep] ** 2), 1e-12))
        r = z - g * x
        mad = float(np.median(np.abs(r[keep] - np.median(r[keep]))))
        keep = np.isfinite(z) & np.isfinite(x) & (np.abs(r) <= 3 * 1.4826 * max(mad, 1e-9))
    r = (z - g * x)[keep]
    sd = 1.4826 * float(np.median(np.abs(r - np.median(r))))
    return g, sd, float(np.mean(keep))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("logs", nargs="+", help="synthetic logs of training roads")
    p.add_argument("--model", required=True)
    p.add_argument("--out", required=True, help="the model with the metadata (never the input)")
    p.add_argument("--inflate", type=float, default=2.0, help="factor on the measured noise (correlated errors)")
    p.add_argument("--vpd", default=os.environ.get("VPD_BIN", "vpd"))
    a = p.parse_args(argv)
    if os.path.abspath(a.out) == os.path.abspath(a.model):
        raise SystemExit(f"--out {a.out}: that is the input model; name another file")
    data: dict[str, list] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for i, log in enumerate(a.logs):
            out = os.path.join(tmp, f"{i}.mcap")
            r = subprocess.run([a.vpd, "-q", "infer", log, "-o", out, "--model", a.model, "--lane-estimator", "paper"],
                               capture_output=True, text=True)
            if r.returncode != 0:
                raise SystemExit(f"vpd infer {log}: {r.stderr.strip()}")
            for k, v in eval_lanes.read(out).items():
                data.setdefault(k, []).append(v)
    d = {k: np.concatenate(v) for k, v in data.items()}
    params, report = {}, {}
    for field, truth, gk, rk, lines_only in MEASUREMENTS:
        sel = d["valid"] if lines_only else np.ones_like(d["valid"])
        g, sd, kept = robust_gain(d[field][sel], d[truth][sel])
        params[gk] = round(g, 4)
        params[rk] = round(sd * a.inflate, 5)
        report[field] = {"gain": round(g, 4), "noise_sd": round(sd, 5), "kept": round(kept, 3)}
    params_json = json.dumps(params, sort_keys=True)
    m = onnx.load(a.model)
    props = {e.key: e.value for e in m.metadata_props}
    props["vpd.lane_estimator"] = params_json
    props["vpd.lane_estimator_calibration"] = json.dumps(
        {"logs": [os.path.basename(x) for x in a.logs], "frames": int(len(d["valid"])), "inflate": a.inflate,
         "measurements": report}, sort_keys=True)
    del m.metadata_props[:]
    for k, v in props.items():
        m.metadata_props.add(key=k, value=v)
    tmp = a.out + ".tmp"
    onnx.save(m, tmp)
    os.replace(tmp, a.out)
    print(json.dumps({"vpd.lane_estimator": params, "measured": report}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
