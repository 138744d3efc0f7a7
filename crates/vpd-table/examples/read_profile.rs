//! Where `vpd.read`'s time goes: chunk decompression alone, with the CRC, with the record walk,
//! then the whole read. Usage: read_profile LOG [TOPIC...]
use std::time::Instant;
use vpd_log::LogReader;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let log = &args[0];
    let topics: Vec<String> = args[1..].to_vec();
    let r = LogReader::open(log).unwrap();
    let s = r.summary().unwrap();
    let bytes = r.bytes();
    let wanted: Vec<u16> = s
        .channels
        .values()
        .filter(|c| topics.is_empty() || topics.contains(&c.topic))
        .map(|c| c.id)
        .collect();
    let mut dctx = zstd::bulk::Decompressor::new().unwrap();
    let mut buf: Vec<u8> = Vec::new();
    let passes = if std::env::var_os("READ_ONLY").is_some() {
        0
    } else {
        3
    };
    for pass in 0..passes {
        let t = Instant::now();
        let (mut n, mut total) = (0u64, 0u64);
        for ci in &s.chunk_indexes {
            let at = ci.compressed_data_offset().unwrap() as usize;
            let src = &bytes[at..at + ci.compressed_size as usize];
            buf.clear();
            buf.reserve(ci.uncompressed_size as usize);
            dctx.decompress_to_buffer(src, &mut buf).unwrap();
            total += buf.len() as u64;
            if pass >= 1 {
                std::hint::black_box(crc32fast::hash(&buf));
            }
            if pass >= 2 {
                let mut o = 0;
                while o + 9 <= buf.len() {
                    let op = buf[o];
                    let len = u64::from_le_bytes(buf[o + 1..o + 9].try_into().unwrap()) as usize;
                    if op == 0x05 {
                        let ch = u16::from_le_bytes(buf[o + 9..o + 11].try_into().unwrap());
                        if wanted.contains(&ch) {
                            n += 1;
                        }
                    }
                    o += 9 + len;
                }
            }
        }
        let what = ["zstd", "zstd+crc", "zstd+crc+walk"][pass];
        println!(
            "{what}: {:.3} s ({total} bytes, {n} msgs)",
            t.elapsed().as_secs_f64()
        );
    }
    // The decoding alone: every wanted message copied out first, then pushed into its table.
    if passes > 0 {
        let msgs = r.messages(&vpd_log::ReadFilter::topics(topics.clone())).unwrap();
        let mut tables: std::collections::HashMap<u16, vpd_table::TopicTable> =
            std::collections::HashMap::new();
        for m in &msgs {
            tables.entry(m.channel.id).or_insert_with(|| {
                let d = vpd_table::descriptor(&m.channel).unwrap();
                vpd_table::TopicTable::new(d, "x", Default::default())
            });
        }
        let t = Instant::now();
        for m in &msgs {
            tables
                .get_mut(&m.channel.id)
                .unwrap()
                .push(m.log_time, &m.data)
                .unwrap();
        }
        let n: usize = tables.values_mut().map(|t| t.finish().num_rows()).sum();
        println!("decode only: {:.3} s ({n} rows)", t.elapsed().as_secs_f64());
    }
    let opts = vpd_table::ExportOptions {
        topics: topics.clone(),
        ..Default::default()
    };
    let t = Instant::now();
    let out = vpd_table::read(std::path::Path::new(log), &opts).unwrap();
    let rows: usize = out.iter().flat_map(|t| &t.batches).map(|b| b.num_rows()).sum();
    println!(
        "vpd_table::read: {:.3} s ({rows} rows)",
        t.elapsed().as_secs_f64()
    );
}
