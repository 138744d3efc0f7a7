//! Any bytes as an MCAP file: the indexed reader (with its linear fallback), by topic and time
//! range, the metadata and the counts, and `vpd info`'s reader. Errors are fine; a panic, an
//! abort, a hang or an allocation past libFuzzer's -rss_limit_mb is a bug.
#![no_main]
#[path = "common.rs"]
mod common;
use libfuzzer_sys::fuzz_target;
use vpd_log::{LogReader, ReadFilter};

fuzz_target!(|data: &[u8]| {
    let dir = common::scratch();
    let p = dir.join("in.mcap");
    common::write(&p, data);
    let _ = vpd_log::info::info(&p);
    let Ok(r) = LogReader::open(&p) else { return };
    let mut n = 0u64;
    let _ = r.for_each(&ReadFilter::default(), |m| {
        n += m.data.len() as u64 + m.log_time % 2;
        Ok(())
    });
    if let Ok(topics) = r.topics() {
        for (t, _) in topics.iter().take(4) {
            let _ = r.count(t);
            let _ = r.for_each(&ReadFilter::topic(t).between(Some(1), Some(u64::MAX)), |_| Ok(()));
        }
    }
    let _ = r.metadata();
});
