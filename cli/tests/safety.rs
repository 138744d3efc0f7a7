//! Outputs that never destroy an input (issue 17), on the binary: an output that is one of the
//! command's inputs (the same path, or a hard link to it) is a usage error (exit 2) that leaves the
//! input's bytes as they were; an existing output is overwritten only with --force. Also: a missing
//! input says its OS error once, `vpd completions`, and a closed pipe on stdout.
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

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

/// Asserts `o` is a usage error (exit 2) whose message holds every one of `words`.
fn refused(o: &Output, words: &[&str]) {
    let e = stderr(o);
    assert_eq!(o.status.code(), Some(2), "expected a usage error: {e}");
    for w in words {
        assert!(e.contains(w), "{w:?} not in: {e}");
    }
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

/// A 1 s synthetic log (20 frames).
fn small_log(dir: &Path, name: &str) -> PathBuf {
    let p = dir.join(name);
    ok(vpd()
        .args(["-q", "synth", "--track", "track-b", "--duration", "1", "-o"])
        .arg(&p)
        .output()
        .unwrap());
    p
}

fn tiny_model(dir: &Path) -> PathBuf {
    // A copy: a broken check must not reach the fixture.
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("../crates/vpd-perception/tests/fixtures/tiny.onnx");
    let p = dir.join("tiny.onnx");
    std::fs::copy(src, &p).unwrap();
    p
}

#[test]
fn infer_never_writes_over_its_input_or_model() {
    let d = tempfile::tempdir().unwrap();
    let log = small_log(d.path(), "in.mcap");
    let model = tiny_model(d.path());
    let (log_bytes, model_bytes) = (std::fs::read(&log).unwrap(), std::fs::read(&model).unwrap());
    let infer = |out: &Path, extra: &[&str]| {
        vpd()
            .args(["-q", "infer"])
            .arg(&log)
            .arg("--model")
            .arg(&model)
            .arg("-o")
            .arg(out)
            .args(extra)
            .output()
            .unwrap()
    };
    // The input itself, another spelling of it, a hard link to it, the model; --force changes nothing.
    refused(
        &infer(&log, &["--force"]),
        &[&s(&log), "never writes over an input"],
    );
    refused(&infer(&d.path().join(".").join("in.mcap"), &[]), &["in.mcap"]);
    let link = d.path().join("link.mcap");
    std::fs::hard_link(&log, &link).unwrap();
    refused(&infer(&link, &["--force"]), &[&s(&link), &s(&log)]);
    refused(&infer(&model, &["--force"]), &[&s(&model)]);
    assert_eq!(std::fs::read(&log).unwrap(), log_bytes, "the input is untouched");
    assert_eq!(
        std::fs::read(&model).unwrap(),
        model_bytes,
        "the model is untouched"
    );

    // An existing output: refused without --force, replaced with it.
    let out = d.path().join("out.mcap");
    std::fs::write(&out, b"an earlier output").unwrap();
    refused(&infer(&out, &[]), &[&s(&out), "--force to overwrite"]);
    assert_eq!(std::fs::read(&out).unwrap(), b"an earlier output");
    ok(infer(&out, &["--force"]));
    let r = vpd_log::LogReader::open(&out).unwrap();
    assert_eq!(r.count(vpd_msgs::topics::PERCEPTION_LANES).unwrap(), 20);
    assert_eq!(std::fs::read(&log).unwrap(), log_bytes);
}

#[test]
fn open_loop_replay_never_writes_over_its_log_or_reference() {
    let d = tempfile::tempdir().unwrap();
    let log = small_log(d.path(), "in.mcap");
    let bytes = std::fs::read(&log).unwrap();
    let replay = |out: &Path, extra: &[&str]| {
        vpd()
            .args(["-q", "replay"])
            .arg(&log)
            .args(["--controller", "cilqr", "-o"])
            .arg(out)
            .args(extra)
            .output()
            .unwrap()
    };
    refused(
        &replay(&log, &["--force"]),
        &[&s(&log), "never writes over an input"],
    );
    let link = d.path().join("link.mcap");
    std::fs::hard_link(&log, &link).unwrap();
    refused(&replay(&link, &["--force"]), &[&s(&link), &s(&log)]);
    assert_eq!(std::fs::read(&log).unwrap(), bytes);

    let out = d.path().join("run.parquet");
    ok(replay(&out, &[]));
    let first = std::fs::read(&out).unwrap();
    refused(&replay(&out, &[]), &[&s(&out), "--force to overwrite"]);
    assert_eq!(std::fs::read(&out).unwrap(), first, "the output is untouched");
    // The --against reference is an input too: written first, it would compare with itself.
    refused(
        &replay(&out, &["--against", &s(&out), "--force"]),
        &[&s(&out), "never writes over an input"],
    );
    assert_eq!(std::fs::read(&out).unwrap(), first);
    ok(replay(&out, &["--force"]));
    assert!(vpd_replay::metrics::read_metrics(&out).unwrap().rows.len() >= 20);
    assert_eq!(std::fs::read(&log).unwrap(), bytes);
}

#[test]
fn closed_loop_outputs_are_distinct_and_kept_without_force() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("run.parquet");
    let closed = |extra: &[&str]| {
        vpd()
            .args(["-q", "replay", "--mode", "closed", "--distance", "20", "-o"])
            .arg(&out)
            .args(extra)
            .output()
            .unwrap()
    };
    refused(&closed(&["--record", &s(&out)]), &["same file"]);
    assert!(!out.exists());
    let rec = d.path().join("rec.mcap");
    std::fs::write(&rec, b"an earlier recording").unwrap();
    refused(
        &closed(&["--record", &s(&rec)]),
        &[&s(&rec), "--force to overwrite"],
    );
    assert_eq!(std::fs::read(&rec).unwrap(), b"an earlier recording");
    assert!(!out.exists(), "nothing written when an output is refused");
    ok(closed(&["--record", &s(&rec), "--force"]));
    assert!(vpd_log::LogReader::open(&rec).is_ok() && out.exists());
}

#[test]
fn synth_never_writes_over_its_track_or_an_existing_log() {
    let d = tempfile::tempdir().unwrap();
    let track = d.path().join("mini-track.xml");
    std::fs::copy(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../crates/vpd-sim/tests/fixtures/mini-track.xml"),
        &track,
    )
    .unwrap();
    let xml = std::fs::read(&track).unwrap();
    let synth = |out: &Path, extra: &[&str]| {
        vpd()
            .args(["-q", "synth", "--duration", "1", "--size", "64x64", "-o"])
            .arg(out)
            .args(extra)
            .output()
            .unwrap()
    };
    let spec = format!("--track=torcs:{}", s(&track));
    refused(&synth(&track, &[&spec, "--force"]), &[&s(&track)]);
    assert_eq!(std::fs::read(&track).unwrap(), xml);

    let out = d.path().join("a.mcap");
    std::fs::write(&out, b"an earlier log").unwrap();
    refused(&synth(&out, &[]), &[&s(&out), "--force to overwrite"]);
    assert_eq!(std::fs::read(&out).unwrap(), b"an earlier log");
    ok(synth(&out, &["--force"]));
    assert!(std::fs::read(&out).unwrap().starts_with(b"\x89MCAP"));
}

#[test]
fn report_never_writes_over_its_runs() {
    let d = tempfile::tempdir().unwrap();
    let run = d.path().join("run.parquet");
    ok(vpd()
        .args(["-q", "replay", "--mode", "closed", "--distance", "20", "-o"])
        .arg(&run)
        .output()
        .unwrap());
    let bytes = std::fs::read(&run).unwrap();
    let report = |extra: &[&str]| {
        vpd()
            .args(["-q", "report"])
            .arg(&run)
            .args(extra)
            .output()
            .unwrap()
    };
    refused(
        &report(&["-o", &s(&run), "--force"]),
        &[&s(&run), "never writes over an input"],
    );
    assert_eq!(std::fs::read(&run).unwrap(), bytes);

    let md = d.path().join("report.md");
    std::fs::write(&md, b"an earlier report").unwrap();
    refused(&report(&["-o", &s(&md)]), &[&s(&md), "--force to overwrite"]);
    assert_eq!(std::fs::read(&md).unwrap(), b"an earlier report");
    let o = ok(report(&["-o", &s(&md), "--force"]));
    assert_eq!(
        std::fs::read(&md).unwrap(),
        o.stdout[..o.stdout.len() - 1].to_vec()
    );

    // Figures: a folder that holds a figure of the same name needs --force.
    let figs = d.path().join("figs");
    ok(report(&["--figures", &s(&figs)]));
    let png: Vec<_> = std::fs::read_dir(&figs)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(png.len(), 1);
    refused(
        &report(&["--figures", &s(&figs)]),
        &[&s(&png[0]), "--force to overwrite"],
    );
    ok(report(&["--figures", &s(&figs), "--force"]));
    assert_eq!(std::fs::read(&run).unwrap(), bytes);
}

#[test]
fn dataset_export_refuses_a_folder_that_holds_its_logs() {
    let d = tempfile::tempdir().unwrap();
    let logs = d.path().join("logs");
    std::fs::create_dir(&logs).unwrap();
    let a = small_log(&logs, "a.mcap");
    let bytes = std::fs::read(&a).unwrap();
    // --force would replace the folder, and the log in it with it.
    let o = vpd()
        .args(["-q", "dataset", "export"])
        .arg(&a)
        .arg("--out")
        .arg(&logs)
        .arg("--force")
        .output()
        .unwrap();
    refused(&o, &[&s(&a), "lies in the output folder"]);
    assert_eq!(std::fs::read(&a).unwrap(), bytes);
    // An existing folder (even an empty one) is replaced only with --force, as before.
    let ds = d.path().join("ds");
    std::fs::create_dir(&ds).unwrap();
    let o = vpd()
        .args(["-q", "dataset", "export"])
        .arg(&a)
        .arg("--out")
        .arg(&ds)
        .output()
        .unwrap();
    refused(&o, &[&s(&ds), "--force to overwrite"]);
}

#[test]
fn a_missing_input_says_its_error_once() {
    let d = tempfile::tempdir().unwrap();
    let missing = d.path().join("no-such-log.mcap");
    let o = vpd()
        .args(["-q", "replay"])
        .arg(&missing)
        .arg("-o")
        .arg(d.path().join("x.parquet"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(e.contains(&s(&missing)), "{e}");
    assert_eq!(e.matches("os error 2").count(), 1, "{e}");
}

#[test]
fn completions_are_printed_for_bash_zsh_and_fish() {
    let o = ok(vpd().args(["completions", "bash"]).output().unwrap());
    let script = String::from_utf8(o.stdout).unwrap();
    assert!(script.contains("replay") && script.contains("infer"), "{script}");
    assert!(script.contains("complete -F _vpd"), "a bash completion function");
    for shell in ["zsh", "fish"] {
        let o = ok(vpd().args(["completions", shell]).output().unwrap());
        assert!(String::from_utf8_lossy(&o.stdout).contains("sweep"), "{shell}");
    }
    let o = vpd().args(["completions", "tcsh"]).output().unwrap();
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn a_closed_pipe_ends_the_command_quietly() {
    // `vpd replay ... --json | true`: the reader is gone before the summary is printed. Like any
    // Unix tool, vpd then ends by SIGPIPE, without a panic message, and its output is complete.
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("run.parquet");
    let mut child = vpd()
        .args([
            "-q",
            "replay",
            "--mode",
            "closed",
            "--distance",
            "200",
            "--json",
            "-o",
        ])
        .arg(&out)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    let e = stderr(&o);
    assert!(!e.contains("panicked"), "{e}");
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        // 13: SIGPIPE on Linux and the BSDs.
        assert_eq!(o.status.signal(), Some(13), "{:?}: {e}", o.status);
    }
    assert!(std::fs::read(&out).unwrap().starts_with(b"PAR1"));
}
