//! The ROS 2 message-definition parser and the CDR decoder together: the input is a definition
//! (text up to the first NUL byte) and a message (the bytes after it). Definitions that
//! multiply (nested arrays of structs) and lengths near 2^64 must be bounded errors.
#![no_main]
use libfuzzer_sys::fuzz_target;
use vpd_log::ingest::{cdr, ros2msg};

fuzz_target!(|data: &[u8]| {
    let (def, msg) = match data.iter().position(|&b| b == 0) {
        Some(i) => (&data[..i], &data[i + 1..]),
        None => (data, &[][..]),
    };
    let Ok(text) = std::str::from_utf8(def) else {
        return;
    };
    let Ok(defs) = ros2msg::parse("fuzz_msgs/msg/Root", text) else {
        return;
    };
    if let Ok(v) = cdr::decode(&defs, msg) {
        let _ = v.path("data");
        let _ = v.get("header").and_then(|h| h.get("stamp"));
    }
});
