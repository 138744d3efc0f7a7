"""Every `vpd label export` layout, read by the tools it is for: Datumaro (pinned in
requirements.txt) imports each export and agrees with the store on images, subsets, labels, box
coordinates and attributes; the Ultralytics layout has its file pairs and class ids within `names`;
accepted frames hold one box per object; `import-annotations` reads every export back."""

import json
import math
import sqlite3
from pathlib import Path

import pytest

from test_label import Server, vpd

FORMATS = {"coco": "coco_instances", "yolo": "yolo", "voc": "voc_detection", "cvat": "cvat"}


def iou(a, b):
    ix = min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0])
    iy = min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1])
    if ix <= 0 or iy <= 0:
        return 0.0
    inter = ix * iy
    return inter / (a[2] * a[3] + b[2] * b[3] - inter)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A demo store reviewed through the API (attributes set, frames accepted), exported in every
    format with a seeded 25% val split."""
    d = tmp_path_factory.mktemp("formats")
    log, db = d / "demo.mcap", d / "labels.db"
    vpd("label", "demo", log, "--frames", "24", "--seed", "7")
    vpd("label", "import", log, "--store", db, "--from", "ground-truth")
    vpd("label", "import", log, "--store", db, "--from", "perception")
    s = Server(db)
    try:
        _, images = s.call("GET", "/api/images")
        for k, im in enumerate(images[:20]):
            _, cur = s.call("GET", f"/api/images/{im['id']}")
            gt = [b for b in cur["boxes"] if b["source"] == "ground-truth"]
            if gt and k % 3 == 0:
                st, _ = s.call("PATCH", f"/api/boxes/{gt[0]['id']}", {"occluded": True, "x": gt[0]["x"] + 0.4})
                assert st == 200
            if gt and k % 4 == 1:
                st, _ = s.call("PATCH", f"/api/boxes/{gt[-1]['id']}", {"truncated": True})
                assert st == 200
            st, _ = s.call("POST", f"/api/images/{im['id']}/accept")
            assert st == 200
    finally:
        s.stop()
    reports = {}
    for f in FORMATS:
        out = d / f
        r = vpd("label", "export", db, "--format", f, "--out", out, "--val-fraction", "0.25", "--seed", "3", "--json")
        reports[f] = json.loads(r.stdout)
    return d, db, reports


def store_labels(db):
    """The reviewed boxes by export file stem (as vpd names exported images), and the class names."""
    con = sqlite3.connect(db)
    labels = [n for (n,) in con.execute("SELECT class_name FROM boxes GROUP BY class_name ORDER BY MIN(class_id)")]
    by_stem = {}
    rows = con.execute(
        "SELECT i.log, i.log_time, i.width, i.height, b.class_name, b.x, b.y, b.w, b.h, b.occluded, b.truncated, b.source "
        "FROM boxes b JOIN images i ON i.id = b.image_id WHERE b.deleted = 0 AND b.reviewed = 1")
    for log, t, iw, ih, cls, x, y, w, h, occ, trunc, src in rows:
        stem = f"{Path(log).stem}_{t:020d}"
        by_stem.setdefault(stem, []).append(dict(label=cls, box=(x, y, w, h), size=(iw, ih),
                                                 occluded=bool(occ), truncated=bool(trunc), source=src))
    reviewed = {f"{Path(log).stem}_{t:020d}" for log, t in con.execute("SELECT log, log_time FROM images WHERE reviewed = 1")}
    return labels, by_stem, reviewed


def expected_box(fmt, e):
    """A store box as the format holds it: COCO and CVAT as is, VOC in whole 1-based pixels (read
    by Datumaro as they stand), YOLO clipped to the image; Datumaro rounds every coordinate to 2
    decimals (COORDINATE_ROUNDING_DIGITS)."""
    x, y, w, h = e["box"]
    iw, ih = e["size"]
    if fmt == "voc":
        x0, y0 = max(round(x) + 1, 1), max(round(y) + 1, 1)
        x1, y1 = min(round(x + w), iw), min(round(y + h), ih)
        return (x0, y0, x1 - x0, y1 - y0), 0.0
    if fmt == "yolo":
        x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + w, iw), min(y + h, ih)
        return (x0, y0, x1 - x0, y1 - y0), 0.005 + 1e-6 * max(iw, ih) * 2
    return (x, y, w, h), 0.005 + 1e-4


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_datumaro_imports_the_export_and_agrees_with_vpd(exported, fmt):
    from datumaro.components.annotation import AnnotationType
    from datumaro.components.dataset import Dataset
    from datumaro.components.environment import Environment

    d, db, reports = exported
    out = d / fmt
    assert FORMATS[fmt] in Environment().detect_dataset(str(out)) or fmt in Environment().detect_dataset(str(out))
    ds = Dataset.import_from(str(out), FORMATS[fmt])
    labels, want, reviewed = store_labels(db)
    names = [c.name for c in ds.categories()[AnnotationType.label]]
    assert names == labels
    rep = reports[fmt]
    assert len(ds) == rep["images"] == len(reviewed) == 20
    if fmt == "cvat":
        assert (rep["train"], rep["val"]) == (20, 0)
    else:
        subsets = {s: len(ds.get_subset(s)) for s in ds.subsets()}
        assert subsets == {"train": rep["train"], "val": rep["val"]} == {"train": 15, "val": 5}
    total = 0
    for item in ds:
        assert item.id in reviewed, item.id
        assert item.media.has_data, f"{fmt}: image of {item.id} found"
        got = [a for a in item.annotations if a.type == AnnotationType.bbox]
        exp = want.get(item.id, [])
        assert len(got) == len(exp), (fmt, item.id)
        total += len(got)
        unmatched = list(got)
        for e in exp:
            box, tol = expected_box(fmt, e)
            m = next((a for a in unmatched if names[a.label] == e["label"]
                      and all(abs(p - q) <= tol + 1e-9 for p, q in zip(a.get_bbox(), box))), None)
            assert m is not None, (fmt, item.id, e, [(names[a.label], a.get_bbox()) for a in unmatched])
            unmatched.remove(m)
            if fmt != "yolo":
                assert m.attributes["occluded"] == e["occluded"], (fmt, e)
            if fmt in ("coco", "voc", "cvat"):
                trunc = e["truncated"]
                if fmt == "voc":  # a box VOC had to clip is truncated
                    x, y, w, h = e["box"]
                    trunc = trunc or x < -0.5 or y < -0.5 or round(x + w) > e["size"][0] or round(y + h) > e["size"][1]
                assert m.attributes["truncated"] == trunc, (fmt, e)
            if fmt == "coco":
                assert m.attributes["source"] == e["source"]
    assert total == rep["boxes"] == sum(len(v) for v in want.values())


def test_reviewed_attributes_and_sources_are_in_the_exports(exported):
    _, db, _ = exported
    _, want, _ = store_labels(db)
    boxes = [b for v in want.values() for b in v]
    assert any(b["occluded"] for b in boxes) and any(b["truncated"] for b in boxes)
    assert {b["source"] for b in boxes} >= {"ground-truth", "person"}


def test_accepted_frames_hold_one_box_per_object(exported):
    """The issue's export had 255 pairs of one object's boxes; after accept's merge, none."""
    _, db, _ = exported
    _, want, _ = store_labels(db)
    pairs = 0
    for boxes in want.values():
        for i, a in enumerate(boxes):
            for b in boxes[i + 1:]:
                pairs += a["label"] == b["label"] and iou(a["box"], b["box"]) > 0.5
    assert pairs == 0
    con = sqlite3.connect(db)
    merged = con.execute("SELECT COUNT(*) FROM boxes WHERE merged_into IS NOT NULL AND deleted = 1").fetchone()[0]
    assert merged > 0, "the demo's model boxes sit on its ground truth"


def test_ultralytics_layout(exported):
    import yaml

    d, _, reports = exported
    out = d / "yolo"
    cfg = yaml.safe_load((out / "data.yaml").read_text())
    assert Path(cfg["path"]) == out.resolve()
    names = cfg["names"]
    assert isinstance(names, dict) and sorted(names) == list(range(len(names))) and cfg["nc"] == len(names)
    n = {}
    for sub in ("train", "val"):
        imgs = sorted(p.stem for p in (out / cfg[sub]).iterdir())
        labs = sorted(p.stem for p in (out / "labels" / sub).iterdir())
        assert imgs == labs, f"{sub}: every image has its label file and no label file is alone"
        n[sub] = len(imgs)
        for p in (out / "labels" / sub).iterdir():
            for line in p.read_text().splitlines():
                c, *v = line.split()
                assert int(c) in names, (p, line)
                assert len(v) == 4 and all(0.0 <= float(x) <= 1.0 for x in v), (p, line)
                assert float(v[2]) > 0 and float(v[3]) > 0
    assert n == {"train": reports["yolo"]["train"], "val": reports["yolo"]["val"]}


def test_pycocotools_reads_each_subset(exported):
    from pycocotools.coco import COCO

    d, _, reports = exported
    n_img = n_ann = 0
    for sub in ("train", "val"):
        c = COCO(str(d / "coco" / "annotations" / f"instances_{sub}.json"))
        n_img += len(c.getImgIds())
        n_ann += len(c.getAnnIds())
        for im in c.loadImgs(c.getImgIds()):
            assert (d / "coco" / "images" / sub / im["file_name"]).is_file()
    assert (n_img, n_ann) == (reports["coco"]["images"], reports["coco"]["boxes"])


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_import_annotations_reads_every_export_back(exported, tmp_path, fmt):
    d, _, reports = exported
    r = json.loads(vpd("label", "import-annotations", d / fmt, "--format", fmt, "--store", tmp_path / "back.db", "--json").stdout)
    assert (r["images"], r["boxes"], r["missing_image_files"]) == (20, reports[fmt]["boxes"], 0)
    con = sqlite3.connect(tmp_path / "back.db")
    occ, trunc = con.execute("SELECT SUM(occluded), SUM(truncated) FROM boxes").fetchone()
    if fmt != "yolo":
        assert occ > 0 and trunc > 0, "attributes come back where the format holds them"
    sources = {s for (s,) in con.execute("SELECT DISTINCT source FROM boxes")}
    _, want, _ = store_labels(exported[1])
    recorded = {b["source"] for v in want.values() for b in v}
    assert sources == (recorded if fmt in ("coco", "cvat") else {"person"}), sources
    assert not math.isnan(con.execute("SELECT SUM(x) FROM boxes").fetchone()[0])
