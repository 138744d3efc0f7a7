//! End-to-end tests of `vpd ingest` and `vpd info` on the binary.
use std::path::{Path, PathBuf};
use std::process::Command;
use vpd_log::{LogReader, ReadFilter};
use vpd_msgs::{foxglove as fg, topics, vpd};

fn vpd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_vpd"))
}

#[path = "../../tests/fixtures/paths.rs"]
mod fixture_paths;

fn png(path: &Path, w: u32, h: u32, seed: u8) {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x as u8).wrapping_add(seed), y as u8, seed])
    });
    img.save(path).unwrap();
}

fn run_json(cmd: &mut Command) -> (bool, serde_json::Value, String) {
    let out = cmd.output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    let v = serde_json::from_str(&stdout).unwrap_or(serde_json::Value::Null);
    (out.status.success(), v, stderr)
}

#[test]
fn image_folder_with_index_radar_and_calibration() {
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    for i in 0..6 {
        png(&frames.join(format!("f{i}.png")), 64, 48, i as u8);
    }
    // A corrupt JPEG: valid magic, truncated body.
    let mut jpeg = Vec::new();
    image::RgbImage::new(64, 48)
        .write_to(&mut std::io::Cursor::new(&mut jpeg), image::ImageFormat::Jpeg)
        .unwrap();
    std::fs::write(frames.join("bad.jpg"), &jpeg[..jpeg.len() / 3]).unwrap();
    png(&frames.join("small.png"), 32, 32, 9);
    std::fs::write(
        frames.join("index.csv"),
        "file,timestamp_ns\nf0.png,1000\nf1.png,2000\nbad.jpg,2500\nf2.png,3000\nmissing.png,3500\nf3.png,2900\nf4.png,3000\nsmall.png,3800\nf5.png,4000\n",
    )
    .unwrap();
    let radar = dir.path().join("radar.csv");
    std::fs::write(
        &radar,
        "timestamp_ns,target_id,range_m,range_rate_mps,azimuth_rad,strength\n1000,1,20.5,-1.0,0.01,10\n1000,2,40.0,0.5,-0.1,8\n2000,1,NaN,-1.0,0.01,10\n2000,2,abc,0.5,-0.1,8\n3000,1,19.0,-1.0,0.01,10\n2500,1,19.5,-1.0,0.01,10\n4000,1,-3,0,0,0\n",
    )
    .unwrap();
    let calib = dir.path().join("calib.json");
    std::fs::write(&calib, r#"{"width": 64, "height": 48, "fx": 50, "fy": 50, "cx": 32, "cy": 24, "camera_height_m": 1.2, "pitch_rad": 0.05}"#).unwrap();
    let out = dir.path().join("log.mcap");
    let (ok, rep, err) = run_json(
        vpd()
            .args(["ingest", "--json", "--images"])
            .arg(&frames)
            .arg("--radar")
            .arg(&radar)
            .arg("--calib")
            .arg(&calib)
            .arg("-o")
            .arg(&out),
    );
    assert!(ok, "{err}");
    assert_eq!(rep["messages"][topics::CAMERA_FRONT], 4, "{rep:#}");
    assert_eq!(rep["messages"][topics::RADAR_FRONT], 2, "{rep:#}");
    let reasons = &rep["skipped_by_reason"];
    assert_eq!(reasons["unreadable image"], 2, "{rep:#}"); // bad.jpg, missing.png
    assert_eq!(reasons["timestamp goes backwards"], 2, "{rep:#}"); // f3.png, radar 2500
    assert_eq!(reasons["duplicate timestamp"], 1, "{rep:#}"); // f4.png
    assert_eq!(reasons["image size differs from the first frame"], 1, "{rep:#}");
    assert_eq!(reasons["NaN, infinite or negative radar value"], 2, "{rep:#}");
    assert_eq!(reasons["unparsable CSV row"], 1, "{rep:#}");
    let text = rep["skipped"].to_string();
    assert!(
        text.contains("line 5") && text.contains("range_m"),
        "the text field is located: {text}"
    );

    let r = LogReader::open(&out).unwrap();
    let imgs = r
        .read::<fg::CompressedImage>(topics::CAMERA_FRONT, &ReadFilter::default())
        .unwrap();
    let times: Vec<u64> = imgs.iter().map(|(t, _)| *t).collect();
    assert_eq!(times, vec![1000, 2000, 3000, 4000]);
    // Stored as they came: byte-identical to the files.
    assert_eq!(imgs[0].1.data, std::fs::read(frames.join("f0.png")).unwrap());
    assert_eq!(imgs[0].1.format, "png");
    let scans = r
        .read::<vpd::RadarScan>(topics::RADAR_FRONT, &ReadFilter::default())
        .unwrap();
    assert_eq!(scans[0].1.targets.len(), 2);
    let cal = r
        .read::<fg::CameraCalibration>(topics::CAMERA_CALIBRATION, &ReadFilter::default())
        .unwrap();
    assert_eq!(cal[0].1.k[0], 50.0);
    assert_eq!(
        r.read::<fg::FrameTransforms>(topics::TF, &ReadFilter::default())
            .unwrap()
            .len(),
        1
    );

    // --strict fails on the first bad item and leaves no output.
    let strict_out = dir.path().join("strict.mcap");
    let o = vpd()
        .args(["ingest", "--strict", "--images"])
        .arg(&frames)
        .arg("-o")
        .arg(&strict_out)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("bad.jpg") && err.contains("--strict"), "{err}");
    assert!(!strict_out.exists());
    assert_eq!(
        std::fs::read_dir(dir.path())
            .unwrap()
            .filter(|e| e
                .as_ref()
                .unwrap()
                .file_name()
                .to_string_lossy()
                .ends_with(".tmp"))
            .count(),
        0
    );
}

#[test]
fn numeric_names_need_fps_and_missing_output_folder_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    for i in 0..3 {
        png(&dir.path().join(format!("{i:06}.png")), 16, 16, i as u8);
    }
    let o = vpd()
        .args(["ingest", "--images"])
        .arg(dir.path())
        .arg("-o")
        .arg(dir.path().join("a.mcap"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--fps"));
    let out = dir.path().join("b.mcap");
    let (ok, rep, err) = run_json(
        vpd()
            .args(["ingest", "--json", "--fps", "20", "--images"])
            .arg(dir.path())
            .arg("-o")
            .arg(&out),
    );
    assert!(ok, "{err}");
    assert_eq!(rep["messages"][topics::CAMERA_FRONT], 3);
    let r = LogReader::open(&out).unwrap();
    let t: Vec<u64> = r
        .read::<fg::CompressedImage>(topics::CAMERA_FRONT, &ReadFilter::default())
        .unwrap()
        .into_iter()
        .map(|x| x.0)
        .collect();
    assert_eq!(t, vec![0, 50_000_000, 100_000_000]);

    let o = vpd()
        .args(["ingest", "--fps", "20", "--images"])
        .arg(dir.path())
        .arg("-o")
        .arg(dir.path().join("no/such/dir/c.mcap"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("does not exist") && err.contains("no/such/dir"),
        "{err}"
    );
}

#[test]
fn ros2_bag_ingest_is_byte_exact_for_jpeg() {
    let rel = "mcap/ros2-camera-radar-bag";
    ros2_bag_ingest(&fixture_paths::fixtures().join(rel));
    if let Some(ext) = fixture_paths::external("ROS 2 camera/radar bag") {
        ros2_bag_ingest(&ext.join(rel));
    }
}

fn ros2_bag_ingest(bag: &Path) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bag.mcap");
    let (ok, rep, err) = run_json(
        vpd()
            .args(["ingest", "--json", "--ros2"])
            .arg(bag)
            .arg("-o")
            .arg(&out),
    );
    assert!(ok, "{}: {err}", bag.display());
    assert_eq!(rep["skipped"].as_array().unwrap().len(), 0, "{rep:#}");
    let r = LogReader::open(&out).unwrap();
    let jpegs = r
        .read::<fg::CompressedImage>("/camera/front/image_raw/compressed", &ReadFilter::default())
        .unwrap();
    assert_eq!(jpegs.len(), 6);
    for (_, m) in &jpegs {
        assert_eq!(m.format, "jpeg");
        let img = image::load_from_memory(&m.data).unwrap();
        assert_eq!((img.width(), img.height()), (960, 540));
    }
    let raws = r
        .read::<fg::CompressedImage>(topics::CAMERA_FRONT, &ReadFilter::default())
        .unwrap();
    assert_eq!(raws.len(), 6);
    let img = image::load_from_memory(&raws[0].1.data).unwrap();
    assert_eq!((img.width(), img.height()), (320, 180));
    let radar = r
        .read::<vpd::RadarScan>(topics::RADAR_FRONT, &ReadFilter::default())
        .unwrap();
    assert_eq!(radar.len(), 6);
    assert!(radar[0].1.targets.iter().all(|t| t.range_m > 0.0));
    // (Byte- and pixel-identity against the rosbags reader: tests/python/test_ros2_ingest.py.)
}

/// Every .mcap of the committed fixtures (a few of each conformance family, ROS 2 bags, the
/// truncated file), then of the whole external corpus when present (416 conformance files and more).
#[test]
fn info_describes_every_external_mcap_or_names_the_offset() {
    info_on_every_mcap(&fixture_paths::fixtures().join("mcap"), 23);
    if let Some(ext) = fixture_paths::external("every external .mcap") {
        info_on_every_mcap(&ext.join("mcap"), 400);
    }
}

fn info_on_every_mcap(root: &Path, at_least: usize) {
    let mut files: Vec<PathBuf> = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "mcap") {
                files.push(p);
            }
        }
    }
    assert!(
        files.len() >= at_least,
        "{}: {} .mcap files",
        root.display(),
        files.len()
    );
    let mut truncated = 0;
    for f in &files {
        let o = vpd().args(["info", "--json"]).arg(f).output().unwrap();
        let code = o.status.code();
        assert!(
            code == Some(0) || code == Some(1),
            "{}: exit {code:?} (a panic?)",
            f.display()
        );
        let err = String::from_utf8_lossy(&o.stderr);
        if f.ends_with("chunk_not_closed.mcap") {
            truncated += 1;
            assert_eq!(code, Some(1));
            assert!(err.contains("offset 39") && err.contains("truncated"), "{err}");
        } else {
            assert_eq!(code, Some(0), "{}: {err}", f.display());
            let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
            assert!(v["message_count"].is_u64());
        }
    }
    assert_eq!(truncated, 1, "{}: the truncated file is swept", root.display());
    // Spot check against a conformance file's own record list.
    let ten = files
        .iter()
        .find(|f| f.file_name().unwrap() == "TenMessages-ch-chx-mx-st-sum.mcap")
        .unwrap_or_else(|| panic!("{}: TenMessages-ch-chx-mx-st-sum.mcap", root.display()));
    let o = vpd().args(["info", "--json"]).arg(ten).output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["message_count"], 10);
}
