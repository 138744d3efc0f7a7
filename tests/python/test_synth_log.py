"""The official Python mcap + protobuf readers decode the synthetic sample log with no vpd code."""
import io
import math
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

SAMPLE = Path(__file__).resolve().parents[2] / "sample_logs" / "sample.mcap"


@pytest.fixture(scope="module")
def messages():
    if not SAMPLE.exists():
        pytest.skip(f"{SAMPLE} missing")
    out = {}
    with open(SAMPLE, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, proto in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append((schema.name, message.log_time, proto))
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return out, meta


def test_every_topic_with_its_schema(messages):
    msgs, meta = messages
    expect = {
        "/camera/front": "foxglove.CompressedImage",
        "/camera/front/calibration": "foxglove.CameraCalibration",
        "/tf": "foxglove.FrameTransforms",
        "/radar/front": "vpd.RadarScan",
        "/ego/state": "vpd.EgoState",
        "/ground_truth/state": "vpd.GroundTruth",
        "/ground_truth/lane_mask": "foxglove.RawImage",
        "/ground_truth/boxes": "vpd.Boxes2D",
    }
    for topic, schema in expect.items():
        assert topic in msgs, topic
        assert {s for s, _, _ in msgs[topic]} == {schema}
    assert len(msgs["/camera/front"]) == 400
    src = meta["vpd.source"]
    assert src["track"] == "track-a" and src["seed"] == "1"


def test_images_masks_and_calibration(messages):
    from PIL import Image

    msgs, _ = messages
    _, t, img = msgs["/camera/front"][0]
    assert img.format == "jpeg" and img.frame_id == "camera_front"
    im = Image.open(io.BytesIO(img.data))
    assert im.size == (228, 228) and im.mode == "RGB"
    _, _, mask = msgs["/ground_truth/lane_mask"][0]
    assert (mask.width, mask.height, mask.encoding, mask.step) == (228, 228, "mono8", 228)
    m = np.frombuffer(mask.data, dtype=np.uint8).reshape(228, 228)
    assert set(np.unique(m)) <= {0, 255} and (m == 255).sum() > 300
    # Line pixels lie below the horizon, on both halves of the image.
    rows, cols = np.nonzero(m)
    assert rows.min() > 100 and (cols < 114).any() and (cols > 114).any()
    _, _, cal = msgs["/camera/front/calibration"][0]
    k = np.array(cal.K).reshape(3, 3)
    assert k[0, 0] == pytest.approx(114 / math.tan(math.radians(30)))
    assert list(cal.P[3::4]) == [0, 0, 0]
    _, _, tf = msgs["/tf"][0]
    tr = tf.transforms[0]
    assert (tr.parent_frame_id, tr.child_frame_id) == ("base_link", "camera_front")
    q = tr.rotation
    # The optical axis (camera z) points forward and slightly down in base_link.
    x, y, z, w = q.x, q.y, q.z, q.w
    zc = (2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y))
    assert zc[0] > 0.99 and zc[2] < 0 and abs(zc[1]) < 1e-9


def test_ground_truth_and_radar(messages):
    msgs, _ = messages
    gts = [p for _, _, p in msgs["/ground_truth/state"]]
    assert all(g.track == "track-a" for g in gts)
    assert max(abs(g.offset_m) for g in gts) < 2.0
    assert all(g.lane_width_m == 4.0 and g.lane_index == 1 for g in gts)
    assert any(g.lead_present for g in gts)
    boxes = [p for _, _, p in msgs["/ground_truth/boxes"]]
    with_box = [b for b in boxes if b.boxes]
    assert with_box and all(b.boxes[0].class_name == "car" for b in with_box)
    scans = [p for _, _, p in msgs["/radar/front"]]
    hits = [s.targets[0] for s in scans if s.targets]
    assert hits and all(0 < t.range_m <= 150 for t in hits)
