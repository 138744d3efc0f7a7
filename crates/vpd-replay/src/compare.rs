//! `--against`: a run compared with a reference run frame by frame, column by column, each
//! within its tolerance. The regression gate for controller and model changes: a run that
//! drifts makes `vpd replay` exit with code 3.
//!
//! Timing columns (wall-clock times, see [`crate::metrics::ColumnSpec::timing`]) differ between
//! identical runs and are not compared. Null equals null; a null against a value is a drift.

use crate::metrics::{FrameRow, COLUMNS};
use serde::Serialize;
use std::collections::BTreeMap;

/// Tolerances: |run - reference| <= abs + rel x |reference| passes.
#[derive(Debug, Clone, Serialize)]
pub struct Tolerances {
    pub default_abs: f64,
    pub default_rel: f64,
    /// Absolute tolerance per column, overriding the default.
    pub per_column: BTreeMap<String, f64>,
}

impl Default for Tolerances {
    fn default() -> Self {
        // The replay is deterministic, so a rerun matches to the last bit; these leave room only
        // for floating-point reassociation between builds (another compiler, another CPU).
        Tolerances {
            default_abs: 1e-6,
            default_rel: 1e-9,
            per_column: BTreeMap::new(),
        }
    }
}

impl Tolerances {
    /// Parses `COLUMN=ABS`, checking the column exists.
    pub fn set(&mut self, spec: &str) -> Result<(), String> {
        let (col, v) = spec
            .split_once('=')
            .ok_or_else(|| format!("tolerance {spec:?}: expected COLUMN=ABS"))?;
        if !COLUMNS.iter().any(|c| c.name == col) {
            return Err(format!(
                "tolerance {spec:?}: no column {col:?} (see crates/vpd-replay/SCHEMA.md)"
            ));
        }
        let v: f64 = v
            .parse()
            .ok()
            .filter(|v: &f64| *v >= 0.0)
            .ok_or_else(|| format!("tolerance {spec:?}: expected a number >= 0 after '='"))?;
        self.per_column.insert(col.to_string(), v);
        Ok(())
    }

    fn abs_for(&self, col: &str) -> f64 {
        self.per_column.get(col).copied().unwrap_or(self.default_abs)
    }
}

/// One column that drifted.
#[derive(Debug, Clone, Serialize)]
pub struct ColumnDrift {
    pub column: String,
    /// Frames beyond tolerance.
    pub frames: u64,
    pub first_frame: u64,
    /// The largest difference (infinite where one side is null) and its frame.
    pub max_abs_diff: f64,
    pub max_frame: u64,
    pub run_value: Option<f64>,
    pub ref_value: Option<f64>,
    pub tolerance_abs: f64,
}

/// The result of a comparison.
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    pub rows_run: usize,
    pub rows_ref: usize,
    pub columns_compared: usize,
    pub drifts: Vec<ColumnDrift>,
}

impl Comparison {
    /// True when every compared column is within tolerance and the row counts agree.
    pub fn passed(&self) -> bool {
        self.drifts.is_empty() && self.rows_run == self.rows_ref
    }

    pub fn to_text(&self) -> String {
        let mut s = String::new();
        if self.passed() {
            s.push_str(&format!(
                "against: OK, {} frames, {} columns within tolerance\n",
                self.rows_run, self.columns_compared
            ));
            return s;
        }
        if self.rows_run != self.rows_ref {
            s.push_str(&format!(
                "against: DRIFT: the run has {} frames, the reference {}\n",
                self.rows_run, self.rows_ref
            ));
        }
        for d in &self.drifts {
            s.push_str(&format!(
                "against: DRIFT: {} beyond {} in {} frames (first at frame {}; largest {:.3e} at frame {}: run {} vs reference {})\n",
                d.column,
                d.tolerance_abs,
                d.frames,
                d.first_frame,
                d.max_abs_diff,
                d.max_frame,
                fmt_opt(d.run_value),
                fmt_opt(d.ref_value)
            ));
        }
        s
    }
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map(|v| format!("{v:.6}")).unwrap_or_else(|| "null".into())
}

/// Compares the common frames of `run` and `reference`.
pub fn compare(run: &[FrameRow], reference: &[FrameRow], tol: &Tolerances) -> Comparison {
    let n = run.len().min(reference.len());
    let mut drifts = Vec::new();
    let mut compared = 0;
    for (ci, spec) in COLUMNS.iter().enumerate() {
        if spec.timing {
            continue;
        }
        compared += 1;
        let abs = tol.abs_for(spec.name);
        let mut drift: Option<ColumnDrift> = None;
        for i in 0..n {
            let a = run[i].value(ci);
            let b = reference[i].value(ci);
            let diff = match (a, b) {
                (None, None) => 0.0,
                (Some(x), Some(y)) if x.is_nan() && y.is_nan() => 0.0,
                (Some(x), Some(y)) => (x - y).abs(),
                _ => f64::INFINITY,
            };
            let limit = abs + tol.default_rel * b.unwrap_or(0.0).abs();
            if diff > limit || diff.is_nan() {
                let d = drift.get_or_insert_with(|| ColumnDrift {
                    column: spec.name.to_string(),
                    frames: 0,
                    first_frame: i as u64,
                    max_abs_diff: -1.0,
                    max_frame: i as u64,
                    run_value: a,
                    ref_value: b,
                    tolerance_abs: abs,
                });
                d.frames += 1;
                if diff > d.max_abs_diff || diff.is_nan() {
                    d.max_abs_diff = diff;
                    d.max_frame = i as u64;
                    d.run_value = a;
                    d.ref_value = b;
                }
            }
        }
        drifts.extend(drift);
    }
    Comparison {
        rows_run: run.len(),
        rows_ref: reference.len(),
        columns_compared: compared,
        drifts,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(k: f64) -> Vec<FrameRow> {
        (0..50)
            .map(|i| FrameRow {
                frame: i,
                steer_cmd: k * (i as f64 * 0.1).sin(),
                lat_solve_time_us: i as f64 * k * 100.0,
                true_offset_m: Some(0.1),
                ..Default::default()
            })
            .collect()
    }

    #[test]
    fn identical_runs_pass_timing_ignored() {
        let a = rows(1.0);
        let mut b = rows(1.0);
        for r in &mut b {
            r.lat_solve_time_us += 17.0;
        }
        let c = compare(&a, &b, &Tolerances::default());
        assert!(c.passed(), "{}", c.to_text());
        assert!(c.to_text().contains("OK"));
    }

    #[test]
    fn changed_column_drifts_and_names_the_frame() {
        let a = rows(1.0);
        let b = rows(1.1);
        let c = compare(&a, &b, &Tolerances::default());
        assert!(!c.passed());
        assert_eq!(c.drifts.len(), 1);
        let d = &c.drifts[0];
        assert_eq!(d.column, "steer_cmd");
        assert_eq!(d.first_frame, 1, "frame 0 has sin(0) = 0 on both sides");
        assert!(c.to_text().contains("steer_cmd"));
        let mut loose = Tolerances::default();
        loose.set("steer_cmd=0.2").unwrap();
        assert!(compare(&a, &b, &loose).passed());
    }

    #[test]
    fn null_against_value_and_row_count_drift() {
        let a = rows(1.0);
        let mut b = rows(1.0);
        b[3].true_offset_m = None;
        let c = compare(&a, &b, &Tolerances::default());
        assert_eq!(c.drifts[0].column, "true_offset_m");
        assert!(c.drifts[0].max_abs_diff.is_infinite());
        let c = compare(&a, &a[..40], &Tolerances::default());
        assert!(!c.passed());
        assert!(c.to_text().contains("50 frames, the reference 40"));
    }

    #[test]
    fn bad_tolerance_specs() {
        let mut t = Tolerances::default();
        assert!(t.set("nope=1").unwrap_err().contains("no column"));
        assert!(t.set("steer_cmd").unwrap_err().contains("COLUMN=ABS"));
        assert!(t.set("steer_cmd=-1").unwrap_err().contains(">= 0"));
    }
}
