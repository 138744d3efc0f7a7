"""`vpd infer` against Python: on 20 frames, the model input vpd builds equals PIL's decoding, the raw
outputs of vpd's ONNX Runtime session equal Python onnxruntime's on that input within 1e-5, and the
decoded heading and road-type probabilities in /perception/lanes follow training/README.md's contract."""
import io

import numpy as np
import onnxruntime as ort
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from PIL import Image

FIXTURES = "crates/vpd-perception/tests/fixtures"


def messages(path, topic):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [(m.log_time, msg) for _, _, m, msg in reader.iter_decoded_messages(topics=[topic])]


@pytest.fixture(scope="module")
def log20(vpd, tmp_path_factory):
    d = tmp_path_factory.mktemp("parity")
    log = d / "a.mcap"
    # 20 frames of track A as PNG (lossless: PIL and vpd decode to the same pixels).
    vpd("-q", "synth", "--track", "track-a", "--duration", "1", "--format", "png", "-o", log)
    return log


@pytest.mark.parametrize("model", ["tiny.onnx", "shipped"])
def test_outputs_match_python_onnxruntime(vpd, root, log20, tmp_path, model):
    path = root / "models" / "mtunet-compact.onnx" if model == "shipped" else root / FIXTURES / model
    dump = tmp_path / "raw"
    out = tmp_path / "out.mcap"
    vpd("-q", "infer", log20, "-o", out, "--model", path, "--dump-raw", dump, "--dump-frames", 20, "--batch", 4)
    image = np.load(dump / "image.npy")
    assert image.shape == (20, 3, 228, 228) and image.dtype == np.float32
    times = np.load(dump / "log_time.npy")

    # Pre-processing: RGB / 255, planar, as PIL decodes the same PNG frames.
    frames = messages(log20, "/camera/front")
    assert [t for t, _ in frames[:20]] == list(times)
    for i, (_, msg) in enumerate(frames[:20]):
        rgb = np.asarray(Image.open(io.BytesIO(msg.data)).convert("RGB"), dtype=np.float32) / 255.0
        np.testing.assert_array_equal(image[i], rgb.transpose(2, 0, 1))

    # Inference: Python onnxruntime on vpd's input, one batch of 20.
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    ref = dict(zip([o.name for o in sess.get_outputs()], sess.run(None, {"image": image})))
    for name in ["lane_logits", "heading", "road_type", "detections"]:
        got = np.load(dump / f"{name}.npy")
        assert got.shape == ref[name].shape, name
        diff = float(np.max(np.abs(got - ref[name])))
        print(f"{model} {name}: max |rust - python| = {diff:.2e}")
        assert diff <= 1e-5, f"{name}: max abs difference {diff}"

    # Decoding of the pose head into /perception/lanes.
    lanes = messages(out, "/perception/lanes")[:20]
    h = np.clip(ref["heading"][:, 0].astype(np.float64), 1e-7, 1 - 1e-7)
    heading = 0.1 * np.log(h / (1 - h))
    # The pose head's heading of each frame (heading_rad is the lane estimator's, see README).
    np.testing.assert_allclose([l.heading_pose_rad for _, l in lanes], heading, atol=1e-5)
    np.testing.assert_allclose([list(l.road_type_probs) for _, l in lanes], ref["road_type"], atol=1e-5)
