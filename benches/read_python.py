"""`vpd.read` of every numeric topic of a log against the Python loop a user writes without vpd, on
the same file in one run, and a check that both give equal values.

The Python loop is the natural one: the official `mcap` reader with a topic filter, each message
decoded by `mcap-protobuf-support` and flattened into a row of the same columns (nested messages
as dotted names, repeated fields as lists, enums by name, Timestamps as ns, bytes left out), then
one `pl.DataFrame` per topic. "Numeric" topics: those with a protobuf schema whose messages are
not images (no bytes field holding the frame); they are what a user queries.

Usage: read_python.py LOG [RUNS]   (VPD_PY_MODULE: the built module; see benches/read.sh).
Prints one JSON line per run: vpd.read's median of three reads (wall and the CPU time of that read,
all threads), the Python loop's one pass, and their ratios."""
import json
import math
import os
import pathlib
import shutil
import sys
import tempfile
import time

import polars as pl
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from pyloop import flatten  # benches/, the script's folder, is on sys.path

# Image topics: their messages are a frame or a mask in a bytes field.
IMAGE_SCHEMAS = {"foxglove.CompressedImage", "foxglove.RawImage", "sensor_msgs.Image", "sensor_msgs.CompressedImage"}


def numeric_topics(log):
    with open(log, "rb") as f:
        s = make_reader(f).get_summary()
    return sorted(
        {c.topic for c in s.channels.values() if s.schemas[c.schema_id].encoding == "protobuf" and s.schemas[c.schema_id].name not in IMAGE_SCHEMAS}
    )


def python_loop(log, topics):
    rows = {}
    with open(log, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, m in reader.iter_decoded_messages(topics=topics, log_time_order=True):
            row = {"log_time": message.log_time}
            flatten(m, m.DESCRIPTOR, "", row)
            rows.setdefault(channel.topic, []).append(row)
    return {t: pl.DataFrame(r, infer_schema_length=None) for t, r in rows.items()}, rows


def no_time(dt):
    if isinstance(dt, (pl.Datetime, pl.Duration)):
        return pl.Int64
    if isinstance(dt, pl.List):
        return pl.List(no_time(dt.inner))
    if isinstance(dt, pl.Struct):
        return pl.Struct([pl.Field(f.name, no_time(f.dtype)) for f in dt.fields])
    return dt


def same(a, b):
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, dict) and isinstance(b, dict):
        return list(a) == list(b) and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return a == b


def check_equal(frames, rows):
    """Every value of vpd.read equals the Python decoding's (row dicts, before Polars)."""
    assert sorted(frames) == sorted(rows), (sorted(frames), sorted(rows))
    for topic, df in frames.items():
        got = df.drop("log").cast({c: no_time(t) for c, t in df.schema.items() if c != "log"}).to_dicts()
        want = rows[topic]
        assert len(got) == len(want), (topic, len(got), len(want))
        for i, (g, w) in enumerate(zip(got, want)):
            assert same(g, w), f"{topic} row {i}:\n vpd    {g}\n python {w}"


def load_vpd():
    module = os.environ["VPD_PY_MODULE"]
    site = tempfile.mkdtemp()
    root = pathlib.Path(__file__).resolve().parents[1]
    shutil.copytree(root / "python" / "vpd" / "vpd", os.path.join(site, "vpd"), ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(module, os.path.join(site, "vpd", "_vpd.abi3.so"))
    sys.path.insert(0, site)
    import vpd

    return vpd


def main():
    log = sys.argv[1]
    runs = int(sys.argv[2]) if len(sys.argv) > 2 else 1
    vpd = load_vpd()
    topics = numeric_topics(log)
    for run in range(runs):
        out = {"log_mb": round(os.path.getsize(log) / 1e6, 1), "topics": len(topics)}
        # vpd.read three times (a few seconds each, so a moment of load from other work on a shared
        # machine moves one of them a lot): the median is reported, all three listed.
        reads = []
        for _ in range(3):
            frames = None
            t, c = time.perf_counter(), time.process_time()
            frames = vpd.read(log, topics)
            reads.append((time.perf_counter() - t, time.process_time() - c))
        wall, cpu = sorted(reads)[1]
        out["vpd_read"] = {"s": round(wall, 3), "cpu_s": round(cpu, 3), "runs_s": [round(w, 3) for w, _ in reads]}
        out["rows"] = sum(len(df) for df in frames.values())
        t, c = time.perf_counter(), time.process_time()
        py, rows = python_loop(log, topics)
        out["python"] = {"s": round(time.perf_counter() - t, 3), "cpu_s": round(time.process_time() - c, 3)}
        assert sum(len(df) for df in py.values()) == out["rows"]
        out["ratio_wall"] = round(out["python"]["s"] / out["vpd_read"]["s"], 1)
        out["ratio_cpu"] = round(out["python"]["cpu_s"] / out["vpd_read"]["cpu_s"], 1)
        if run == 0:
            t = time.perf_counter()
            check_equal(frames, rows)
            out["equal_values_checked_s"] = round(time.perf_counter() - t, 1)
        del py, rows, frames
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
