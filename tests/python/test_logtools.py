"""`vpd filter`, `vpd recover` and `vpd merge` outputs read by the official Python `mcap` reader with
the same messages as the inputs (issue 17): on every MCAP conformance file (the committed copies, and
the full corpus in ../shared/external when present) and on synthetic logs, truncated ones included."""
import json

import pytest
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader


def messages(path):
    """(topic, log_time, publish_time, sequence, data) of every message, sorted; read record by
    record (no index: some conformance files index channels their summary does not repeat)."""
    channels, out = {}, []
    with open(path, "rb") as f:
        for r in StreamReader(f, skip_magic=False).records:
            if isinstance(r, Channel):
                channels[r.id] = r.topic
            elif isinstance(r, Message):
                out.append((channels[r.channel_id], r.log_time, r.publish_time, r.sequence, bytes(r.data)))
    return sorted(out)


def indexed_count(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        n = sum(1 for _ in reader.iter_messages())
        assert n == summary.statistics.message_count
        return n


def conformance_files(root):
    files = sorted((root / "mcap" / "conformance").glob("*/*.mcap"))
    assert files, root
    return files


def test_filter_and_recover_keep_every_conformance_message(vpd, material, tmp_path):
    for f in conformance_files(material):
        want = messages(f)
        for cmd in ("filter", "recover"):
            out = tmp_path / f"{cmd}.mcap"
            p = vpd(cmd, f, "-o", out, "--force", "--json")
            assert messages(out) == want, f"{cmd} {f.name}"
            assert indexed_count(out) == len(want), f"{cmd} {f.name}"
            report = json.loads(p.stdout)
            if cmd == "recover":
                assert report["messages"] == len(want) and report["bytes_unreadable"] == 0, f.name


def test_doctor_passes_every_conformance_file(vpd, material):
    for f in conformance_files(material):
        p = vpd("doctor", "--json", f, check=False)
        assert p.returncode in (0, 4), f"{f.name}: {p.stdout}{p.stderr}"
        assert json.loads(p.stdout)["errors"] == [], f.name


@pytest.fixture(scope="module")
def synth(vpd, tmp_path_factory):
    d = tmp_path_factory.mktemp("synth")
    a, b = d / "a.mcap", d / "b.mcap"
    vpd("-q", "synth", "--duration", "2", "-o", a)
    vpd("-q", "synth", "--duration", "1", "--seed", "7", "--track", "track-b", "-o", b)
    return a, b


def test_filter_by_topic_and_time(vpd, synth, tmp_path):
    a, _ = synth
    out = tmp_path / "f.mcap"
    vpd("filter", a, "-o", out, "--topic", "/camera/*", "--exclude-topic", "*/calibration",
        "--start", "0.5", "--end", "1.5")
    got = messages(out)
    t0 = min(m[1] for m in messages(a))  # seconds count from the first message (vpd synth's epoch)
    want = [m for m in messages(a) if m[0] == "/camera/front" and t0 + 500_000_000 <= m[1] < t0 + 1_500_000_000]
    assert got == want and len(want) == 20


def test_merge_interleaves_and_keeps_every_message(vpd, synth, tmp_path):
    a, b = synth
    out = tmp_path / "m.mcap"
    vpd("merge", a, b, "-o", out)
    assert messages(out) == sorted(messages(a) + messages(b))
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        # The two logs' channels are identical (topic, schema, encoding, metadata): one each.
        assert len(summary.channels) == len({c.topic for c in summary.channels.values()})
    with open(out, "rb") as f:
        times = [r.log_time for r in StreamReader(f).records if isinstance(r, Message)]
    assert times == sorted(times)


def test_recover_of_a_truncated_log_is_read_by_python(vpd, synth, tmp_path):
    a, _ = synth
    data = a.read_bytes()
    full = messages(a)
    cut = tmp_path / "cut.mcap"
    out = tmp_path / "out.mcap"
    last = 0
    for n in range(0, len(data), max(1, len(data) // 23)):
        cut.write_bytes(data[:n])
        p = vpd("recover", cut, "-o", out, "--force", "--json", check=False)
        assert p.returncode in (0, 3), p.stderr
        report = json.loads(p.stdout)
        got = messages(out)
        assert len(got) == report["messages"] >= last
        assert set(got) <= set(full)
        last = len(got)
