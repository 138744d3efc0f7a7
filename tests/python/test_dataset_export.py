"""`vpd synth` logs -> `vpd dataset export` -> training/dataset.py: the folder the Rust exporter writes
is what the PyTorch reader expects (no PyTorch needed)."""
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(ROOT, "training"))
import dataset  # noqa: E402


def run_vpd(*args):
    exe = os.environ.get("VPD_BIN") or shutil.which("vpd")
    if not exe or not os.path.exists(exe):
        pytest.fail("VPD_BIN is not set to a built vpd binary (run scripts/test, which builds it)")
    p = subprocess.run([exe, *map(str, args)], capture_output=True, text=True)
    assert p.returncode == 0, f"vpd {' '.join(map(str, args))} failed ({p.returncode}):\n{p.stderr}"
    return p


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    d = tmp_path_factory.mktemp("ds")
    run_vpd("synth", "-q", "--track", "track-a", "--duration", "2", "--seed", "1", "-o", d / "a.mcap")
    run_vpd("synth", "-q", "--track", "track-b", "--duration", "2", "--seed", "2", "--scenario", "car-following",
            "--start", "1075", "-o", d / "b.mcap")
    p = run_vpd("dataset", "export", d / "a.mcap", d / "b.mcap", "--out", d / "out", "--every", "2",
                "--test-track", "track-b", "--json")
    return d, json.loads(p.stdout)


def test_split_is_by_track_and_reader_agrees(exported):
    d, summary = exported
    assert summary["train_tracks"] == ["track-a"] and summary["test_tracks"] == ["track-b"]
    tr = dataset.VpdDataset(str(d / "out"), "train")
    te = dataset.VpdDataset(str(d / "out"), "test")
    assert (len(tr), len(te)) == (summary["train_frames"], summary["test_frames"]) == (20, 20)
    assert tr.tracks == ["track-a"] and te.tracks == ["track-b"]
    s = te.get(3)
    assert s.image.shape == (228, 228, 3) and s.image.dtype == np.uint8
    assert set(np.unique(s.mask)) <= {0, 1} and 0.001 < s.mask.mean() < 0.2
    assert s.road_type in (0, 1, 2) and abs(s.heading_rad) < 0.5
    # Car following: the lead car is boxed, inside the image.
    boxes = te.all_boxes()
    assert len(boxes) > 0
    assert np.all(boxes[:, 0] >= -1) and np.all(boxes[:, 0] + boxes[:, 2] <= 229) and np.all(boxes[:, 2] > 0)


def test_export_is_deterministic(exported):
    d, _ = exported
    run_vpd("dataset", "export", d / "a.mcap", d / "b.mcap", "--out", d / "again", "--every", "2",
            "--test-track", "track-b")
    m1 = json.loads((d / "out" / "manifest.json").read_text())
    m2 = json.loads((d / "again" / "manifest.json").read_text())
    m1.pop("logs"), m2.pop("logs")
    assert m1 == m2
    assert (d / "out" / "masks" / "000005.png").read_bytes() == (d / "again" / "masks" / "000005.png").read_bytes()


def test_refuses_a_single_track(exported, tmp_path):
    d, _ = exported
    exe = os.environ.get("VPD_BIN") or shutil.which("vpd")
    p = subprocess.run([exe, "dataset", "export", str(d / "a.mcap"), "--out", str(tmp_path / "x")],
                       capture_output=True, text=True)
    assert p.returncode == 1 and "at least two tracks" in p.stderr
    assert not (tmp_path / "x").exists()


def test_merge_keeps_one_folder_whole_and_the_hard_frames_of_another(tmp_path):
    base = dataset.write_fake_dataset(str(tmp_path / "base"), frames_per_track=4, tracks=("a", "b"))
    # Headings 0.02 * (k - 1): k = 5..7 are beyond 0.07 rad.
    laps = dataset.write_fake_dataset(str(tmp_path / "laps"), frames_per_track=8, tracks=("c", "d"), seed=1)
    out = tmp_path / "merged"
    cmd = [sys.executable, os.path.join(ROOT, "training", "merge_datasets.py"), "--out", str(out),
           "--keep", base, "--hard", laps, "--heading", "0.07", "--offset", "1", "--easy-every", "5"]
    p = subprocess.run(cmd, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    tr, te = dataset.VpdDataset(str(out), "train"), dataset.VpdDataset(str(out), "test")
    # base: 4 train + 4 test; laps: per track 3 hard and the 5th of the 5 others, all train.
    assert (len(tr), len(te)) == (4 + 2 * 4, 4)
    assert te.tracks == ["b"] and tr.tracks == ["a", "c", "d"]
    laps_frames = [f for f in tr.frames if f["track"] in ("c", "d")]
    assert sum(abs(f["heading_rad"]) > 0.07 for f in laps_frames) == 6
    ids = [f["id"] for f in tr.frames + te.frames]
    assert sorted(ids) == list(range(len(ids)))
    s = tr.get(len(tr) - 1)  # an image of the second source, through its link
    assert s.image.shape == (228, 228, 3) and s.mask.any()
    p = subprocess.run(cmd, capture_output=True, text=True)
    assert p.returncode != 0 and "exists" in p.stderr
    # A source without a manifest: named, and nothing left behind.
    bad = [sys.executable, os.path.join(ROOT, "training", "merge_datasets.py"), "--out", str(tmp_path / "m2"),
           "--keep", base, "--hard", str(tmp_path)]
    p = subprocess.run(bad, capture_output=True, text=True)
    assert p.returncode != 0 and f"{tmp_path}/manifest.json" in p.stderr
    assert not (tmp_path / "m2").exists() and not (tmp_path / "m2.part").exists()
