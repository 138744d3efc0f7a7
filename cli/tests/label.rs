//! `vpd label` end to end: the binary with its flags, files and exit codes.

use std::path::Path;
use std::process::{Command, Output};

fn vpd(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_vpd"))
        .args(args)
        .output()
        .expect("vpd runs")
}

fn ok(args: &[&str]) -> String {
    let o = vpd(args);
    assert!(
        o.status.success(),
        "vpd {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[path = "../../tests/fixtures/paths.rs"]
mod fixture_paths;

const DATUMARO: &str = "annotations/datumaro/tests/assets";

#[test]
fn import_export_round_trip_through_every_format() {
    let d = tempfile::tempdir().unwrap();
    let log = d.path().join("demo.mcap");
    let db = d.path().join("labels.db");
    ok(&["label", "demo", s(&log), "--frames", "6", "--jpeg"]);
    ok(&[
        "label",
        "import",
        s(&log),
        "--store",
        s(&db),
        "--from",
        "ground-truth",
    ]);
    // Ground truth boxes as they came (not yet reviewed): export them by source.
    let truth: serde_json::Value = serde_json::from_str(&ok(&[
        "label",
        "eval",
        s(&db),
        "--pred",
        "ground-truth",
        "--truth",
        "ground-truth",
        "--json",
    ]))
    .unwrap();
    assert!(
        (truth["ap50"].as_f64().unwrap() - 1.0).abs() < 1e-9,
        "a set against itself: {truth}"
    );
    for f in ["coco", "yolo", "voc", "cvat"] {
        let out = d.path().join(f);
        ok(&[
            "label",
            "export",
            s(&db),
            "--format",
            f,
            "--out",
            s(&out),
            "--boxes",
            "ground-truth",
        ]);
        let db2 = d.path().join(format!("{f}.db"));
        let r: serde_json::Value = serde_json::from_str(&ok(&[
            "label",
            "import-annotations",
            s(&out),
            "--format",
            f,
            "--store",
            s(&db2),
            "--json",
        ]))
        .unwrap();
        assert_eq!(r["images"], 6, "{f}: {r}");
        assert_eq!(
            r["missing_image_files"], 0,
            "{f}: JPEG images written beside the labels"
        );
        // The imported boxes, as a person's (reviewed), against the original ground truth: same
        // images by content, so evaluate in a store holding both.
        let r: serde_json::Value = serde_json::from_str(&ok(&[
            "label",
            "import-annotations",
            s(&out),
            "--format",
            f,
            "--store",
            s(&db),
            "--source",
            "person",
            "--json",
        ]))
        .unwrap();
        assert_eq!(r["matched_frames"], 6, "{f}: {r}");
        let e: serde_json::Value = serde_json::from_str(&ok(&[
            "label",
            "eval",
            s(&db),
            "--pred",
            "ground-truth",
            "--truth",
            "person",
            "--json",
        ]))
        .unwrap();
        assert!(
            (e["ap50"].as_f64().unwrap() - 1.0).abs() < 1e-9 && e["recall"] == 1.0,
            "{f}: {e}"
        );
        // Next format starts from ground truth only again.
        std::fs::remove_file(&db).unwrap();
        let _ = std::fs::remove_file(d.path().join("labels.db-wal"));
        let _ = std::fs::remove_file(d.path().join("labels.db-shm"));
        ok(&[
            "label",
            "import",
            s(&log),
            "--store",
            s(&db),
            "--from",
            "ground-truth",
        ]);
    }
}

#[test]
fn datumaro_fixtures_import_through_the_cli() {
    datumaro_import(&fixture_paths::fixtures().join(DATUMARO));
    if let Some(ext) = fixture_paths::external("datumaro annotations") {
        datumaro_import(&ext.join(DATUMARO));
    }
}

fn datumaro_import(root: &Path) {
    assert!(
        root.is_dir(),
        "{}: the datumaro fixtures are missing",
        root.display()
    );
    let d = tempfile::tempdir().unwrap();
    for (f, dir, boxes) in [
        ("coco", "coco_dataset/coco_instances", 3),
        ("yolo", "yolo_dataset/strict", 2),
        ("voc", "voc_dataset/voc_dataset1", 2),
        ("cvat", "cvat_dataset/for_images/export_task", 1),
        ("cvat", "cvat_dataset/for_video", 1),
    ] {
        let db = d.path().join(format!("{}.db", dir.replace('/', "_")));
        let r: serde_json::Value = serde_json::from_str(&ok(&[
            "label",
            "import-annotations",
            s(&root.join(dir)),
            "--format",
            f,
            "--store",
            s(&db),
            "--json",
        ]))
        .unwrap();
        assert_eq!(r["boxes"], boxes, "{dir}: {r}");
        let out = d.path().join(format!("{}-out", dir.replace('/', "_")));
        ok(&["label", "export", s(&db), "--format", "coco", "--out", s(&out)]);
    }
}

#[test]
fn writeback_anchors_and_errors() {
    let d = tempfile::tempdir().unwrap();
    let log = d.path().join("demo.mcap");
    let db = d.path().join("labels.db");
    ok(&["label", "demo", s(&log), "--frames", "12"]);
    ok(&[
        "label",
        "import",
        s(&log),
        "--store",
        s(&db),
        "--from",
        "ground-truth",
    ]);
    let a: serde_json::Value = serde_json::from_str(&ok(&[
        "label",
        "anchors",
        s(&db),
        "--k",
        "3",
        "--boxes",
        "ground-truth",
        "--json",
    ]))
    .unwrap();
    assert_eq!(a["anchors"].as_array().unwrap().len(), 3);
    assert!(a["mean_iou"].as_f64().unwrap() > 0.4, "{a}");
    let text = ok(&["label", "anchors", s(&db), "--k", "3", "--boxes", "ground-truth"]);
    assert!(text.contains("mean IoU"), "{text}");

    // Nothing reviewed yet: writeback adds no labels, eval against a person has nothing.
    let out = d.path().join("out.mcap");
    let t = ok(&["label", "writeback", s(&db), s(&log), "-o", s(&out)]);
    assert!(t.contains("0 labelled frames"), "{t}");
    let e = vpd(&["label", "eval", s(&db), "--truth", "person"]);
    assert_eq!(e.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&e.stderr).contains("nothing to evaluate"));

    // A person's labels in a log come in reviewed, and go back out.
    let lab = d.path().join("lab");
    ok(&[
        "label",
        "export",
        s(&db),
        "--format",
        "cvat",
        "--out",
        s(&lab),
        "--boxes",
        "ground-truth",
    ]);
    ok(&[
        "label",
        "import-annotations",
        s(&lab),
        "--format",
        "cvat",
        "--store",
        s(&db),
        "--source",
        "person",
    ]);
    let t = ok(&["label", "writeback", s(&db), s(&log), "-o", s(&out), "--force"]);
    assert!(t.contains("12 labelled frames"), "{t}");
    let j: serde_json::Value = serde_json::from_str(&ok(&[
        "label",
        "writeback",
        s(&db),
        s(&log),
        "-o",
        s(&out),
        "--force",
        "--json",
    ]))
    .unwrap();
    assert_eq!(j["labelled_frames"], 12, "{j}");
    let db2 = d.path().join("again.db");
    let t = ok(&["label", "import", s(&out), "--store", s(&db2), "--from", "labels"]);
    assert!(t.contains("12 frames"), "{t}");
    let e: serde_json::Value = serde_json::from_str(&ok(&[
        "label",
        "eval",
        s(&db2),
        "--pred",
        "person",
        "--truth",
        "person",
        "--json",
    ]))
    .unwrap();
    assert_eq!(e["recall"], 1.0, "{e}");

    let bad = vpd(&[
        "label",
        "export",
        s(&db),
        "--format",
        "kitti",
        "--out",
        s(&d.path().join("k")),
    ]);
    assert_eq!(bad.status.code(), Some(2), "an unknown format is a usage error");
    assert!(String::from_utf8_lossy(&bad.stderr).contains("[possible values: coco, yolo, voc, cvat]"));
    let bad = vpd(&[
        "label",
        "export",
        s(&db),
        "--format",
        "coco",
        "--val-fraction",
        "1.5",
        "--out",
        s(&d.path().join("k")),
    ]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--val-fraction 1.5"));
    assert!(!d.path().join("k").exists());
    let missing = vpd(&["label", "eval", s(&d.path().join("nope.db"))]);
    assert_eq!(missing.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&missing.stderr).contains("does not exist"));
    assert!(
        !d.path().join("nope.db").exists(),
        "reading commands never create a store"
    );
    let usage = vpd(&["label", "import", s(&log), "--store", s(&db)]);
    assert_eq!(usage.status.code(), Some(2), "missing --from is a usage error");
}

/// Issue 20: a failed first import left an empty store behind. Now the store it created is
/// removed; a store that existed before is kept as it was.
#[test]
fn a_failed_import_leaves_no_store_it_created() {
    let d = tempfile::tempdir().unwrap();
    let bad = d.path().join("bad.mcap");
    std::fs::write(&bad, b"not an mcap").unwrap();
    let db = d.path().join("new.db");
    let o = vpd(&[
        "label",
        "import",
        s(&bad),
        "--store",
        s(&db),
        "--from",
        "ground-truth",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("bad.mcap"));
    let coco = d.path().join("coco");
    std::fs::create_dir(&coco).unwrap();
    std::fs::write(coco.join("annotations.json"), b"{\"images\": [").unwrap();
    let o = vpd(&[
        "label",
        "import-annotations",
        s(&coco),
        "--format",
        "coco",
        "--store",
        s(&db),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", String::from_utf8_lossy(&o.stderr));
    let left: Vec<_> = std::fs::read_dir(d.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("new.db"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
    // An existing store survives a failed import with its images.
    let log = d.path().join("demo.mcap");
    ok(&["label", "demo", s(&log), "--frames", "2"]);
    ok(&[
        "label",
        "import",
        s(&log),
        "--store",
        s(&db),
        "--from",
        "ground-truth",
    ]);
    let o = vpd(&[
        "label",
        "import",
        s(&bad),
        "--store",
        s(&db),
        "--from",
        "ground-truth",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(db.is_file());
    let out = ok(&[
        "label",
        "import",
        s(&log),
        "--store",
        s(&db),
        "--from",
        "ground-truth",
    ]);
    assert!(out.contains("2 frames imported before"), "{out}");
}

/// `label import --start/--end` imports the frames of a log-time range and their boxes only;
/// `--topic` is `--camera`; a range with no frame leaves no store behind.
#[test]
fn import_a_time_range() {
    let d = tempfile::tempdir().unwrap();
    let log = d.path().join("demo.mcap");
    let db = d.path().join("labels.db");
    // 8 frames 50 ms apart.
    ok(&["label", "demo", s(&log), "--frames", "8"]);
    let r: serde_json::Value = serde_json::from_str(&ok(&[
        "label",
        "import",
        s(&log),
        "--store",
        s(&db),
        "--from",
        "ground-truth",
        "--topic",
        "/camera/front",
        "--start",
        "0.1",
        "--end",
        "0.3",
        "--json",
    ]))
    .unwrap();
    assert_eq!(r["frames"], 4, "{r}");
    assert_eq!(r["unmatched_messages"], 0, "the boxes of the range only: {r}");
    let empty = d.path().join("empty.db");
    let o = vpd(&[
        "label",
        "import",
        s(&log),
        "--store",
        s(&empty),
        "--from",
        "ground-truth",
        "--start",
        "5",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("in log time"));
    assert!(!empty.exists());
}
