//! The per-frame metrics table: one row per control tick, its Arrow schema, and the Parquet
//! writer that appends row groups as the run goes and renames the file into place at the end.
//!
//! The columns are declared once, in [`frame_columns!`], which generates the row struct, the Arrow
//! schema, the array builders, the reader and [`COLUMNS`] (name, unit, meaning) that SCHEMA.md
//! documents; a test keeps SCHEMA.md and [`COLUMNS`] in step.

use crate::{Error, Result};
use arrow_array::{Array, ArrayRef, BooleanArray, Float64Array, RecordBatch, UInt32Array, UInt64Array};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The Arrow type of a column.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColumnKind {
    F64,
    /// Nullable f64: null where the value does not exist (no ground truth, no lead car, ...).
    OptF64,
    U32,
    U64,
    Bool,
}

impl ColumnKind {
    pub fn arrow(self) -> DataType {
        match self {
            ColumnKind::F64 | ColumnKind::OptF64 => DataType::Float64,
            ColumnKind::U32 => DataType::UInt32,
            ColumnKind::U64 => DataType::UInt64,
            ColumnKind::Bool => DataType::Boolean,
        }
    }
    pub fn nullable(self) -> bool {
        matches!(self, ColumnKind::OptF64)
    }
    /// The name SCHEMA.md uses.
    pub fn doc_name(self) -> &'static str {
        match self {
            ColumnKind::F64 => "f64",
            ColumnKind::OptF64 => "f64?",
            ColumnKind::U32 => "u32",
            ColumnKind::U64 => "u64",
            ColumnKind::Bool => "bool",
        }
    }
}

/// One column: name, type, unit, meaning, and whether it is a wall-clock timing (such columns
/// differ between identical runs and are left out of determinism checks and `--against`).
#[derive(Debug, Clone, Copy)]
pub struct ColumnSpec {
    pub name: &'static str,
    pub kind: ColumnKind,
    pub unit: &'static str,
    pub doc: &'static str,
    pub timing: bool,
}

macro_rules! rust_ty {
    (F64) => { f64 };
    (OptF64) => { Option<f64> };
    (U32) => { u32 };
    (U64) => { u64 };
    (Bool) => { bool };
}

macro_rules! build_array {
    (F64, $it:expr) => {
        Arc::new(Float64Array::from_iter_values($it)) as ArrayRef
    };
    (OptF64, $it:expr) => {
        Arc::new($it.collect::<Float64Array>()) as ArrayRef
    };
    (U32, $it:expr) => {
        Arc::new(UInt32Array::from_iter_values($it)) as ArrayRef
    };
    (U64, $it:expr) => {
        Arc::new(UInt64Array::from_iter_values($it)) as ArrayRef
    };
    (Bool, $it:expr) => {
        Arc::new($it.map(Some).collect::<BooleanArray>()) as ArrayRef
    };
}

macro_rules! as_f64 {
    (F64, $v:expr) => {
        Some($v)
    };
    (OptF64, $v:expr) => {
        $v
    };
    (U32, $v:expr) => {
        Some($v as f64)
    };
    (U64, $v:expr) => {
        Some($v as f64)
    };
    (Bool, $v:expr) => {
        Some(if $v { 1.0 } else { 0.0 })
    };
}

macro_rules! read_value {
    (F64, $col:expr, $i:expr) => {
        $col.as_any()
            .downcast_ref::<Float64Array>()
            .map(|a| if a.is_null($i) { f64::NAN } else { a.value($i) })
    };
    (OptF64, $col:expr, $i:expr) => {
        $col.as_any()
            .downcast_ref::<Float64Array>()
            .map(|a| if a.is_null($i) { None } else { Some(a.value($i)) })
    };
    (U32, $col:expr, $i:expr) => {
        $col.as_any().downcast_ref::<UInt32Array>().map(|a| a.value($i))
    };
    (U64, $col:expr, $i:expr) => {
        $col.as_any().downcast_ref::<UInt64Array>().map(|a| a.value($i))
    };
    (Bool, $col:expr, $i:expr) => {
        $col.as_any()
            .downcast_ref::<BooleanArray>()
            .map(|a| !a.is_null($i) && a.value($i))
    };
}

macro_rules! frame_columns {
    ($( $name:ident : $kind:ident, $unit:literal, $timing:literal, $doc:literal; )*) => {
        /// One row of the metrics table: everything about one control tick.
        #[derive(Debug, Clone, Copy, Default, PartialEq)]
        pub struct FrameRow {
            $( #[doc = $doc] pub $name: rust_ty!($kind), )*
        }

        /// Every column in table order.
        pub const COLUMNS: &[ColumnSpec] = &[
            $( ColumnSpec { name: stringify!($name), kind: ColumnKind::$kind, unit: $unit, doc: $doc, timing: $timing }, )*
        ];

        impl FrameRow {
            /// The value of column `i` (in [`COLUMNS`] order) as f64: bools 0/1, null as None.
            pub fn value(&self, i: usize) -> Option<f64> {
                let mut k = 0usize;
                $(
                    if k == i { return as_f64!($kind, self.$name); }
                    k += 1;
                )*
                let _ = k;
                None
            }
        }

        fn arrays(rows: &[FrameRow]) -> Vec<ArrayRef> {
            vec![ $( build_array!($kind, rows.iter().map(|r| r.$name)), )* ]
        }

        /// Rows of one batch; `path` and the batch's first row index name any mismatch.
        fn rows_from_batch(batch: &RecordBatch, path: &Path, first_row: usize, out: &mut Vec<FrameRow>) -> Result<()> {
            let n = batch.num_rows();
            let start = out.len();
            out.resize(start + n, FrameRow::default());
            $(
                {
                    let name = stringify!($name);
                    let col = batch.column_by_name(name).ok_or_else(|| {
                        Error::invalid(path, format!("column {name} is missing (row {first_row}); not a vpd metrics file of this version?"))
                    })?;
                    for i in 0..n {
                        out[start + i].$name = read_value!($kind, col, i).ok_or_else(|| {
                            Error::invalid(path, format!("column {name} has type {}, expected {}", col.data_type(), ColumnKind::$kind.arrow()))
                        })?;
                    }
                }
            )*
            Ok(())
        }
    };
}

// name: kind, unit, timing, meaning. Sign conventions follow the topics: offsets positive to
// the left, headings and curvatures positive counter-clockwise (a left turn).
frame_columns! {
    frame: U64, "", false, "Index of the control tick, from 0.";
    t_s: F64, "s", false, "Time since the start of the run (closed loop: simulated; open loop: log time since the first frame).";
    log_time_ns: U64, "ns", false, "log_time of the tick (closed loop: simulated time; open loop: the perception message's log_time).";
    s_m: F64, "m", false, "Distance driven along the track since the start (closed loop: centreline arc length, unwrapped; open loop: ground truth s, else the odometer).";
    camera_frame: U64, "", false, "Index of the camera frame whose perception estimate the controllers used.";
    new_frame: Bool, "", false, "Whether a new perception estimate arrived at this tick.";
    perception_valid: Bool, "", false, "Whether the estimate was valid (two ego-lane lines found; always true for oracle perception; false where it held NaN or infinity and the last finite estimate was given instead).";
    true_heading_rad: OptF64, "rad", false, "True heading relative to the road tangent (null without ground truth).";
    true_offset_m: OptF64, "m", false, "True offset from the ego-lane centre (null without ground truth).";
    true_curvature_0: OptF64, "1/m", false, "True road curvature at the car.";
    true_curvature_10: OptF64, "1/m", false, "True road curvature 10 m ahead.";
    est_heading_rad: F64, "rad", false, "Heading the controllers were given (perception estimate).";
    est_offset_m: F64, "m", false, "Offset the controllers were given.";
    est_curvature_0: F64, "1/m", false, "Curvature at the car the controllers were given.";
    est_curvature_10: F64, "1/m", false, "Curvature 10 m ahead the controllers were given (VPC's input).";
    speed_mps: F64, "m/s", false, "Ego speed (closed loop: true; open loop: /ego/state).";
    accel_mps2: F64, "m/s^2", false, "Ego longitudinal acceleration.";
    target_speed_mps: F64, "m/s", false, "Cruise speed the PI controller tracks: the set speed held to the curve-speed limit of the perceived curvature.";
    lead_present: Bool, "", false, "Whether a lead car is in the ego lane ahead (ground truth, else radar).";
    lead_gap_m: OptF64, "m", false, "True bumper-to-bumper gap to the lead car (null without one).";
    lead_speed_mps: OptF64, "m/s", false, "True lead-car speed (null without one).";
    radar_gap_m: OptF64, "m", false, "Gap the controllers were given, from the radar (null when no target).";
    radar_lead_speed_mps: OptF64, "m/s", false, "Lead speed the controllers were given (ego speed plus range rate).";
    steer_cmd: F64, "1", false, "Normalised steering command in [-1, 1] (eq. 22/34), positive left.";
    steer_rad: F64, "rad", false, "Steering angle commanded (steer_cmd x pi/6).";
    vpc_correction: F64, "1", false, "VPC correction added to steer_cmd (eq. 34), normalised; 0 without VPC.";
    accel_cmd: F64, "1", false, "Normalised acceleration command (eq. 24/28), negative asks for deceleration.";
    brake_cmd: F64, "1", false, "Brake command in [0, 1].";
    jerk_mps3: F64, "m/s^3", false, "First planned jerk of the longitudinal controller (0 when cruising).";
    following: Bool, "", false, "Whether the longitudinal controller was following a lead car.";
    applied_steer_cmd: OptF64, "1", false, "Steering command at the actuator this tick, after the latency (closed loop only).";
    applied_accel_cmd: OptF64, "1", false, "Acceleration command at the actuator after the latency (closed loop only).";
    applied_brake_cmd: OptF64, "1", false, "Brake command at the actuator after the latency (closed loop only).";
    wheel_angle_rad: OptF64, "rad", false, "Front-wheel angle of the plant, after the actuator's delay and rate limit (closed loop only).";
    lat_iterations: U32, "", false, "Lateral solver inner iterations (0 for Stanley).";
    lat_outer_iterations: U32, "", false, "Lateral solver outer (barrier) iterations.";
    lat_cost: OptF64, "1", false, "Lateral objective at the returned plan (null for Stanley).";
    lat_converged: Bool, "", false, "Whether the lateral solve met its tolerance (true for Stanley).";
    lat_solve_time_us: F64, "us", true, "Wall time of the lateral solve.";
    lon_iterations: U32, "", false, "Longitudinal solver inner iterations (0 when cruising).";
    lon_cost: OptF64, "1", false, "Longitudinal objective (null when the planner did not run).";
    lon_solve_time_us: F64, "us", true, "Wall time of the longitudinal solve (0 when it did not run).";
    control_time_us: F64, "us", true, "Wall time of the whole control step (both controllers).";
    render_time_ms: F64, "ms", true, "Wall time to render the camera frame that arrived this tick (0 when none was rendered).";
    inference_ms: F64, "ms", true, "Model inference time of the frame that arrived this tick (0 for oracle perception).";
    postprocess_ms: F64, "ms", true, "Lane post-processing time (the lane fit VPC uses) of the frame that arrived this tick.";
    perception_time_ms: F64, "ms", true, "Whole perception time of the frame that arrived this tick (oracle: the noise model).";
    lat_latency_ms: F64, "ms", false, "Delay from this tick's camera frame to the steering command reaching the actuator, before the actuator's own delay.";
    lon_latency_ms: F64, "ms", false, "Delay before this tick's longitudinal command reaches the actuator.";
    rec_steer_cmd: OptF64, "1", false, "Recorded steering command at this frame (open loop, when the log has /control/command).";
    rec_accel_cmd: OptF64, "1", false, "Recorded acceleration command.";
    rec_brake_cmd: OptF64, "1", false, "Recorded brake command.";
    steer_diff: OptF64, "1", false, "steer_cmd minus rec_steer_cmd.";
    accel_diff: OptF64, "1", false, "accel_cmd minus rec_accel_cmd.";
    departed: Bool, "", false, "Lane departure at this tick (|true offset| > 2 m); the run ends on the first.";
    collided: Bool, "", false, "Collision with the lead car at this tick (gap <= 0); the run ends on the first.";
}

/// The ground truth of a tick, as both loops know it (closed loop: the world; open loop: the log's
/// /ground_truth/state).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthAt {
    pub heading_rad: f64,
    pub offset_m: f64,
    pub curvature_0: f64,
    pub curvature_10: f64,
    /// The lead car in the ego lane: (bumper-to-bumper gap m, speed m/s); None without one.
    pub lead: Option<(f64, f64)>,
}

impl FrameRow {
    /// What the controllers were given (the estimate, the ego's motion, the radar's lead) and
    /// the ground truth beside it, the same in both loops. Without ground truth (a log that has
    /// none) `lead_present` says whether the radar saw a lead, and no departure is known.
    pub fn set_inputs(&mut self, input: &vpd_control::ControlInput, truth: Option<&TruthAt>) {
        self.est_heading_rad = input.heading_rad;
        self.est_offset_m = input.offset_m;
        self.est_curvature_0 = input.curvature_0;
        self.est_curvature_10 = input.curvature_10;
        self.speed_mps = input.speed_mps;
        self.accel_mps2 = input.accel_mps2;
        self.radar_gap_m = input.lead.map(|l| l.gap_m);
        self.radar_lead_speed_mps = input.lead.map(|l| l.speed_mps);
        self.true_heading_rad = truth.map(|t| t.heading_rad);
        self.true_offset_m = truth.map(|t| t.offset_m);
        self.true_curvature_0 = truth.map(|t| t.curvature_0);
        self.true_curvature_10 = truth.map(|t| t.curvature_10);
        self.lead_present = truth.map_or(input.lead.is_some(), |t| t.lead.is_some());
        self.lead_gap_m = truth.and_then(|t| t.lead).map(|l| l.0);
        self.lead_speed_mps = truth.and_then(|t| t.lead).map(|l| l.1);
        self.departed = truth.is_some_and(|t| t.offset_m.abs() > vpd_sim::world::DEPARTURE_OFFSET);
    }

    /// The controllers' part of the row, the same in both loops: what they commanded this tick
    /// and how their solves went.
    pub fn set_commands(
        &mut self,
        lc: &vpd_control::controller::LateralCommand,
        gc: &vpd_control::controller::LongitudinalCommand,
    ) {
        self.steer_cmd = lc.steer_cmd;
        self.steer_rad = lc.steer_rad;
        self.vpc_correction = lc.vpc_correction;
        self.accel_cmd = gc.accel_cmd;
        self.brake_cmd = gc.brake_cmd;
        self.jerk_mps3 = gc.jerk_mps3;
        self.following = gc.following;
        self.target_speed_mps = gc.cruise_speed_mps;
        self.lat_converged = lc.report.map(|r| r.converged).unwrap_or(true);
        self.lat_solve_time_us = lc.report.map(|r| r.solve_time_us).unwrap_or(0.0);
        self.lon_solve_time_us = gc.report.map(|r| r.solve_time_us).unwrap_or(0.0);
        if let Some(r) = lc.report {
            self.lat_iterations = r.iterations;
            self.lat_outer_iterations = r.outer_iterations;
            self.lat_cost = Some(r.cost);
        }
        if let Some(r) = gc.report {
            self.lon_iterations = r.iterations;
            self.lon_cost = Some(r.cost);
        }
    }
}

/// The Arrow schema of the table.
pub fn schema() -> SchemaRef {
    Arc::new(Schema::new(
        COLUMNS
            .iter()
            .map(|c| Field::new(c.name, c.kind.arrow(), c.kind.nullable()))
            .collect::<Vec<_>>(),
    ))
}

/// Index of a column by name.
pub fn column_index(name: &str) -> Option<usize> {
    COLUMNS.iter().position(|c| c.name == name)
}

/// Metadata keys in the Parquet footer.
pub mod meta {
    /// The run's configuration, JSON ([`crate::RunConfig`]).
    pub const CONFIG: &str = "vpd.config";
    pub const VERSION: &str = "vpd.version";
    pub const GIT_SHA: &str = "vpd.git_sha";
    pub const MODEL_SHA256: &str = "vpd.model_sha256";
    pub const SEED: &str = "vpd.seed";
    /// How the run ended, JSON ([`crate::Outcome`]); written last.
    pub const OUTCOME: &str = "vpd.outcome";
    /// Open loop: frames whose estimate, ego state or radar held NaN or infinity, where the
    /// controllers got the last finite values (the estimate's frames: perception_valid false).
    pub const NON_FINITE_INPUTS: &str = "vpd.non_finite_inputs";
    /// Open loop: frames whose command came back non-finite (the last finite one is written).
    pub const NON_FINITE_COMMANDS: &str = "vpd.non_finite_commands";
    /// The metrics schema version (bumped when columns change meaning).
    pub const SCHEMA_VERSION: &str = "vpd.metrics_schema";
}

/// Bumped whenever a column is added, removed or changes meaning.
pub const SCHEMA_VERSION: &str = "1";

/// Rows per row group: about 27 s of a 150 Hz run, so a crashed run loses little and a reader
/// can skip by row group.
pub const ROW_GROUP_ROWS: usize = 4096;

/// Writes the metrics table as the run goes: rows collect in a buffer allocated once, each full
/// buffer becomes a row group, and [`MetricsWriter::finish`] closes the file beside the target and
/// renames it into place. Dropped without finishing, nothing is left at the target.
pub struct MetricsWriter {
    writer: ArrowWriter<File>,
    atomic: vpd_log::AtomicFile,
    buf: Vec<FrameRow>,
    schema: SchemaRef,
    path: PathBuf,
    rows: u64,
}

impl MetricsWriter {
    /// Creates the writer; `metadata` goes into the file's key-value metadata.
    pub fn create(path: impl AsRef<Path>, metadata: &BTreeMap<String, String>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let (atomic, file) = vpd_log::AtomicFile::create(&path)?;
        let mut kv: Vec<KeyValue> = metadata
            .iter()
            .map(|(k, v)| KeyValue::new(k.clone(), v.clone()))
            .collect();
        kv.push(KeyValue::new(
            meta::SCHEMA_VERSION.to_string(),
            SCHEMA_VERSION.to_string(),
        ));
        let props = WriterProperties::builder()
            .set_compression(Compression::ZSTD(
                ZstdLevel::try_new(1).expect("valid zstd level"),
            ))
            .set_max_row_group_size(ROW_GROUP_ROWS)
            .set_key_value_metadata(Some(kv))
            .set_created_by(format!("vpd {}", env!("CARGO_PKG_VERSION")))
            // Min/max per column chunk is what row-group skipping needs; page statistics cost
            // write time for no use on tables this size.
            .set_statistics_enabled(parquet::file::properties::EnabledStatistics::Chunk)
            .build();
        let schema = schema();
        let writer =
            ArrowWriter::try_new(file, schema.clone(), Some(props)).map_err(|e| Error::parquet(&path, e))?;
        Ok(MetricsWriter {
            writer,
            atomic,
            buf: Vec::with_capacity(ROW_GROUP_ROWS),
            schema,
            path,
            rows: 0,
        })
    }

    /// Appends one row; writes a row group when the buffer is full.
    pub fn push(&mut self, row: &FrameRow) -> Result<()> {
        self.buf.push(*row);
        self.rows += 1;
        if self.buf.len() >= ROW_GROUP_ROWS {
            self.flush()?;
        }
        Ok(())
    }

    /// Rows pushed so far.
    pub fn rows(&self) -> u64 {
        self.rows
    }

    fn flush(&mut self) -> Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let batch =
            RecordBatch::try_new(self.schema.clone(), arrays(&self.buf)).map_err(|e| Error::Arrow {
                path: self.path.clone(),
                source: e,
            })?;
        self.writer
            .write(&batch)
            .map_err(|e| Error::parquet(&self.path, e))?;
        self.writer.flush().map_err(|e| Error::parquet(&self.path, e))?;
        self.buf.clear();
        Ok(())
    }

    /// Writes the last rows and `trailer` (e.g. the outcome, known only at the end) into the
    /// metadata, closes the file and renames it onto the target.
    pub fn finish(mut self, trailer: &BTreeMap<String, String>) -> Result<PathBuf> {
        self.flush()?;
        for (k, v) in trailer {
            self.writer
                .append_key_value_metadata(KeyValue::new(k.clone(), v.clone()));
        }
        let path = self.path.clone();
        let file = self.writer.into_inner().map_err(|e| Error::parquet(&path, e))?;
        self.atomic.commit(file)?;
        Ok(path)
    }
}

/// A metrics file read back: its rows and its key-value metadata.
#[derive(Debug, Clone, Default)]
pub struct MetricsFile {
    pub path: PathBuf,
    pub rows: Vec<FrameRow>,
    pub metadata: BTreeMap<String, String>,
}

/// The key-value metadata of a metrics file (its footer alone; no rows are read).
pub fn read_metadata(path: impl AsRef<Path>) -> Result<BTreeMap<String, String>> {
    let path = path.as_ref();
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| Error::parquet(path, e))?;
    Ok(key_values(&builder))
}

fn key_values<T>(builder: &parquet::arrow::arrow_reader::ArrowReaderBuilder<T>) -> BTreeMap<String, String> {
    let mut metadata = BTreeMap::new();
    if let Some(kv) = builder.metadata().file_metadata().key_value_metadata() {
        for e in kv {
            if let Some(v) = &e.value {
                metadata.insert(e.key.clone(), v.clone());
            }
        }
    }
    metadata
}

/// Reads a metrics file written by [`MetricsWriter`].
pub fn read_metrics(path: impl AsRef<Path>) -> Result<MetricsFile> {
    let path = path.as_ref().to_path_buf();
    let file = File::open(&path).map_err(|e| Error::io(&path, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| Error::parquet(&path, e))?;
    let metadata = key_values(&builder);
    let reader = builder
        .with_batch_size(8192)
        .build()
        .map_err(|e| Error::parquet(&path, e))?;
    let mut rows = Vec::new();
    for batch in reader {
        let batch = batch.map_err(|e| Error::Arrow {
            path: path.clone(),
            source: e,
        })?;
        let first = rows.len();
        rows_from_batch(&batch, &path, first, &mut rows)?;
    }
    Ok(MetricsFile { path, rows, metadata })
}

/// SCHEMA.md's table body, generated from [`COLUMNS`] (the test compares it with the file).
pub fn schema_markdown_table() -> String {
    let mut s = String::from("| column | type | unit | timing | meaning |\n|---|---|---|---|---|\n");
    for c in COLUMNS {
        let unit = if c.unit.is_empty() { "-" } else { c.unit };
        let timing = if c.timing { "yes" } else { "" };
        s.push_str(&format!(
            "| `{}` | {} | {} | {} | {} |\n",
            c.name,
            c.kind.doc_name(),
            unit,
            timing,
            c.doc.replace('|', "\\|")
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(i: u64) -> FrameRow {
        FrameRow {
            frame: i,
            t_s: i as f64 / 150.0,
            s_m: i as f64 * 0.1,
            true_offset_m: if i.is_multiple_of(3) {
                None
            } else {
                Some(0.01 * i as f64)
            },
            est_offset_m: -0.5,
            new_frame: i.is_multiple_of(5),
            lat_iterations: 7,
            ..Default::default()
        }
    }

    #[test]
    fn round_trip_across_row_groups() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run.parquet");
        let mut meta = BTreeMap::new();
        meta.insert(meta::SEED.to_string(), "7".to_string());
        let mut w = MetricsWriter::create(&path, &meta).unwrap();
        let n = ROW_GROUP_ROWS as u64 * 2 + 17;
        for i in 0..n {
            w.push(&row(i)).unwrap();
        }
        assert!(!path.exists(), "the target appears only on finish");
        let mut trailer = BTreeMap::new();
        trailer.insert(meta::OUTCOME.to_string(), "{}".to_string());
        w.finish(&trailer).unwrap();
        let back = read_metrics(&path).unwrap();
        assert_eq!(back.rows.len() as u64, n);
        for (i, r) in back.rows.iter().enumerate() {
            assert_eq!(*r, row(i as u64));
        }
        assert_eq!(back.metadata.get(meta::SEED).map(String::as_str), Some("7"));
        assert_eq!(back.metadata.get(meta::OUTCOME).map(String::as_str), Some("{}"));
        assert_eq!(
            back.metadata.get(meta::SCHEMA_VERSION).map(String::as_str),
            Some(SCHEMA_VERSION)
        );
    }

    #[test]
    fn dropped_writer_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run.parquet");
        let mut w = MetricsWriter::create(&path, &BTreeMap::new()).unwrap();
        w.push(&row(0)).unwrap();
        drop(w);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }

    #[test]
    fn value_matches_columns() {
        let r = row(4);
        assert_eq!(r.value(column_index("frame").unwrap()), Some(4.0));
        assert_eq!(r.value(column_index("true_offset_m").unwrap()), Some(0.04));
        assert_eq!(r.value(column_index("new_frame").unwrap()), Some(0.0));
        assert_eq!(r.value(COLUMNS.len()), None);
    }

    #[test]
    fn schema_md_lists_every_column() {
        let md = include_str!("../SCHEMA.md");
        if std::env::var_os("VPD_WRITE_SCHEMA").is_some() {
            // Regenerates the table in place: VPD_WRITE_SCHEMA=1 cargo test -p vpd-replay schema_md
            let start = md.find("| column |").expect("SCHEMA.md has a column table");
            let end = md[start..]
                .find("\n\n")
                .map(|e| start + e + 1)
                .unwrap_or(md.len());
            let new = format!("{}{}{}", &md[..start], schema_markdown_table(), &md[end..]);
            std::fs::write(concat!(env!("CARGO_MANIFEST_DIR"), "/SCHEMA.md"), new).unwrap();
            return;
        }
        assert!(
            md.contains(&schema_markdown_table()),
            "SCHEMA.md's column table is out of date; regenerate it with VPD_WRITE_SCHEMA=1 cargo test --release -p vpd-replay schema_md:\n{}",
            schema_markdown_table()
        );
    }

    #[test]
    fn not_parquet_is_an_error_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.parquet");
        std::fs::write(&path, b"not parquet at all").unwrap();
        let e = read_metrics(&path).unwrap_err().to_string();
        assert!(e.contains("bad.parquet"), "{e}");
    }
}
