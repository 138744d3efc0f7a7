"""`vpd ingest --ros2` against the rosbags reader: every JPEG byte-identical, every raw image
pixel-identical, every radar return carried over."""
import io
import pathlib

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from PIL import Image
from rosbags.highlevel import AnyReader


def read_bag(bag: pathlib.Path):
    out = {}
    with AnyReader([bag]) as reader:
        for conn, _t, raw in reader.messages():
            out.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
    return out


def read_vpd(path):
    out = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, _message, msg in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append(msg)
    return out


def test_ros2_bag_comes_through_exactly(vpd, external, tmp_path):
    bag = external / "mcap" / "ros2-camera-radar-bag"
    out = tmp_path / "bag.mcap"
    vpd("ingest", "--ros2", bag, "-o", out)
    src = read_bag(bag)
    got = read_vpd(out)

    jpeg_src = src["/camera/front/image_raw/compressed"]
    jpeg_got = got["/camera/front/image_raw/compressed"]
    assert len(jpeg_src) == len(jpeg_got) == 6
    for a, b in zip(jpeg_src, jpeg_got):
        assert bytes(a.data) == b.data, "JPEG bytes differ"
        assert b.format == "jpeg"

    raw_src = src["/camera/front/image_raw"]
    raw_got = got["/camera/front"]
    assert len(raw_src) == len(raw_got) == 6
    for a, b in zip(raw_src, raw_got):
        assert b.format == "png"
        want = np.frombuffer(bytes(a.data), np.uint8).reshape(a.height, a.step)[:, : a.width * 3].reshape(a.height, a.width, 3)
        if a.encoding == "bgr8":
            want = want[:, :, ::-1]
        have = np.asarray(Image.open(io.BytesIO(b.data)).convert("RGB"))
        assert have.shape == want.shape
        assert np.array_equal(have, want), "pixels differ"
        assert b.timestamp.seconds == a.header.stamp.sec and b.timestamp.nanos == a.header.stamp.nanosec

    radar_src = src["/radar/front/scan"]
    radar_got = got["/radar/front"]
    assert len(radar_src) == len(radar_got) == 6
    for a, b in zip(radar_src, radar_got):
        pts = getattr(a, "returns", None) or getattr(a, "points")
        assert len(pts) == len(b.targets)
        for p, t in zip(pts, b.targets):
            assert abs(p.range - t.range_m) < 1e-6
            assert abs(p.azimuth - t.azimuth_rad) < 1e-6
            assert abs(p.doppler_velocity - t.range_rate_mps) < 1e-6
