"""The fleet runner (python/vpd_fleet, issue 16) on a local Ray cluster (2 CPUs, 127.0.0.1): its
outputs equal those of plain local `vpd infer`, `vpd replay` and `vpd sweep` (the same decoded
messages and rows, timings aside), a killed task is retried or resumed, a corrupt log is reported
while the others finish, and `vpd report` reads a fleet sweep.

The package is imported from the working tree (python/vpd_fleet), not the venv's install; its
task module travels to the workers by value, so the workers run this tree's code too. One Ray
cluster serves the whole module (its start-up is most of the time)."""
import json
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time

import polars as pl
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from conftest import vpd_bin

ROOT = pathlib.Path(__file__).resolve().parents[2]
TIMING_FIELDS = ("decode_ms", "inference_ms", "postprocess_ms")


@pytest.fixture(scope="module")
def fleet():
    sys.path.insert(0, str(ROOT / "python" / "vpd_fleet"))
    for m in [m for m in sys.modules if m == "vpd_fleet" or m.startswith("vpd_fleet.")]:
        sys.modules.pop(m)
    os.environ.setdefault("VPD_BIN", vpd_bin())
    import ray
    import vpd_fleet

    assert pathlib.Path(vpd_fleet.__file__).is_relative_to(ROOT / "python"), vpd_fleet.__file__
    assert vpd_fleet.connect("local", num_cpus=2)
    try:
        yield vpd_fleet
    finally:
        ray.shutdown()
        sys.path.remove(str(ROOT / "python" / "vpd_fleet"))


@pytest.fixture(scope="module")
def logs(vpd, tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    for name, seed, secs in [("a", 1, 2), ("b", 2, 2), ("long", 3, 6)]:
        vpd("-q", "synth", "--track", "track-b", "--duration", secs, "--seed", seed, "-o", d / f"{name}.mcap")
    # A log cut short inside its first chunk: vpd infer fails on it, naming the offset.
    (d / "corrupt.mcap").write_bytes((d / "a.mcap").read_bytes()[:60_000])
    return d


def messages(path):
    """Every message as (topic, log_time, bytes), LaneEstimate with its stage timings cleared."""
    out = []
    with open(path, "rb") as f:
        for schema, channel, message, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            data = message.data
            if channel.topic == "/perception/lanes":
                for fld in TIMING_FIELDS:
                    msg.ClearField(fld)
                data = msg.SerializeToString(deterministic=True)
            out.append((channel.topic, message.log_time, data))
    return out


def test_infer_equals_local_and_a_corrupt_log_is_reported(fleet, logs, vpd, tmp_path):
    out = tmp_path / "fleet"
    s = fleet.infer([logs / "a.mcap", logs / "corrupt.mcap", logs / "b.mcap"], out, quiet=True)
    assert s["ran"] == ["a.mcap", "b.mcap"] and s["failed"] == ["corrupt.mcap"], s
    m = json.loads((out / "manifest.json").read_text())
    bad = m["runs"]["corrupt.mcap"]
    assert bad["status"] == "failed" and "corrupt.mcap" in bad["error"] and "offset" in bad["error"], bad
    assert len(bad["attempts"]) == 1, "vpd's own error is its verdict: not retried"
    assert not (out / "corrupt.mcap").exists()
    model_sha = m["model"]["sha256"]
    for name in ("a.mcap", "b.mcap"):
        vpd("-q", "infer", logs / name, "-o", tmp_path / name)
        want = messages(tmp_path / name)
        assert len(want) > 100 and any(t == "/perception/lanes" for t, _, _ in want)
        assert messages(out / name) == want, name
        e = m["runs"][name]
        assert e["status"] == "ok" and e["settings"]["model_sha256"] == model_sha
        assert e["report"]["frames"] == 40 and e["report"]["model_sha256"] == model_sha
        assert len(e["input_sha256"]) == 64 and e["vpd_s"] > 0
        assert e["nice"] == os.nice(0), "a local cluster runs vpd at the driver's priority, not Ray's nice 15"
    assert m["vpd"]["version"].startswith("vpd ")

    # Open-loop replays of the inferred logs: one Hive table, rows equal to local vpd replay's.
    rep = tmp_path / "replay"
    s = fleet.replay([out / "a.mcap", out / "b.mcap"], rep, vpd_args=["--controller", "cilqr"], quiet=True)
    assert s["ran"] == ["a", "b"], s
    table = pl.read_parquet(rep / "**" / "*.parquet", hive_partitioning=True)
    assert sorted(table["log"].unique().to_list()) == ["a", "b"]
    for name in ("a", "b"):
        vpd("-q", "replay", out / f"{name}.mcap", "--controller", "cilqr", "-o", tmp_path / f"{name}.parquet")
        want = pl.read_parquet(tmp_path / f"{name}.parquet")
        got = pl.read_parquet(rep / f"log={name}" / "part-0.parquet")
        timing = [c for c in want.columns if c.endswith(("_time_us", "_time_ms")) or c in ("inference_ms", "postprocess_ms")]
        assert got.drop(timing).equals(want.drop(timing)), name
    # The README's query over the fleet's Parquet and its manifest, as documented.
    readme = (ROOT / "README.md").read_text()
    block = readme[readme.index("Reading the fleet's Parquet"):]
    code = block[block.index("```python\n") + 10:block.index("```\n", block.index("```python\n") + 10)]
    ns = {}
    exec(code.replace('"fleet/replay', f'"{rep}'), ns)
    assert ns["replays"].collect().height == table.height and ns["runs"].height == 2

    again = fleet.replay([out / "a.mcap", out / "b.mcap"], rep, vpd_args=["--controller", "cilqr"], quiet=True)
    assert again["skipped"] == ["a", "b"] and not again["ran"]


def test_refusals(fleet, logs, tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    (other / "a.mcap").write_bytes((logs / "a.mcap").read_bytes())
    with pytest.raises(fleet.UsageError, match="distinct names"):
        fleet.infer([logs / "a.mcap", other / "a.mcap"], tmp_path / "o", quiet=True)
    with pytest.raises(fleet.UsageError, match="is an input"):
        fleet.infer([other / "a.mcap"], other, quiet=True)
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "b.mcap").write_bytes(b"someone's file")
    with pytest.raises(fleet.UsageError, match="--force"):
        fleet.infer([logs / "b.mcap"], tmp_path / "o", quiet=True)
    with pytest.raises(fleet.UsageError, match="no such file"):
        fleet.infer([logs / "nope.mcap"], tmp_path / "o", quiet=True)


def kill_when_running(needle, timeout=60.0):
    """SIGKILLs the first process whose command line holds `needle` (the vpd a task started);
    returns its pid."""
    end = time.time() + timeout
    while time.time() < end:
        for pid, argv in cmdlines():
            if b"infer" in argv and needle.encode() in argv:
                os.kill(pid, signal.SIGKILL)
                return pid
        time.sleep(0.005)
    raise AssertionError(f"no process running {needle} within {timeout} s")


def test_a_killed_task_is_retried_and_resumed(fleet, logs, vpd, tmp_path):
    out = tmp_path / "fleet"
    ins = [logs / "a.mcap", logs / "long.mcap"]
    result = {}

    def run(retries):
        result["s"] = fleet.infer(ins, out, retries=retries, quiet=True)

    # No retries: the killed log is reported, the other finishes.
    t = threading.Thread(target=run, args=(0,))
    t.start()
    kill_when_running(str(logs / "long.mcap"))
    t.join()
    s = result["s"]
    assert s["ran"] == ["a.mcap"] and s["failed"] == ["long.mcap"], s
    e = json.loads((out / "manifest.json").read_text())["runs"]["long.mcap"]
    assert e["status"] == "failed" and "signal 9" in e["error"], e
    assert not (out / "long.mcap").exists(), "no partial output"

    # Again, with one retry, killed once more: a.mcap is kept, long.mcap runs twice and finishes.
    t = threading.Thread(target=run, args=(1,))
    t.start()
    kill_when_running(str(logs / "long.mcap"))
    t.join()
    s = result["s"]
    assert s["skipped"] == ["a.mcap"] and s["ran"] == ["long.mcap"] and not s["failed"], s
    e = json.loads((out / "manifest.json").read_text())["runs"]["long.mcap"]
    assert e["status"] == "ok" and [a["rc"] for a in e["attempts"]] == [-9, 0], e["attempts"]
    vpd("-q", "infer", logs / "long.mcap", "-o", tmp_path / "long.mcap")
    assert messages(out / "long.mcap") == messages(tmp_path / "long.mcap")

    # Unchanged inputs and settings: nothing runs; a touched input with the same bytes neither.
    os.utime(logs / "a.mcap")
    s = fleet.infer(ins, out, quiet=True)
    assert s["skipped"] == ["a.mcap", "long.mcap"] and not s["ran"], s
    # Other settings (the lane estimator): both run again.
    s = fleet.infer(ins, out, vpd_args=["--lane-estimator", "paper"], quiet=True)
    assert s["ran"] == ["a.mcap", "long.mcap"] and s["changed"], s


SWEEP = ["--controllers", "vpc-cilqr,cilqr", "--tracks", "track-a", "--speeds", "50,60", "--distance", "150"]
TIMING = ("lat_solve_time_us", "lon_solve_time_us", "control_time_us", "render_time_ms", "inference_ms",
          "postprocess_ms", "perception_time_ms")


def test_sweep_cli_equals_local_sweep_and_resumes(fleet, vpd, tmp_path):
    import ray

    local, out = tmp_path / "local", tmp_path / "fleet"
    vpd("-q", "sweep", *SWEEP, "-j", "2", "-o", local)
    # The CLI, as a user runs it, joining this module's cluster.
    env = dict(os.environ, PYTHONPATH=str(ROOT / "python" / "vpd_fleet"))
    cmd = [sys.executable, "-m", "vpd_fleet", "sweep", *SWEEP, "--out", str(out),
           "--address", ray.get_runtime_context().gcs_address, "-q", "--json"]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    assert len(s["ran"]) == 4 and not s["failed"], s
    want = sorted(str(q.relative_to(local)) for q in local.rglob("*.parquet"))
    assert sorted(str(q.relative_to(out)) for q in out.rglob("*.parquet")) == want and len(want) == 4
    for rel in want:
        a, b = pl.read_parquet(local / rel), pl.read_parquet(out / rel)
        assert a.drop(TIMING).equals(b.drop(TIMING)), rel
    m = json.loads((out / "manifest.json").read_text())
    cell = m["runs"]["controller=cilqr/track=track-a/speed=50/latency=paper/perception=oracle"]
    assert cell["status"] == "ok" and cell["outcome"]["end"] == "distance_limit"
    assert cell["settings"]["config"]["max_distance_m"] == 150

    r = vpd("-q", "report", out)
    assert "Table VIII" in r.stdout and "| lane-keeping | track-a | 60 | cilqr |" in r.stdout
    # Resume: every cell kept, without joining Ray at all (the address leads nowhere); a local
    # vpd sweep on the fleet's folder agrees.
    nowhere = cmd[:cmd.index("--address") + 1] + ["127.0.0.1:1"] + cmd[cmd.index("--address") + 2:]
    p = subprocess.run(nowhere, capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 0 and len(json.loads(p.stdout)["skipped"]) == 4, p.stderr
    assert "4 cells, 4 already finished, 0 run" in vpd("-q", "sweep", *SWEEP, "-o", out).stderr
    # One cell removed (as if its task had been killed before the rename): only it runs.
    (out / want[0]).unlink()
    s = fleet.sweep(SWEEP, out, quiet=True)
    assert len(s["ran"]) == 1 and len(s["skipped"]) == 3, s
    assert pl.read_parquet(out / want[0]).drop(TIMING).equals(pl.read_parquet(local / want[0]).drop(TIMING))


def test_a_killed_driver_resumes(fleet, logs, tmp_path):
    """The driver SIGKILLed while a task runs: what finished is in the manifest (its journal),
    the running vpd is ended with its worker (by Ray), and the next run does only the rest."""
    import ray

    out = tmp_path / "fleet"
    env = dict(os.environ, PYTHONPATH=str(ROOT / "python" / "vpd_fleet"))
    cmd = [sys.executable, "-m", "vpd_fleet", "infer", str(logs / "a.mcap"), str(logs / "long.mcap"), "--out", str(out),
           "--address", ray.get_runtime_context().gcs_address, "-q", "--json"]
    driver = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        end = time.time() + 60
        while not ((out / "a.mcap").exists() and (out / ".manifest.journal").exists() or (out / "manifest.json").exists()):
            assert time.time() < end and driver.poll() is None, driver.poll()
            time.sleep(0.01)
        driver.kill()
        driver.wait()
    finally:
        if driver.poll() is None:
            driver.kill()
    end = time.time() + 30
    while any(b"infer" in argv and str(logs / "long.mcap").encode() in argv for _, argv in cmdlines()):
        assert time.time() < end, "the orphaned vpd infer did not end with its worker"
        time.sleep(0.05)
    assert not (out / "long.mcap").exists()
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    assert s["skipped"] == ["a.mcap"] and s["ran"] == ["long.mcap"], s
    assert not (out / ".manifest.journal").exists()


def cmdlines():
    """(pid, argv) of every process of this machine."""
    for d in pathlib.Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                yield int(d.name), (d / "cmdline").read_bytes().split(b"\0")
            except OSError:
                pass
