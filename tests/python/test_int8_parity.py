"""The int8 model (models/mtunet-compact.int8.onnx, training/quantize.py) against the fp32 model it
was made from, on 50 frames of a held-out log (track B, a road the model never trained on, seed 3):

- raw outputs, Python onnxruntime on vpd's own model input: lane mask (logit > 0) IoU, pose-head
  heading, road type;
- what the controllers get, /perception/lanes of `vpd infer` with each model: offset and heading;
- the Rust `ort` path (`vpd infer --dump-raw`) against Python onnxruntime on the same int8 file.

Bounds (the values measured when they were set are in training/README.md, "Int8"): mean lane IoU
>= 0.90 and every frame >= 0.75; pose-head heading |int8 - fp32| mean <= 0.002 rad, max <= 0.02 rad;
road-type argmax the same on >= 95 % of frames; /perception/lanes offset_m |diff| mean <= 0.05 m and
heading_rad (the Kalman estimate, lane lines + pose head) mean <= 0.006 rad; Rust vs Python on the
int8 file bit-exact (the same ONNX Runtime library, batch 1, one thread per session).
"""
import hashlib

import numpy as np
import onnxruntime as ort
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

FRAMES = 50
OUTPUTS = ["lane_logits", "heading", "road_type", "detections"]


def int8_path(root):
    p = root / "models" / "mtunet-compact.int8.onnx"
    if not p.exists():
        reason = (f"{p} not found: make it with `python training/quantize.py --model models/mtunet-compact.onnx "
                  "--data DIR --out models/mtunet-compact.int8.onnx` (training/README.md, \"Int8\")")
        print(f"SKIP: {reason}")
        pytest.skip(reason)
    made_from = ort.InferenceSession(str(p), providers=["CPUExecutionProvider"]).get_modelmeta().custom_metadata_map
    fp32 = hashlib.sha256((root / "models" / "mtunet-compact.onnx").read_bytes()).hexdigest()
    if made_from.get("vpd.fp32_sha256") != fp32:
        pytest.fail(f"{p} was made from a model with sha256 {made_from.get('vpd.fp32_sha256')}, not from "
                    f"models/mtunet-compact.onnx ({fp32}): regenerate it (training/README.md, \"Int8\")")
    return p


def perception_metadata(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        for rec in reader.iter_metadata():
            if rec.name == "perception":
                return rec.metadata
    raise AssertionError(f"{path}: no `perception` metadata")


def lanes(path):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [msg for _, _, _, msg in reader.iter_decoded_messages(topics=["/perception/lanes"])]


def session(path):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def run_per_frame(sess, images):
    """Batch 1, as `vpd infer` runs by default."""
    outs = [sess.run(OUTPUTS, {"image": x[None]}) for x in images]
    return {k: np.concatenate([o[i] for o in outs]) for i, k in enumerate(OUTPUTS)}


def heading_rad(h, scale=0.1):
    h = np.clip(h[:, 0].astype(np.float64), 1e-7, 1 - 1e-7)
    return scale * np.log(h / (1 - h))


@pytest.fixture(scope="module")
def held_out(vpd, root, tmp_path_factory):
    """The held-out log, and `vpd infer` on it with each model (raw outputs of the first 50 frames)."""
    int8 = int8_path(root)
    d = tmp_path_factory.mktemp("int8")
    log = d / "b.mcap"
    vpd("-q", "synth", "--track", "track-b", "--duration", "5", "--seed", "3", "-o", log)
    runs = {}
    for name, model in [("fp32", root / "models" / "mtunet-compact.onnx"), ("int8", int8)]:
        out, dump = d / f"{name}.mcap", d / f"raw-{name}"
        vpd("-q", "infer", log, "-o", out, "--model", model, "--dump-raw", dump, "--dump-frames", FRAMES)
        raw = {k: np.load(dump / f"{k}.npy") for k in ["image", "log_time"] + OUTPUTS}
        runs[name] = {"model": model, "out": out, "raw": raw, "lanes": lanes(out)}
    assert runs["fp32"]["raw"]["image"].shape == (FRAMES, 3, 228, 228)
    np.testing.assert_array_equal(runs["fp32"]["raw"]["image"], runs["int8"]["raw"]["image"])
    return runs


def test_int8_outputs_match_fp32(held_out):
    image = held_out["fp32"]["raw"]["image"]
    a = run_per_frame(session(held_out["fp32"]["model"]), image)
    b = run_per_frame(session(held_out["int8"]["model"]), image)
    la, lb = a["lane_logits"] > 0, b["lane_logits"] > 0
    union = np.logical_or(la, lb).sum(axis=(1, 2, 3))
    iou = np.where(union > 0, np.logical_and(la, lb).sum(axis=(1, 2, 3)) / np.maximum(union, 1), 1.0)
    dh = np.abs(heading_rad(a["heading"]) - heading_rad(b["heading"]))
    agree = np.mean(a["road_type"].argmax(1) == b["road_type"].argmax(1))
    print(f"int8 vs fp32 on {len(image)} held-out frames: lane IoU mean {iou.mean():.4f} min {iou.min():.4f}; "
          f"heading |diff| mean {dh.mean():.2e} max {dh.max():.2e} rad; road type agreement {agree:.3f}")
    assert iou.mean() >= 0.90 and iou.min() >= 0.75
    assert dh.mean() <= 0.002 and dh.max() <= 0.02
    assert agree >= 0.95


def test_int8_lane_estimates_match_fp32(held_out):
    la, lb = held_out["fp32"]["lanes"], held_out["int8"]["lanes"]
    assert len(la) == len(lb) == 100
    both = [(x, y) for x, y in zip(la, lb) if x.valid and y.valid]
    assert len(both) >= 0.9 * len(la), f"{len(both)} of {len(la)} frames valid in both"
    do = np.array([abs(x.offset_m - y.offset_m) for x, y in both])
    dh = np.array([abs(x.heading_rad - y.heading_rad) for x, y in both])
    print(f"/perception/lanes int8 vs fp32 ({len(both)} frames valid in both): offset |diff| mean {do.mean():.4f} "
          f"max {do.max():.4f} m; heading |diff| mean {dh.mean():.2e} max {dh.max():.2e} rad")
    assert do.mean() <= 0.05
    assert dh.mean() <= 0.006


def test_rust_matches_python_on_the_int8_file(held_out):
    r = held_out["int8"]["raw"]
    ref = run_per_frame(session(held_out["int8"]["model"]), r["image"])
    for name in OUTPUTS:
        assert r[name].shape == ref[name].shape, name
        diff = float(np.max(np.abs(r[name] - ref[name])))
        print(f"int8 {name}: max |rust - python| = {diff:.2e}")
        np.testing.assert_array_equal(r[name], ref[name], err_msg=f"{name}: max abs difference {diff}")


def test_infer_metadata_names_the_precision(held_out):
    for name in ["fp32", "int8"]:
        run = held_out[name]
        meta = perception_metadata(run["out"])
        assert meta["precision"] == name
        assert meta["model_sha256"] == hashlib.sha256(run["model"].read_bytes()).hexdigest()
