//! Writes N small messages (vpd.EgoState at 100 Hz) to an MCAP file: the per-message-overhead
//! case of benches/log_io.sh.
use vpd_msgs::{timestamp, topics, vpd};

fn main() {
    let mut args = std::env::args().skip(1);
    let path = args.next().expect("usage: write_small FILE.mcap N");
    let n: u64 = args.next().and_then(|s| s.parse().ok()).unwrap_or(100_000);
    let mut w = vpd_log::LogWriter::create(&path).unwrap_or_else(|e| panic!("{e}"));
    for i in 0..n {
        let t = i * 10_000_000;
        let m = vpd::EgoState {
            timestamp: Some(timestamp(t)),
            speed_mps: 20.0 + (i % 7) as f64,
            odometer_m: i as f64 * 0.2,
            ..Default::default()
        };
        w.write(topics::EGO_STATE, t, &m)
            .unwrap_or_else(|e| panic!("{e}"));
    }
    w.finish().unwrap_or_else(|e| panic!("{e}"));
}
