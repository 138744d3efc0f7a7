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
}
