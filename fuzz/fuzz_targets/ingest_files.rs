//! `vpd ingest`'s file parsers: the first byte picks a radar CSV, an image folder's index CSV or
//! a calibration JSON; the rest is that file. The ingest writes a log (atomically) or fails.
#![no_main]
#[path = "common.rs"]
mod common;
use libfuzzer_sys::fuzz_target;
use vpd_log::ingest::{ingest_files, CalibrationFile, ImageFolder, IngestSources};

fuzz_target!(|data: &[u8]| {
    let Some((&pick, file)) = data.split_first() else {
        return;
    };
    let dir = common::scratch();
    let out = dir.join("out.mcap");
    let mut src = IngestSources::default();
    match pick % 3 {
        0 => {
            let p = dir.join("radar.csv");
            common::write(&p, file);
            src.radar = Some(p);
        }
        1 => {
            let f = dir.join("frames");
            common::write(&f.join("index.csv"), file);
            common::write(&f.join("0.png"), b"not a png");
            src.images = Some(ImageFolder {
                dir: f,
                frame_id: "camera_front".into(),
                ..Default::default()
            });
        }
        _ => {
            let p = dir.join("calib.json");
            common::write(&p, file);
            let _ = CalibrationFile::read(&p);
            src.calib = Some(p);
        }
    }
    if ingest_files(&src, &out, &|_, _| {}).is_ok() {
        assert!(out.is_file());
    }
});
