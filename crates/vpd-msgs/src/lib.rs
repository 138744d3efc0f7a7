//! vpd-msgs owns the message types of every vpd topic. They are generated at build time from the
//! `.proto` files in `schemas/` (vpd's own messages and the Foxglove ones vpd uses), so the Rust
//! types, the MCAP schemas and what Foxglove or any protobuf reader decodes are one definition.
//!
//! It also owns the topic names ([`topics`]) and the per-schema `FileDescriptorSet`s written into
//! MCAP ([`schema_descriptor`]), which let a generic reader decode vpd logs without vpd code.

use prost::Message as _;
use prost_types::{FileDescriptorProto, FileDescriptorSet};
use std::collections::{BTreeSet, HashMap};
use std::sync::OnceLock;

/// Foxglove's well-known schemas (package `foxglove`).
pub mod foxglove {
    include!(concat!(env!("OUT_DIR"), "/foxglove.rs"));
}

/// vpd's own schemas (package `vpd`).
pub mod vpd {
    include!(concat!(env!("OUT_DIR"), "/vpd.rs"));
}

pub use prost;
pub use prost_types::Timestamp;

/// The compiled FileDescriptorSet of every schema in `schemas/`, including
/// `google/protobuf/timestamp.proto`.
pub const DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/vpd_descriptors.bin"));

/// Topic names of DESIGN.md.
pub mod topics {
    pub const CAMERA_FRONT: &str = "/camera/front";
    pub const CAMERA_CALIBRATION: &str = "/camera/front/calibration";
    pub const TF: &str = "/tf";
    pub const RADAR_FRONT: &str = "/radar/front";
    pub const EGO_STATE: &str = "/ego/state";
    pub const GROUND_TRUTH_STATE: &str = "/ground_truth/state";
    pub const GROUND_TRUTH_LANE_MASK: &str = "/ground_truth/lane_mask";
    pub const GROUND_TRUTH_BOXES: &str = "/ground_truth/boxes";
    pub const PERCEPTION_BOXES: &str = "/perception/boxes";
    pub const LABELS_BOXES: &str = "/labels/boxes";
    pub const PERCEPTION_LANES: &str = "/perception/lanes";
    pub const PERCEPTION_LANE_MASK: &str = "/perception/lane_mask";
    pub const PERCEPTION_OVERLAY: &str = "/perception/overlay";
    pub const LABELS_OVERLAY: &str = "/labels/overlay";
    pub const CONTROL_COMMAND: &str = "/control/command";
    pub const CONTROL_PLAN: &str = "/control/plan";
}

/// A message type with a fully qualified protobuf name, as written in MCAP schema records.
pub trait Schema: prost::Message + Default {
    /// Fully qualified protobuf name, e.g. `foxglove.CompressedImage`.
    const NAME: &'static str;
}

macro_rules! schema {
    ($($ty:path => $name:literal),* $(,)?) => {
        $(impl Schema for $ty { const NAME: &'static str = $name; })*
        /// Every message type name vpd writes.
        pub const ALL_SCHEMAS: &[&str] = &[$($name),*];
    };
}

schema! {
    foxglove::CompressedImage => "foxglove.CompressedImage",
    foxglove::RawImage => "foxglove.RawImage",
    foxglove::CameraCalibration => "foxglove.CameraCalibration",
    foxglove::FrameTransforms => "foxglove.FrameTransforms",
    foxglove::ImageAnnotations => "foxglove.ImageAnnotations",
    vpd::RadarScan => "vpd.RadarScan",
    vpd::EgoState => "vpd.EgoState",
    vpd::GroundTruth => "vpd.GroundTruth",
    vpd::Boxes2D => "vpd.Boxes2D",
    vpd::LaneEstimate => "vpd.LaneEstimate",
    vpd::ControlCommand => "vpd.ControlCommand",
    vpd::ControlPlan => "vpd.ControlPlan",
}

fn all_files() -> &'static HashMap<String, FileDescriptorProto> {
    static FILES: OnceLock<HashMap<String, FileDescriptorProto>> = OnceLock::new();
    FILES.get_or_init(|| {
        let set = FileDescriptorSet::decode(DESCRIPTOR_SET).expect("built-in descriptor set decodes");
        set.file.into_iter().map(|f| (f.name().to_string(), f)).collect()
    })
}

/// A serialized `FileDescriptorSet` holding the file that defines `full_name` and everything it
/// imports, dependencies first: the MCAP `protobuf` schema encoding. `None` for unknown names.
pub fn schema_descriptor(full_name: &str) -> Option<Vec<u8>> {
    let files = all_files();
    let (pkg, msg) = full_name.rsplit_once('.')?;
    let root = files
        .values()
        .find(|f| f.package() == pkg && f.message_type.iter().any(|m| m.name() == msg))?;
    // Depth-first, dependencies before dependants, each file once.
    fn visit<'a>(
        f: &'a FileDescriptorProto,
        files: &'a HashMap<String, FileDescriptorProto>,
        seen: &mut BTreeSet<String>,
        out: &mut Vec<FileDescriptorProto>,
    ) {
        if !seen.insert(f.name().to_string()) {
            return;
        }
        for dep in &f.dependency {
            if let Some(d) = files.get(dep) {
                visit(d, files, seen, out);
            }
        }
        out.push(f.clone());
    }
    let mut out = Vec::new();
    visit(root, files, &mut BTreeSet::new(), &mut out);
    Some(FileDescriptorSet { file: out }.encode_to_vec())
}

/// Nanoseconds since the epoch as a protobuf timestamp.
pub fn timestamp(ns: u64) -> Timestamp {
    Timestamp {
        seconds: (ns / 1_000_000_000) as i64,
        nanos: (ns % 1_000_000_000) as i32,
    }
}

/// A protobuf timestamp as nanoseconds since the epoch (0 for negative times).
pub fn timestamp_ns(t: &Timestamp) -> u64 {
    if t.seconds < 0 {
        return 0;
    }
    t.seconds as u64 * 1_000_000_000 + t.nanos.max(0) as u64
}

/// Days since 1970-01-01 of a proleptic Gregorian date (Howard Hinnant's days_from_civil).
fn days_from_civil(y: i64, m: u32, d: u32) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m as i64 + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d as i64 - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// An RFC 3339 date-time (`2024-01-01T00:00:00Z`, `2024-06-30T12:00:00.5+02:00`; `t` or a space
/// for `T`, `z` for `Z`) as nanoseconds since the Unix epoch. Err says what was expected; times
/// before 1970 or past 2554 (the u64 range of ns) are refused.
pub fn rfc3339_ns(s: &str) -> Result<u64, String> {
    let bad = || format!("{s:?}: expected an RFC 3339 time such as 2024-01-01T00:00:00Z");
    let b = s.trim().as_bytes();
    let num = |r: std::ops::Range<usize>| -> Result<u32, String> {
        let part = b.get(r).ok_or_else(bad)?;
        if part.iter().all(u8::is_ascii_digit) {
            Ok(part.iter().fold(0, |a, d| a * 10 + (d - b'0') as u32))
        } else {
            Err(bad())
        }
    };
    if b.len() < 20
        || b[4] != b'-'
        || b[7] != b'-'
        || !matches!(b[10], b'T' | b't' | b' ')
        || b[13] != b':'
        || b[16] != b':'
    {
        return Err(bad());
    }
    let (y, mo, d, h, mi, sec) = (
        num(0..4)?,
        num(5..7)?,
        num(8..10)?,
        num(11..13)?,
        num(14..16)?,
        num(17..19)?,
    );
    let leap = (y % 4 == 0 && y % 100 != 0) || y % 400 == 0;
    let days_in = [
        31,
        if leap { 29 } else { 28 },
        31,
        30,
        31,
        30,
        31,
        31,
        30,
        31,
        30,
        31,
    ];
    if !(1..=12).contains(&mo) || d == 0 || d > days_in[mo as usize - 1] || h > 23 || mi > 59 || sec > 60 {
        return Err(format!("{s:?}: no such date or time of day"));
    }
    let mut i = 19;
    let mut frac_ns = 0u64;
    if b.get(i) == Some(&b'.') {
        i += 1;
        let start = i;
        while b.get(i).is_some_and(u8::is_ascii_digit) {
            if i - start < 9 {
                frac_ns = frac_ns * 10 + (b[i] - b'0') as u64;
            }
            i += 1;
        }
        if i == start {
            return Err(bad());
        }
        frac_ns *= 10u64.pow(9u32.saturating_sub((i - start) as u32));
    }
    let offset_s: i64 = match b.get(i) {
        Some(b'Z' | b'z') if i + 1 == b.len() => 0,
        Some(&c @ (b'+' | b'-')) if i + 6 == b.len() && b[i + 3] == b':' => {
            let (oh, om) = (num(i + 1..i + 3)?, num(i + 4..i + 6)?);
            if oh > 23 || om > 59 {
                return Err(bad());
            }
            let o = (oh * 3600 + om * 60) as i64;
            if c == b'+' {
                o
            } else {
                -o
            }
        }
        _ => return Err(bad()),
    };
    // A leap second (:60) is the next second's start, as in POSIX time.
    let secs = days_from_civil(y as i64, mo, d) * 86_400 + (h * 3600 + mi * 60 + sec) as i64 - offset_s;
    u64::try_from(secs)
        .ok()
        .and_then(|s| s.checked_mul(1_000_000_000))
        .and_then(|n| n.checked_add(frac_ns))
        .ok_or_else(|| format!("{s:?}: outside the times a log can hold (1970 to 2554)"))
}

/// Nanoseconds since the Unix epoch as RFC 3339 in UTC (`2024-01-01T00:00:00Z`, with the fraction
/// of a second only when there is one).
pub fn rfc3339(ns: u64) -> String {
    let secs = (ns / 1_000_000_000) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // civil_from_days (Hinnant).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    let frac = ns % 1_000_000_000;
    let frac = if frac == 0 {
        String::new()
    } else {
        format!(".{frac:09}").trim_end_matches('0').to_string()
    };
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}{frac}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

impl vpd::RoadType {
    /// Index into MTUNet's 3-way road-type output (left, straight, right); `None` for unknown.
    pub fn class_index(self) -> Option<usize> {
        match self {
            vpd::RoadType::Left => Some(0),
            vpd::RoadType::Straight => Some(1),
            vpd::RoadType::Right => Some(2),
            vpd::RoadType::Unknown => None,
        }
    }

    /// The road type of a 3-way class index.
    pub fn from_class_index(i: usize) -> Self {
        match i {
            0 => vpd::RoadType::Left,
            1 => vpd::RoadType::Straight,
            2 => vpd::RoadType::Right,
            _ => vpd::RoadType::Unknown,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_schema_has_a_descriptor_that_names_it() {
        for name in ALL_SCHEMAS {
            let bytes = schema_descriptor(name).unwrap_or_else(|| panic!("{name}"));
            let set = FileDescriptorSet::decode(bytes.as_slice()).unwrap();
            let (pkg, msg) = name.rsplit_once('.').unwrap();
            let last = set.file.last().unwrap();
            assert_eq!(last.package(), pkg);
            assert!(last.message_type.iter().any(|m| m.name() == msg));
            // Imports resolved inside the set, so a generic reader can build the pool.
            let names: BTreeSet<_> = set.file.iter().map(|f| f.name().to_string()).collect();
            for f in &set.file {
                for d in &f.dependency {
                    assert!(names.contains(d), "{name}: {d} missing");
                }
            }
        }
        assert!(schema_descriptor("vpd.Nope").is_none());
    }

    #[test]
    fn timestamps_round_trip() {
        for ns in [0u64, 1, 999_999_999, 1_000_000_000, 1_700_000_000_123_456_789] {
            assert_eq!(timestamp_ns(&timestamp(ns)), ns);
        }
    }

    #[test]
    fn rfc3339_both_ways() {
        assert_eq!(rfc3339_ns("1970-01-01T00:00:00Z"), Ok(0));
        assert_eq!(rfc3339_ns("2024-01-01T00:00:00Z"), Ok(1_704_067_200_000_000_000));
        assert_eq!(
            rfc3339_ns("2024-01-01T01:00:00+01:00"),
            Ok(1_704_067_200_000_000_000)
        );
        assert_eq!(
            rfc3339_ns("2024-02-29 12:30:15.25z"),
            Ok(1_709_209_815_250_000_000)
        );
        assert_eq!(
            rfc3339_ns("2000-03-01T00:00:00.123456789123Z"),
            Ok(951_868_800_123_456_789)
        );
        for bad in [
            "2024-01-01",
            "2024-13-01T00:00:00Z",
            "2023-02-29T00:00:00Z",
            "1969-12-31T23:59:59Z",
            "2024-01-01T00:00:00",
            "9999-01-01T00:00:00Z",
            "2024-01-01T00:00:00.Z",
            "2024-01-01T00:00:00+1:00",
        ] {
            assert!(rfc3339_ns(bad).is_err(), "{bad}");
        }
        for ns in [
            0u64,
            1_704_067_200_000_000_000,
            1_709_209_815_250_000_000,
            951_868_800_123_456_789,
            u64::MAX / 1_000_000_000 * 1_000_000_000,
        ] {
            assert_eq!(rfc3339_ns(&rfc3339(ns)), Ok(ns), "{}", rfc3339(ns));
        }
        assert_eq!(rfc3339(1_704_067_200_500_000_000), "2024-01-01T00:00:00.5Z");
    }
}
