"""Logs written by vpd open in the official Python `mcap` reader, and `mcap-protobuf-support`
decodes every message from the schemas stored in the file, with no vpd code."""
import glob

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def decode_all(path):
    counts = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None, "vpd writes a summary"
        for schema, channel, message, msg in reader.iter_decoded_messages():
            assert schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
            assert msg.DESCRIPTOR.full_name == schema.name
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        assert sum(counts.values()) == summary.statistics.message_count
    return counts


def test_ingested_bag_decodes(vpd, material, tmp_path):
    out = tmp_path / "bag.mcap"
    vpd("ingest", "--ros2", material / "mcap" / "ros2-camera-radar-bag", "-o", out)
    counts = decode_all(out)
    assert counts == {"/camera/front": 6, "/camera/front/image_raw/compressed": 6, "/radar/front": 6}


def test_image_folder_ingest_decodes(vpd, material, tmp_path):
    frames = material / "images" / "udacity-lanelines" / "test_images"
    calib = tmp_path / "calib.json"
    calib.write_text('{"width": 960, "height": 540, "fx": 800, "fy": 800, "cx": 480, "cy": 270, "camera_height_m": 1.3, "pitch_rad": 0.03}')
    # The Udacity frames have descriptive names: give them times through an index.
    jpgs = sorted(p for p in frames.iterdir() if p.suffix.lower() in (".jpg", ".jpeg"))
    index = tmp_path / "index.csv"
    index.write_text("file,timestamp_ns\n" + "".join(f"{p.name},{(i + 1) * 50_000_000}\n" for i, p in enumerate(jpgs)))
    out = tmp_path / "frames.mcap"
    vpd("ingest", "--images", frames, "--index", index, "--calib", calib, "-o", out)
    counts = decode_all(out)
    assert counts["/camera/front"] == len(jpgs)
    assert counts["/camera/front/calibration"] == 1 and counts["/tf"] == 1


def test_every_committed_sample_log_decodes(root):
    logs = sorted(glob.glob(str(root / "sample_logs" / "*.mcap")))
    for log in logs:
        counts = decode_all(log)
        assert counts, log
