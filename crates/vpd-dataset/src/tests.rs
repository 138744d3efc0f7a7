use super::*;
use vpd_log::LogWriter;
use vpd_msgs::foxglove::CompressedImage;
use vpd_msgs::vpd::Box2D;

const W: u32 = 32;
const H: u32 = 24;

fn png_rgb(seed: u8) -> Vec<u8> {
    let img = image::RgbImage::from_fn(W, H, |x, y| image::Rgb([seed, x as u8, y as u8]));
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png).unwrap();
    buf.into_inner()
}

fn mask(w: u32, h: u32, col: u32) -> RawImage {
    let step = w + 3; // padded rows: the exporter must honour step
    let mut data = vec![7u8; (step * h) as usize];
    for y in 0..h {
        for x in 0..w {
            data[(y * step + x) as usize] = if x == col { 255 } else { 0 };
        }
    }
    RawImage {
        width: w,
        height: h,
        encoding: "mono8".into(),
        step,
        data,
        ..Default::default()
    }
}

struct Spec {
    track: &'static str,
    frames: u64,
    /// Frame index that lacks its lane mask.
    no_mask: Option<u64>,
    mask_size: (u32, u32),
}

fn write_log(path: &Path, spec: &Spec) {
    let mut w = LogWriter::create(path).unwrap();
    for i in 0..spec.frames {
        let t = 1_000_000_000 + i * 50_000_000;
        // Written in mixed topic order at one log time, as a simulator might.
        let gt = GroundTruth {
            track: spec.track.into(),
            s_m: i as f64,
            heading_rad: 0.01 * i as f64,
            offset_m: -0.1,
            road_type: [
                RoadType::Left,
                RoadType::Straight,
                RoadType::Right,
                RoadType::Unknown,
            ][(i % 4) as usize] as i32,
            lead_present: i % 2 == 0,
            ..Default::default()
        };
        w.write(topics::GROUND_TRUTH_STATE, t, &gt).unwrap();
        w.write(
            topics::CAMERA_FRONT,
            t,
            &CompressedImage {
                data: png_rgb(i as u8),
                format: "png".into(),
                ..Default::default()
            },
        )
        .unwrap();
        if spec.no_mask != Some(i) {
            w.write(
                topics::GROUND_TRUTH_LANE_MASK,
                t,
                &mask(spec.mask_size.0, spec.mask_size.1, (i % W as u64) as u32),
            )
            .unwrap();
        }
        if i % 2 == 0 {
            let b = Box2D {
                x: 3.0,
                y: 4.0,
                w: 10.0,
                h: 8.0,
                class_id: 0,
                class_name: "car".into(),
                ..Default::default()
            };
            w.write(
                topics::GROUND_TRUTH_BOXES,
                t,
                &Boxes2D {
                    boxes: vec![b],
                    image_width: W,
                    image_height: H,
                    ..Default::default()
                },
            )
            .unwrap();
        }
    }
    w.finish().unwrap();
}

fn logs(dir: &Path, specs: &[Spec]) -> Vec<PathBuf> {
    specs
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let p = dir.join(format!("log{i}.mcap"));
            write_log(&p, s);
            p
        })
        .collect()
}

fn read_manifest(out: &Path) -> serde_json::Value {
    serde_json::from_slice(&fs::read(out.join("manifest.json")).unwrap()).unwrap()
}

#[test]
fn exports_frames_masks_and_pose_split_by_track() {
    let d = tempfile::tempdir().unwrap();
    let paths = logs(
        d.path(),
        &[
            Spec {
                track: "track-a",
                frames: 6,
                no_mask: Some(2),
                mask_size: (W, H),
            },
            Spec {
                track: "random:3",
                frames: 4,
                no_mask: None,
                mask_size: (W, H),
            },
        ],
    );
    let out = d.path().join("ds");
    let opts = ExportOptions {
        test_tracks: vec!["random:3".into()],
        ..Default::default()
    };
    let s = export(&paths, &out, &opts, &|_| {}).unwrap();
    assert_eq!((s.train_frames, s.test_frames), (5, 4));
    assert_eq!(s.skipped_incomplete, 1);
    assert_eq!(s.test_tracks, vec!["random:3".to_string()]);

    let m = read_manifest(&out);
    assert_eq!(m["image_width"], W);
    assert_eq!(m["road_types"][0], "left");
    assert_eq!(m["classes"]["0"], "car");
    let frames = m["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 9);
    for f in frames {
        let split = f["split"].as_str().unwrap();
        assert_eq!(
            split == "test",
            f["track"] == "random:3",
            "split must follow the track"
        );
    }
    // Frame 0 of log 0: straight from the ground truth.
    let f0 = &frames[0];
    assert_eq!(f0["road_type"], 0);
    assert_eq!(f0["boxes"][0], serde_json::json!([3.0, 4.0, 10.0, 8.0, 0.0]));
    assert_eq!(frames[1]["boxes"].as_array().unwrap().len(), 0);
    assert_eq!(frames[1]["road_type"], 1);
    // Frame index 3 has road type UNKNOWN -> -1 (index 2 was skipped: no mask).
    assert_eq!(frames[2]["heading_rad"], 0.03);
    assert_eq!(frames[2]["road_type"], -1);

    // Images round-trip; the mask honours the padded step.
    let img = image::open(out.join(f0["image"].as_str().unwrap()))
        .unwrap()
        .to_rgb8();
    assert_eq!(img.get_pixel(5, 7).0, [0, 5, 7]);
    let mk = image::open(out.join(frames[1]["lane_mask"].as_str().unwrap()))
        .unwrap()
        .to_luma8();
    assert_eq!(mk.dimensions(), (W, H));
    assert_eq!(mk.get_pixel(1, 3).0, [255]);
    assert_eq!(mk.get_pixel(2, 3).0, [0]);
    // Nothing partial left beside the output.
    let names: Vec<String> = fs::read_dir(d.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.iter().all(|n| !n.contains("partial")), "{names:?}");
}

#[test]
fn every_and_default_split() {
    let d = tempfile::tempdir().unwrap();
    let paths = logs(
        d.path(),
        &[
            Spec {
                track: "a",
                frames: 8,
                no_mask: None,
                mask_size: (W, H),
            },
            Spec {
                track: "b",
                frames: 8,
                no_mask: None,
                mask_size: (W, H),
            },
            Spec {
                track: "c",
                frames: 8,
                no_mask: None,
                mask_size: (W, H),
            },
        ],
    );
    let out = d.path().join("ds");
    let opts = ExportOptions {
        every: 2,
        ..Default::default()
    };
    let s = export(&paths, &out, &opts, &|_| {}).unwrap();
    assert_eq!(s.train_frames + s.test_frames, 12);
    assert_eq!(s.test_tracks.len(), 1);
    assert_eq!(s.train_tracks.len(), 2);
    // Same input, same split.
    let again = export(
        &paths,
        &out,
        &ExportOptions {
            every: 2,
            force: true,
            ..Default::default()
        },
        &|_| {},
    )
    .unwrap();
    assert_eq!(again.test_tracks, s.test_tracks);
}

#[test]
fn refuses_one_track_existing_output_and_unknown_test_track() {
    let d = tempfile::tempdir().unwrap();
    let one = logs(
        d.path(),
        &[Spec {
            track: "only",
            frames: 2,
            no_mask: None,
            mask_size: (W, H),
        }],
    );
    let out = d.path().join("ds");
    let e = export(&one, &out, &ExportOptions::default(), &|_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("at least two tracks"), "{e}");
    assert!(!out.exists());

    fs::create_dir(&out).unwrap();
    let e = export(&one, &out, &ExportOptions::default(), &|_| {}).unwrap_err();
    assert!(matches!(e, Error::OutputExists(_)), "{e}");

    let d2 = tempfile::tempdir().unwrap();
    let two = logs(
        d2.path(),
        &[
            Spec {
                track: "a",
                frames: 2,
                no_mask: None,
                mask_size: (W, H),
            },
            Spec {
                track: "b",
                frames: 2,
                no_mask: None,
                mask_size: (W, H),
            },
        ],
    );
    let opts = ExportOptions {
        test_tracks: vec!["zzz".into()],
        ..Default::default()
    };
    let e = export(&two, &d2.path().join("ds"), &opts, &|_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("\"zzz\"") && e.contains("a, b"), "{e}");
}

#[test]
fn bad_mask_names_the_file_and_frame_and_leaves_nothing() {
    let d = tempfile::tempdir().unwrap();
    let paths = logs(
        d.path(),
        &[
            Spec {
                track: "a",
                frames: 3,
                no_mask: None,
                mask_size: (W, H),
            },
            Spec {
                track: "b",
                frames: 3,
                no_mask: None,
                mask_size: (W, H - 1),
            },
        ],
    );
    let out = d.path().join("ds");
    let e = export(
        &paths,
        &out,
        &ExportOptions {
            test_tracks: vec!["b".into()],
            ..Default::default()
        },
        &|_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("log1.mcap") && e.contains("log_time 1000000000") && e.contains("lane mask is 32x23"),
        "{e}"
    );
    assert!(!out.exists());
    let names: Vec<String> = fs::read_dir(d.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.iter().all(|n| !n.starts_with('.')), "{names:?}");
}

#[test]
fn split_choice_is_by_whole_tracks() {
    let counts: BTreeMap<String, u64> = [("a", 100), ("b", 100), ("c", 100), ("d", 100), ("e", 10)]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
    let t = choose_split(&counts, &[], 0.1).unwrap();
    let n: u64 = t.iter().map(|k| counts[k]).sum();
    assert!(!t.is_empty() && t.len() < counts.len());
    assert!(n <= 200, "{t:?}");
    assert!(choose_split(
        &counts,
        &["a".into(), "b".into(), "c".into(), "d".into(), "e".into()],
        0.1
    )
    .is_err());
}
