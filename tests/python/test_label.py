"""vpd label, checked from outside: pycocotools reads the COCO export and agrees with `vpd label
eval`; the review server keeps every saved box when killed, binds 127.0.0.1 and serves nothing
but its logs; and the review page works in headless Chromium (Playwright from npm, Debian's
browser)."""

import json
import os
import re
import shutil
import signal
import socket
import sqlite3
import subprocess
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

VPD = os.environ.get("VPD_BIN", "vpd")
ROOT = Path(__file__).resolve().parents[2]


def vpd(*args, check=True):
    r = subprocess.run([VPD, *map(str, args)], capture_output=True, text=True)
    if check and r.returncode != 0:
        raise AssertionError(f"vpd {' '.join(map(str, args))} failed ({r.returncode}):\n{r.stderr}")
    return r


class Server:
    """`vpd label serve STORE --port 0`, with its address read from its first line."""

    def __init__(self, store, *extra):
        self.p = subprocess.Popen([VPD, "label", "serve", str(store), "--port", "0", *extra],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.p.stdout.readline()
        m = re.search(r"http://([\d.]+):(\d+)/", line)
        if not m:
            self.p.kill()
            raise AssertionError(f"no address in {line!r}: {self.p.stderr.read()}")
        self.host, self.port = m.group(1), int(m.group(2))
        self.url = f"http://{self.host}:{self.port}/"

    def call(self, method, path, body=None):
        data = json.dumps(body).encode() if body is not None else None
        req = urllib.request.Request(self.url.rstrip("/") + path, data=data, method=method,
                                     headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=30) as r:
                raw = r.read()
                return r.status, (json.loads(raw) if r.headers.get("Content-Type", "").startswith("application/json") else raw)
        except urllib.error.HTTPError as e:
            return e.code, e.read()

    def stop(self, sig=signal.SIGTERM):
        if self.p.poll() is None:
            self.p.send_signal(sig)
        self.p.wait(timeout=30)


@pytest.fixture
def store(tmp_path):
    log = tmp_path / "demo.mcap"
    db = tmp_path / "labels.db"
    vpd("label", "demo", log, "--frames", "30", "--seed", "7")
    vpd("label", "import", log, "--store", db, "--from", "ground-truth")
    vpd("label", "import", log, "--store", db, "--from", "perception")
    return log, db


def review(db, frames=20):
    """Reviews frames through the API as a person would: model boxes rejected, ground truth
    accepted, one box per frame nudged (which makes it a person's box)."""
    s = Server(db)
    try:
        _, images = s.call("GET", "/api/images?filter=unreviewed")
        for im in images[:frames]:
            _, cur = s.call("GET", f"/api/images/{im['id']}")
            for b in cur["boxes"]:
                if b["source"] == "model":
                    st, _ = s.call("DELETE", f"/api/boxes/{b['id']}")
                    assert st == 200
            gt = [b for b in cur["boxes"] if b["source"] == "ground-truth"]
            if gt and im["id"] % 3 == 0:
                st, _ = s.call("PATCH", f"/api/boxes/{gt[0]['id']}", {"x": gt[0]["x"] + 1.5, "w": gt[0]["w"] - 0.5})
                assert st == 200
            st, _ = s.call("POST", f"/api/images/{im['id']}/accept")
            assert st == 200
    finally:
        s.stop()


def coco_ap50(ann, res):
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    gt = COCO(str(ann))
    dt = gt.loadRes(str(res))
    e = COCOeval(gt, dt, "bbox")
    e.evaluate()
    e.accumulate()
    e.summarize()
    rec = e.eval["recall"][0, :, 0, -1]  # IoU 0.5, every class, area all, 100 detections
    return e.stats[1], float(rec[rec > -1].mean())


@pytest.mark.parametrize("truth", ["person", "ground-truth"])
def test_pycocotools_reads_the_coco_export_and_agrees_with_vpd_eval(store, tmp_path, truth):
    log, db = store
    review(db)
    boxes = "reviewed" if truth == "person" else "ground-truth"
    out = tmp_path / f"coco-{truth}"
    # Everything in train: one ground truth file and one results file for pycocotools.
    vpd("label", "export", db, "--format", "coco", "--out", out, "--boxes", boxes, "--predictions", "model",
        "--val-fraction", "0")
    ann = out / "annotations" / "instances_train.json"
    doc = json.loads(ann.read_text())
    assert doc["annotations"] and doc["images"]
    assert json.loads((out / "annotations" / "instances_val.json").read_text())["images"] == []
    for im in doc["images"]:
        assert (out / "images" / "train" / im["file_name"]).is_file()
    ap, recall = coco_ap50(ann, out / "predictions_train.json")
    ev = json.loads(vpd("label", "eval", db, "--pred", "model", "--truth", truth, "--json").stdout)
    assert 0.2 < ap < 1.0, "the demo model is imperfect, not useless"
    assert abs(ev["ap50"] - ap) < 1e-3, (ev["ap50"], ap)
    assert abs(ev["recall"] - recall) < 1e-3, (ev["recall"], recall)


def test_server_killed_mid_session_loses_no_saved_box(store):
    _, db = store
    s = Server(db)
    _, images = s.call("GET", "/api/images")
    saved = []
    for i, im in enumerate(images[:10]):
        st, b = s.call("POST", f"/api/images/{im['id']}/boxes", {"x": 1 + i, "y": 2, "w": 10, "h": 12, "class_name": "car"})
        assert st == 201
        saved.append(b["id"])
    st, _ = s.call("PATCH", f"/api/boxes/{saved[0]}", {"x": 50.25})
    assert st == 200
    s.stop(signal.SIGKILL)
    con = sqlite3.connect(db)
    rows = dict(con.execute(f"SELECT id, x FROM boxes WHERE id IN ({','.join(map(str, saved))}) AND deleted = 0"))
    assert sorted(rows) == sorted(saved)
    assert rows[saved[0]] == 50.25
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    # Every edit has its history row.
    n = con.execute(f"SELECT COUNT(*) FROM history WHERE entity = 'box' AND entity_id IN ({','.join(map(str, saved))})").fetchone()[0]
    assert n == len(saved) + 1


def test_two_writers_on_one_store_lose_no_edit(store):
    """Two servers (say two reviewers) on one store, editing at once, the same box included."""
    import threading

    _, db = store
    a, b = Server(db), Server(db)
    try:
        _, images = a.call("GET", "/api/images")
        _, shared = a.call("POST", f"/api/images/{images[0]['id']}/boxes", {"x": 1, "y": 1, "w": 5, "h": 5, "class_name": "car"})
        made = {0: [], 1: []}
        fails = []

        def work(k, srv):
            for i in range(40):
                st, box = srv.call("POST", f"/api/images/{images[i % len(images)]['id']}/boxes",
                                   {"x": 2 + i, "y": 3, "w": 8, "h": 9, "class_name": f"w{k}"})
                if st != 201:
                    fails.append((k, st, box))
                    continue
                made[k].append(box["id"])
                field = "x" if k == 0 else "y"
                st, _ = srv.call("PATCH", f"/api/boxes/{shared['id']}", {field: float(i)})
                if st != 200:
                    fails.append((k, st))

        ts = [threading.Thread(target=work, args=(k, srv)) for k, srv in ((0, a), (1, b))]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
    finally:
        a.stop()
        b.stop()
    assert fails == []
    con = sqlite3.connect(db)
    for k in (0, 1):
        n = con.execute("SELECT COUNT(*) FROM boxes WHERE class_name = ? AND deleted = 0", (f"w{k}",)).fetchone()[0]
        assert n == 40 == len(made[k])
    assert con.execute("SELECT x, y FROM boxes WHERE id = ?", (shared["id"],)).fetchone() == (39.0, 39.0)
    updates = con.execute("SELECT COUNT(*) FROM history WHERE entity_id = ? AND action = 'update'", (shared["id"],)).fetchone()[0]
    assert updates == 80


def test_server_binds_loopback_and_refuses_paths_outside_its_logs(store):
    log, db = store
    s = Server(db)
    try:
        assert s.host == "127.0.0.1"
        t = json.loads(json.dumps(s.call("GET", "/api/images")[1]))[0]["log_time"]
        real = str(log.resolve())
        q = urllib.parse.quote
        st, png = s.call("GET", f"/api/frame?log={q(real, safe='')}&t={t}")
        assert st == 200 and png[1:4] == b"PNG"
        for bad in ["/etc/passwd", real + "/../../../../../etc/passwd", str(db), str(ROOT / "Cargo.toml")]:
            st, _ = s.call("GET", f"/api/frame?log={q(bad, safe='')}&t={t}")
            assert st == 403, bad
        for path in ["/../../etc/passwd", "/%2e%2e/%2e%2e/etc/passwd", "/api/images/1/../../../../etc/passwd"]:
            st, _ = s.call("GET", path)
            assert st == 404, path
        # Not reachable on another interface of this machine, when it has one.
        try:
            probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            probe.connect(("10.255.255.255", 1))
            other = probe.getsockname()[0]
            probe.close()
        except OSError:
            other = None
        if other and not other.startswith("127."):
            with pytest.raises(OSError):
                socket.create_connection((other, s.port), timeout=2).close()
    finally:
        s.stop()


def node_modules():
    cache = os.environ.get("VPD_CACHE") or os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "vpd")
    return Path(cache) / "node" / "node_modules"


def test_review_page_in_headless_chromium(store, tmp_path):
    chromium = os.environ.get("CHROMIUM") or shutil.which("chromium")
    if not chromium:
        pytest.skip("chromium is not installed (scripts/setup installs Debian's chromium)")
    nm = node_modules()
    assert shutil.which("node"), "node is missing: run scripts/setup"
    assert (nm / "playwright-core").is_dir(), f"playwright-core is missing from {nm}: run scripts/setup"
    _, db = store
    s = Server(db)
    try:
        env = dict(os.environ, NODE_PATH=str(nm), CHROMIUM=chromium)
        r = subprocess.run(["node", str(ROOT / "tests/browser/label_page.js"), s.url, str(tmp_path / "chromium-profile")],
                           capture_output=True, text=True, env=env, timeout=300)
        assert r.returncode == 0, r.stderr + r.stdout
        out = json.loads(r.stdout.strip().splitlines()[-1])
    finally:
        s.stop()
    assert out["after_draw"] == out["before"] + 1
    assert out["image_after_reload"] == out["image"]
    assert out["found_after_reload"] == 1 and out["after_reload"] == out["after_draw"]
    assert "pedestrian" in out["drawn_text"]
    assert out["after_delete"] == out["after_draw"] - 1 and out["after_undo"] == out["after_draw"]
    assert out["next_image"] != out["image"] and out["back_image"] == out["image"]
    assert out["unreviewed_first"] != out["image"]
    assert re.search(r"frames reviewed 1/30", out["progress"]), out["progress"]
    assert out["errors"] == [] and out["foreign_requests"] == []
    check_labels(out)
    # What the page did is in the store.
    con = sqlite3.connect(db)
    x, y, w, h, cls, src, deleted, reviewed = con.execute(
        "SELECT x, y, w, h, class_name, source, deleted, reviewed FROM boxes WHERE id = ?", (out["drawn_id"],)).fetchone()
    fx, fy, bw, bh = out["drawn_at"]
    assert (cls, src, deleted, reviewed) == ("cyclist", "person", 0, 1)
    assert "cyclist" in out["final_text"]
    # Drawn at (fx, fy, bw, bh), moved 10 px right, resized 6 px at its bottom-right corner.
    assert abs(x - (fx + 10)) <= 1 and abs(y - fy) <= 1 and abs(w - (bw + 6)) <= 1 and abs(h - (bh + 6)) <= 1, (x, y, w, h)
    assert con.execute("SELECT reviewed FROM images WHERE id = ?", (out["image"],)).fetchone()[0] == 1
    # Accept merged the model's boxes of one object into the ground truth's: none left twice.
    merged = con.execute("SELECT COUNT(*) FROM boxes WHERE image_id = ? AND merged_into IS NOT NULL AND deleted = 1",
                         (out["image"],)).fetchone()[0]
    assert out["pairs_before_accept"] > 0 and merged > 0, (out["pairs_before_accept"], merged)
    assert out["pairs_after_accept"] == 0
    assert out["boxes_after_accept"] == out["boxes_before_accept"] - merged
    actions = [a for (a,) in con.execute("SELECT action FROM history WHERE entity = 'box' AND entity_id = ? ORDER BY id", (out["drawn_id"],))]
    # The frame accept adds nothing here: a box a person drew is reviewed already.
    assert actions == ["create", "update", "delete", "undo", "update", "update"], actions


def check_labels(out):
    """The page's labels (canvas pixels): off their own box, off each other, and off any box
    smaller than the label, so a small box is never hidden."""
    sc = out["scale"]
    boxes = {b["id"]: {k: b[k] * sc for k in "xywh"} for b in out["boxes"]}
    labels = out["labels"]
    assert len(labels) == len(boxes)

    def over(a, b):
        return a["x"] < b["x"] + b["w"] - 0.5 and b["x"] < a["x"] + a["w"] - 0.5 and a["y"] < b["y"] + b["h"] - 0.5 and b["y"] < a["y"] + a["h"] - 0.5

    for i, lab in enumerate(labels):
        assert not over(lab, boxes[lab["id"]]), lab
        assert not any(over(lab, o) for o in labels[i + 1:]), lab
        for bid, b in boxes.items():
            if b["w"] * b["h"] < lab["w"] * lab["h"]:
                assert not over(lab, b), (lab, bid, b)


def test_review_page_at_a_real_camera_size(tmp_path):
    """A 1920x1080 frame in a 1400x900 window: fit without scrolling, zoom, pan, labels off the
    boxes, class hotkeys, attributes, undo and redo, merge on accept, propagate."""
    chromium = os.environ.get("CHROMIUM") or shutil.which("chromium")
    if not chromium:
        pytest.skip("chromium is not installed (scripts/setup installs Debian's chromium)")
    nm = node_modules()
    log, db = tmp_path / "hd.mcap", tmp_path / "hd.db"
    vpd("label", "demo", log, "--frames", "4", "--seed", "3", "--width", "1920", "--height", "1080")
    vpd("label", "import", log, "--store", db, "--from", "ground-truth")
    vpd("label", "import", log, "--store", db, "--from", "perception")
    s = Server(db)
    try:
        env = dict(os.environ, NODE_PATH=str(nm), CHROMIUM=chromium)
        r = subprocess.run(["node", str(ROOT / "tests/browser/label_page_tools.js"), s.url, str(tmp_path / "profile")],
                           capture_output=True, text=True, env=env, timeout=300)
        assert r.returncode == 0, r.stderr + r.stdout
        out = json.loads(r.stdout.strip().splitlines()[-1])
    finally:
        s.stop()
    assert out["errors"] == []
    assert out["frame"] == [1920, 1080]
    fit = out["fit"]
    left, top, w, h = fit["canvas"]
    assert not fit["page_scrolls"] and not fit["wrap_scrolls"], fit
    assert left >= 0 and top >= 0 and left + w <= 1400 and top + h <= 900, fit
    assert abs(w / h - 1920 / 1080) < 0.01 and w > 900, "the whole frame, as large as the window allows"
    assert fit["header_h"] < 40, "the header stays on one line"
    assert fit["zoom"].startswith("fit")
    check_labels(out)
    # Zoom and pan.
    assert out["zoomed_width"] > w * 1.2 and out["zoomed_width2"] > out["zoomed_width"] * 1.2
    assert out["pan"][0] >= 100 and out["pan"][1] > 0, out["pan"]
    assert abs(out["refit_width"] - w) <= 2
    # Class hotkeys, attributes, undo and redo.
    assert out["class_list"][:2] == ["car", "truck"], out["class_list"]
    assert out["cls_value"] == "truck"
    fork = next(b for b in out["hotkey_box"] if b["id"] == out["hotkey_id"])
    assert (fork["class_name"], fork["source"]) == ("truck", "person")
    assert out["attr_box"]["occluded"] and out["attr_box"]["truncated"]
    assert out["after_undo"]["occluded"] and not out["after_undo"]["truncated"]
    assert out["after_redo"]["occluded"] and out["after_redo"]["truncated"]
    assert out["pairs_after_accept"] == 0
    # Propagate: the copy on the next frame, same geometry and class, one track, to be reviewed.
    p = out["propagated"]
    assert out["next_image"] != out["image"] and p["image_id"] == out["next_image"]
    assert (p["class_name"], p["source"], p["reviewed"], p["occluded"]) == ("truck", "person", False, True)
    assert abs(p["x"] - out["attr_box"]["x"]) < 1e-9 and p["track_id"] > 0
    con = sqlite3.connect(db)
    assert con.execute("SELECT track_id FROM boxes WHERE id = ?", (out["hotkey_id"],)).fetchone()[0] == p["track_id"]
    # Interpolated half-way between the keyframes (the demo's frames are evenly spaced).
    q = out["interpolated"]
    assert out["third_image"] not in (out["image"], out["next_image"])
    assert abs(q["x"] - (p["x"] + 15)) < 1e-6 and not q["reviewed"], (q, p)
    # Ground truth and model boxes of the same track stay as they were.
    orig = {b["id"]: b for b in out["boxes_next_before"]}
    for b in out["next_image_boxes"]:
        if b["source"] != "person":
            assert (b["x"], b["y"], b["w"], b["h"]) == tuple(orig[b["id"]][k] for k in "xywh"), b


def test_synth_ground_truth_to_labels_that_the_mcap_library_decodes(tmp_path):
    """The synthetic world's boxes, reviewed by import, written back, read by Python's mcap."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    log, db, gt, out = tmp_path / "s.mcap", tmp_path / "l.db", tmp_path / "gt", tmp_path / "w.mcap"
    vpd("synth", "--scenario", "car-following", "--duration", "2", "-o", log)
    vpd("label", "import", log, "--store", db, "--from", "ground-truth")
    vpd("label", "export", db, "--format", "voc", "--out", gt, "--boxes", "ground-truth")
    rep = json.loads(vpd("label", "import-annotations", gt, "--format", "voc", "--store", db, "--json").stdout)
    assert rep["matched_frames"] == rep["images"] > 0
    vpd("label", "writeback", db, log, "-o", out)
    con = sqlite3.connect(db)
    want = {t: n for t, n in con.execute(
        "SELECT i.log_time, COUNT(b.id) FROM images i LEFT JOIN boxes b ON b.image_id = i.id AND b.source = 'person' GROUP BY i.id")}
    got, overlay, topics = {}, {}, set()
    with open(out, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, ch, msg, dec in r.iter_decoded_messages():
            topics.add(ch.topic)
            if ch.topic == "/labels/boxes":
                assert schema.name == "vpd.Boxes2D"
                got[msg.log_time] = len(dec.boxes)
            elif ch.topic == "/labels/overlay":
                assert schema.name == "foxglove.ImageAnnotations"
                overlay[msg.log_time] = len(dec.points)
                assert all(p.type == 2 and len(p.points) == 4 for p in dec.points)  # LINE_LOOP
    assert got == want and overlay == want
    assert {"/camera/front", "/ground_truth/boxes", "/ego/state", "/radar/front"} <= topics
