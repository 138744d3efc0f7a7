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


def test_ros2_bag_comes_through_exactly(vpd, material, tmp_path):
    bag = material / "mcap" / "ros2-camera-radar-bag"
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


def test_bgr8_mono8_camera_info_and_unknown_types(vpd, tmp_path):
    """A bag written here with rosbags: bgr8 and mono8 images become RGB / grey PNGs pixel for
    pixel, CameraInfo becomes foxglove.CameraCalibration, two cameras keep two topics, and a type
    vpd does not ingest is skipped and counted."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Image_ = ts.types["sensor_msgs/msg/Image"]
    CameraInfo = ts.types["sensor_msgs/msg/CameraInfo"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    String = ts.types["std_msgs/msg/String"]
    RoiT = ts.types["sensor_msgs/msg/RegionOfInterest"]

    rng = np.random.default_rng(1)
    bgr = rng.integers(0, 255, (12, 10, 3), dtype=np.uint8)
    mono = rng.integers(0, 255, (8, 6), dtype=np.uint8)
    bag = tmp_path / "bag"
    with Writer(bag, version=8, storage_plugin=StoragePlugin.MCAP) as w:
        c_left = w.add_connection("/left/image_raw", Image_.__msgtype__, typestore=ts)
        c_right = w.add_connection("/right/image_raw", Image_.__msgtype__, typestore=ts)
        c_info = w.add_connection("/left/camera_info", CameraInfo.__msgtype__, typestore=ts)
        c_str = w.add_connection("/chatter", String.__msgtype__, typestore=ts)
        for i in range(3):
            t = 1_000_000_000 + i * 50_000_000
            h = Header(stamp=Time(sec=1, nanosec=i * 50_000_000), frame_id="cam")
            # Row padding (step > width * 3) must be dropped.
            padded = np.zeros((12, 32), np.uint8)
            padded[:, :30] = bgr.reshape(12, 30)
            w.write(c_left, t, ts.serialize_cdr(Image_(header=h, height=12, width=10, encoding="bgr8", is_bigendian=0, step=32, data=padded.reshape(-1)), Image_.__msgtype__))
            w.write(c_right, t, ts.serialize_cdr(Image_(header=h, height=8, width=6, encoding="mono8", is_bigendian=0, step=6, data=mono.reshape(-1)), Image_.__msgtype__))
            info = CameraInfo(
                header=h, height=12, width=10, distortion_model="plumb_bob",
                d=np.zeros(5), k=np.array([5.0, 0, 5, 0, 5.0, 6, 0, 0, 1]), r=np.eye(3).reshape(-1),
                p=np.array([5.0, 0, 5, 0, 0, 5.0, 6, 0, 0, 0, 1, 0]), binning_x=0, binning_y=0,
                roi=RoiT(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
            )
            w.write(c_info, t, ts.serialize_cdr(info, CameraInfo.__msgtype__))
            w.write(c_str, t, ts.serialize_cdr(String(data="hi"), String.__msgtype__))

    out = tmp_path / "out.mcap"
    p = vpd("ingest", "--json", "--ros2", bag, "-o", out)
    import json
    rep = json.loads(p.stdout)
    assert rep["messages"] == {"/left": 3, "/right": 3, "/left/calibration": 3}, rep
    assert rep["skipped_by_reason"] == {"message type vpd does not ingest": 3}, rep
    got = read_vpd(out)
    left = np.asarray(Image.open(io.BytesIO(got["/left"][0].data)))
    assert left.shape == (12, 10, 3) and np.array_equal(left, bgr[:, :, ::-1])
    right = np.asarray(Image.open(io.BytesIO(got["/right"][0].data)))
    assert right.shape == (8, 6) and np.array_equal(right, mono)
    cal = got["/left/calibration"][0]
    assert list(cal.K) == [5.0, 0, 5, 0, 5.0, 6, 0, 0, 1] and cal.width == 10 and cal.distortion_model == "plumb_bob"

    # --topic-map overrides the default names.
    out2 = tmp_path / "out2.mcap"
    p = vpd("ingest", "--json", "--ros2", bag, "-o", out2, "--topic-map", "/left/image_raw=/camera/front")
    assert "/camera/front" in json.loads(p.stdout)["messages"]
