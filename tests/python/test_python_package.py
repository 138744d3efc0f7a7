"""The Python package (python/vpd, issue 21): `vpd.read` gives Polars the tables `vpd export` writes
(the same columns, types and values, checked against Python `mcap` + protobuf decoding by
test_export_parquet.py), through the Arrow C stream interface; `vpd.info` is `vpd info --json`.

The package is the wheel scripts/test builds with maturin and installs into the venv (the conftest's
`vpd_py` fixture checks it is this checkout's); `pip install ./python/vpd` builds the same.
`vpd.lanes.fit` is checked against what `vpd infer` recorded for the same masks and against the
ground truth of synthetic logs."""
import json

import polars as pl
import pyarrow as pa
import pytest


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


@pytest.fixture(scope="module")
def inferred(vpd, tmp_path_factory):
    """Two seconds of track A through `vpd infer` with the shipped model."""
    d = tmp_path_factory.mktemp("lanes")
    log, out = d / "a.mcap", d / "a-out.mcap"
    vpd("-q", "synth", "--track", "track-a", "--duration", "2", "-o", log)
    vpd("-q", "infer", log, "-o", out)
    return log, out


def png_mask(data):
    import io

    import numpy as np
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("L"))


def test_lanes_fit_gives_what_vpd_infer_recorded(vpd_py, inferred):
    """vpd.lanes.fit on the mask /perception/lane_mask holds (the model's logits thresholded)
    gives the per-frame fit /perception/lanes records: the same Rust function on the same pixels."""
    log, out = inferred
    masks = vpd_py.read(out, "/perception/lane_mask", with_bytes=True)
    lanes = vpd_py.read(out, "/perception/lanes")
    assert len(masks) == len(lanes) == 40
    fitter = vpd_py.lanes.Fitter.from_log(log)
    assert "/camera/front/calibration" in fitter.camera
    valid = 0
    for mask, est in zip(masks.iter_rows(named=True), lanes.iter_rows(named=True)):
        assert mask["log_time"] == est["log_time"]
        got = fitter.fit(png_mask(mask["data"]))
        assert got["valid"] == est["valid"], est["log_time"]
        assert got["clusters"] == est["clusters"]
        assert got["lines"] == est["lines"]
        assert (got["single"] is not None) == (got["lines"] == 1)
        if not est["valid"]:
            continue  # /perception/lanes holds the last valid frame's lines then
        valid += 1
        for side in ("left", "right"):
            for k in ("c0", "c1", "c2", "points", "x_min_m", "x_max_m"):
                assert got[side][k] == est[f"{side}.{k}"], (side, k)
        assert got["offset_m"] == est["offset_raw_m"]
        assert got["heading_lines_rad"] == est["heading_lines_rad"]
        assert got["curvature_0"] == est["curvature_0_raw"]
        assert got["curvature_10"] == est["curvature_10_raw"]
        assert got["near"]["d_m"] == est["near_m"] and est["near_m"] > 0
        assert got["near"]["offset_m"] == est["offset_near_m"]
        assert got["near"]["heading_rad"] == est["heading_near_rad"]
        assert got["near"]["curvature"] == est["curvature_near"]
        assert got["lane_width_m"] == est["lane_width_m"]
    assert valid >= 30, f"{valid} of 40 frames with both lines"


def test_lanes_fit_on_ground_truth_masks_finds_the_true_offset(vpd_py, inferred):
    """The ground-truth masks (a perfect model's) of a synthetic log, with the log's camera given as
    dicts from vpd.read, fit to the recorded lateral offset and lane width."""
    import numpy as np

    log, _ = inferred
    calib = vpd_py.read(log, "/camera/front/calibration").row(0, named=True)
    tf = vpd_py.read(log, "/tf").row(0, named=True)["transforms"]
    (cam,) = [t for t in tf if "camera" in t["child_frame_id"]]
    masks = vpd_py.read(log, "/ground_truth/lane_mask", with_bytes=True)
    truth = vpd_py.read(log, "/ground_truth/state")
    fitter = vpd_py.lanes.Fitter(calib, cam)
    errors = []
    for m, gt in zip(masks.iter_rows(named=True), truth.iter_rows(named=True)):
        mask = np.frombuffer(m["data"], dtype=np.uint8).reshape(m["height"], m["width"])
        got = fitter.fit(mask)
        assert got == vpd_py.lanes.fit(mask.astype(bool), calib, cam)
        assert got["valid"]
        errors.append(abs(got["offset_m"] - gt["offset_m"]))
        assert abs(got["lane_width_m"] - 4.0) < 0.3
    assert np.median(errors) < 0.05, errors


def test_lanes_fit_refuses_what_it_cannot_fit(vpd_py):
    import numpy as np

    with pytest.raises(ValueError, match=r"\(228, 228\)"):
        vpd_py.lanes.fit(np.zeros((100, 100), dtype=np.uint8))
    with pytest.raises(ValueError, match="or neither"):
        vpd_py.lanes.Fitter({"width": 228, "height": 228, "K": [1.0] * 9})
    with pytest.raises(ValueError, match="K has 3 values"):
        vpd_py.lanes.Fitter({"width": 228, "height": 228, "K": [1.0] * 3}, {"translation": (1.5, 0, 1.2), "rotation": (0, 0, 0, 1)})
    empty = vpd_py.lanes.fit(np.zeros((228, 228), dtype=np.uint8))
    assert empty["valid"] is False and empty["clusters"] == 0
