//! `vpd_log::recover::recover` (issue 17): a log truncated at any offset keeps every complete
//! message before the cut; damaged chunks and lengths lose only what they held; the output is a
//! valid indexed log. Also what `doctor` says of the damaged and the recovered files.
use std::path::{Path, PathBuf};
use vpd_log::recover::recover;
use vpd_log::{LogReader, LogWriter, ReadFilter, WriterOptions};
use vpd_msgs::{foxglove, timestamp, vpd};

/// A log of 120 messages on two topics (an image every other frame, of varying size), with small
/// chunks, metadata and an attachment.
fn log(dir: &Path, name: &str, compress: bool) -> PathBuf {
    let path = dir.join(name);
    let mut w = LogWriter::with_options(
        &path,
        WriterOptions {
            chunk_size: 6 << 10,
            compress,
            ..Default::default()
        },
    )
    .unwrap();
    w.metadata("vpd.source", [("k".to_string(), "v".to_string())].into())
        .unwrap();
    for i in 0..80u64 {
        let t = 1_000_000_000 + i * 50_000_000;
        let ego = vpd::EgoState {
            timestamp: Some(timestamp(t)),
            speed_mps: i as f64,
            ..Default::default()
        };
        w.write("/ego/state", t, &ego).unwrap();
        if i % 2 == 0 {
            let n = 200 + (i as usize * 37) % 1500;
            let img = foxglove::CompressedImage {
                timestamp: Some(timestamp(t)),
                frame_id: "cam".into(),
                data: (0..n).map(|k| (k as u64 * 7919 + i) as u8).collect(),
                format: "jpeg".into(),
            };
            w.write("/camera/front", t, &img).unwrap();
        }
    }
    w.attach(&mcap::Attachment {
        log_time: 5,
        create_time: 6,
        name: "calib.txt".into(),
        media_type: "text/plain".into(),
        data: std::borrow::Cow::Borrowed(b"fx 100"),
    })
    .unwrap();
    w.finish().unwrap();
    path
}

type Msg = (String, u64, Vec<u8>);

fn messages(p: &Path) -> Vec<Msg> {
    let r = LogReader::open(p).unwrap();
    let mut v: Vec<Msg> = r
        .messages(&ReadFilter::default())
        .unwrap()
        .into_iter()
        .map(|m| (m.topic().to_string(), m.log_time, m.data))
        .collect();
    v.sort();
    v
}

/// The end offset in the file of every message record, and each chunk's end, of an
/// uncompressed-chunk log (messages in file order).
fn message_ends(bytes: &[u8]) -> (Vec<usize>, Vec<(usize, usize)>) {
    let mut ends = Vec::new();
    let mut chunks = Vec::new();
    let mut pos = 8;
    while pos + 9 <= bytes.len() {
        let op = bytes[pos];
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        let body = pos + 9;
        if op == 0x06 {
            let clen = u32::from_le_bytes(bytes[body + 28..body + 32].try_into().unwrap()) as usize;
            assert_eq!(clen, 0, "uncompressed chunks");
            let mut q = body + 40;
            let mut count = 0;
            while q < body + len {
                let l = u64::from_le_bytes(bytes[q + 1..q + 9].try_into().unwrap()) as usize;
                if bytes[q] == 0x05 {
                    ends.push(q + 9 + l);
                    count += 1;
                }
                q += 9 + l;
            }
            chunks.push((body + len, count));
        }
        if op == 0x02 {
            break;
        }
        pos = body + len;
    }
    (ends, chunks)
}

fn in_file_order(p: &Path) -> Vec<(u64, Vec<u8>)> {
    // The test logs are written in log-time order, ego before camera at each time.
    let mut v: Vec<(u64, u8, Vec<u8>)> = LogReader::open(p)
        .unwrap()
        .messages(&ReadFilter::default())
        .unwrap()
        .into_iter()
        .map(|m| (m.log_time, u8::from(m.topic() != "/ego/state"), m.data))
        .collect();
    v.sort();
    v.into_iter().map(|(t, _, d)| (t, d)).collect()
}

#[test]
fn a_whole_log_is_recovered_unchanged() {
    let d = tempfile::tempdir().unwrap();
    let src = log(d.path(), "in.mcap", true);
    let out = d.path().join("out.mcap");
    let r = recover(&src, &out, &WriterOptions::default(), &|_, _| {}).unwrap();
    assert!(r.complete(), "{}", r.to_text());
    assert_eq!(r.messages, 120);
    assert_eq!((r.attachments, r.metadata), (1, 1));
    assert_eq!(messages(&src), messages(&out));
    let lr = LogReader::open(&out).unwrap();
    assert!(lr.is_indexed());
    assert_eq!(lr.metadata().unwrap()[0].name, "vpd.source");
    let diag = vpd_log::doctor::doctor(&out).unwrap();
    assert!(diag.errors.is_empty(), "{:?}", diag.errors);
}

/// Uncompressed chunks put every message record at a known file offset: a cut keeps exactly the
/// messages whose records end before it.
#[test]
fn a_truncation_at_any_offset_keeps_every_complete_message_before_it() {
    let d = tempfile::tempdir().unwrap();
    let src = log(d.path(), "plain.mcap", false);
    let bytes = std::fs::read(&src).unwrap();
    let (ends, _) = message_ends(&bytes);
    assert_eq!(ends.len(), 120);
    let all = in_file_order(&src);
    let cut = d.path().join("cut.mcap");
    let out = d.path().join("out.mcap");
    let mut cuts: Vec<usize> = (0..bytes.len()).step_by(97).collect();
    // Right at and around a few message ends.
    for &e in ends.iter().step_by(17) {
        cuts.extend([e - 1, e, e + 1]);
    }
    for n in cuts {
        std::fs::write(&cut, &bytes[..n]).unwrap();
        let r = recover(&cut, &out, &WriterOptions::default(), &|_, _| {})
            .unwrap_or_else(|e| panic!("cut at {n}: {e}"));
        let want = ends.iter().filter(|&&e| e <= n).count();
        assert_eq!(r.messages as usize, want, "cut at {n}: {}", r.to_text());
        if want > 0 {
            assert_eq!(in_file_order(&out), all[..want].to_vec(), "cut at {n}");
        }
        if n < bytes.len() {
            assert!(!r.losses.is_empty() || n <= 8 || want == 120, "cut at {n}");
        }
    }
}

/// zstd chunks: a cut keeps a prefix of the messages that holds at least every message of the
/// chunks before the cut (and whatever of the cut chunk decompresses), more with a later cut.
#[test]
fn a_truncated_compressed_log_keeps_its_whole_chunks_and_more() {
    let d = tempfile::tempdir().unwrap();
    let src = log(d.path(), "z.mcap", true);
    let bytes = std::fs::read(&src).unwrap();
    let all = in_file_order(&src);
    // Chunk ends and how many messages precede each, from the indexes.
    let lr = LogReader::open(&src).unwrap();
    let s = lr.summary().unwrap();
    let mut chunk_ends: Vec<(u64, u64)> = Vec::new();
    let mut before = 0;
    let mut cis = s.chunk_indexes.clone();
    cis.sort_by_key(|c| c.chunk_start_offset);
    for ci in &cis {
        let rec = &bytes[ci.chunk_start_offset as usize..][..ci.chunk_length as usize];
        let Ok(mcap::records::Record::Chunk { header, data }) = mcap::parse_record(0x06, &rec[9..]) else {
            panic!("no chunk at {}", ci.chunk_start_offset)
        };
        let r = mcap::read::ChunkReader::new(header, &data)
            .unwrap()
            .map(|c| c.unwrap())
            .filter(|r| matches!(r, mcap::records::Record::Message { .. }))
            .count() as u64;
        before += r;
        chunk_ends.push((ci.chunk_start_offset + ci.chunk_length, before));
    }
    assert!(chunk_ends.len() >= 4, "{} chunks", chunk_ends.len());
    let cut = d.path().join("cut.mcap");
    let out = d.path().join("out.mcap");
    let mut last = 0;
    for n in (0..bytes.len()).step_by(151).chain([bytes.len() - 1]) {
        std::fs::write(&cut, &bytes[..n]).unwrap();
        let r = recover(&cut, &out, &WriterOptions::default(), &|_, _| {}).unwrap();
        let at_least = chunk_ends
            .iter()
            .filter(|(e, _)| *e as usize <= n)
            .map(|(_, k)| *k)
            .max()
            .unwrap_or(0);
        assert!(r.messages >= at_least, "cut at {n}: {} < {at_least}", r.messages);
        assert!(r.messages >= last, "cut at {n}: fewer than a shorter cut");
        last = r.messages;
        if r.messages > 0 {
            assert_eq!(
                in_file_order(&out),
                all[..r.messages as usize].to_vec(),
                "cut at {n}"
            );
        }
    }
    assert_eq!(last, 120, "a cut in the summary keeps everything");
}

fn chunk_offsets(p: &Path) -> Vec<(usize, usize)> {
    let lr = LogReader::open(p).unwrap();
    let mut v: Vec<(usize, usize)> = lr
        .summary()
        .unwrap()
        .chunk_indexes
        .iter()
        .map(|c| (c.chunk_start_offset as usize, c.chunk_length as usize))
        .collect();
    v.sort();
    v
}

#[test]
fn a_damaged_chunk_loses_only_its_own_messages() {
    let d = tempfile::tempdir().unwrap();
    let src = log(d.path(), "z.mcap", true);
    let bytes = std::fs::read(&src).unwrap();
    let chunks = chunk_offsets(&src);
    let (at, len) = chunks[1];
    let out = d.path().join("out.mcap");
    // Bytes of the compressed data overwritten: a decompression failure or a CRC mismatch.
    let mut b = bytes.clone();
    for x in &mut b[at + 80..at + 120] {
        *x ^= 0x5a;
    }
    let bad = d.path().join("bad.mcap");
    std::fs::write(&bad, &b).unwrap();
    let r = recover(&bad, &out, &WriterOptions::default(), &|_, _| {}).unwrap();
    assert_eq!(r.chunks_damaged, 1, "{}", r.to_text());
    assert!(r.messages >= 100 && r.messages <= 120, "{}", r.to_text());
    let diag = vpd_log::doctor::doctor(&bad).unwrap();
    assert!(!diag.errors.is_empty());
    // A damaged record length in the middle of a file that still ends with the magic: the walk
    // finds the next chunk and goes on.
    let mut b = bytes.clone();
    b[at + 1..at + 9].copy_from_slice(&(u64::MAX / 3).to_le_bytes());
    std::fs::write(&bad, &b).unwrap();
    let r = recover(&bad, &out, &WriterOptions::default(), &|_, _| {}).unwrap();
    assert!(
        r.losses
            .iter()
            .any(|l| l.offset == at as u64 && l.bytes as usize >= len),
        "{}",
        r.to_text()
    );
    let per_chunk = messages(&src).len() / chunks.len();
    assert!(r.messages as usize >= 120 - 3 * per_chunk, "{}", r.to_text());
    assert!(r.messages < 120, "{}", r.to_text());
    let diag = vpd_log::doctor::doctor(&out).unwrap();
    assert!(diag.errors.is_empty(), "{:?}", diag.errors);
}

/// A damaged first chunk loses its Schema and Channel records (with any messages it held): the later messages are
/// written as they are met, with the summary's copies of the channels, not held in memory until
/// the end (a file without its summary has to hold them).
#[test]
fn channels_lost_with_the_first_chunk_come_from_the_summary() {
    let d = tempfile::tempdir().unwrap();
    let src = log(d.path(), "z.mcap", true);
    let bytes = std::fs::read(&src).unwrap();
    let mut pos = 8;
    let first_chunk = loop {
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        if bytes[pos] == 0x06 {
            break pos;
        }
        pos += 9 + len;
    };
    let mut b = bytes.clone();
    b[first_chunk + 9 + 44 + 10] ^= 0x5a; // inside the compressed records
    let bad = d.path().join("bad.mcap");
    std::fs::write(&bad, &b).unwrap();
    let out = d.path().join("out.mcap");
    let r = recover(&bad, &out, &WriterOptions::default(), &|_, _| {}).unwrap();
    assert_eq!(r.chunks_damaged, 1, "{}", r.to_text());
    assert_eq!(r.channels, 2, "{}", r.to_text());
    assert!(r.messages > 60, "{}", r.to_text());
    assert_eq!(r.messages_held, 0, "{}", r.to_text());
    assert_eq!(messages(&out).len() as u64, r.messages);
    // Cut before the summary: the channels are nowhere but in the lost chunk, so the messages
    // wait (and are dropped).
    let summary_start = {
        let f = b.len() - 8 - 29;
        u64::from_le_bytes(b[f + 9..f + 17].try_into().unwrap()) as usize
    };
    std::fs::write(&bad, &b[..summary_start]).unwrap();
    let r = recover(&bad, &out, &WriterOptions::default(), &|_, _| {}).unwrap();
    assert!(r.messages_held > 60, "{}", r.to_text());
}

/// Bit flips anywhere: an answer or an error naming the file, never a panic.
#[test]
fn recover_survives_bit_flips() {
    let d = tempfile::tempdir().unwrap();
    let src = log(d.path(), "z.mcap", true);
    let bytes = std::fs::read(&src).unwrap();
    let bad = d.path().join("bad.mcap");
    let out = d.path().join("out.mcap");
    for i in (0..bytes.len()).step_by(211) {
        let mut b = bytes.clone();
        b[i] ^= 0x10;
        std::fs::write(&bad, &b).unwrap();
        match recover(&bad, &out, &WriterOptions::default(), &|_, _| {}) {
            Ok(r) => assert!(r.messages <= 120),
            Err(e) => assert!(e.to_string().contains("bad.mcap"), "{e}"),
        }
        let _ = vpd_log::doctor::doctor(&bad);
    }
}
