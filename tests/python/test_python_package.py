"""The Python package (python/vpd, issue 21): `vpd.read` gives Polars the tables `vpd export` writes
(the same columns, types and values, checked against Python `mcap` + protobuf decoding by
test_export_parquet.py), through the Arrow C stream interface; `vpd.info` is `vpd info --json`.

The module is the one scripts/test builds (`cargo build --release -p vpd-py --features
extension-module`, the build maturin makes), staged here beside the package's __init__.py;
`pip install ./python/vpd` builds the same with maturin."""
import importlib
import json
import os
import pathlib
import shutil
import sys

import polars as pl
import pyarrow as pa
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def vpd_py(tmp_path_factory):
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR") or ROOT / "target")
    so = pathlib.Path(os.environ.get("VPD_PY_MODULE") or target / "release" / "lib_vpd.so")
    if not so.is_file():
        pytest.fail(f"{so} not built: run `cargo build --release -p vpd-py --features extension-module` (scripts/test does)")
    pkg = tmp_path_factory.mktemp("site") / "vpd"
    shutil.copytree(ROOT / "python" / "vpd" / "vpd", pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(so, pkg / "_vpd.abi3.so")
    sys.path.insert(0, str(pkg.parent))
    try:
        sys.modules.pop("vpd", None)
        yield importlib.import_module("vpd")
    finally:
        sys.path.remove(str(pkg.parent))
        sys.modules.pop("vpd", None)
        for m in [m for m in sys.modules if m.startswith("vpd.")]:
            sys.modules.pop(m)


def sample(root):
    return root / "sample_logs" / "sample.mcap"


def test_read_gives_the_exported_tables(vpd_py, vpd, root, tmp_path):
    frames = vpd_py.read(sample(root))
    out = tmp_path / "t"
    vpd("export", sample(root), "-o", out)
    assert len(frames) == len(list(out.iterdir())) == 8
    for topic, df in frames.items():
        path = out / (topic.lstrip("/").replace("/", ".") + ".parquet")
        want = pl.read_parquet(path)
        assert df.schema == want.schema, topic
        assert df.equals(want), topic
    assert frames["/ego/state"].schema["log_time"] == pl.Datetime("ns", "UTC")


def test_one_topic_a_time_range_and_pyarrow(vpd_py, root):
    # Log times are ns since the Unix epoch; the sample starts at vpd synth's 2024-01-01T00:00:00Z.
    t0 = 1_704_067_200_000_000_000
    df = vpd_py.read(sample(root), "/ground_truth/state", start=t0 + 1_000_000_000, end=t0 + 2_500_000_000)
    assert isinstance(df, pl.DataFrame) and len(df) == 30
    assert df["log_time"].dt.epoch("ns").min() == t0 + 1_000_000_000
    (t,) = vpd_py.read_tables(sample(root), ["/radar/front"])
    assert t.topic == "/radar/front" and t.schema_name == "vpd.RadarScan" and t.num_rows == 400
    # The same object imports twice, into pyarrow and Polars.
    assert pa.table(t).num_rows == 400
    assert pl.DataFrame(t).equals(pl.from_arrow(pa.table(t)))
    (img,) = vpd_py.read_tables(sample(root), "/camera/front")
    assert img.left_out == [("data", "bytes")]
    with_data = vpd_py.read(sample(root), "/camera/front", with_bytes=True)
    assert with_data["data"].dtype == pl.Binary
    assert all(len(b) > 1000 for b in with_data["data"].to_list())


def test_errors_name_what_was_wrong(vpd_py, root, tmp_path):
    with pytest.raises(OSError, match="nope.mcap"):
        vpd_py.read(tmp_path / "nope.mcap")
    with pytest.raises(ValueError, match="/not/there"):
        vpd_py.read(sample(root), ["/not/there"])
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(sample(root).read_bytes()[:3000])
    with pytest.raises(ValueError, match="bad.mcap"):
        vpd_py.read(bad)


def test_info_is_vpd_info_json(vpd_py, vpd, root):
    got = vpd_py.info(sample(root))
    want = json.loads(vpd("info", sample(root), "--json").stdout)
    assert got == want
    assert got["message_count"] == 3200


@pytest.mark.parametrize("controller,curvature", [("cilqr", None), ("vpc-cilqr", (0.004, 0.006))])
def test_lateral_cilqr_solves_as_vpd_control_solve(vpd_py, vpd, controller, curvature):
    args = ["control", "solve", "--lateral", "--state", "1.0,0.05", "--speed-mps", "20", "--controller", controller, "--json"]
    if curvature:
        args += ["--curvature", ",".join(map(str, curvature))]
    want = json.loads(vpd(*args).stdout)
    c = vpd_py.control.LateralCilqr(vpc=controller.startswith("vpc"))
    got = c.solve((1.0, 0.05), 20.0, curvature or (0.0, 0.0))
    assert got["cost"] == want["cost"]
    assert got["plan"]["controls"] == want["plan"]["controls"]
    assert got["command"] == want["command"]
    assert got["report"]["converged"] and got["report"]["iterations"] == want["report"]["iterations"]
    with pytest.raises(ValueError, match="speed must be positive"):
        c.solve((1.0, 0.05), 0.0)
    with pytest.raises(ValueError, match="ControlParams"):
        vpd_py.control.LateralCilqr({"lateral": {"no_such_field": 1}})
