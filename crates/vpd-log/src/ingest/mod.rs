//! Ingest adapters: camera image folders, radar CSV, camera calibration JSON and ROS 2 bags
//! (MCAP or sqlite3 storage, CDR) into a vpd log.
//!
//! Bad items are skipped and counted with their reason and position, or, with `strict`, the first
//! one fails the whole ingest. Either way the output is written atomically: a failed ingest leaves
//! no file behind.

pub mod cdr;
mod files;
mod ros2;
pub mod ros2msg;
mod sqlite;

pub use files::{camera_calibration, camera_mount, CalibrationFile, ImageFolder, RadarCsv, MAX_CSV_LINE};
pub use ros2::ingest_ros2;

use crate::{Error, LogWriter, Result};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Why an input item was not written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SkipReason {
    UnreadableImage,
    ImageSizeMismatch,
    NonMonotonicTimestamp,
    DuplicateTimestamp,
    MissingTimestamp,
    BadRadarValue,
    BadCsvRow,
    UnknownType,
    UndecodableMessage,
}

impl SkipReason {
    pub fn describe(self) -> &'static str {
        match self {
            SkipReason::UnreadableImage => "unreadable image",
            SkipReason::ImageSizeMismatch => "image size differs from the first frame",
            SkipReason::NonMonotonicTimestamp => "timestamp goes backwards",
            SkipReason::DuplicateTimestamp => "duplicate timestamp",
            SkipReason::MissingTimestamp => "no timestamp",
            SkipReason::BadRadarValue => "NaN, infinite or negative radar value",
            SkipReason::BadCsvRow => "unparsable CSV row",
            SkipReason::UnknownType => "message type vpd does not ingest",
            SkipReason::UndecodableMessage => "message does not decode",
        }
    }
}

/// One skipped item: where it was and why.
#[derive(Debug, Clone, Serialize)]
pub struct Skipped {
    pub source: PathBuf,
    /// Position in the source: `line 12`, `frame 000042.png`, `message 7 on /topic`.
    pub position: String,
    pub reason: SkipReason,
    pub detail: String,
}

/// What an ingest wrote and skipped.
#[derive(Debug, Clone, Default, Serialize)]
pub struct IngestReport {
    pub output: PathBuf,
    pub messages: BTreeMap<String, u64>,
    /// The first [`MAX_LISTED_SKIPS`] skipped items (all are counted in `skipped_by_reason`).
    pub skipped: Vec<Skipped>,
    /// Skipped items per reason.
    pub skipped_by_reason: BTreeMap<String, u64>,
    /// Every skipped item, listed or not.
    pub skipped_total: u64,
    /// Source topics mapped to output topics (ROS 2 bags).
    pub topic_map: BTreeMap<String, String>,
    pub input_bytes: u64,
    pub output_bytes: u64,
    pub seconds: f64,
}

/// Skipped items listed one by one in a report (and logged); the rest are only counted, so that
/// an input of millions of bad rows takes no more memory than a good one.
pub const MAX_LISTED_SKIPS: usize = 1000;

/// Collects skipped items; in strict mode the first one is an error.
pub struct Skips {
    strict: bool,
    items: Vec<Skipped>,
    by_reason: BTreeMap<SkipReason, u64>,
    total: u64,
}

impl Skips {
    pub fn new(strict: bool) -> Self {
        Skips {
            strict,
            items: Vec::new(),
            by_reason: BTreeMap::new(),
            total: 0,
        }
    }

    /// Counts `s` as `count` skipped items (a topic of unknown type: its messages), listed while
    /// the list is short.
    pub(crate) fn record(&mut self, s: Skipped, count: u64) {
        *self.by_reason.entry(s.reason).or_insert(0) += count;
        self.total += count;
        if self.items.len() < MAX_LISTED_SKIPS {
            self.items.push(s);
        }
    }

    pub fn skip(
        &mut self,
        source: &Path,
        position: impl Into<String>,
        reason: SkipReason,
        detail: impl Into<String>,
    ) -> Result<()> {
        let s = Skipped {
            source: source.to_path_buf(),
            position: position.into(),
            reason,
            detail: detail.into(),
        };
        if self.strict {
            return Err(Error::invalid(
                &s.source,
                format!("{}: {}: {} (--strict)", s.position, s.reason.describe(), s.detail),
            ));
        }
        if self.items.len() < MAX_LISTED_SKIPS {
            tracing::warn!(
                "skipping {} {}: {}: {}",
                s.source.display(),
                s.position,
                s.reason.describe(),
                s.detail
            );
        } else if self.items.len() == MAX_LISTED_SKIPS && self.total == MAX_LISTED_SKIPS as u64 {
            tracing::warn!(
                "{}: more than {MAX_LISTED_SKIPS} items skipped; the rest are only counted",
                s.source.display()
            );
        }
        self.record(s, 1);
        Ok(())
    }
}

/// Options of a folder/CSV ingest.
#[derive(Debug, Clone, Default)]
pub struct IngestSources {
    pub images: Option<ImageFolder>,
    pub radar: Option<PathBuf>,
    pub calib: Option<PathBuf>,
    pub strict: bool,
}

/// Ingests an image folder, a radar CSV and a calibration into `output`.
pub fn ingest_files(
    src: &IngestSources,
    output: &Path,
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<IngestReport> {
    let started = std::time::Instant::now();
    let mut skips = Skips::new(src.strict);
    let mut w = LogWriter::create(output)?;
    let mut input_bytes = 0;
    let mut sources = BTreeMap::new();
    let calib = match &src.calib {
        Some(p) => Some(CalibrationFile::read(p)?),
        None => None,
    };
    let mut first_time = None;
    if let Some(folder) = &src.images {
        let (bytes, t0) = folder.ingest(&mut w, calib.as_ref(), &mut skips, progress)?;
        input_bytes += bytes;
        first_time = t0;
        sources.insert("images".to_string(), folder.dir.display().to_string());
    }
    if let Some(path) = &src.radar {
        input_bytes += RadarCsv::ingest(path, &mut w, &mut skips)?;
        sources.insert("radar".to_string(), path.display().to_string());
    }
    if let Some(c) = &calib {
        // Calibration and mounting are constant: one message at the start of the log.
        c.write(&mut w, first_time.unwrap_or(0))?;
        sources.insert("calibration".to_string(), c.path.display().to_string());
    }
    sources.insert("vpd_version".to_string(), env!("CARGO_PKG_VERSION").to_string());
    w.metadata("vpd.source", sources)?;
    let stats = w.finish()?;
    Ok(report(
        output,
        stats,
        skips,
        BTreeMap::new(),
        input_bytes,
        started,
    ))
}

pub(crate) fn report(
    output: &Path,
    stats: crate::WriteStats,
    skips: Skips,
    topic_map: BTreeMap<String, String>,
    input_bytes: u64,
    started: std::time::Instant,
) -> IngestReport {
    IngestReport {
        output: output.to_path_buf(),
        messages: stats.messages,
        skipped: skips.items,
        skipped_by_reason: skips
            .by_reason
            .into_iter()
            .map(|(r, n)| (r.describe().to_string(), n))
            .collect(),
        skipped_total: skips.total,
        topic_map,
        input_bytes,
        output_bytes: stats.bytes,
        seconds: started.elapsed().as_secs_f64(),
    }
}
