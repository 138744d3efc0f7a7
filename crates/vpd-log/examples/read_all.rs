//! Reads every message of an MCAP file through `LogReader` (indexes, one chunk in memory at a
//! time) and prints what it read and how fast, as JSON. Used by benches/log_io.sh.
fn main() {
    let path = std::env::args().nth(1).expect("usage: read_all FILE.mcap");
    let t0 = std::time::Instant::now();
    let r = vpd_log::LogReader::open(&path).unwrap_or_else(|e| panic!("{e}"));
    let (mut n, mut bytes) = (0u64, 0u64);
    r.for_each(&vpd_log::ReadFilter::default(), |m| {
        n += 1;
        bytes += m.data.len() as u64;
        Ok(())
    })
    .unwrap_or_else(|e| panic!("{e}"));
    let s = t0.elapsed().as_secs_f64();
    println!("{{\"reader\": \"vpd\", \"messages\": {n}, \"bytes\": {bytes}, \"seconds\": {s:.6}, \"messages_per_s\": {:.0}}}", n as f64 / s);
}
