"""vpd replay's metrics read back by Polars (and the footer by pyarrow), with the schema that
crates/vpd-replay/SCHEMA.md documents; a sweep read as one Hive-partitioned table."""
import json
import re

import polars as pl
import pyarrow.parquet as pq
import pytest

DTYPES = {"f64": pl.Float64, "f64?": pl.Float64, "u32": pl.UInt32, "u64": pl.UInt64, "bool": pl.Boolean}


def documented_columns(root):
    text = (root / "crates" / "vpd-replay" / "SCHEMA.md").read_text()
    rows = re.findall(r"^\| `([a-z0-9_]+)` \| (f64\?|f64|u32|u64|bool) \|", text, flags=re.M)
    assert len(rows) > 40
    return rows


@pytest.fixture(scope="module")
def run(vpd, tmp_path_factory):
    out = tmp_path_factory.mktemp("replay") / "run.parquet"
    vpd("-q", "replay", "--mode", "closed", "--track", "track-b", "--speed", "50", "--controller", "vpc-cilqr",
        "--perception", "oracle", "--latency", "paper", "--timing", "physical", "--distance", "200", "--seed", "5",
        "-o", out)
    return out


def test_polars_reads_the_documented_schema(run, root):
    df = pl.read_parquet(run)
    cols = documented_columns(root)
    assert df.columns == [c for c, _ in cols]
    for name, kind in cols:
        assert df.schema[name] == DTYPES[kind], name
        if kind != "f64?":
            assert df[name].null_count() == 0, name
    assert df["frame"].to_list() == list(range(df.height))
    assert df["s_m"].is_sorted()
    assert 195 <= df["s_m"].max() - df["s_m"].min() <= 205
    # Closed loop: ground truth everywhere, a command at the actuator every tick.
    assert df["true_offset_m"].null_count() == 0
    assert df["applied_steer_cmd"].null_count() == 0
    assert df.filter(pl.col("new_frame")).height == pytest.approx(df.height / 5, abs=2)
    # Physical timing: camera frame to actuator is Table IX's MTUNet + VPC + lateral CILQR.
    assert df["lat_latency_ms"].unique().to_list() == [pytest.approx(24.52 + 15.56 + 0.58)]


def test_footer_metadata(run):
    kv = {k.decode(): v.decode() for k, v in pq.ParquetFile(run).metadata.metadata.items()}
    cfg = json.loads(kv["vpd.config"])
    assert cfg["controller"] == "vpc-cilqr" and cfg["track"] == "track-b" and cfg["speed_kmh"] == 50
    assert cfg["latency"] == "paper"
    assert kv["vpd.seed"] == "5"
    assert kv["vpd.version"]
    assert kv["vpd.git_sha"]
    assert json.loads(kv["vpd.outcome"])["end"] == "distance_limit"
    assert pq.ParquetFile(run).metadata.row_group(0).column(0).compression == "ZSTD"


def test_sweep_is_one_hive_table(vpd, tmp_path):
    out = tmp_path / "sweep"
    vpd("-q", "sweep", "--controllers", "cilqr,stanley", "--tracks", "track-a", "--speeds", "60,70",
        "--latency", "fixed:5", "--distance", "80", "-j", "2", "-o", out)
    df = pl.read_parquet(out / "**" / "*.parquet", hive_partitioning=True)
    assert {"controller", "track", "speed", "latency", "perception"} <= set(df.columns)
    per = df.group_by("controller", "speed").agg(pl.len()).sort("controller", "speed")
    assert per.height == 4
    assert set(df["latency"].unique()) == {"fixed-5"}
    mae = df.group_by("controller").agg(pl.col("true_offset_m").abs().mean())
    assert mae.height == 2
