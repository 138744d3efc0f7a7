//! `vpd ingest --ros2` on ROS 2 bags in sqlite3 storage (`.db3`): the same messages as the same
//! bag in MCAP storage, with or without the definitions stored, and a clear error (naming the
//! file, no output left) for a file that is not such a bag.
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use vpd_log::{LogReader, ReadFilter};
use vpd_msgs::foxglove as fg;

#[path = "../../tests/fixtures/paths.rs"]
mod fixture_paths;

fn ingest(bag: &Path, out: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_vpd"))
        .args(["-q", "ingest", "--json", "--ros2"])
        .arg(bag)
        .arg("-o")
        .arg(out)
        .output()
        .unwrap()
}

fn mcap_bag() -> PathBuf {
    fixture_paths::fixtures().join("mcap/ros2-camera-radar-bag/lanes_bag.mcap")
}

/// rosbag2's tables: Humble's (no definitions stored) or, with `definitions`, Iron's and later.
fn create_tables(db: &rusqlite::Connection, definitions: bool) {
    let hash = if definitions {
        ", type_description_hash TEXT NOT NULL"
    } else {
        ""
    };
    db.execute_batch(&format!(
        "CREATE TABLE schema(schema_version INTEGER PRIMARY KEY, ros_distro TEXT NOT NULL);
         CREATE TABLE metadata(id INTEGER PRIMARY KEY, metadata_version INTEGER NOT NULL, metadata TEXT NOT NULL);
         CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL,
             serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL{hash});
         CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, timestamp INTEGER NOT NULL, data BLOB NOT NULL);
         CREATE INDEX timestamp_idx ON messages (timestamp ASC);"
    ))
    .unwrap();
    if definitions {
        db.execute_batch(
            "CREATE TABLE message_definitions(id INTEGER PRIMARY KEY, topic_type TEXT NOT NULL, encoding TEXT NOT NULL,
                 encoded_message_definition TEXT NOT NULL, type_description_hash TEXT NOT NULL);",
        )
        .unwrap();
    }
}

/// The MCAP bag's topics and CDR messages copied into a `.db3` (the rows stored in reverse, so
/// that the reader's timestamp order is what puts them right), plus `extra` messages.
fn db3_from_mcap(mcap: &Path, db3: &Path, definitions: bool, extra: &[(&str, &str, u64, Vec<u8>)]) {
    let db = rusqlite::Connection::open(db3).unwrap();
    create_tables(&db, definitions);
    let r = LogReader::open(mcap).unwrap();
    let mut topics: Vec<(String, String, Vec<u8>)> = Vec::new();
    let mut msgs: Vec<(usize, u64, Vec<u8>)> = Vec::new();
    r.for_each(&ReadFilter::default(), |m| {
        let s = m.channel.schema.as_ref().unwrap();
        let i = match topics.iter().position(|t| t.0 == m.channel.topic) {
            Some(i) => i,
            None => {
                topics.push((m.channel.topic.clone(), s.name.clone(), s.data.to_vec()));
                topics.len() - 1
            }
        };
        msgs.push((i, m.log_time, m.data.to_vec()));
        Ok(())
    })
    .unwrap();
    for (topic, ty, t, data) in extra {
        let i = match topics.iter().position(|x| x.0 == *topic) {
            Some(i) => i,
            None => {
                topics.push((topic.to_string(), ty.to_string(), Vec::new()));
                topics.len() - 1
            }
        };
        msgs.push((i, *t, data.clone()));
    }
    for (i, (name, ty, def)) in topics.iter().enumerate() {
        if definitions {
            db.execute(
                "INSERT INTO topics VALUES (?1, ?2, ?3, 'cdr', '', '')",
                rusqlite::params![i as i64 + 1, name, ty],
            )
            .unwrap();
            if !def.is_empty() {
                db.execute(
                    "INSERT INTO message_definitions (topic_type, encoding, encoded_message_definition, type_description_hash) VALUES (?1, 'ros2msg', ?2, '')",
                    rusqlite::params![ty, String::from_utf8_lossy(def)],
                )
                .unwrap();
            }
        } else {
            db.execute(
                "INSERT INTO topics VALUES (?1, ?2, ?3, 'cdr', '')",
                rusqlite::params![i as i64 + 1, name, ty],
            )
            .unwrap();
        }
    }
    // Row ids in write order, as rosbag2's; rows inserted last first.
    for (id, (i, t, data)) in msgs.iter().enumerate().rev() {
        db.execute(
            "INSERT INTO messages (id, topic_id, timestamp, data) VALUES (?1, ?2, ?3, ?4)",
            rusqlite::params![id as i64 + 1, *i as i64 + 1, *t as i64, data],
        )
        .unwrap();
    }
}

/// Every message of a log: (topic, log_time, size, sha256 of the data).
fn messages(log: &Path) -> Vec<(String, u64, usize, String)> {
    use sha2::Digest;
    let r = LogReader::open(log).unwrap();
    let mut v: Vec<_> = r
        .messages(&ReadFilter::default())
        .unwrap()
        .into_iter()
        .map(|m| {
            (
                m.topic().to_string(),
                m.log_time,
                m.data.len(),
                hex::encode(sha2::Sha256::digest(&m.data))[..16].to_string(),
            )
        })
        .collect();
    v.sort();
    v
}

/// A little-endian CDR writer (alignment counted from the end of the 4-byte encapsulation header).
struct Cdr(Vec<u8>);
impl Cdr {
    fn new() -> Cdr {
        Cdr(vec![0, 1, 0, 0])
    }
    fn align(&mut self, n: usize) {
        while !(self.0.len() - 4).is_multiple_of(n) {
            self.0.push(0);
        }
    }
    fn u32(&mut self, v: u32) {
        self.align(4);
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f64s(&mut self, v: &[f64]) {
        for x in v {
            self.align(8);
            self.0.extend_from_slice(&x.to_le_bytes());
        }
    }
    fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.0.extend_from_slice(s.as_bytes());
        self.0.push(0);
    }
}

/// A sensor_msgs/CameraInfo in CDR (the bag fixture has none).
fn camera_info() -> Vec<u8> {
    let mut c = Cdr::new();
    c.u32(1_700_000_000); // header.stamp.sec
    c.u32(25); // header.stamp.nanosec
    c.string("camera_front");
    c.u32(180); // height
    c.u32(320); // width
    c.string("plumb_bob");
    c.u32(5);
    c.f64s(&[0.1, -0.2, 0.0, 0.0, 0.01]);
    c.f64s(&[300.0, 0.0, 160.0, 0.0, 300.0, 90.0, 0.0, 0.0, 1.0]);
    c.f64s(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    c.f64s(&[300.0, 0.0, 160.0, 0.0, 0.0, 300.0, 90.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
    for v in [0, 0, 0, 0, 0, 0] {
        c.u32(v); // binning x, y; roi x, y, height, width
    }
    c.0.push(0); // roi.do_rectify
    c.0
}

#[test]
fn db3_bag_gives_the_messages_of_the_same_mcap_bag() {
    let d = tempfile::tempdir().unwrap();
    let from_mcap = d.path().join("from_mcap.mcap");
    let o = ingest(&mcap_bag(), &from_mcap);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let want = messages(&from_mcap);
    assert_eq!(want.len(), 18);
    let want_rep: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for definitions in [false, true] {
        // As a file, and as a bag folder (metadata.yaml beside it is not needed).
        let folder = d.path().join(format!("bag_{definitions}"));
        std::fs::create_dir(&folder).unwrap();
        let db3 = folder.join("bag_0.db3");
        db3_from_mcap(&mcap_bag(), &db3, definitions, &[]);
        let before = std::fs::read(&db3).unwrap();
        for input in [&db3, &folder] {
            let out = d.path().join(format!("from_db3_{definitions}.mcap"));
            let _ = std::fs::remove_file(&out);
            let o = ingest(input, &out);
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            assert_eq!(messages(&out), want, "definitions stored: {definitions}");
            let rep: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
            assert_eq!(rep["messages"], want_rep["messages"]);
            assert_eq!(rep["topic_map"], want_rep["topic_map"]);
            assert_eq!(rep["skipped_total"], 0, "{rep:#}");
        }
        // Read only: the input is unchanged and nothing was created beside it.
        assert_eq!(std::fs::read(&db3).unwrap(), before);
        assert_eq!(std::fs::read_dir(&folder).unwrap().count(), 1);
    }
}

#[test]
fn db3_camera_info_and_unknown_types_from_the_built_in_definitions() {
    let d = tempfile::tempdir().unwrap();
    let db3 = d.path().join("bag.db3");
    db3_from_mcap(
        &mcap_bag(),
        &db3,
        false,
        &[
            (
                "/camera/front/camera_info",
                "sensor_msgs/msg/CameraInfo",
                1_700_000_000_000_000_025,
                camera_info(),
            ),
            (
                "/chatter",
                "std_msgs/msg/String",
                1_700_000_000_000_000_030,
                vec![0, 1, 0, 0, 3, 0, 0, 0, b'h', b'i', 0],
            ),
        ],
    );
    let out = d.path().join("out.mcap");
    let o = ingest(&db3, &out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rep: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    // A type vpd does not ingest is skipped and named with its topic, as from an MCAP bag.
    assert_eq!(rep["skipped_total"], 1, "{rep:#}");
    let s = &rep["skipped"][0];
    assert_eq!(s["position"], "topic /chatter");
    assert!(
        s["detail"].as_str().unwrap().contains("std_msgs/msg/String"),
        "{s}"
    );
    let r = LogReader::open(&out).unwrap();
    let cal = r
        .read::<fg::CameraCalibration>("/camera/front/calibration", &ReadFilter::default())
        .unwrap();
    assert_eq!(cal.len(), 1);
    let (t, c) = &cal[0];
    assert_eq!(*t, 1_700_000_000_000_000_025);
    assert_eq!(
        (c.width, c.height, c.distortion_model.as_str()),
        (320, 180, "plumb_bob")
    );
    assert_eq!(c.frame_id, "camera_front");
    assert_eq!(c.d, vec![0.1, -0.2, 0.0, 0.0, 0.01]);
    assert_eq!(c.k[0], 300.0);
    assert_eq!(c.p[6], 90.0);
}

#[test]
fn bad_db3_files_are_named_errors_with_no_output() {
    let d = tempfile::tempdir().unwrap();
    let good = d.path().join("good.db3");
    db3_from_mcap(&mcap_bag(), &good, false, &[]);
    let bytes = std::fs::read(&good).unwrap();
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        (
            "text.db3",
            b"this is not a database at all, just some text\n".repeat(200),
            "not a readable SQLite file",
        ),
        ("empty.db3", Vec::new(), "without a `topics` table"),
        ("half.db3", bytes[..bytes.len() / 2].to_vec(), "truncated"),
        ("head.db3", bytes[..4096.min(bytes.len())].to_vec(), "truncated"),
    ];
    for (name, data, expect) in cases {
        let path = d.path().join(name);
        std::fs::write(&path, &data).unwrap();
        let out = d.path().join(format!("{name}.mcap"));
        let o = ingest(&path, &out);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{name}: {err}");
        assert!(
            err.contains(path.to_str().unwrap()),
            "{name}: names the file: {err}"
        );
        assert!(err.contains(expect), "{name}: {err}");
        assert!(!out.exists(), "{name}: no output");
        assert_eq!(std::fs::read(&path).unwrap(), data, "{name}: input unchanged");
    }
    // An SQLite file with a topics table and no messages table.
    let path = d.path().join("no_messages.db3");
    let db = rusqlite::Connection::open(&path).unwrap();
    db.execute_batch(
        "CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT, type TEXT, serialization_format TEXT)",
    )
    .unwrap();
    drop(db);
    let out = d.path().join("no_messages.mcap");
    let o = ingest(&path, &out);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("without a `messages` table") && err.contains("no_messages.db3"),
        "{err}"
    );
    assert!(!out.exists());
    // A message of a topic id the topics table lacks.
    let path = d.path().join("orphan.db3");
    std::fs::copy(&good, &path).unwrap();
    let db = rusqlite::Connection::open(&path).unwrap();
    db.execute(
        "INSERT INTO messages (topic_id, timestamp, data) VALUES (99, 5, x'00')",
        [],
    )
    .unwrap();
    drop(db);
    let o = ingest(&path, &out);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("topic_id 99") && err.contains("orphan.db3"), "{err}");
    assert!(!out.exists());
}

/// rosbag2's own sqlite3 test bag (Rolling, with message_definitions): nothing vpd ingests, each
/// topic named as skipped.
#[test]
fn rosbag2_db3_test_bag() {
    let Some(ext) = fixture_paths::external("rosbag2 sqlite3 bag") else {
        return;
    };
    let bag = ext.join("mcap/rosbag2/rosbag2_cpp/test/rosbag2_cpp/bags/topics_and_services.db3");
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("out.mcap");
    let o = ingest(&bag, &out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rep: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(rep["skipped_total"], 13, "{rep:#}");
    let skipped: Vec<&str> = rep["skipped"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["position"].as_str().unwrap())
        .collect();
    assert!(skipped.contains(&"topic /parameter_events"), "{skipped:?}");
}
