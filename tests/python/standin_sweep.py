"""A STAND-IN for `vpd sweep` output, for the notebook tests until the closed-loop engine lands.

It writes Hive-partitioned per-frame metrics files that follow crates/vpd-replay/SCHEMA.md
exactly: the columns, their order, types and nullability are parsed from SCHEMA.md itself, and
the footer carries the same key-value metadata (plus `vpd.standin`, so nobody mistakes these
numbers for results). The dynamics are a toy: a kinematic car on a curvature profile, a linear
steering law per "controller" with the paper's Table IX delays, noisy oracle perception. The
numbers mean nothing; the shape of the table is what the notebooks need.

    python tests/python/standin_sweep.py OUT_DIR      # writes OUT_DIR/controller=…/…/part-0.parquet
"""
from __future__ import annotations

import json
import math
import pathlib
import re
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

ROOT = pathlib.Path(__file__).resolve().parents[2]
SCHEMA_MD = ROOT / "crates" / "vpd-replay" / "SCHEMA.md"

ARROW = {"f64": pa.float64(), "f64?": pa.float64(), "u32": pa.uint32(), "u64": pa.uint64(), "bool": pa.bool_()}

# Table IX, ms (as crates/vpd-replay/src/latency.rs).
MTUNET_MS, VPC_MS = 24.52, 15.56
LAT_MS = {"cilqr": 0.58, "sqp": 9.70, "stanley": 0.0}
LON_MS = {"cilqr": 0.65, "sqp": 14.01, "stanley": 0.65}


def schema_columns(path: pathlib.Path = SCHEMA_MD) -> list[tuple[str, str]]:
    """(name, SCHEMA.md type) of every column, in table order."""
    cols = []
    in_columns = False
    for line in path.read_text().splitlines():
        if line.startswith("## "):
            in_columns = line.strip() == "## Columns"
            continue
        m = re.match(r"\|\s*`([a-z0-9_]+)`\s*\|\s*([a-z0-9?]+)\s*\|", line)
        if in_columns and m:
            cols.append((m.group(1), m.group(2)))
    if not cols:
        raise ValueError(f"{path}: no column table found under '## Columns'")
    return cols


def arrow_schema(path: pathlib.Path = SCHEMA_MD) -> pa.Schema:
    return pa.schema([pa.field(n, ARROW[t], nullable=t.endswith("?")) for n, t in schema_columns(path)])


def family(controller: str) -> tuple[str, bool]:
    return {"vpc-cilqr": ("cilqr", True), "cilqr": ("cilqr", False), "vpc-sqp": ("sqp", True), "sqp": ("sqp", False)}.get(
        controller, ("stanley", False)
    )


def curvature(track: str, s: np.ndarray) -> np.ndarray:
    """A toy curvature profile: smooth arcs (left and right) between straights."""
    kmax = 0.05 if track == "track-b" else 0.033
    # Arcs of 120 m every 250 m, alternating left/right, raised-cosine entries.
    phase = np.mod(s, 250.0)
    sign = np.where(np.mod(np.floor(s / 250.0), 2) == 0, 1.0, -1.0)
    shape = np.where((phase > 100) & (phase < 220), 0.5 - 0.5 * np.cos(2 * np.pi * (phase - 100) / 120.0), 0.0)
    return sign * kmax * shape


def latency_ms(profile, fam: str, vpc: bool) -> tuple[float, float]:
    if isinstance(profile, dict):
        ms = profile["fixed"]["ms"]
        return ms, ms
    return MTUNET_MS + (VPC_MS if vpc else 0.0) + LAT_MS[fam], LON_MS[fam]


def latency_label(profile) -> str:
    return f"fixed-{profile['fixed']['ms']:g}" if isinstance(profile, dict) else profile


def run_cell(controller: str, track: str, speed_kmh: float, profile, seed: int, distance_m: float, control_hz=150.0, camera_hz=30.0):
    """Rows (dict of column -> array) and the outcome of one toy run."""
    rng = np.random.default_rng(seed)
    fam, vpc = family(controller)
    dt = 1.0 / control_hz
    v = speed_kmh / 3.6
    n = int(distance_m / v / dt)
    lat_ms, lon_ms = latency_ms(profile, fam, vpc)
    delay = max(1, int(round(lat_ms / 1000.0 / dt)))
    wheelbase = 2.64
    # Gains and curvature feed-forward: the "SQP" law is softer and feeds less curvature forward,
    # so it leaves the lane in the faster run; VPC adds the curvature 10 m ahead.
    k_off, k_head, ff = {"cilqr": (0.12, 0.9, 0.9), "sqp": (0.04, 0.6, 0.45), "stanley": (0.05, 0.5, 0.3)}[fam]
    cam_every = int(round(control_hz / camera_hz))
    cols = {name: [] for name, _ in schema_columns()}
    y = 0.0  # offset, m
    psi = 0.0  # heading relative to the road, rad
    s = 0.0
    queue = [0.0] * delay
    wheel = 0.0
    est = (0.0, 0.0, 0.0, 0.0)
    cam = 0
    end = "distance_limit"
    for k in range(n):
        new_frame = k % cam_every == 0
        kap0 = float(curvature(track, np.array([s]))[0])
        kap10 = float(curvature(track, np.array([s + 10.0]))[0])
        if new_frame:
            cam = k // cam_every
            est = (
                psi + rng.normal(0, 0.005),
                y + rng.normal(0, 0.03),
                kap0 + rng.normal(0, 0.0005),
                kap10 + rng.normal(0, 0.0005),
            )
        e_psi, e_y, e_k0, e_k10 = est
        steer_rad = -(k_off * e_y + k_head * e_psi) + ff * wheelbase * e_k0
        corr = (0.1 * wheelbase * e_k10 / (math.pi / 6)) if vpc else 0.0
        steer_cmd = float(np.clip(steer_rad / (math.pi / 6) + corr, -1.0, 1.0))
        queue.append(steer_cmd)
        applied = queue.pop(0)
        # Actuator: rate limit.
        wheel += float(np.clip(applied * math.pi / 6 - wheel, -0.5 * dt, 0.5 * dt))
        lat_us = {"cilqr": 580.0, "sqp": 9700.0, "stanley": 2.0}[fam] * float(rng.lognormal(0.0, 0.25))
        row = {
            "frame": k,
            "t_s": k * dt,
            "log_time_ns": int(round(k * dt * 1e9)),
            "s_m": s,
            "camera_frame": cam,
            "new_frame": new_frame,
            "perception_valid": True,
            "true_heading_rad": psi,
            "true_offset_m": y,
            "true_curvature_0": kap0,
            "true_curvature_10": kap10,
            "est_heading_rad": e_psi,
            "est_offset_m": e_y,
            "est_curvature_0": e_k0,
            "est_curvature_10": e_k10,
            "speed_mps": v,
            "accel_mps2": 0.0,
            "target_speed_mps": v,
            "lead_present": False,
            "lead_gap_m": None,
            "lead_speed_mps": None,
            "radar_gap_m": None,
            "radar_lead_speed_mps": None,
            "steer_cmd": steer_cmd,
            "steer_rad": steer_cmd * math.pi / 6,
            "vpc_correction": corr,
            "accel_cmd": 0.0,
            "brake_cmd": 0.0,
            "jerk_mps3": 0.0,
            "following": False,
            "applied_steer_cmd": applied,
            "applied_accel_cmd": 0.0,
            "applied_brake_cmd": 0.0,
            "wheel_angle_rad": wheel,
            "lat_iterations": 0 if fam == "stanley" else int(rng.integers(3, 12)),
            "lat_outer_iterations": 0 if fam == "stanley" else int(rng.integers(1, 4)),
            "lat_cost": None if fam == "stanley" else float(20 * y * y + 20 * psi * psi),
            "lat_converged": True,
            "lat_solve_time_us": lat_us,
            "lon_iterations": 0,
            "lon_cost": None,
            "lon_solve_time_us": 0.0,
            "control_time_us": lat_us + float(rng.uniform(5, 15)),
            "render_time_ms": float(rng.uniform(2.0, 4.0)) if new_frame else 0.0,
            "inference_ms": 0.0,
            "postprocess_ms": float(rng.uniform(0.3, 0.6)) if new_frame else 0.0,
            "perception_time_ms": float(rng.uniform(0.01, 0.02)) if new_frame else 0.0,
            "lat_latency_ms": lat_ms,
            "lon_latency_ms": lon_ms,
            "rec_steer_cmd": None,
            "rec_accel_cmd": None,
            "rec_brake_cmd": None,
            "steer_diff": None,
            "accel_diff": None,
            "departed": abs(y) > 2.0,
            "collided": False,
        }
        for c in cols:
            cols[c].append(row[c])
        if row["departed"]:
            end = "departure"
            break
        # Kinematic bicycle relative to the road, with an understeer gradient (faster, wider).
        psi += dt * (v * math.tan(wheel) / (wheelbase * (1.0 + 0.0011 * v * v)) - v * kap0)
        y += dt * v * math.sin(psi)
        s += dt * v * math.cos(psi)
    outcome = {"end": end, "frames": len(cols["frame"]), "t_s": cols["t_s"][-1], "s_m": cols["s_m"][-1], "offset_m": cols["true_offset_m"][-1]}
    return cols, outcome


def write_cell(root: pathlib.Path, controller: str, track: str, speed_kmh: float, profile, seed=0, distance_m=600.0) -> pathlib.Path:
    cols, outcome = run_cell(controller, track, speed_kmh, profile, seed, distance_m)
    schema = arrow_schema()
    config = {
        "mode": "closed", "controller": controller, "track": track, "speed_kmh": speed_kmh, "scenario": "free",
        "perception": "oracle", "latency": profile, "seed": seed, "log": None, "model": None, "control_hz": 150.0,
        "camera_hz": 30.0, "steering_disabled": False, "noise_heading_rad": 0.005, "noise_offset_m": 0.03,
        "noise_curvature": 0.0005, "laps": 1, "max_distance_m": distance_m,
    }
    meta = {
        "vpd.config": json.dumps(config), "vpd.version": "standin", "vpd.git_sha": "unknown", "vpd.model_sha256": "",
        "vpd.seed": str(seed), "vpd.outcome": json.dumps(outcome), "vpd.metrics_schema": "1",
        "vpd.standin": "tests/python/standin_sweep.py: toy dynamics, not vpd results",
    }
    table = pa.table({n: pa.array(cols[n], type=schema.field(n).type) for n in schema.names}, schema=schema.with_metadata(meta))
    speed = f"{speed_kmh:g}"
    d = root / f"controller={controller}" / f"track={track}" / f"speed={speed}" / f"latency={latency_label(profile)}" / "perception=oracle"
    d.mkdir(parents=True, exist_ok=True)
    path = d / "part-0.parquet"
    pq.write_table(table, path, compression="zstd", row_group_size=4096)
    return path


def make_sweep(root: pathlib.Path, distance_m: float = 600.0) -> list[pathlib.Path]:
    """The stand-in grid: four controllers, track-a at 76 and 80 km/h, paper latency, plus a
    fixed 80 ms profile at 76 km/h for the latency notebook."""
    out = []
    for c in ["vpc-cilqr", "cilqr", "vpc-sqp", "sqp"]:
        for speed in [76.0, 80.0]:
            out.append(write_cell(root, c, "track-a", speed, "paper", distance_m=distance_m))
        out.append(write_cell(root, c, "track-a", 76.0, {"fixed": {"ms": 80.0}}, distance_m=distance_m))
    return out


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    for p in make_sweep(pathlib.Path(sys.argv[1])):
        print(p)
