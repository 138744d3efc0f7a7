//! The log tools on the binary (issue 17): exit codes of doctor and recover, a truncation sweep of
//! a synthetic log through `vpd recover`, `vpd cat` lines, and outputs that never replace an input.
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use vpd_log::{LogReader, ReadFilter};

fn vpd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_vpd"))
}

fn run(args: &[&str]) -> Output {
    vpd().args(args).output().unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn synth(dir: &Path, name: &str, seconds: &str) -> PathBuf {
    let p = dir.join(name);
    let o = run(&["-q", "synth", "--duration", seconds, "-o", s(&p)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    p
}

fn messages(p: &Path) -> Vec<(String, u64, Vec<u8>)> {
    let mut v: Vec<_> = LogReader::open(p)
        .unwrap()
        .messages(&ReadFilter::default())
        .unwrap()
        .into_iter()
        .map(|m| (m.topic().to_string(), m.log_time, m.data))
        .collect();
    v.sort();
    v
}

/// The Footer record (opcode, length, 20 bytes) and the closing magic (8 bytes).
const FOOTER_AND_MAGIC: usize = 1 + 8 + 20 + 8;

#[test]
fn recover_keeps_what_a_truncation_left_and_says_what_was_lost() {
    let d = tempfile::tempdir().unwrap();
    let log = synth(d.path(), "s.mcap", "1");
    let bytes = std::fs::read(&log).unwrap();
    let all = messages(&log);
    let cut = d.path().join("cut.mcap");
    let out = d.path().join("out.mcap");
    let mut last = 0;
    for n in (0..bytes.len()).step_by(bytes.len() / 17).chain([bytes.len()]) {
        std::fs::write(&cut, &bytes[..n]).unwrap();
        let o = run(&["recover", s(&cut), "-o", s(&out), "--force", "--json"]);
        let code = o.status.code();
        let r: serde_json::Value = serde_json::from_slice(&o.stdout)
            .unwrap_or_else(|e| panic!("cut at {n}: {e}: {}", String::from_utf8_lossy(&o.stderr)));
        let got = messages(&out);
        assert_eq!(got.len() as u64, r["messages"].as_u64().unwrap());
        assert!(got.iter().all(|m| all.binary_search(m).is_ok()), "cut at {n}");
        assert!(got.len() >= last, "cut at {n}: fewer messages than a shorter cut");
        last = got.len();
        if n == bytes.len() {
            assert_eq!(code, Some(0));
            assert_eq!(got, all);
        } else if n + FOOTER_AND_MAGIC >= bytes.len() {
            // Cut inside the Footer record or the closing magic: every record before it was read.
            assert!(matches!(code, Some(0 | 3)), "cut at {n}");
            assert_eq!(got, all, "cut at {n}");
        } else {
            assert_eq!(code, Some(3), "cut at {n}: something was lost");
            assert!(r["bytes_unreadable"].as_u64().unwrap() > 0 || n < 9);
            assert!(!r["losses"].as_array().unwrap().is_empty());
        }
        // The recovered file is clean of errors.
        let o = run(&["doctor", s(&out)]);
        assert!(
            matches!(o.status.code(), Some(0 | 4)),
            "{}",
            String::from_utf8_lossy(&o.stdout)
        );
    }
}

#[test]
fn doctor_exit_codes() {
    let d = tempfile::tempdir().unwrap();
    let log = synth(d.path(), "s.mcap", "1");
    // A filtered copy is written in log-time order: clean.
    let sorted = d.path().join("sorted.mcap");
    assert!(run(&["filter", s(&log), "-o", s(&sorted)]).status.success());
    assert_eq!(run(&["doctor", s(&sorted)]).status.code(), Some(0));
    let bytes = std::fs::read(&log).unwrap();
    let cut = d.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let o = run(&["doctor", "--json", s(&cut)]);
    assert_eq!(o.status.code(), Some(3));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(!j["errors"].as_array().unwrap().is_empty());
    assert_eq!(
        run(&["doctor", s(&d.path().join("missing.mcap"))]).status.code(),
        Some(1)
    );
    assert_eq!(run(&["doctor"]).status.code(), Some(2));
    // Several files: errors win over clean.
    assert_eq!(run(&["doctor", s(&sorted), s(&cut)]).status.code(), Some(3));
}

#[test]
fn cat_prints_one_decoded_line_per_message() {
    let d = tempfile::tempdir().unwrap();
    let log = synth(d.path(), "s.mcap", "1");
    let o = run(&[
        "cat",
        s(&log),
        "--topic",
        "/ego/state",
        "--topic",
        "/camera/front",
        "--start",
        "0.5",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lines: Vec<serde_json::Value> = String::from_utf8(o.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 20);
    let ego = lines.iter().find(|l| l["topic"] == "/ego/state").unwrap();
    assert!(ego["message"]["speed_mps"].as_f64().unwrap() > 0.0);
    let t0 = vpd_log::copy::first_log_time(&log).unwrap().unwrap();
    assert!(ego["log_time"].as_u64().unwrap() >= t0 + 500_000_000);
    let cam = lines.iter().find(|l| l["topic"] == "/camera/front").unwrap();
    assert!(cam["message"]["data"]["bytes"].as_u64().unwrap() > 100, "{cam}");
    let o = run(&[
        "cat",
        s(&log),
        "--topic",
        "/camera/front",
        "--bytes",
        "base64",
        "--end",
        "0.01",
    ]);
    let line: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(
        line["message"]["data"].as_str().unwrap().starts_with("/9j/"),
        "a JPEG in base64"
    );
    assert_eq!(run(&["cat", s(&log), "--start", "soon"]).status.code(), Some(2));
}

#[test]
fn log_tools_never_write_over_an_input() {
    let d = tempfile::tempdir().unwrap();
    let a = synth(d.path(), "a.mcap", "1");
    let b = synth(d.path(), "b.mcap", "1");
    let before = std::fs::read(&a).unwrap();
    for args in [
        vec!["recover", s(&a), "-o", s(&a), "--force"],
        vec!["filter", s(&a), "-o", s(&a), "--force"],
        vec!["merge", s(&b), s(&a), "-o", s(&a), "--force"],
    ] {
        let o = run(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}");
        assert!(String::from_utf8_lossy(&o.stderr).contains("never writes over an input"));
    }
    // An existing output needs --force.
    let o = run(&["merge", s(&a), s(&a), "-o", s(&b)]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--force"));
    assert_eq!(std::fs::read(&a).unwrap(), before);
    let out = d.path().join("m.mcap");
    assert!(run(&["merge", s(&a), s(&b), "-o", s(&out)]).status.success());
    assert_eq!(messages(&out).len(), messages(&a).len() * 2);
}
