//! `vpd_log::doctor` (issue 17): no error on any file of the MCAP conformance corpus (the
//! committed dozen; all of them where ../shared/external is present), nor on what vpd writes;
//! an error, naming the offset, on files damaged from valid ones: truncated, a bad chunk CRC, a
//! bad data section CRC, a chunk index or message index that disagrees, wrong statistics.
use std::path::{Path, PathBuf};
use vpd_log::doctor::doctor;
use vpd_log::{LogWriter, WriterOptions};
use vpd_msgs::{timestamp, vpd};

#[path = "../../../tests/fixtures/paths.rs"]
mod fixture_paths;

fn mcap_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let p = e.unwrap().path();
        if p.is_dir() {
            mcap_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "mcap") {
            out.push(p);
        }
    }
}

fn conformance_clean(dir: &Path, at_least: usize) {
    let mut files = Vec::new();
    mcap_files(dir, &mut files);
    assert!(
        files.len() >= at_least,
        "{}: {} files",
        dir.display(),
        files.len()
    );
    for f in &files {
        let d = doctor(f).unwrap();
        assert!(d.errors.is_empty(), "{}: {:?}", f.display(), d.errors);
    }
}

#[test]
fn every_conformance_file_is_free_of_errors() {
    conformance_clean(&fixture_paths::fixtures().join("mcap/conformance"), 18);
    if let Some(ext) = fixture_paths::external("MCAP conformance corpus for doctor") {
        conformance_clean(&ext.join("mcap/conformance"), 400);
    }
}

fn log(dir: &Path) -> PathBuf {
    let path = dir.join("good.mcap");
    let mut w = LogWriter::with_options(
        &path,
        WriterOptions {
            chunk_size: 4 << 10,
            ..Default::default()
        },
    )
    .unwrap();
    w.metadata("vpd.source", [("k".to_string(), "v".to_string())].into())
        .unwrap();
    for i in 0..200u64 {
        let ego = vpd::EgoState {
            timestamp: Some(timestamp(i * 10_000_000)),
            speed_mps: i as f64 * 0.37,
            yaw_rate_rps: (i as f64).sin(),
            ..Default::default()
        };
        w.write("/ego/state", i * 10_000_000, &ego).unwrap();
    }
    w.finish().unwrap();
    path
}

/// Body offsets of every record with `opcode` (top level).
fn bodies(bytes: &[u8], opcode: u8) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut pos = 8;
    while pos + 9 <= bytes.len() {
        let op = bytes[pos];
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        if op == opcode {
            out.push((pos + 9, len));
        }
        if op == 0x02 {
            break;
        }
        pos += 9 + len;
    }
    out
}

fn errors_of(dir: &Path, name: &str, bytes: &[u8]) -> Vec<String> {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    doctor(&p)
        .unwrap()
        .errors
        .into_iter()
        .map(|f| format!("{:?} {}", f.offset, f.message))
        .collect()
}

#[test]
fn vpd_logs_are_clean_and_damaged_ones_are_flagged() {
    let d = tempfile::tempdir().unwrap();
    let good = log(d.path());
    let diag = doctor(&good).unwrap();
    assert!(
        diag.errors.is_empty() && diag.warnings.is_empty(),
        "{}",
        diag.to_text()
    );
    assert_eq!(diag.messages, 200);
    assert!(diag.chunks >= 3, "{}", diag.chunks);
    let bytes = std::fs::read(&good).unwrap();
    let chunks = bodies(&bytes, 0x06);
    let footer = bodies(&bytes, 0x02)[0].0;
    let has = |e: &[String], w: &str| e.iter().any(|x| x.contains(w));

    // Truncated at a few places: always an error.
    for n in [
        bytes.len() - 3,
        bytes.len() - 30,
        chunks[1].0 + 50,
        chunks[1].0 - 3,
        20,
    ] {
        let e = errors_of(d.path(), "cut.mcap", &bytes[..n]);
        assert!(!e.is_empty(), "cut at {n}");
    }
    let e = errors_of(d.path(), "cut.mcap", &bytes[..chunks[1].0 + 50]);
    assert!(has(&e, "truncated") && has(&e, "no Footer"), "{e:?}");

    // The CRC field of a chunk.
    let mut b = bytes.clone();
    let (c, _) = chunks[1];
    b[c + 24] ^= 0xff;
    let e = errors_of(d.path(), "crc.mcap", &b);
    assert!(has(&e, "CRC") && has(&e, &format!("Some({})", c - 9)), "{e:?}");

    // A chunk's compressed data.
    let mut b = bytes.clone();
    b[c + 60] ^= 0x21;
    assert!(!errors_of(d.path(), "data.mcap", &b).is_empty());

    // The chunk's message_end_time (its index then disagrees too).
    let mut b = bytes.clone();
    b[c + 8..c + 16].copy_from_slice(&u64::MAX.to_le_bytes());
    let e = errors_of(d.path(), "time.mcap", &b);
    assert!(has(&e, "message_end_time") && has(&e, "ChunkIndex"), "{e:?}");

    // A chunk index's length, a message index entry, the statistics' message count; the
    // summary CRC zeroed so that only the edited field is wrong.
    let unchecked = |mut b: Vec<u8>| {
        b[footer + 16..footer + 20].copy_from_slice(&0u32.to_le_bytes());
        b
    };
    let ci = bodies(&bytes, 0x08)[0].0;
    let mut b = bytes.clone();
    let l = u64::from_le_bytes(b[ci + 24..ci + 32].try_into().unwrap());
    b[ci + 24..ci + 32].copy_from_slice(&(l + 1).to_le_bytes());
    let e = errors_of(d.path(), "ci.mcap", &unchecked(b));
    assert!(has(&e, "ChunkIndex") && has(&e, "length"), "{e:?}");

    let (mi, _) = bodies(&bytes, 0x07)[0];
    let mut b = bytes.clone();
    // channel id u16, records length u32, then (log_time, offset) pairs: the first offset.
    b[mi + 14] ^= 0x04;
    let e = errors_of(d.path(), "mi.mcap", &b);
    assert!(has(&e, "MessageIndex"), "{e:?}");

    let (st, _) = bodies(&bytes, 0x0b)[0];
    let mut b = bytes.clone();
    b[st] ^= 0x01;
    let e = errors_of(d.path(), "st.mcap", &unchecked(b));
    assert!(has(&e, "Statistics") && has(&e, "message_count"), "{e:?}");

    // The summary CRC itself.
    let mut b = bytes.clone();
    b[st] ^= 0x01;
    let e = errors_of(d.path(), "sum.mcap", &b);
    assert!(has(&e, "summary section CRC"), "{e:?}");

    // A data-section CRC (the mcap crate writes one).
    let (de, _) = bodies(&bytes, 0x0f)[0];
    let crc = u32::from_le_bytes(bytes[de..de + 4].try_into().unwrap());
    if crc != 0 {
        let mut b = bytes.clone();
        b[de] ^= 0x01;
        let e = errors_of(d.path(), "de.mcap", &unchecked(b));
        assert!(has(&e, "data section CRC"), "{e:?}");
    }

    // Not MCAP at all.
    let e = errors_of(d.path(), "text.mcap", b"hello, world, this is not mcap");
    assert!(has(&e, "magic"), "{e:?}");
}

/// Every conformance file, damaged: cut short (always an error: no closing magic or Footer), a
/// byte of its first chunk's data changed where the chunk has a CRC, and its first chunk index
/// pointed one byte off (with the summary CRC zeroed, so the index itself is what is wrong).
fn conformance_damaged(dir: &Path) -> (usize, usize, usize) {
    let mut files = Vec::new();
    mcap_files(dir, &mut files);
    let tmp = tempfile::tempdir().unwrap();
    let (mut cuts, mut crcs, mut idx) = (0, 0, 0);
    for f in &files {
        let bytes = std::fs::read(f).unwrap();
        let name = f.file_name().unwrap().to_string_lossy().into_owned();
        for n in [bytes.len() - 1, bytes.len() - 8, bytes.len() / 2, 9] {
            let e = errors_of(tmp.path(), "cut.mcap", &bytes[..n]);
            assert!(!e.is_empty(), "{name} cut at {n}");
            cuts += 1;
        }
        if let Some(&(c, len)) = bodies(&bytes, 0x06).first() {
            let crc = u32::from_le_bytes(bytes[c + 24..c + 28].try_into().unwrap());
            let clen = u32::from_le_bytes(bytes[c + 28..c + 32].try_into().unwrap()) as usize;
            let data = c + 32 + clen + 8;
            if crc != 0 && data < c + len {
                let mut b = bytes.clone();
                b[(data + c + len) / 2] ^= 0x08;
                let e = errors_of(tmp.path(), "crc.mcap", &b);
                assert!(!e.is_empty(), "{name}: a changed chunk byte");
                crcs += 1;
            }
        }
        let footer = bodies(&bytes, 0x02);
        if let (Some(&(ci, _)), Some(&(ft, _))) = (bodies(&bytes, 0x08).first(), footer.first()) {
            let mut b = bytes.clone();
            let at = u64::from_le_bytes(b[ci + 16..ci + 24].try_into().unwrap());
            b[ci + 16..ci + 24].copy_from_slice(&(at + 1).to_le_bytes());
            b[ft + 16..ft + 20].copy_from_slice(&0u32.to_le_bytes());
            let e = errors_of(tmp.path(), "idx.mcap", &b);
            assert!(e.iter().any(|x| x.contains("ChunkIndex")), "{name}: {e:?}");
            idx += 1;
        }
    }
    (cuts, crcs, idx)
}

#[test]
fn every_damaged_conformance_file_is_flagged() {
    let (c, k, i) = conformance_damaged(&fixture_paths::fixtures().join("mcap/conformance"));
    assert!(c >= 18 * 4 && k > 0 && i > 0, "{c} {k} {i}");
    if let Some(ext) = fixture_paths::external("MCAP conformance corpus, damaged, for doctor") {
        let (c, k, i) = conformance_damaged(&ext.join("mcap/conformance"));
        assert!(c >= 400 * 4 && k >= 50 && i >= 50, "{c} {k} {i}");
    }
}
