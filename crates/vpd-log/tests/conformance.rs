//! The reader on the foxglove/mcap conformance corpus: every variant of TenMessages (chunked or
//! not, with or without indexes, statistics and summary) yields the same ten messages, through the
//! indexes when the file has them and by a linear scan when it does not. The committed fixtures
//! hold a dozen of the layouts; the external corpus, when present, all of them.
use std::path::Path;
use vpd_log::{LogReader, ReadFilter};

#[path = "../../../tests/fixtures/paths.rs"]
mod fixture_paths;

#[test]
fn ten_messages_in_every_layout() {
    let rel = "mcap/conformance/TenMessages";
    ten_messages_in(&fixture_paths::fixtures().join(rel), 12);
    if let Some(ext) = fixture_paths::external("TenMessages conformance corpus") {
        ten_messages_in(&ext.join(rel), 100);
    }
}

fn ten_messages_in(dir: &Path, at_least: usize) {
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    files.sort();
    assert!(
        files.len() >= at_least,
        "{}: {} files",
        dir.display(),
        files.len()
    );
    let (mut indexed, mut linear) = (0, 0);
    let mut reference: Option<Vec<(u64, Vec<u8>)>> = None;
    for f in &files {
        let r = LogReader::open(f).unwrap_or_else(|e| panic!("{e}"));
        if r.is_indexed() {
            indexed += 1;
        } else {
            linear += 1;
        }
        let mut msgs: Vec<(u64, Vec<u8>)> = r
            .messages(&ReadFilter::default())
            .unwrap()
            .into_iter()
            .map(|m| (m.log_time, m.data))
            .collect();
        if r.is_indexed() {
            assert!(
                msgs.windows(2).all(|w| w[0].0 <= w[1].0),
                "indexed reads come in log-time order: {}",
                f.display()
            );
        }
        // A linear scan yields file order, which these files do not keep sorted.
        msgs.sort();
        assert_eq!(msgs.len(), 10, "{}", f.display());
        match &reference {
            None => reference = Some(msgs),
            Some(want) => assert_eq!(&msgs, want, "{}", f.display()),
        }
        // A time window through whichever path applies.
        let first = reference.as_ref().unwrap()[0].0;
        let some = r
            .messages(&ReadFilter::default().between(Some(first + 1), None))
            .unwrap();
        assert!(some.len() < 10, "{}", f.display());
    }
    assert!(
        indexed > 0 && linear > 0,
        "{}: both read paths exercised ({indexed} indexed, {linear} linear)",
        dir.display()
    );
}
