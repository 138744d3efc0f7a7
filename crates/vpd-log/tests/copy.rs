//! `vpd_log::copy` (issue 17): filter by topic (names, globs, exclusions) and time keeps exactly
//! the selected messages, the schemas, metadata and attachments, and skips chunks by the index;
//! every conformance file filters to the same messages; merge interleaves by log time and gives
//! identical channels one id.
use std::path::{Path, PathBuf};
use vpd_log::copy::{filter, merge, Selection, TimeArg};
use vpd_log::{LogReader, LogWriter, ReadFilter, WriterOptions};
use vpd_msgs::{foxglove, timestamp, vpd};

#[path = "../../../tests/fixtures/paths.rs"]
mod fixture_paths;

fn log(dir: &Path, name: &str, t0: u64) -> PathBuf {
    let path = dir.join(name);
    let mut w = LogWriter::with_options(
        &path,
        WriterOptions {
            chunk_size: 8 << 10,
            ..Default::default()
        },
    )
    .unwrap();
    w.metadata("vpd.source", [("seed".to_string(), t0.to_string())].into())
        .unwrap();
    for i in 0..100u64 {
        let t = t0 + i * 100_000_000;
        w.write(
            "/ego/state",
            t,
            &vpd::EgoState {
                timestamp: Some(timestamp(t)),
                speed_mps: i as f64,
                ..Default::default()
            },
        )
        .unwrap();
        w.write(
            "/camera/front",
            t,
            &foxglove::CompressedImage {
                timestamp: Some(timestamp(t)),
                frame_id: "cam".into(),
                data: (0..2000).map(|k| (k * 31 + i as usize) as u8).collect(),
                format: "jpeg".into(),
            },
        )
        .unwrap();
        w.write(
            "/camera/front/calibration",
            t,
            &foxglove::CameraCalibration::default(),
        )
        .unwrap();
    }
    w.attach(&mcap::Attachment {
        log_time: t0,
        create_time: t0,
        name: "notes.txt".into(),
        media_type: "text/plain".into(),
        data: std::borrow::Cow::Borrowed(b"hello"),
    })
    .unwrap();
    w.finish().unwrap();
    path
}

fn msgs(p: &Path, f: &ReadFilter) -> Vec<(String, u64, u32, Vec<u8>)> {
    let mut v: Vec<_> = LogReader::open(p)
        .unwrap()
        .messages(f)
        .unwrap()
        .into_iter()
        .map(|m| (m.topic().to_string(), m.log_time, m.sequence, m.data))
        .collect();
    v.sort();
    v
}

#[test]
fn filter_by_topic_glob_and_time_skips_chunks_by_the_index() {
    let d = tempfile::tempdir().unwrap();
    let src = log(d.path(), "in.mcap", 1_000_000_000);
    let out = d.path().join("out.mcap");
    let sel = Selection {
        topics: vec!["/camera/*".into()],
        exclude: vec!["*/calibration".into()],
        start: Some(TimeArg::FromStart(2.0)),
        end: Some(TimeArg::Absolute(1_000_000_000 + 5_000_000_000)),
    };
    let r = filter(&src, &out, &sel, &WriterOptions::default(), &|_, _| {}).unwrap();
    let want = msgs(
        &src,
        &ReadFilter::topic("/camera/front").between(Some(3_000_000_000), Some(6_000_000_000)),
    );
    assert_eq!(want.len(), 30);
    assert_eq!(msgs(&out, &ReadFilter::default()), want);
    assert_eq!(r.messages, 30);
    assert!(r.chunks_read < r.chunks, "{}", r.to_text());
    assert_eq!((r.metadata, r.attachments), (1, 1));
    let lr = LogReader::open(&out).unwrap();
    assert!(lr.is_indexed());
    assert_eq!(lr.metadata().unwrap()[0].metadata["seed"], "1000000000");
    assert_eq!(lr.summary().unwrap().attachment_indexes.len(), 1);
    assert_eq!(lr.topics().unwrap().len(), 1);
    let diag = vpd_log::doctor::doctor(&out).unwrap();
    assert!(diag.errors.is_empty(), "{}", diag.to_text());
    // No topic matches: an error naming the file and its topics.
    let e = filter(
        &src,
        &d.path().join("none.mcap"),
        &Selection {
            topics: vec!["/nothing".into()],
            ..Default::default()
        },
        &WriterOptions::default(),
        &|_, _| {},
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("in.mcap") && e.contains("/ego/state"), "{e}");
}

fn conformance(dir: &Path, out: &Path) -> usize {
    let mut n = 0;
    for sub in std::fs::read_dir(dir).unwrap() {
        let sub = sub.unwrap().path();
        if !sub.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&sub).unwrap() {
            let f = f.unwrap().path();
            if f.extension().is_none_or(|x| x != "mcap") {
                continue;
            }
            let r = filter(
                &f,
                out,
                &Selection::default(),
                &WriterOptions::default(),
                &|_, _| {},
            )
            .unwrap_or_else(|e| panic!("{}: {e}", f.display()));
            assert_eq!(
                msgs(out, &ReadFilter::default()),
                msgs(&f, &ReadFilter::default()),
                "{}",
                f.display()
            );
            let name = f.file_name().unwrap().to_string_lossy().into_owned();
            if name.starts_with("OneMetadata") {
                assert_eq!(r.metadata, 1, "{name}");
            }
            if name.starts_with("OneAttachment") {
                assert_eq!(r.attachments, 1, "{name}");
            }
            let diag = vpd_log::doctor::doctor(out).unwrap();
            assert!(diag.errors.is_empty(), "{name}: {}", diag.to_text());
            std::fs::remove_file(out).unwrap();
            n += 1;
        }
    }
    n
}

#[test]
fn every_conformance_file_filters_to_the_same_messages() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("out.mcap");
    assert!(conformance(&fixture_paths::fixtures().join("mcap/conformance"), &out) >= 18);
    if let Some(ext) = fixture_paths::external("MCAP conformance corpus for filter") {
        assert!(conformance(&ext.join("mcap/conformance"), &out) >= 400);
    }
}

#[test]
fn merge_interleaves_by_log_time_and_deduplicates_channels() {
    let d = tempfile::tempdir().unwrap();
    let a = log(d.path(), "a.mcap", 1_000_000_000);
    let b = log(d.path(), "b.mcap", 1_050_000_000);
    let out = d.path().join("ab.mcap");
    let r = merge(
        &[a.clone(), b.clone()],
        &out,
        &Selection::default(),
        &WriterOptions::default(),
        &|_, _| {},
    )
    .unwrap();
    assert_eq!(r.messages, 600);
    assert_eq!(
        r.channels, 3,
        "same topic, schema, encoding and metadata: one channel"
    );
    assert_eq!(r.schemas, 3);
    assert_eq!((r.metadata, r.attachments), (2, 2));
    let mut want = msgs(&a, &ReadFilter::default());
    want.extend(msgs(&b, &ReadFilter::default()));
    want.sort();
    assert_eq!(msgs(&out, &ReadFilter::default()), want);
    // In log-time order in the file: a linear scan of the data section sees times ascending.
    let bytes = std::fs::read(&out).unwrap();
    let times: Vec<u64> = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| m.unwrap().log_time)
        .collect();
    assert!(times.windows(2).all(|w| w[0] <= w[1]));
    let diag = vpd_log::doctor::doctor(&out).unwrap();
    assert!(
        diag.errors.is_empty() && diag.warnings.is_empty(),
        "{}",
        diag.to_text()
    );
}

/// Before: a topic the log lacks read every message of an indexed log (the mcap crate's reader
/// takes an include list naming no channel as every channel).
#[test]
fn a_topic_the_log_lacks_reads_nothing() {
    let d = tempfile::tempdir().unwrap();
    let src = log(d.path(), "in.mcap", 1_000_000_000);
    let r = LogReader::open(&src).unwrap();
    assert!(r.is_indexed());
    assert!(r.messages(&ReadFilter::topic("/missing")).unwrap().is_empty());
    assert_eq!(
        r.messages(&ReadFilter::topics(["/missing", "/ego/state"]))
            .unwrap()
            .len(),
        100
    );
}
