//! Ingest adapters: camera image folders, radar CSV, camera calibration JSON and ROS 2 bags
//! (MCAP storage, CDR) into a vpd log.
//!
//! Bad items are skipped and counted with their reason and position, or, with `strict`, the first
//! one fails the whole ingest. Either way the output is written atomically: a failed ingest leaves
//! no file behind.

pub mod cdr;
mod files;
mod ros2;
pub mod ros2msg;

pub use files::{camera_calibration, camera_mount, CalibrationFile, ImageFolder, RadarCsv};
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
    pub skipped: Vec<Skipped>,
    /// Skipped items per reason.
    pub skipped_by_reason: BTreeMap<String, u64>,
    /// Source topics mapped to output topics (ROS 2 bags).
    pub topic_map: BTreeMap<String, String>,
    pub input_bytes: u64,
    pub output_bytes: u64,
    pub seconds: f64,
}

/// Collects skipped items; in strict mode the first one is an error.
pub struct Skips {
    strict: bool,
    items: Vec<Skipped>,
}

impl Skips {
    pub fn new(strict: bool) -> Self {
        Skips {
            strict,
            items: Vec::new(),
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
        tracing::warn!(
            "skipping {} {}: {}: {}",
            s.source.display(),
            s.position,
            s.reason.describe(),
            s.detail
        );
        self.items.push(s);
        Ok(())
    }
    pub fn into_items(self) -> Vec<Skipped> {
        self.items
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
    let skipped = skips.into_items();
    Ok(report(
        output,
        stats,
        skipped,
        BTreeMap::new(),
        input_bytes,
        started,
    ))
}

pub(crate) fn report(
    output: &Path,
    stats: crate::WriteStats,
    skipped: Vec<Skipped>,
    topic_map: BTreeMap<String, String>,
    input_bytes: u64,
    started: std::time::Instant,
) -> IngestReport {
    let mut by_reason = BTreeMap::new();
    for s in &skipped {
        *by_reason.entry(s.reason.describe().to_string()).or_insert(0) += 1;
    }
    IngestReport {
        output: output.to_path_buf(),
        messages: stats.messages,
        skipped,
        skipped_by_reason: by_reason,
        topic_map,
        input_bytes,
        output_bytes: stats.bytes,
        seconds: started.elapsed().as_secs_f64(),
    }
}
