//! Hostile input (issue 20): lengths read from a file never size an allocation beyond what the
//! file holds and a fixed cap; bad input is an error naming the file and offset, never a panic or
//! an abort.
use std::path::{Path, PathBuf};
use vpd_log::{LogReader, LogWriter, ReadFilter};
use vpd_msgs::{timestamp, vpd};

fn record(out: &mut Vec<u8>, opcode: u8, body: &[u8]) {
    out.push(opcode);
    out.extend_from_slice(&(body.len() as u64).to_le_bytes());
    out.extend_from_slice(body);
}

fn string(out: &mut Vec<u8>, s: &str) {
    out.extend_from_slice(&(s.len() as u32).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

/// An MCAP file: magic, Header, one Chunk record built from `records` (uncompressed, declaring
/// `uncompressed_size`, CRC 0 = unchecked), DataEnd, an empty Footer, magic.
fn file_with_chunk(records: &[u8], uncompressed_size: u64, compression: &str) -> Vec<u8> {
    let mut f = mcap::MAGIC.to_vec();
    let mut h = Vec::new();
    string(&mut h, "");
    string(&mut h, "hostile");
    record(&mut f, 0x01, &h);
    let mut c = Vec::new();
    c.extend_from_slice(&0u64.to_le_bytes());
    c.extend_from_slice(&0u64.to_le_bytes());
    c.extend_from_slice(&uncompressed_size.to_le_bytes());
    c.extend_from_slice(&0u32.to_le_bytes());
    string(&mut c, compression);
    c.extend_from_slice(&(records.len() as u64).to_le_bytes());
    c.extend_from_slice(records);
    record(&mut f, 0x06, &c);
    record(&mut f, 0x0f, &0u32.to_le_bytes());
    let mut footer = Vec::new();
    footer.extend_from_slice(&0u64.to_le_bytes());
    footer.extend_from_slice(&0u64.to_le_bytes());
    footer.extend_from_slice(&0u32.to_le_bytes());
    record(&mut f, 0x02, &footer);
    f.extend_from_slice(mcap::MAGIC);
    f
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

/// Before: `vpd info` aborted, "memory allocation of 261993398281 bytes failed", when a flipped
/// bit made a record inside a chunk claim 244 GiB.
#[test]
fn info_bounds_a_record_inside_a_chunk_by_the_chunk() {
    let dir = tempfile::tempdir().unwrap();
    // A Message record inside the chunk that claims 261993398281 bytes, followed by 40 bytes.
    let mut inner = vec![0x05];
    inner.extend_from_slice(&261_993_398_281u64.to_le_bytes());
    inner.extend_from_slice(&[0u8; 40]);
    let p = write(
        dir.path(),
        "inner.mcap",
        &file_with_chunk(&inner, inner.len() as u64, ""),
    );
    let e = vpd_log::info::info(&p).unwrap_err().to_string();
    assert!(
        e.contains("inner.mcap") && e.contains("offset 32") && e.contains("exceeds limit"),
        "{e}"
    );
}

#[test]
fn info_rejects_a_chunk_declaring_a_huge_uncompressed_size() {
    let dir = tempfile::tempdir().unwrap();
    for (size, comp) in [
        (u64::MAX, "zstd"),
        (261_993_398_281, "zstd"),
        (u64::MAX, ""),
        (1 << 40, "lz4"),
    ] {
        let p = write(dir.path(), "big.mcap", &file_with_chunk(&[0u8; 64], size, comp));
        let e = vpd_log::info::info(&p).unwrap_err().to_string();
        assert!(e.contains("big.mcap") && e.contains("offset"), "{e}");
    }
}

/// Every single-bit flip and every truncation of a small compressed vpd log gives `info` an
/// answer or an error, never a panic or an abort.
/// Found by the mcap_reader fuzz target: an Attachment whose body ends inside the CRC after its
/// data (the mcap crate sliced `body[62..61]`). Built here by hand: each field, then a body 3
/// bytes short of its CRC.
#[test]
fn an_attachment_cut_inside_its_crc_is_an_error() {
    let d = tempfile::tempdir().unwrap();
    let mut f = mcap::MAGIC.to_vec();
    let mut h = Vec::new();
    string(&mut h, "");
    string(&mut h, "");
    record(&mut f, 0x01, &h);
    for cut in 1..=4 {
        let mut a = Vec::new();
        a.extend_from_slice(&1u64.to_le_bytes());
        a.extend_from_slice(&2u64.to_le_bytes());
        string(&mut a, "myFile");
        string(&mut a, "application/octet-stream");
        a.extend_from_slice(&3u64.to_le_bytes());
        a.extend_from_slice(&[1, 2, 3]);
        a.extend_from_slice(&[0; 4]);
        a.truncate(a.len() - cut);
        let mut file = f.clone();
        record(&mut file, 0x09, &a);
        file.extend_from_slice(mcap::MAGIC);
        let p = write(d.path(), "att.mcap", &file);
        let e = vpd_log::info::info(&p).unwrap_err().to_string();
        assert!(e.contains("att.mcap") && e.contains("CRC"), "{e}");
        // The readers and the doctor answer too.
        let _ = LogReader::open(&p).and_then(|r| r.messages(&ReadFilter::default()));
        let _ = vpd_log::doctor::doctor(&p);
    }
}

#[test]
fn info_survives_bit_flips_and_truncations() {
    let dir = tempfile::tempdir().unwrap();
    let good = small_log(dir.path());
    let bytes = std::fs::read(&good).unwrap();
    let p = dir.path().join("bad.mcap");
    for i in (0..bytes.len()).step_by(7) {
        for bit in [0u8, 3, 7] {
            let mut b = bytes.clone();
            b[i] ^= 1 << bit;
            std::fs::write(&p, &b).unwrap();
            let _ = vpd_log::info::info(&p);
            if let Ok(r) = LogReader::open(&p) {
                let _ = r.for_each(&ReadFilter::default(), |_| Ok(()));
                let _ = r.metadata();
                let _ = r.topics();
            }
        }
    }
    for n in (0..bytes.len()).step_by(13) {
        std::fs::write(&p, &bytes[..n]).unwrap();
        let _ = vpd_log::info::info(&p);
        if let Ok(r) = LogReader::open(&p) {
            let _ = r.for_each(&ReadFilter::default(), |_| Ok(()));
        }
    }
}

fn small_log(dir: &Path) -> PathBuf {
    let path = dir.join("small.mcap");
    let mut w = LogWriter::create(&path).unwrap();
    for i in 0..40u64 {
        let ego = vpd::EgoState {
            timestamp: Some(timestamp(i * 50_000_000)),
            speed_mps: 20.0 + i as f64,
            ..Default::default()
        };
        w.write("/ego", i * 50_000_000, &ego).unwrap();
    }
    w.metadata("vpd", [("k".to_string(), "v".to_string())].into())
        .unwrap();
    w.finish().unwrap();
    path
}

/// Offsets of the body of every record with `opcode` in an MCAP file.
fn bodies(bytes: &[u8], opcode: u8) -> Vec<usize> {
    let mut out = Vec::new();
    let mut pos = 8;
    while pos + 9 <= bytes.len() {
        let op = bytes[pos];
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        if op == opcode {
            out.push(pos + 9);
        }
        if op == 0x02 {
            break;
        }
        pos += 9 + len;
    }
    out
}

/// Before: a chunk index claiming 2^64-1 bytes made replay, infer and label import panic with
/// "capacity overflow"; one claiming 12 GB committed 12.6 GB before failing.
#[test]
fn indexed_reader_ignores_chunk_indexes_that_claim_more_than_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let good = small_log(dir.path());
    let bytes = std::fs::read(&good).unwrap();
    let ci = bodies(&bytes, 0x08);
    assert!(!ci.is_empty());
    let body = ci[0];
    // ChunkIndex: start, end, chunk_start_offset, chunk_length, message_index_offsets (u32
    // byte length + 10 bytes per entry), message_index_length, compression, compressed_size,
    // uncompressed_size.
    let map_len = u32::from_le_bytes(bytes[body + 32..body + 36].try_into().unwrap()) as usize;
    let after_map = body + 36 + map_len;
    let comp_len = u32::from_le_bytes(bytes[after_map + 8..after_map + 12].try_into().unwrap()) as usize;
    let compressed = after_map + 12 + comp_len;
    let fields = [
        ("chunk_length", body + 24),
        ("message_index_length", after_map),
        ("compressed_size", compressed),
        ("uncompressed_size", compressed + 8),
    ];
    // The footer's summary CRC set to 0 (unchecked), so the edited summary is read.
    let footer = bodies(&bytes, 0x02)[0];
    for (name, at) in fields {
        for v in [u64::MAX, 12_000_000_000, u64::MAX / 2 + 1] {
            let mut b = bytes.clone();
            b[at..at + 8].copy_from_slice(&v.to_le_bytes());
            b[footer + 16..footer + 20].copy_from_slice(&0u32.to_le_bytes());
            let p = write(dir.path(), "ci.mcap", &b);
            let r = LogReader::open(&p).unwrap();
            let mut n = 0;
            let res = r.for_each(&ReadFilter::default(), |_| {
                n += 1;
                Ok(())
            });
            match res {
                Ok(()) => assert_eq!(n, 40, "{name} = {v}"),
                Err(e) => assert!(e.to_string().contains("ci.mcap"), "{name} = {v}: {e}"),
            }
        }
    }
}

/// The reproducers of issue 20, where this machine has them (a clone has no ../shared).
#[test]
fn shared_reproducers_give_errors_or_answers() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/reliability");
    for name in ["a_flip_071_u2.mcap", "chunkidx_usize_max.mcap"] {
        let p = dir.join(name);
        if !p.exists() {
            continue;
        }
        let _ = vpd_log::info::info(&p);
        if let Ok(r) = LogReader::open(&p) {
            let _ = r.for_each(&ReadFilter::default(), |_| Ok(()));
        }
    }
}

/// Before: `vpd ingest --ros2` panicked on `uint8[18446744073709551615] data` (slice index in the
/// CDR decoder), on image width or step near 2^64 (capacity overflow, index out of range), and
/// took 14-23 GB on a definition of nested empty structs. Each is now a skipped message (an
/// error under --strict).
fn ros2_ingest_survives(name: &str) {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/hostile");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.mcap");
    let map = std::collections::BTreeMap::new();
    let input = fixtures.join(name);
    let r = vpd_log::ingest::ingest_ros2(&input, &out, &map, false, &|_, _| {});
    if let Err(e) = &r {
        assert!(e.to_string().contains(name), "{name}: {e}");
    }
    let strict = vpd_log::ingest::ingest_ros2(&input, &out, &map, true, &|_, _| {});
    let e = strict.expect_err(name).to_string();
    assert!(e.contains(name), "{name}: {e}");
}

#[test]
fn ros2_fixed_array_of_2_64_bytes() {
    ros2_ingest_survives("def_fixed_u8_max.mcap");
}

#[test]
fn ros2_image_width_near_2_64() {
    ros2_ingest_survives("img64_wrap.mcap");
}

#[test]
fn ros2_image_step_near_2_64() {
    ros2_ingest_survives("img64_step_wrap.mcap");
}

#[test]
fn ros2_nested_empty_structs_are_bounded() {
    ros2_ingest_survives("def_fanout_200e5.mcap");
}

/// Before: `vpd ingest --images DIR --start-ns 18446744073709551615` wrapped the timestamps of
/// every frame after the first and reordered them.
#[test]
fn image_folder_start_near_2_64_is_an_error_not_a_wrap() {
    let dir = tempfile::tempdir().unwrap();
    let images = dir.path().join("frames");
    std::fs::create_dir(&images).unwrap();
    for n in 0..3 {
        std::fs::write(images.join(format!("{n}.png")), b"not decoded before timing").unwrap();
    }
    let src = vpd_log::ingest::IngestSources {
        images: Some(vpd_log::ingest::ImageFolder {
            dir: images,
            fps: Some(10.0),
            start_ns: u64::MAX,
            frame_id: "camera_front".into(),
            ..Default::default()
        }),
        ..Default::default()
    };
    let out = dir.path().join("out.mcap");
    let e = vpd_log::ingest::ingest_files(&src, &out, &|_, _| {})
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("frames") && e.contains(".png") && e.contains("--start-ns"),
        "{e}"
    );
    assert!(!out.exists());
}

/// Before: an index.csv naming /dev/zero made `vpd ingest --images` read without end.
#[cfg(unix)]
#[test]
fn image_index_naming_dev_zero_is_skipped_not_read_forever() {
    let dir = tempfile::tempdir().unwrap();
    let images = dir.path().join("frames");
    std::fs::create_dir(&images).unwrap();
    std::fs::write(images.join("index.csv"), "file,timestamp_ns\n/dev/zero,1000\n").unwrap();
    for strict in [false, true] {
        let src = vpd_log::ingest::IngestSources {
            images: Some(vpd_log::ingest::ImageFolder {
                dir: images.clone(),
                frame_id: "camera_front".into(),
                ..Default::default()
            }),
            strict,
            ..Default::default()
        };
        let out = dir.path().join("out.mcap");
        match vpd_log::ingest::ingest_files(&src, &out, &|_, _| {}) {
            Ok(r) => assert!(!strict, "{r:?}"),
            Err(e) => assert!(e.to_string().contains("regular file"), "{e}"),
        }
    }
}

/// Before: a metadata index whose offset + length overflows made `LogReader::metadata` panic
/// (the mcap crate adds them unchecked and slices).
#[test]
fn metadata_index_past_the_end_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("meta.mcap");
    let mut w = LogWriter::create(&path).unwrap();
    w.metadata("vpd", [("k".to_string(), "v".to_string())].into())
        .unwrap();
    w.write("/ego", 1, &vpd::EgoState::default()).unwrap();
    w.finish().unwrap();
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(LogReader::open(&path).unwrap().metadata().unwrap().len(), 1);
    let mi = bodies(&bytes, 0x0d);
    assert_eq!(mi.len(), 1);
    let footer = bodies(&bytes, 0x02)[0];
    // MetadataIndex: offset u64, length u64, name.
    for (at, v) in [(0, u64::MAX), (8, u64::MAX), (0, 1 << 40), (8, 1 << 40)] {
        let mut b = bytes.clone();
        b[mi[0] + at..mi[0] + at + 8].copy_from_slice(&v.to_le_bytes());
        b[footer + 16..footer + 20].copy_from_slice(&0u32.to_le_bytes());
        let p = write(dir.path(), "meta-bad.mcap", &b);
        let r = LogReader::open(&p).unwrap();
        if r.summary().is_some_and(|s| !s.metadata_indexes.is_empty()) {
            let e = r.metadata().unwrap_err().to_string();
            assert!(e.contains("meta-bad.mcap"), "{e}");
        }
    }
}

/// Size-field edits: every byte offset of a small log overwritten with a huge little-endian u64
/// or u32 (as a hand-edited length would be). No panic, no abort, no huge allocation. Before: a
/// string length of 2^32-1 in the Header, a summary record or a Metadata record made the mcap
/// crate's parser allocate 4 GiB.
#[test]
fn readers_survive_size_field_edits_at_every_offset() {
    let dir = tempfile::tempdir().unwrap();
    let good = small_log(dir.path());
    let bytes = std::fs::read(&good).unwrap();
    let p = dir.path().join("edit.mcap");
    for i in 8..bytes.len().saturating_sub(4) {
        for v in [u64::MAX, 12_000_000_000, u32::MAX as u64] {
            let mut b = bytes.clone();
            let n = 8.min(b.len() - i);
            b[i..i + n].copy_from_slice(&v.to_le_bytes()[..n]);
            std::fs::write(&p, &b).unwrap();
            if std::env::var_os("HOSTILE_TRACE").is_some() {
                eprintln!("offset {i} value {v}");
            }
            let _ = vpd_log::info::info(&p);
            if let Ok(r) = LogReader::open(&p) {
                let _ = r.for_each(&ReadFilter::default(), |_| Ok(()));
                let _ = r.for_each(&ReadFilter::topic("/ego").between(Some(10), None), |_| Ok(()));
                let _ = r.metadata();
                let _ = r.count("/ego");
            }
        }
    }
}

/// A string length of 2^32-1 in a Channel record inside an uncompressed chunk of a file without a
/// summary: the linear scan (mcap's MessageStream) allocated 4 GiB before.
#[test]
fn linear_scan_checks_strings_inside_chunks() {
    let dir = tempfile::tempdir().unwrap();
    let mut channel = Vec::new();
    channel.extend_from_slice(&1u16.to_le_bytes());
    channel.extend_from_slice(&0u16.to_le_bytes());
    channel.extend_from_slice(&u32::MAX.to_le_bytes()); // topic length
    channel.extend_from_slice(b"/x");
    let mut inner = Vec::new();
    record(&mut inner, 0x04, &channel);
    let bytes = file_with_chunk(&inner, inner.len() as u64, "");
    let p = write(dir.path(), "lin.mcap", &bytes);
    let e = vpd_log::info::info(&p).unwrap_err().to_string();
    assert!(e.contains("lin.mcap") && e.contains("topic"), "{e}");
    let r = LogReader::open(&p).unwrap();
    assert!(!r.is_indexed());
    let e = r
        .for_each(&ReadFilter::default(), |_| Ok(()))
        .unwrap_err()
        .to_string();
    assert!(e.contains("lin.mcap") && e.contains("topic"), "{e}");
}

/// The log tools on the same edits (issue 17): doctor, recover and filter give an answer or an
/// error naming the file, never a panic, an abort or a huge allocation; a recovered file is
/// always one the reader opens.
#[test]
fn log_tools_survive_size_field_edits_and_truncations() {
    let dir = tempfile::tempdir().unwrap();
    let good = small_log(dir.path());
    let bytes = std::fs::read(&good).unwrap();
    let p = dir.path().join("edit.mcap");
    let out = dir.path().join("out.mcap");
    let opts = vpd_log::WriterOptions::default();
    let sel = vpd_log::copy::Selection {
        topics: vec!["/e*".into()],
        start: Some(vpd_log::copy::TimeArg::FromStart(0.1)),
        ..Default::default()
    };
    let check = |e: &vpd_log::Error| assert!(e.to_string().contains("edit.mcap"), "{e}");
    for i in (8..bytes.len().saturating_sub(4)).step_by(11) {
        for v in [u64::MAX, 12_000_000_000, u32::MAX as u64] {
            let mut b = bytes.clone();
            let n = 8.min(b.len() - i);
            b[i..i + n].copy_from_slice(&v.to_le_bytes()[..n]);
            std::fs::write(&p, &b).unwrap();
            if let Err(e) = vpd_log::doctor::doctor(&p) {
                check(&e);
            }
            // Each recover and filter writes (and syncs) a file: at a few offsets in each 97.
            if i % 97 < 11 {
                match vpd_log::recover::recover(&p, &out, &opts, &|_, _| {}) {
                    Ok(r) => {
                        assert!(r.messages <= 40);
                        LogReader::open(&out).unwrap();
                    }
                    Err(e) => check(&e),
                }
                if let Err(e) = vpd_log::copy::filter(&p, &out, &sel, &opts, &|_, _| {}) {
                    check(&e);
                }
            }
        }
    }
    for n in (0..bytes.len()).step_by(97).chain(bytes.len() - 8..bytes.len()) {
        std::fs::write(&p, &bytes[..n]).unwrap();
        let d = vpd_log::doctor::doctor(&p).unwrap();
        assert!(!d.errors.is_empty(), "cut at {n}");
        let r = vpd_log::recover::recover(&p, &out, &opts, &|_, _| {}).unwrap();
        // Only the closing magic cut: every record was read, but the input was not closed.
        assert!(!r.complete() || !r.input_had_footer, "cut at {n}");
    }
}

/// A log of 60 messages on /x in chunks of about 1 KiB, compressed or not.
fn chunked_log(path: &Path, compression: Option<mcap::Compression>) {
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut w = mcap::WriteOptions::new()
        .compression(compression)
        .chunk_size(Some(1024))
        .create(file)
        .unwrap();
    let ch = w
        .add_channel(0, "/x", "application/octet-stream", &Default::default())
        .unwrap();
    for i in 0..60u64 {
        let data = format!("PAYLOAD-{i:04}-{}", "abcdefgh".repeat(8));
        let header = mcap::records::MessageHeader {
            channel_id: ch,
            sequence: i as u32,
            log_time: i * 1000,
            publish_time: i * 1000,
        };
        w.write_to_known_channel(&header, data.as_bytes()).unwrap();
    }
    w.finish().unwrap();
}

/// Before: indexed reads returned a damaged chunk's bytes as they were (only `vpd info`
/// checked chunk CRCs). Now a byte flipped in an uncompressed chunk, or a compressed chunk whose
/// data no longer hashes to its recorded CRC, is an error naming the file and the chunk's offset.
#[test]
fn indexed_reads_check_chunk_crcs() {
    let dir = tempfile::tempdir().unwrap();
    for (name, compression) in [
        ("none", None),
        ("zstd", Some(mcap::Compression::Zstd)),
        ("lz4", Some(mcap::Compression::Lz4)),
    ] {
        let good = dir.path().join(format!("{name}.mcap"));
        chunked_log(&good, compression);
        let bytes = std::fs::read(&good).unwrap();
        let chunks = bodies(&bytes, 0x06);
        assert!(chunks.len() >= 3, "{name}: {} chunks", chunks.len());
        let r = LogReader::open(&good).unwrap();
        assert!(r.is_indexed(), "{name}");
        let mut n = 0;
        r.for_each(&ReadFilter::default(), |m| {
            assert!(m.data.starts_with(format!("PAYLOAD-{n:04}").as_bytes()));
            n += 1;
            Ok(())
        })
        .unwrap();
        assert_eq!(n, 60, "{name}");
        // The second chunk damaged: its data (uncompressed) or its recorded CRC (compressed).
        let body = chunks[1];
        let mut b = bytes.clone();
        if compression.is_none() {
            let at = body + b[body..].windows(7).position(|w| w == b"PAYLOAD").unwrap() + 9;
            b[at] ^= 0x01;
        } else {
            b[body + 24] ^= 0x01;
        }
        let p = write(dir.path(), &format!("bad-{name}.mcap"), &b);
        let r = LogReader::open(&p).unwrap();
        assert!(r.is_indexed(), "{name}");
        let mut seen = 0;
        let e = r
            .for_each(&ReadFilter::default(), |_| {
                seen += 1;
                Ok(())
            })
            .unwrap_err()
            .to_string();
        let chunk_offset = body - 9;
        assert!(
            e.contains(&format!("bad-{name}.mcap"))
                && e.contains(&format!("chunk at offset {chunk_offset}:"))
                && e.contains("CRC"),
            "{name}: {e}"
        );
        assert!(seen < 60, "{name}: stopped at the damaged chunk");
        // A read that does not need the damaged chunk is not stopped by it.
        let last = r
            .messages(&ReadFilter::default().between(Some(59_000), None))
            .unwrap();
        assert_eq!(last.len(), 1, "{name}");
        // vpd info says the same chunk is damaged.
        let e = vpd_log::info::info(&p).unwrap_err().to_string();
        assert!(e.contains("CRC") || e.contains("crc"), "{name}: {e}");
    }
}

fn ingest_radar(csv: &Path, out: &Path) -> vpd_log::Result<vpd_log::ingest::IngestReport> {
    let src = vpd_log::ingest::IngestSources {
        radar: Some(csv.to_path_buf()),
        ..Default::default()
    };
    vpd_log::ingest::ingest_files(&src, out, &|_, _| {})
}

const RADAR_HEADER: &str = "timestamp_ns,target_id,range_m,range_rate_mps,azimuth_rad,strength\n";

/// Before: a 100 MB radar CSV of bad rows took 716 MB (every skipped row was kept, with its
/// position and detail strings). Now the first 1000 are listed and all are counted.
#[test]
fn radar_csv_of_many_bad_rows_lists_the_first_and_counts_all() {
    let dir = tempfile::tempdir().unwrap();
    let mut text = String::from(RADAR_HEADER);
    for i in 0..200_000u64 {
        text.push_str(&format!("{},1,-{}.5,0,0,1\n", i + 1, i % 100));
    }
    text.push_str("300000,1,12.5,0,0,1\n");
    let csv = write(dir.path(), "bad.csv", text.as_bytes());
    let r = ingest_radar(&csv, &dir.path().join("bad.mcap")).unwrap();
    assert_eq!(r.skipped.len(), vpd_log::ingest::MAX_LISTED_SKIPS);
    assert_eq!(r.skipped_total, 200_000);
    assert_eq!(
        r.skipped_by_reason["NaN, infinite or negative radar value"],
        200_000
    );
    assert_eq!(r.skipped[0].position, "line 2");
    assert_eq!(r.messages["/radar/front"], 1);
}

/// A CSV of one endless line is an error naming the file and line, not a row held in memory.
#[test]
fn csv_lines_longer_than_the_cap_are_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let mut text = String::from(RADAR_HEADER);
    text.push_str("1,1,5,0,0,1\n2,1,");
    text.push_str(&"9".repeat(vpd_log::ingest::MAX_CSV_LINE + 10));
    text.push_str(",0,0,1\n");
    let csv = write(dir.path(), "long.csv", text.as_bytes());
    let out = dir.path().join("long.mcap");
    let e = ingest_radar(&csv, &out).unwrap_err().to_string();
    assert!(
        e.contains("long.csv") && e.contains("line 3 is longer than"),
        "{e}"
    );
    assert!(!out.exists(), "no partial output");
    // The image index CSV too.
    let imgs = dir.path().join("frames");
    std::fs::create_dir(&imgs).unwrap();
    std::fs::write(
        imgs.join("index.csv"),
        format!("file,timestamp_ns\n{}\n", "a".repeat(3 << 20)),
    )
    .unwrap();
    let src = vpd_log::ingest::IngestSources {
        images: Some(vpd_log::ingest::ImageFolder {
            dir: imgs.clone(),
            frame_id: "camera_front".into(),
            ..Default::default()
        }),
        ..Default::default()
    };
    let e = vpd_log::ingest::ingest_files(&src, &out, &|_, _| {})
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("index.csv") && e.contains("line 2 is longer than"),
        "{e}"
    );
}

/// A large-ish radar CSV (50,000 scans of 4 targets, 6 MB) read back exactly, scan by scan.
#[test]
fn a_large_radar_csv_is_ingested_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let scans = 50_000u64;
    let mut text = String::from(RADAR_HEADER);
    let value = |t: u64, k: u64| {
        (
            t as f64 * 0.001 + k as f64,
            k as f64 * -0.25,
            (k as f64 - 1.5) * 0.01,
            t as f64 % 7.0,
        )
    };
    for t in 0..scans {
        for k in 0..4 {
            let (r, rr, az, st) = value(t, k);
            text.push_str(&format!("{},{k},{r},{rr},{az},{st}\n", 1_000 + t * 50_000_000));
        }
    }
    let csv = write(dir.path(), "radar.csv", text.as_bytes());
    let out = dir.path().join("radar.mcap");
    let r = ingest_radar(&csv, &out).unwrap();
    assert_eq!((r.skipped_total, r.messages["/radar/front"]), (0, scans));
    let log = LogReader::open(&out).unwrap();
    let mut n = 0u64;
    log.for_each_decoded::<vpd::RadarScan, _>(&ReadFilter::topic("/radar/front"), |t, s| {
        assert_eq!(t, 1_000 + n * 50_000_000);
        assert_eq!(s.targets.len(), 4);
        for (k, tg) in s.targets.iter().enumerate() {
            let (r, rr, az, st) = value(n, k as u64);
            assert_eq!(
                (tg.id, tg.range_m, tg.range_rate_mps, tg.azimuth_rad, tg.strength),
                (k as u32, r, rr, az, st),
                "scan {n}"
            );
        }
        n += 1;
        Ok(())
    })
    .unwrap();
    assert_eq!(n, scans);
}

/// Truncations, replaced bytes and numbers that do not fit, as in vpd-label's importer sweep.
fn hostile_variants(bytes: &[u8]) -> Vec<Vec<u8>> {
    let step = (bytes.len() / 40).max(1);
    let mut out: Vec<Vec<u8>> = (0..bytes.len())
        .step_by(step)
        .map(|n| bytes[..n].to_vec())
        .collect();
    for i in (0..bytes.len()).step_by(step) {
        for v in [b'"', b',', b'9', b'-', b'\n', 0xff] {
            let mut b = bytes.to_vec();
            b[i] = v;
            out.push(b);
        }
    }
    let mut i = 0;
    let mut numbers = Vec::new();
    while i < bytes.len() && numbers.len() < 25 {
        if bytes[i].is_ascii_digit() {
            let j = i + bytes[i..]
                .iter()
                .take_while(|c| c.is_ascii_digit() || **c == b'.')
                .count();
            numbers.push((i, j));
            i = j;
        } else {
            i += 1;
        }
    }
    for (a, b) in numbers {
        for v in [
            "18446744073709551616",
            "18446744073709551615",
            "-1",
            "1e309",
            "NaN",
            "inf",
            "4294967296",
        ] {
            let mut x = bytes[..a].to_vec();
            x.extend_from_slice(v.as_bytes());
            x.extend_from_slice(&bytes[b..]);
            out.push(x);
        }
    }
    out
}

/// The entry point of fuzz/fuzz_targets/ingest_files.rs on stable: a radar CSV, an image index
/// CSV and a calibration JSON, each in hostile variants, through `ingest_files`. Each ingest
/// writes a log or fails and leaves no output; never a panic.
#[test]
fn ingest_parsers_survive_truncations_and_edits() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let frames = d.join("frames");
    std::fs::create_dir(&frames).unwrap();
    let mut png = Vec::new();
    image::RgbImage::from_pixel(8, 6, image::Rgb([9, 9, 9]))
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    for n in ["0.png", "1.png"] {
        std::fs::write(frames.join(n), &png).unwrap();
    }
    let radar =
        format!("{RADAR_HEADER}1000,1,25.5,-1.2,0.01,12\n1000,2,40,0.5,-0.1,8\n2000,1,25.4,-1.2,0.01,12\n");
    let index = "file,timestamp_ns\n0.png,1000\n1.png,2000\n";
    let calib = r#"{"width": 8, "height": 6, "fx": 7.5, "fy": 7.5, "cx": 4, "cy": 3, "camera_height_m": 1.2, "pitch_rad": 0.05}"#;
    let (mut ok, mut err) = (0, 0);
    for (what, text) in [("radar", radar.as_str()), ("index", index), ("calib", calib)] {
        for v in hostile_variants(text.as_bytes()) {
            let out = d.join("out.mcap");
            let _ = std::fs::remove_file(&out);
            let mut src = vpd_log::ingest::IngestSources::default();
            match what {
                "radar" => src.radar = Some(write(d, "radar.csv", &v)),
                "index" => {
                    std::fs::write(frames.join("index.csv"), &v).unwrap();
                    src.images = Some(vpd_log::ingest::ImageFolder {
                        dir: frames.clone(),
                        frame_id: "camera_front".into(),
                        ..Default::default()
                    });
                }
                _ => {
                    std::fs::write(frames.join("index.csv"), index).unwrap();
                    src.images = Some(vpd_log::ingest::ImageFolder {
                        dir: frames.clone(),
                        frame_id: "camera_front".into(),
                        ..Default::default()
                    });
                    src.calib = Some(write(d, "calib.json", &v));
                }
            }
            match vpd_log::ingest::ingest_files(&src, &out, &|_, _| {}) {
                Ok(_) => {
                    ok += 1;
                    assert!(
                        LogReader::open(&out).is_ok(),
                        "{what}: {}",
                        String::from_utf8_lossy(&v)
                    );
                }
                Err(e) => {
                    err += 1;
                    assert!(!out.exists(), "{what}: a failed ingest left {e}");
                }
            }
        }
    }
    assert!(ok > 0 && err > 0, "{ok} written, {err} refused");
}

/// The fuzz find of 2026-12-22: a chunk index whose message index offsets claim 11 bytes, not a
/// whole number of 10-byte entries. The mcap crate read on past them and allocated the 4 GiB that
/// the next bytes read as the compression string's length (libFuzzer: out-of-memory). Now `vpd
/// info` names the field and the reader refuses the summary, before any of it is parsed.
#[test]
fn a_chunk_index_array_of_broken_entries_is_an_error() {
    let p =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/hostile/chunk_index_11_byte_offsets.mcap");
    let e = vpd_log::info::info(&p).expect_err("info").to_string();
    assert!(
        e.contains("message index offsets") && e.contains("10-byte"),
        "{e}"
    );
    assert!(e.contains("chunk_index_11_byte_offsets.mcap"), "{e}");
    if let Ok(r) = LogReader::open(&p) {
        let _ = r.for_each(&ReadFilter::default(), |_| Ok(()));
    }
}
