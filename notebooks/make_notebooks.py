"""Writes the notebooks of this folder from the cells below, with no outputs.

    python notebooks/make_notebooks.py          # rewrite notebooks/*.ipynb
    python notebooks/make_notebooks.py --check  # exit 1 when a committed notebook differs

Edit the cells here, not the .ipynb files: the test (tests/python/test_notebooks.py) checks that the
committed notebooks are exactly what this script writes, carry no outputs, and run.
"""
from __future__ import annotations

import pathlib
import sys
import textwrap

import nbformat

HERE = pathlib.Path(__file__).resolve().parent


def md(text: str):
    return ("markdown", text)


def code(text: str):
    return ("code", text)


# Shared by every notebook: where the data is. Each notebook stays self-contained (a user can copy
# one out), so this is pasted into each rather than imported.
SETUP = '''
import json
import os
import pathlib

import matplotlib.pyplot as plt
import numpy as np
import polars as pl

pl.Config.set_tbl_rows(40)
pl.Config.set_tbl_cols(20)
pl.Config.set_fmt_str_lengths(80)
pl.Config.set_tbl_width_chars(200)


def repo_root() -> pathlib.Path:
    """The vpd checkout this notebook lives in (for the defaults below)."""
    here = pathlib.Path.cwd().resolve()
    for p in [here, *here.parents]:
        if (p / "Cargo.toml").exists() and (p / "notebooks").is_dir():
            return p
    return here


ROOT = repo_root()
'''

SWEEP_VARS = '''
# The sweep to read: VPD_SWEEP_DIR, else out/sweep of the checkout (made by docs/polars.md's demo).
SWEEP = pathlib.Path(os.environ.get("VPD_SWEEP_DIR", ROOT / "out" / "sweep"))
# The Hive partitions `vpd sweep` writes; giving their types keeps `speed=76` and `speed=80.5`
# one Float64 column and `latency=fixed-20` a string.
HIVE = {"controller": pl.String, "track": pl.String, "speed": pl.Float64, "latency": pl.String, "perception": pl.String}
'''

SWEEP_SETUP = SWEEP_VARS + '''KEYS = list(HIVE)
CONTROLLER_ORDER = ["vpc-cilqr", "cilqr", "vpc-sqp", "sqp", "stanley"]
assert SWEEP.is_dir(), f"no sweep at {SWEEP}: set VPD_SWEEP_DIR or run the demo in docs/polars.md"

frames = pl.scan_parquet(str(SWEEP / "**" / "*.parquet"), hive_partitioning=True, hive_schema=HIVE)


def run_table(root: pathlib.Path) -> pl.DataFrame:
    """One row per run: its partition, configuration and outcome, from each file's footer."""
    rows = []
    for path in sorted(root.glob("**/*.parquet")):
        meta = pl.read_parquet_metadata(path)
        part = dict(p.split("=", 1) for p in path.relative_to(root).parent.parts if "=" in p)
        config = json.loads(meta.get("vpd.config", "{}"))
        outcome = json.loads(meta.get("vpd.outcome", "null")) or {}
        rows.append({
            **{k: part.get(k) for k in KEYS},
            "scenario": config.get("scenario", "free"),
            "seed": config.get("seed"),
            "end": outcome.get("end"),
            "end_s_m": outcome.get("s_m"),
            "end_offset_m": outcome.get("offset_m"),
            "vpd_version": meta.get("vpd.version"),
            "git_sha": meta.get("vpd.git_sha"),
            "path": str(path.relative_to(root)),
        })
    return pl.DataFrame(rows).with_columns(pl.col("speed").cast(pl.Float64))


runs = run_table(SWEEP)
runs
'''


CONTROLLERS = [
    md("""
# Controllers: a sweep read with Polars

This notebook reads a `vpd sweep` folder, compares the controllers as the paper's Table VIII does,
draws heading and offset against distance, and looks at where and why the car left the lane.

A sweep is a Hive-partitioned folder, `controller=…/track=…/speed=…/latency=…/perception=…/part-0.parquet`,
one file per closed-loop run with one row per control tick (150 Hz). The columns and their units are in
[crates/vpd-replay/SCHEMA.md](../crates/vpd-replay/SCHEMA.md). Point the notebook at your own sweep with
`VPD_SWEEP_DIR=/path/to/sweep`.
"""),
    code(SETUP + SWEEP_SETUP),
    md("""
## The table, lazily

`scan_parquet` reads nothing yet: it plans. The partition values become columns, so one query covers every run.
Only the columns a query names are read from disk.
"""),
    code('''
print(frames.collect_schema().len(), "columns")
frames.group_by(KEYS).agg(ticks=pl.len(), distance_m=pl.col("s_m").max(), t_s=pl.col("t_s").max()).sort(KEYS).collect()
'''),
    md("""
## Table VIII: lane keeping

The paper's MAE is the error of the true trajectory from its reference: |heading| and |offset| from the lane
centre, over the whole run (the truth comes from the synthetic world's ground truth; where a run has none, the
estimate stands in, as `vpd report` does). A run that left the lane is marked, as the paper's "-".
"""),
    code('''
# The paper's Table VIII, lane keeping: heading MAE (rad), offset MAE (m); null where the car left the lane.
paper = pl.DataFrame(
    [
        ("track-a", 76.0, "vpc-cilqr", 0.0086, 0.0980), ("track-a", 76.0, "cilqr", 0.0083, 0.1058),
        ("track-a", 76.0, "vpc-sqp", 0.0122, 0.1071), ("track-a", 76.0, "sqp", 0.0118, 0.1187),
        ("track-a", 80.0, "vpc-cilqr", 0.0099, 0.1091), ("track-a", 80.0, "cilqr", 0.0098, 0.1097),
        ("track-a", 80.0, "vpc-sqp", None, None), ("track-a", 80.0, "sqp", None, None),
        ("track-b", 50.0, "vpc-cilqr", 0.0079, 0.0748), ("track-b", 50.0, "cilqr", 0.0074, 0.0775),
        ("track-b", 50.0, "vpc-sqp", 0.0099, 0.1286), ("track-b", 50.0, "sqp", 0.0121, 0.1470),
        ("track-b", 60.0, "vpc-cilqr", 0.0078, 0.0779), ("track-b", 60.0, "cilqr", 0.0079, 0.0783),
        ("track-b", 60.0, "vpc-sqp", 0.0099, 0.1083), ("track-b", 60.0, "sqp", 0.0112, 0.1147),
    ],
    schema={"track": pl.String, "speed": pl.Float64, "controller": pl.String, "paper_heading_mae": pl.Float64, "paper_offset_mae": pl.Float64},
    orient="row",
)

lane_keeping = (
    frames.join(runs.lazy().select(*KEYS, "scenario", "end", "end_s_m"), on=KEYS)
    .filter(pl.col("scenario") == "free")
    .group_by(KEYS)
    .agg(
        heading_mae=pl.coalesce("true_heading_rad", "est_heading_rad").abs().mean(),
        offset_mae=pl.coalesce("true_offset_m", "est_offset_m").abs().mean(),
        max_abs_offset=pl.coalesce("true_offset_m", "est_offset_m").abs().max(),
        ground_truth=pl.col("true_offset_m").is_not_null().all(),
        end=pl.col("end").first(),
        end_s_m=pl.col("end_s_m").first(),
    )
    .join(paper.lazy(), on=["track", "speed", "controller"], how="left")
    .with_columns(order=pl.col("controller").replace_strict(CONTROLLER_ORDER, list(range(len(CONTROLLER_ORDER))), default=99))
    .sort("latency", "perception", "track", "speed", "order")
    .drop("order")
    .collect()
)
lane_keeping
'''),
    md("""
The same numbers laid out as the paper prints them: one row per track and speed, a column per controller,
`heading / offset`, and `-` where the car left the lane.
"""),
    code('''
def cell(heading, offset, end):
    return "-" if end == "departure" else f"{heading:.4f} / {offset:.4f}"


table_viii = (
    lane_keeping.with_columns(
        value=pl.struct("heading_mae", "offset_mae", "end").map_elements(
            lambda r: cell(r["heading_mae"], r["offset_mae"], r["end"]), return_dtype=pl.String
        )
    )
    .pivot(on="controller", index=["latency", "perception", "track", "speed"], values="value")
    .sort("latency", "perception", "track", "speed")
)
present = [c for c in CONTROLLER_ORDER if c in table_viii.columns]
table_viii.select("latency", "perception", "track", "speed", *present, *[c for c in table_viii.columns if c not in present and c not in ("latency", "perception", "track", "speed")])
'''),
    md("""
### Car following

For car-following runs (`--scenario car-following`) the paper reports the MAE of speed against the lead car's
and of the gap against the reference gap D_r = 11 m (Table VII), over 1150-1550 m of track B (Table VIII, note a).
"""),
    code('''
REF_GAP_M, WINDOW = 11.0, (1150.0, 1550.0)
car_following = (
    frames.join(runs.lazy().select(*KEYS, "scenario"), on=KEYS)
    .filter((pl.col("scenario") == "car-following") & pl.col("s_m").is_between(*WINDOW))
    .group_by(KEYS)
    .agg(
        speed_mae=(pl.col("speed_mps") - pl.coalesce("lead_speed_mps", "radar_lead_speed_mps")).abs().mean(),
        gap_mae=(pl.coalesce("lead_gap_m", "radar_gap_m") - REF_GAP_M).abs().mean(),
        ticks=pl.len(),
    )
    .sort(KEYS)
    .collect()
)
paper_cf = {"cilqr": (0.1971, 0.4201), "sqp": (0.2629, 0.4930)}
if car_following.is_empty():
    print("no car-following runs in this sweep (vpd sweep --scenario car-following --tracks track-b makes them)")
else:
    print("paper, track B: longitudinal CILQR v MAE 0.1971 m/s, D MAE 0.4201 m; SQP 0.2629, 0.4930")
car_following
'''),
    md("""
## Heading and offset against distance

One figure per track, speed and latency profile, a line per controller, as the paper's Figs. 10-13. The table
has 150 rows a second; the camera-frame rows (`new_frame`, 30 Hz) are plenty for a plot. A cross marks where a
run left the lane.
"""),
    code('''
trace = (
    frames.filter(pl.col("new_frame") | pl.col("departed"))
    .select(*KEYS, "s_m", heading=pl.coalesce("true_heading_rad", "est_heading_rad"), offset=pl.coalesce("true_offset_m", "est_offset_m"), departed="departed")
    .sort(*KEYS, "s_m")
    .collect()
)
groups = trace.select("track", "speed", "latency", "perception").unique().sort("track", "speed", "latency", "perception")
for track, speed, latency, perception in groups.iter_rows():
    g = trace.filter((pl.col("track") == track) & (pl.col("speed") == speed) & (pl.col("latency") == latency) & (pl.col("perception") == perception))
    fig, (ax_h, ax_o) = plt.subplots(2, 1, figsize=(10, 5), sharex=True)
    for ctl in [c for c in CONTROLLER_ORDER if c in g["controller"].unique()] + sorted(set(g["controller"]) - set(CONTROLLER_ORDER)):
        r = g.filter(pl.col("controller") == ctl)
        line, = ax_h.plot(r["s_m"], r["heading"], lw=0.8, label=ctl)
        ax_o.plot(r["s_m"], r["offset"], lw=0.8, color=line.get_color())
        d = r.filter(pl.col("departed"))
        ax_o.plot(d["s_m"], d["offset"], "x", color=line.get_color(), ms=10)
    ax_h.set_ylabel("heading (rad)")
    ax_o.set_ylabel("offset (m)")
    ax_o.set_xlabel("distance (m)")
    ax_o.axhline(2.0, color="grey", ls=":", lw=0.8)
    ax_o.axhline(-2.0, color="grey", ls=":", lw=0.8)
    ax_h.legend(ncol=5, fontsize=8)
    ax_h.set_title(f"{track}, {speed:g} km/h, latency {latency}, perception {perception}")
    fig.tight_layout()
    plt.show()
'''),
    md("""
## Where and why the car left the lane

A run ends at the first tick with |true offset| > 2 m (`departed`); its footer's `vpd.outcome` says where. For
each departure we look at the seconds before it and ask the usual questions:

- **Curve or straight?** The road curvature at the car, and the lateral acceleration the curve asks for, v²κ.
- **Ran wide?** Offset to the outside of the curve (offset positive left, curvature positive for a left turn:
  outside means their signs differ), the sign of too little steering.
- **Steering saturated?** The share of ticks with |steer_cmd| at its limit of 1.
- **Oscillating?** Sign changes of the offset: the loop's delay or gains, not the curve.
- **Perception?** The error of the offset the controllers were given against the truth.
- **Latency:** the delay from camera frame to actuator the run used.
"""),
    code('''
LOOKBACK_S = 3.0
departures = runs.filter(pl.col("end") == "departure").select(*KEYS, "end_s_m")
if departures.is_empty():
    print("no run left the lane in this sweep")

before = (
    frames.join(departures.lazy(), on=KEYS)
    .with_columns(t_end=pl.col("t_s").max().over(KEYS))
    .filter(pl.col("t_s") >= pl.col("t_end") - LOOKBACK_S)
    .collect()
)
why = (
    before.group_by(KEYS)
    .agg(
        at_s_m=pl.col("s_m").max(),
        offset_m=pl.col("true_offset_m").last(),
        curvature=pl.col("true_curvature_0").last(),
        lat_accel_demand=(pl.col("speed_mps") ** 2 * pl.col("true_curvature_0")).abs().last(),
        outside=(pl.col("true_offset_m").last().sign() != pl.col("true_curvature_0").last().sign())
        & (pl.col("true_curvature_0").last().abs() > 1e-3),
        saturated_share=(pl.col("steer_cmd").abs() >= 0.999).mean(),
        offset_sign_changes=(pl.col("true_offset_m").sign().diff().fill_null(0) != 0).sum(),
        perception_offset_err=(pl.col("est_offset_m") - pl.col("true_offset_m")).abs().mean(),
        lat_latency_ms=pl.col("lat_latency_ms").mean(),
    )
    .sort(KEYS)
)


def diagnose(r) -> str:
    reasons = []
    if r["outside"]:
        reasons.append(f"ran wide in a curve (kappa {r['curvature']:.4f} 1/m, v^2 kappa {r['lat_accel_demand']:.1f} m/s^2)")
    if r["saturated_share"] > 0.2:
        reasons.append(f"steering saturated {100 * r['saturated_share']:.0f}% of the last {LOOKBACK_S:g} s")
    if r["offset_sign_changes"] >= 4:
        reasons.append(f"oscillating ({r['offset_sign_changes']} sign changes)")
    if r["perception_offset_err"] > 0.3:
        reasons.append(f"perception offset error {r['perception_offset_err']:.2f} m")
    return "; ".join(reasons) or "drifted out (none of the checks above)"


why = why.with_columns(why=pl.struct(why.columns).map_elements(diagnose, return_dtype=pl.String)) if not why.is_empty() else why
why
'''),
    md("""
Where on the track: the curvature profile (from the runs' ground truth) with the departures marked, and the last
seconds of each departed run: offset true and as given to the controllers, and steering asked and applied.
"""),
    code('''
if not departures.is_empty():
    profile = (
        frames.filter(pl.col("new_frame"))
        .group_by("track", (pl.col("s_m") / 5).floor().alias("bin"))
        .agg(s_m=pl.col("s_m").mean(), curvature=pl.col("true_curvature_0").mean())
        .sort("track", "s_m")
        .collect()
    )
    for track in why["track"].unique().sort():
        fig, ax = plt.subplots(figsize=(10, 2.5))
        p = profile.filter(pl.col("track") == track)
        ax.plot(p["s_m"], p["curvature"], color="k", lw=0.8)
        for r in why.filter(pl.col("track") == track).iter_rows(named=True):
            ax.axvline(r["at_s_m"], color="r", lw=0.8)
            ax.annotate(f"{r['controller']} {r['speed']:g} km/h {r['latency']}", (r["at_s_m"], 0), rotation=90, fontsize=7, va="bottom")
        ax.set_xlabel("distance (m)")
        ax.set_ylabel("curvature (1/m)")
        ax.set_title(f"{track}: departures")
        fig.tight_layout()
        plt.show()

    for key, g in before.sort("t_s").group_by(KEYS, maintain_order=True):
        fig, (ax_o, ax_s) = plt.subplots(1, 2, figsize=(11, 3))
        ax_o.plot(g["s_m"], g["true_offset_m"], label="true offset")
        ax_o.plot(g["s_m"], g["est_offset_m"], lw=0.7, label="given to the controllers")
        ax_o.set_xlabel("distance (m)")
        ax_o.set_ylabel("offset (m)")
        ax_o.legend(fontsize=8)
        ax_s.plot(g["s_m"], g["steer_cmd"], label="steer_cmd")
        ax_s.plot(g["s_m"], g["applied_steer_cmd"], label="applied (after latency)")
        ax_s.plot(g["s_m"], g["vpc_correction"], lw=0.7, label="VPC correction")
        ax_s.set_xlabel("distance (m)")
        ax_s.set_ylabel("normalised steering")
        ax_s.legend(fontsize=8)
        fig.suptitle(" / ".join(f"{k}={v}" for k, v in zip(KEYS, key)))
        fig.tight_layout()
        plt.show()
'''),
    md("""
## Saving the tables

When `VPD_NOTEBOOK_OUT` names a folder, the tables above are written there as Parquet, for other tools (the
test compares them with `vpd report`).
"""),
    code('''
SAVE = os.environ.get("VPD_NOTEBOOK_OUT")
if SAVE:
    pathlib.Path(SAVE).mkdir(parents=True, exist_ok=True)
    lane_keeping.write_parquet(pathlib.Path(SAVE) / "controllers_lane_keeping.parquet")
    car_following.write_parquet(pathlib.Path(SAVE) / "controllers_car_following.parquet")
    why.write_parquet(pathlib.Path(SAVE) / "controllers_departures.parquet")
    print("wrote", sorted(p.name for p in pathlib.Path(SAVE).glob("controllers_*")))
'''),
]


PERCEPTION = [
    md("""
# Perception against ground truth

This notebook reads MCAP logs that carry both the model's estimates (`/perception/lanes`, `vpd.LaneEstimate`) and
the synthetic world's truth (`/ground_truth/state`, `vpd.GroundTruth`), such as `vpd synth` followed by
`vpd infer`, or a closed-loop `vpd replay --record` run. It reads them with the `vpd` Python package
(`vpd.read`: every topic of an MCAP file as a Polars DataFrame, decoded in Rust from the schemas stored in the
file; `pip install ./python/vpd`), joins them on `log_time` with Polars, and breaks the error down by track,
road curvature and speed. Last, the worst frames are shown with their camera images, read back from the log.

Set `VPD_LOG` to one log, or several separated by `:` (`os.pathsep`); the default is `out/perception.mcap`
of the checkout.
"""),
    code(SETUP + """
import io

import vpd
from PIL import Image

LOGS = [pathlib.Path(p) for p in os.environ.get("VPD_LOG", str(ROOT / "out" / "perception.mcap")).split(os.pathsep) if p]
for log in LOGS:
    assert log.is_file(), f"no log at {log}: set VPD_LOG or run the demo in docs/polars.md"
LOGS
"""),
    md("""
## Decoding the logs

`vpd.read` gives each topic as a DataFrame: `log_time`, then the message's fields (nested messages as dotted
names, enums by name, repeated fields as lists). Only the three topics we need are read, and only the chunks that
hold them are decompressed. `log_time` is the camera frame's capture time: the estimate of a frame and the truth
of that frame carry the same one; it is kept here as ns since the Unix epoch (an integer) for the arithmetic
below. `t_s` counts seconds from the log's first message (a synthetic log starts at its `--start-time`,
2024-01-01 by default; a recorded one whenever it was recorded).
"""),
    code('''
GT, LANES, EGO, CAMERA, MASK = "/ground_truth/state", "/perception/lanes", "/ego/state", "/camera/front", "/perception/lane_mask"
GT_MASK = "/ground_truth/lane_mask"
ROAD_TYPES = {"ROAD_TYPE_LEFT": "left", "ROAD_TYPE_STRAIGHT": "straight", "ROAD_TYPE_RIGHT": "right"}


def read_log(path: pathlib.Path):
    info = vpd.info(path)
    present = {t["topic"] for t in info["topics"]}
    assert GT in present, f"{path}: no {GT} (a log from vpd synth or vpd replay --record has it)"
    assert LANES in present, f"{path}: no {LANES} (run vpd infer on it first)"
    frames = vpd.read(path, [t for t in (GT, LANES, EGO) if t in present])
    ns = pl.col("log_time").dt.epoch("ns")
    gt = frames[GT].select(
        ns, "track", "s_m", true_heading_rad="heading_rad", true_offset_m="offset_m",
        true_curvature_0="curvature_0", true_curvature_10="curvature_10",
        true_road_type=pl.col("road_type").replace_strict(ROAD_TYPES, default="unknown"),
        true_speed_mps="speed_mps",
    )
    probs = pl.col("road_type_probs")
    lanes = frames[LANES].select(
        ns, "valid", est_heading_rad="heading_rad", est_offset_m="offset_m", est_curvature_0="curvature_0",
        est_curvature_10="curvature_10",
        est_road_type=pl.when(probs.list.len() == 3)
        .then(probs.list.arg_max().replace_strict({0: "left", 1: "straight", 2: "right"}, return_dtype=pl.String))
        .otherwise(pl.lit("unknown")),
        inference_ms="inference_ms", postprocess_ms="postprocess_ms",
    )
    ego = frames[EGO].select(ns, "speed_mps") if EGO in frames else None
    return gt, lanes, ego, info["start_ns"]


parts = []
for log in LOGS:
    gt, lanes, ego, t0 = read_log(log)
    # Every estimate with the truth of its frame: an exact join on log_time.
    j = lanes.join(gt, on="log_time", how="inner")
    if ego is not None:
        j = j.join(ego, on="log_time", how="left")
    parts.append(j.with_columns(log=pl.lit(log.name), t_s=(pl.col("log_time") - t0) / 1e9))
    print(f"{log.name}: {len(lanes)} estimates, {len(gt)} ground-truth states, {len(j)} joined")
df = pl.concat(parts, how="diagonal_relaxed").sort("log", "log_time")
df.head()
'''),
    md("""
## Errors

Estimate minus truth, in the topics' conventions (offsets positive left, headings and curvatures positive
counter-clockwise). The heading comes from the model's pose head on every frame; offset and curvature come from
the lane fit and mean something only where the estimate is `valid` (two ego-lane lines found); elsewhere the
fields hold the last valid values, so they are left out of those errors.
"""),
    code('''
df = df.with_columns(
    speed_kmh=pl.coalesce(*[c for c in ("speed_mps", "true_speed_mps") if c in df.columns]) * 3.6,
    heading_err=pl.col("est_heading_rad") - pl.col("true_heading_rad"),
    offset_err=pl.when("valid").then(pl.col("est_offset_m") - pl.col("true_offset_m")),
    curvature_0_err=pl.when("valid").then(pl.col("est_curvature_0") - pl.col("true_curvature_0")),
    curvature_10_err=pl.when("valid").then(pl.col("est_curvature_10") - pl.col("true_curvature_10")),
    road_type_ok=pl.col("est_road_type") == pl.col("true_road_type"),
)


def error_summary(by):
    return (
        df.group_by(by)
        .agg(
            frames=pl.len(),
            valid_share=pl.col("valid").mean(),
            heading_mae=pl.col("heading_err").abs().mean(),
            heading_bias=pl.col("heading_err").mean(),
            offset_mae=pl.col("offset_err").abs().mean(),
            curvature_0_mae=pl.col("curvature_0_err").abs().mean(),
            curvature_10_mae=pl.col("curvature_10_err").abs().mean(),
            road_type_accuracy=pl.col("road_type_ok").mean(),
        )
        .sort(by)
    )


print("valid estimates:", df["valid"].sum(), "of", len(df))
error_summary("track")
'''),
    md("""
### By road curvature

Curvature at the car, signed (left turns positive), in bins. Bends are where the lane fit and the heading head
are tested: a straight road is the easy case.
"""),
    code('''
CURVATURE_BINS = [-0.03, -0.015, -0.005, 0.005, 0.015, 0.03]
df = df.with_columns(curvature_bin=pl.col("true_curvature_0").cut(CURVATURE_BINS))
error_summary("curvature_bin")
'''),
    md("""
### By speed

Speed in 10 km/h bins (from /ego/state, else the truth). Faster driving means the 8-frame average of offset and
curvature spans more road, and so lags the truth more.
"""),
    code('''
df = df.with_columns(speed_bin=((pl.col("speed_kmh") / 10).floor() * 10).cast(pl.Int32))
error_summary(["track", "speed_bin"])
'''),
    code('''
fig, axes = plt.subplots(1, 3, figsize=(13, 3.2))
for (log,), g in df.group_by("log", maintain_order=True):
    axes[0].scatter(g["true_curvature_0"], g["heading_err"], s=6, label=log)
    v = g.filter(pl.col("valid"))
    axes[1].scatter(v["true_curvature_0"], v["offset_err"], s=6)
    line, = axes[2].plot(g["s_m"], g["true_heading_rad"], lw=1)
    axes[2].plot(g["s_m"], g["est_heading_rad"], lw=0.7, ls="--", color=line.get_color())
axes[0].set(xlabel="true curvature (1/m)", ylabel="heading error (rad)")
axes[1].set(xlabel="true curvature (1/m)", ylabel="offset error (m), valid frames")
axes[2].set(xlabel="distance (m)", ylabel="heading (rad): true -, estimate --")
axes[0].legend(fontsize=7)
fig.tight_layout()
plt.show()
'''),
    md("""
## The worst frames

The frames with the largest heading error, and the valid frames with the largest offset error, shown with the
camera image, the model's lane mask (`/perception/lane_mask`, PNG) and the true one (`/ground_truth/lane_mask`,
a raw mono8 image). `vpd.read` with `with_bytes=True` keeps the image bytes (left out by default), and a time
range of one instant reads only that frame.
"""),
    code('''
WORST = 4


def worst_by(frame: pl.DataFrame, err: str) -> pl.DataFrame:
    """The WORST frames by |err|, at most one per second of each log (neighbours look alike)."""
    return (
        frame.with_columns(second=pl.col("t_s").floor())
        .sort(pl.col(err).abs(), descending=True)
        .unique(subset=["log", "second"], keep="first", maintain_order=True)
        .head(WORST)
        .with_columns(why=pl.lit(err))
    )


worst = pl.concat([worst_by(df, "heading_err"), worst_by(df.filter(pl.col("valid")), "offset_err")]).unique(
    subset=["log", "log_time"], keep="first", maintain_order=True
)
worst.select("why", "log", "log_time", "t_s", "track", "s_m", "speed_kmh", "valid", "heading_err", "offset_err", "true_curvature_0")
'''),
    code('''
def read_images(path: pathlib.Path, times: set) -> dict:
    """(topic, log_time) -> image array, for the camera frames and lane masks at `times`: one read per frame,
    over its own instant, so only the chunks holding it are decompressed."""
    out = {}
    present = {t["topic"] for t in vpd.info(path)["topics"]}
    topics = [t for t in (CAMERA, MASK, GT_MASK) if t in present]
    for t in sorted(times):
        for topic, frame in vpd.read(path, topics, start=t, end=t + 1, with_bytes=True).items():
            for img in frame.iter_rows(named=True):
                if "step" in img:  # foxglove.RawImage: mono8 rows of `step` bytes
                    pixels = np.frombuffer(img["data"], dtype=np.uint8).reshape(img["height"], img["step"])[:, : img["width"]]
                else:  # foxglove.CompressedImage: JPEG or PNG
                    pixels = np.asarray(Image.open(io.BytesIO(img["data"])))
                out[(topic, t)] = pixels
    return out


by_log = {log.name: log for log in LOGS}
rows = list(worst.iter_rows(named=True))
if rows:
    images = {name: read_images(by_log[name], {r["log_time"] for r in rows if r["log"] == name}) for name in {r["log"] for r in rows}}
    fig, axes = plt.subplots(len(rows), 3, figsize=(9, 3 * len(rows)), squeeze=False)
    for (ax_img, ax_mask, ax_true), r in zip(axes, rows):
        im = images[r["log"]]
        cam, mask, true = (im.get((t, r["log_time"])) for t in (CAMERA, MASK, GT_MASK))
        if cam is not None:
            ax_img.imshow(cam)
        if mask is not None:
            ax_mask.imshow(mask, cmap="gray")
        if true is not None:
            ax_true.imshow(true, cmap="gray")
        off = "-" if r["offset_err"] is None else f"{r['offset_err']:+.2f} m"
        ax_img.set_title(f"{r['log']} t={r['t_s']:.2f} s, s={r['s_m']:.0f} m\\nheading err {r['heading_err']:+.4f} rad, offset err {off}", fontsize=8)
        ax_mask.set_title("model lane mask" if mask is not None else "(no /perception/lane_mask)", fontsize=8)
        ax_true.set_title("true lane mask" if true is not None else "(no /ground_truth/lane_mask)", fontsize=8)
        for a in (ax_img, ax_mask, ax_true):
            a.axis("off")
    fig.tight_layout()
    plt.show()
'''),
    md("""
## Perception inside closed-loop runs

A closed-loop sweep records, for every tick, what the controllers were given (`est_*`) beside the truth
(`true_*`). Where `VPD_SWEEP_DIR` (default `out/sweep`) names a sweep, the same breakdown comes from its
camera-frame rows (`new_frame`), per perception source (`oracle` is the noise model, `model` is MTUNet).
"""),
    code(SWEEP_VARS + '''closed = None
if any(SWEEP.glob("**/*.parquet")):
    closed = (
        pl.scan_parquet(str(SWEEP / "**" / "*.parquet"), hive_partitioning=True, hive_schema=HIVE)
        .filter(pl.col("new_frame") & pl.col("true_offset_m").is_not_null())
        .group_by("perception", "track", "speed")
        .agg(
            frames=pl.len(),
            valid_share=pl.col("perception_valid").mean(),
            heading_mae=(pl.col("est_heading_rad") - pl.col("true_heading_rad")).abs().mean(),
            offset_mae=(pl.col("est_offset_m") - pl.col("true_offset_m")).abs().mean(),
            curvature_10_mae=(pl.col("est_curvature_10") - pl.col("true_curvature_10")).abs().mean(),
        )
        .sort("perception", "track", "speed")
        .collect()
    )
else:
    print(f"no sweep at {SWEEP}")
closed
'''),
    md("""
## Saving the tables

When `VPD_NOTEBOOK_OUT` names a folder, the tables above are written there as Parquet, for other tools (the
test compares them with `vpd report`).
"""),
    code('''
SAVE = os.environ.get("VPD_NOTEBOOK_OUT")
if SAVE:
    pathlib.Path(SAVE).mkdir(parents=True, exist_ok=True)
    for by in ["track", "curvature_bin", ["track", "speed_bin"]]:
        name = by if isinstance(by, str) else "_".join(by)
        error_summary(by).with_columns(pl.selectors.categorical().cast(pl.String)).write_parquet(pathlib.Path(SAVE) / f"perception_by_{name}.parquet")
    print("wrote", sorted(p.name for p in pathlib.Path(SAVE).glob("perception_*")))
'''),
]


LATENCY = [
    md("""
# Latency: solve times and what the delay costs

Two questions about a sweep: how long do the controllers take to solve (the paper's Table IX), and how does the
delay from camera frame to actuator relate to how well the car keeps its lane.

The `*_time_us` and `*_ms` timing columns are wall-clock times of this machine
([SCHEMA.md](../crates/vpd-replay/SCHEMA.md) marks them *timing*): they vary from run to run and with the load
on the machine, so compare distributions, not single numbers. `lat_latency_ms`, the delay the run applied to the
steering, is not a measurement unless the sweep used `--latency measured`: under `paper` it is Table IX's sum
(MTUNet 24.52 ms + VPC 15.56 ms + the solver), under `fixed:MS` it is MS.
"""),
    code(SETUP + SWEEP_SETUP),
    md("""
## Solve-time distributions per controller

Lateral solves run every control tick (Stanley has no solver and shows its closed-form time); longitudinal
solves only while following a lead car. Percentiles beside the paper's averages (Table IX).
"""),
    code('''
TABLE_IX_MS = pl.DataFrame(
    {
        "controller": ["vpc-cilqr", "cilqr", "vpc-sqp", "sqp"],
        "paper_lateral_ms": [0.58, 0.58, 9.70, 9.70],
        "paper_longitudinal_ms": [0.65, 0.65, 14.01, 14.01],
        "paper_vpc_ms": [15.56, None, 15.56, None],
    }
)
lateral = frames.filter((pl.col("lat_iterations") > 0) | (pl.col("lat_solve_time_us") > 0)).select(
    "controller", "track", "speed", "latency", ms=pl.col("lat_solve_time_us") / 1e3, iterations="lat_iterations"
)


def percentiles(lf: pl.LazyFrame, by="controller") -> pl.DataFrame:
    return (
        lf.group_by(by)
        .agg(
            solves=pl.len(),
            mean_ms=pl.col("ms").mean(),
            p50_ms=pl.col("ms").quantile(0.50),
            p90_ms=pl.col("ms").quantile(0.90),
            p99_ms=pl.col("ms").quantile(0.99),
            max_ms=pl.col("ms").max(),
            mean_iterations=pl.col("iterations").mean(),
        )
        .sort(by)
        .collect()
    )


lateral_table = percentiles(lateral).join(TABLE_IX_MS.select("controller", "paper_lateral_ms", "paper_vpc_ms"), on="controller", how="left")
lateral_table
'''),
    code('''
longitudinal = frames.filter(pl.col("following")).select(
    "controller", "track", "speed", "latency", ms=pl.col("lon_solve_time_us") / 1e3, iterations="lon_iterations"
)
longitudinal_table = percentiles(longitudinal)
if longitudinal_table.is_empty():
    print("no car-following ticks in this sweep: the longitudinal planner did not run")
else:
    longitudinal_table = longitudinal_table.join(TABLE_IX_MS.select("controller", "paper_longitudinal_ms"), on="controller", how="left")
longitudinal_table
'''),
    md("""
Histograms on a log scale (CILQR and SQP differ by an order of magnitude) and the empirical CDF, which shows
the tail a real-time budget has to cover.
"""),
    code('''
lat = lateral.collect()
controllers = [c for c in CONTROLLER_ORDER if c in lat["controller"].unique()] + sorted(set(lat["controller"]) - set(CONTROLLER_ORDER))
fig, (ax_h, ax_c) = plt.subplots(1, 2, figsize=(12, 3.5))
positive = lat.filter(pl.col("ms") > 0)
if not positive.is_empty():
    bins = np.logspace(np.log10(positive["ms"].min()), np.log10(positive["ms"].max()) + 1e-9, 60)
    for ctl in controllers:
        ms = positive.filter(pl.col("controller") == ctl)["ms"].to_numpy()
        ax_h.hist(ms, bins=bins, histtype="step", label=ctl)
        x = np.sort(ms)
        ax_c.plot(x, np.arange(1, len(x) + 1) / len(x), label=ctl)
ax_h.set(xscale="log", xlabel="lateral solve time (ms)", ylabel="solves")
ax_c.set(xscale="log", xlabel="lateral solve time (ms)", ylabel="share of solves at or below")
ax_c.axhline(0.99, color="grey", ls=":", lw=0.8)
ax_h.legend(fontsize=8)
fig.tight_layout()
plt.show()
'''),
    md("""
### Per camera frame: perception and rendering

Perception times are per camera frame, so they come from the rows where a new frame arrived (`new_frame`).
Oracle perception has no inference (its time is the noise model's); `model` runs MTUNet.
"""),
    code('''
frames.filter(pl.col("new_frame")).group_by("perception", "controller").agg(
    frames=pl.len(),
    inference_ms=pl.col("inference_ms").mean(),
    postprocess_ms=pl.col("postprocess_ms").mean(),
    perception_ms=pl.col("perception_time_ms").mean(),
    render_ms=pl.col("render_time_ms").mean(),
    control_step_ms=(pl.col("control_time_us") / 1e3).mean(),
).sort("perception", "controller").collect()
'''),
    md("""
## Latency profile against tracking error

One point per run: the mean delay from camera frame to steering actuator (`lat_latency_ms`) against the offset
and heading MAE. Runs that left the lane are drawn hollow: their MAE covers only the distance they drove.
A sweep over `--latency paper,fixed:20,fixed:60,...` draws each controller's line.
"""),
    code('''
per_run = (
    frames.group_by(KEYS)
    .agg(
        lat_latency_ms=pl.col("lat_latency_ms").mean(),
        lat_solve_p99_ms=(pl.col("lat_solve_time_us") / 1e3).quantile(0.99),
        offset_mae=pl.coalesce("true_offset_m", "est_offset_m").abs().mean(),
        heading_mae=pl.coalesce("true_heading_rad", "est_heading_rad").abs().mean(),
        distance_m=pl.col("s_m").max(),
    )
    .join(runs.lazy().select(*KEYS, "end"), on=KEYS)
    .sort("controller", "track", "speed", "lat_latency_ms")
    .collect()
)
per_run
'''),
    code('''
fig, (ax_o, ax_h) = plt.subplots(1, 2, figsize=(12, 3.8))
for ctl in controllers:
    r = per_run.filter(pl.col("controller") == ctl)
    if r.is_empty():
        continue
    for (track, speed), g in r.group_by("track", "speed", maintain_order=True):
        g = g.sort("lat_latency_ms")
        line, = ax_o.plot(g["lat_latency_ms"], g["offset_mae"], "-", lw=0.8, label=f"{ctl} {track} {speed:g} km/h")
        ax_h.plot(g["lat_latency_ms"], g["heading_mae"], "-", lw=0.8, color=line.get_color())
        for ax, col in ((ax_o, "offset_mae"), (ax_h, "heading_mae")):
            done = g.filter(pl.col("end") != "departure")
            gone = g.filter(pl.col("end") == "departure")
            ax.plot(done["lat_latency_ms"], done[col], "o", color=line.get_color())
            ax.plot(gone["lat_latency_ms"], gone[col], "o", mfc="none", color=line.get_color())
ax_o.set(xlabel="camera-to-steering latency (ms)", ylabel="offset MAE (m)")
ax_h.set(xlabel="camera-to-steering latency (ms)", ylabel="heading MAE (rad)")
ax_o.legend(fontsize=7)
fig.tight_layout()
plt.show()
'''),
    md("""
Within a run, the same question tick by tick: the offset error in bins of the delay the tick's command met
(interesting under `--latency measured`, where the delay varies with the compute time of each frame).
"""),
    code('''
frames.with_columns(latency_bin=(pl.col("lat_latency_ms") / 5).floor() * 5).group_by("controller", "latency_bin").agg(
    ticks=pl.len(), abs_offset_m=pl.coalesce("true_offset_m", "est_offset_m").abs().mean()
).sort("controller", "latency_bin").collect()
'''),
    md("""
## Saving the tables

When `VPD_NOTEBOOK_OUT` names a folder, the tables above are written there as Parquet, for other tools (the
test compares them with `vpd report`).
"""),
    code('''
SAVE = os.environ.get("VPD_NOTEBOOK_OUT")
if SAVE:
    pathlib.Path(SAVE).mkdir(parents=True, exist_ok=True)
    lateral_table.write_parquet(pathlib.Path(SAVE) / "latency_lateral.parquet")
    per_run.write_parquet(pathlib.Path(SAVE) / "latency_per_run.parquet")
    print("wrote", sorted(p.name for p in pathlib.Path(SAVE).glob("latency_*")))
'''),
]


NOTEBOOKS = {"controllers.ipynb": CONTROLLERS, "perception.ipynb": PERCEPTION, "latency.ipynb": LATENCY}


def build(cells) -> nbformat.NotebookNode:
    nb = nbformat.v4.new_notebook()
    nb.metadata = {
        "kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
        "language_info": {"name": "python"},
    }
    out = []
    for i, (kind, text) in enumerate(cells):
        src = textwrap.dedent(text).strip("\n")
        c = nbformat.v4.new_markdown_cell(src) if kind == "markdown" else nbformat.v4.new_code_cell(src)
        c.id = f"cell-{i:02d}"  # stable ids: regenerating changes nothing
        out.append(c)
    nb.cells = out
    return nb


def render(cells) -> str:
    return nbformat.writes(build(cells)) + "\n"


def main(argv) -> int:
    check = "--check" in argv
    bad = []
    for name, cells in NOTEBOOKS.items():
        path = HERE / name
        text = render(cells)
        if check:
            if not path.exists() or path.read_text() != text:
                bad.append(name)
        else:
            path.write_text(text)
    if bad:
        print("out of date (run python notebooks/make_notebooks.py):", ", ".join(bad))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
