"""`vpd export` against the Python loop it replaces, on the same log in one run: every protobuf
topic into Polars DataFrames, bytes fields left out, nested messages flattened.
Usage: export_python.py LOG [VPD_BIN]. Prints one JSON line."""
import json
import os
import pathlib
import resource
import subprocess
import sys
import tempfile
import time

import polars as pl
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from pyloop import flatten  # benches/, the script's folder, is on sys.path


def python_loop(log):
    rows = {}
    with open(log, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, m in reader.iter_decoded_messages(log_time_order=True):
            if schema is None or schema.encoding != "protobuf":
                continue
            row = {"log_time": message.log_time}
            flatten(m, m.DESCRIPTOR, "", row)
            rows.setdefault(channel.topic, []).append(row)
    return {t: pl.DataFrame(r, infer_schema_length=None) for t, r in rows.items()}


def cpu_children():
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def vpd_export(log, vpd, threads):
    env = {**os.environ, **({"RAYON_NUM_THREADS": str(threads)} if threads else {})}
    with tempfile.TemporaryDirectory() as d:
        out = pathlib.Path(d) / "t"
        c = cpu_children()
        s = json.loads(subprocess.run([vpd, "-q", "export", log, "-o", out, "--json"], check=True, capture_output=True, text=True, env=env).stdout)
        cpu = cpu_children() - c
        t = time.perf_counter()
        frames = {p.name: pl.read_parquet(p) for p in out.iterdir()}
        return s, cpu, time.perf_counter() - t, frames


def main():
    log = sys.argv[1]
    vpd = sys.argv[2] if len(sys.argv) > 2 else os.environ["VPD_BIN"]
    out = {"log_mb": round(os.path.getsize(log) / 1e6, 1)}
    # Wall time (vpd: its own, then with Polars reading every file back) and CPU time, which a
    # machine shared with other work disturbs less.
    for threads in (1, 0):
        t = time.perf_counter()
        s, cpu, read_s, frames = vpd_export(log, vpd, threads)
        key = "vpd_1thread" if threads == 1 else "vpd"
        out[key] = {"export_s": round(s["seconds"], 3), "export_msgs_per_s": round(s["messages"] / s["seconds"]),
                    "with_polars_read_s": round(time.perf_counter() - t, 3), "cpu_s": round(cpu, 3)}
    out["messages"] = s["messages"]
    t, c = time.perf_counter(), time.process_time()
    py = python_loop(log)
    py_s, py_cpu = time.perf_counter() - t, time.process_time() - c
    rows = sum(len(df) for df in frames.values())
    assert rows == sum(len(df) for df in py.values()) == s["messages"], (rows, s["messages"])
    module = os.environ.get("VPD_PY_MODULE")
    if module:
        # The Python package, staged as tests/python/test_python_package.py does.
        import shutil

        site = tempfile.mkdtemp()
        root = pathlib.Path(__file__).resolve().parents[1]
        shutil.copytree(root / "python" / "vpd" / "vpd", os.path.join(site, "vpd"), ignore=shutil.ignore_patterns("__pycache__"))
        shutil.copy(module, os.path.join(site, "vpd", "_vpd.abi3.so"))
        sys.path.insert(0, site)
        import vpd

        t, c = time.perf_counter(), time.process_time()
        frames = vpd.read(log)
        out["vpd_read"] = {"s": round(time.perf_counter() - t, 3), "cpu_s": round(time.process_time() - c, 3)}
        assert sum(len(df) for df in frames.values()) == s["messages"]
    out["python"] = {"s": round(py_s, 3), "msgs_per_s": round(s["messages"] / py_s), "cpu_s": round(py_cpu, 3)}
    out["ratio_wall"] = round(py_s / out["vpd"]["with_polars_read_s"], 1)
    out["ratio_cpu"] = round(py_cpu / out["vpd"]["cpu_s"], 1)
    if "vpd_read" in out:
        out["ratio_read_wall"] = round(py_s / out["vpd_read"]["s"], 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
