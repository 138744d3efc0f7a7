//! `vpd export` (issue 21) on the binary: every topic of a `vpd synth` log into Parquet with the
//! values the log holds; several logs Hive-partitioned; outputs that appear whole or not at all;
//! bad input named with its file and position; any MCAP file of the fixtures (and the external
//! corpus) exported or refused with an error, never a crash.
use arrow_array::cast::AsArray;
use arrow_array::types::{Float64Type, TimestampNanosecondType};
use arrow_array::RecordBatch;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use vpd_log::{LogReader, LogWriter, ReadFilter};
use vpd_msgs::topics;
use vpd_msgs::vpd::EgoState;

#[path = "../../tests/fixtures/paths.rs"]
mod fixture_paths;

fn vpd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_vpd"))
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn ok(o: Output) -> Output {
    assert!(
        o.status.success(),
        "vpd failed ({:?}): {}",
        o.status.code(),
        stderr(&o)
    );
    o
}

fn export(logs: &[&Path], out: &Path, extra: &[&str]) -> Output {
    vpd()
        .args(["-q", "export"])
        .args(logs)
        .arg("-o")
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

fn small_log(dir: &Path, name: &str) -> PathBuf {
    let p = dir.join(name);
    ok(vpd()
        .args(["-q", "synth", "--track", "track-b", "--duration", "1", "-o"])
        .arg(&p)
        .output()
        .unwrap());
    p
}

fn read(path: &Path) -> RecordBatch {
    let f = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let r = ParquetRecordBatchReaderBuilder::try_new(f)
        .unwrap()
        .build()
        .unwrap();
    let mut batches: Vec<RecordBatch> = r.map(Result::unwrap).collect();
    assert_eq!(
        batches.len(),
        1,
        "{}: one batch for a small table",
        path.display()
    );
    batches.remove(0)
}

/// Names in `dir` (sorted), temporary files included.
fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

#[test]
fn every_topic_of_a_synthetic_log_with_its_values() {
    let d = tempfile::tempdir().unwrap();
    let log = small_log(d.path(), "run.mcap");
    let out = d.path().join("tables");
    let o = ok(export(&[&log], &out, &["--json"]));
    let s: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let reader = LogReader::open(&log).unwrap();
    let all = reader.topics().unwrap();
    assert_eq!(s["topics"].as_array().unwrap().len(), all.len());
    for t in s["topics"].as_array().unwrap() {
        let topic = t["topic"].as_str().unwrap();
        let file = out.join(t["path"].as_str().unwrap());
        let b = read(&file);
        assert_eq!(b.num_rows() as u64, reader.count(topic).unwrap(), "{topic}");
        assert_eq!(t["rows"].as_u64(), Some(reader.count(topic).unwrap()));
    }
    assert_eq!(
        names(&out),
        [
            "camera.front.calibration.parquet",
            "camera.front.parquet",
            "ego.state.parquet",
            "ground_truth.boxes.parquet",
            "ground_truth.lane_mask.parquet",
            "ground_truth.state.parquet",
            "radar.front.parquet",
            "tf.parquet"
        ]
    );
    // The values are the log's.
    let ego = reader
        .read::<EgoState>(topics::EGO_STATE, &ReadFilter::default())
        .unwrap();
    let b = read(&out.join("ego.state.parquet"));
    let speed = b
        .column_by_name("speed_mps")
        .unwrap()
        .as_primitive::<Float64Type>();
    let t = b
        .column_by_name("log_time")
        .unwrap()
        .as_primitive::<TimestampNanosecondType>();
    for (i, (log_time, m)) in ego.iter().enumerate() {
        assert_eq!(speed.value(i), m.speed_mps);
        assert_eq!(t.value(i) as u64, *log_time);
    }
    assert_eq!(
        b.column_by_name("log").unwrap().as_string::<i32>().value(0),
        "run"
    );
    assert!(b.column_by_name("data").is_none());
    assert_eq!(
        names(d.path()),
        ["run.mcap", "tables"],
        "no temporary folder left"
    );
}

#[test]
fn several_logs_are_hive_partitioned() {
    let d = tempfile::tempdir().unwrap();
    let a = small_log(d.path(), "a.mcap");
    let b = d.path().join("b.mcap");
    std::fs::copy(&a, &b).unwrap();
    let out = d.path().join("hive");
    ok(export(
        &[&a, &b],
        &out,
        &["--topic", "/ego/state", "--topic", "/radar/front"],
    ));
    assert_eq!(names(&out), ["topic=ego.state", "topic=radar.front"]);
    assert_eq!(names(&out.join("topic=ego.state")), ["log=a", "log=b"]);
    let part = read(&out.join("topic=ego.state/log=b/part.parquet"));
    assert_eq!(part.num_rows(), 20);
    assert_eq!(
        part.column_by_name("log").unwrap().as_string::<i32>().value(0),
        "b"
    );
    // Two logs of one name would share a partition: refused.
    let sub = d.path().join("sub");
    std::fs::create_dir(&sub).unwrap();
    let a2 = sub.join("a.mcap");
    std::fs::copy(&a, &a2).unwrap();
    let o = export(&[&a, &a2], &d.path().join("x"), &[]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("both named \"a\""), "{}", stderr(&o));
}

#[test]
fn outputs_need_force_and_never_hold_an_input() {
    let d = tempfile::tempdir().unwrap();
    let log = small_log(d.path(), "run.mcap");
    let out = d.path().join("t");
    ok(export(&[&log], &out, &["--topic", "/ego/state"]));
    std::fs::write(out.join("stale.txt"), b"x").unwrap();
    let o = export(&[&log], &out, &["--topic", "/ego/state"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--force"), "{}", stderr(&o));
    ok(export(&[&log], &out, &["--topic", "/tf", "--force"]));
    assert_eq!(names(&out), ["tf.parquet"], "--force replaces the folder");
    // An input inside the folder that --force would replace.
    let inner = out.join("in.mcap");
    std::fs::copy(&log, &inner).unwrap();
    let o = export(&[&inner], &out, &["--force"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("lies in the output folder"), "{}", stderr(&o));
    assert!(inner.is_file());
    // An unknown topic names the topics there are; nothing is written.
    let o = export(&[&log], &d.path().join("u"), &["--topic", "/nope"]);
    assert_eq!(o.status.code(), Some(2));
    let e = stderr(&o);
    assert!(e.contains("/nope") && e.contains("/ego/state"), "{e}");
    let o = export(
        &[&log],
        &d.path().join("u"),
        &["--start-ns", "5", "--end-ns", "5"],
    );
    assert_eq!(o.status.code(), Some(2));
    assert_eq!(names(d.path()), ["run.mcap", "t"]);
}

#[test]
fn a_message_that_does_not_decode_is_named_and_leaves_nothing() {
    let d = tempfile::tempdir().unwrap();
    let log = d.path().join("bad.mcap");
    let mut w = LogWriter::create(&log).unwrap();
    let ch = w.channel::<EgoState>(topics::EGO_STATE).unwrap();
    w.write_to(ch, 10, &EgoState::default()).unwrap();
    // Field 2 as length-delimited, its length past the message's end.
    w.write_raw(ch, 20, 20, &[0x12, 0xff, 0x01, 0]).unwrap();
    w.finish().unwrap();
    let o = export(&[&log], &d.path().join("out"), &[]);
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    for w in [
        &log.display().to_string(),
        "message 1 on /ego/state at log_time 20",
        "expected a vpd.EgoState",
    ] {
        assert!(e.contains(w), "{w:?} not in {e}");
    }
    assert_eq!(names(d.path()), ["bad.mcap"], "no output and no temporary folder");
}

/// Every MCAP file of the fixtures (and of the external corpus when present) either exports or
/// fails with an error naming it (exit 1 or 2), and leaves no partial output.
#[test]
fn any_mcap_file_exports_or_is_refused_cleanly() {
    let mut roots = vec![fixture_paths::fixtures().join("mcap")];
    roots.extend(fixture_paths::external("vpd export over every MCAP file").map(|e| e.join("mcap")));
    let d = tempfile::tempdir().unwrap();
    let mut files = Vec::new();
    for r in roots {
        let mut stack = vec![r];
        while let Some(dir) = stack.pop() {
            for e in std::fs::read_dir(&dir).unwrap().flatten() {
                let p = e.path();
                if p.is_dir() {
                    stack.push(p);
                } else if p.extension().is_some_and(|x| x == "mcap") {
                    files.push(p);
                }
            }
        }
    }
    assert!(files.len() >= 10, "{files:?}");
    let mut exported = 0;
    for (i, f) in files.iter().enumerate() {
        let out = d.path().join(format!("o{i}"));
        let o = export(&[f], &out, &[]);
        match o.status.code() {
            Some(0) => exported += 1,
            Some(1 | 2) => {
                let e = stderr(&o);
                assert!(
                    e.starts_with("error: ") && e.contains(&*f.to_string_lossy()),
                    "{}: {e}",
                    f.display()
                );
                assert!(!out.exists(), "{}: output left after an error", f.display());
            }
            c => panic!("{}: exit {c:?}: {}", f.display(), stderr(&o)),
        }
    }
    let left: Vec<String> = names(d.path())
        .into_iter()
        .filter(|n| n.starts_with('.'))
        .collect();
    assert!(left.is_empty(), "temporary folders left: {left:?}");
    eprintln!("{exported} of {} MCAP files exported", files.len());
}

/// `--start/--end` are the flags (and the parser) of `vpd cat` and `vpd filter`: seconds from the
/// log's first message or log times in ns; `--start-ns/--end-ns` still work.
#[test]
fn export_takes_the_time_range_of_the_log_tools() {
    let d = tempfile::tempdir().unwrap();
    let log = small_log(d.path(), "run.mcap");
    let t0 = vpd_log::copy::first_log_time(&log).unwrap().unwrap();
    let ns = format!("{}ns", t0 + 700_000_000);
    let start_ns = (t0 + 200_000_000).to_string();
    for (name, extra) in [
        ("secs", vec!["--start", "0.2", "--end", "0.7"]),
        ("ns", vec!["--start-ns", &start_ns, "--end", &ns]),
    ] {
        let out = d.path().join(name);
        ok(export(
            &[&log],
            &out,
            &[&["--topic", topics::EGO_STATE][..], &extra[..]].concat(),
        ));
        let b = read(&out.join("ego.state.parquet"));
        assert_eq!(b.num_rows(), 10, "{name}");
        let t = b
            .column_by_name("log_time")
            .unwrap()
            .as_primitive::<TimestampNanosecondType>();
        assert_eq!(t.value(0) as u64, t0 + 200_000_000, "{name}");
    }
    let o = export(&[&log], &d.path().join("x"), &["--start", "1", "--end", "0.5"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
}
