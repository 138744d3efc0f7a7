//! Sweeps: a grid of closed-loop runs (controllers x tracks x speeds x latency profiles x
//! perception), run in parallel, each written to its own Hive partition
//! `controller=…/track=…/speed=…/latency=…/perception=…/part-0.parquet`, so Polars, DuckDB and
//! Spark read the folder as one table. A cell whose file exists holds a finished run (files appear
//! only by an atomic rename); it is not run again when the configuration recorded in the file's
//! metadata (`vpd.config`) is the cell's, so an interrupted sweep resumes where it stopped, and a
//! cell whose settings changed since (another `--distance`, noise, plant...) runs again.
//!
//! Every cell gets the sweep's seed: the controllers then face the same perception noise, which
//! makes their differences the controllers' own.

use crate::latency::LatencyProfile;
use crate::metrics::{meta, read_metadata};
use crate::runs::{fmt_num, sanitize};
use crate::{Error, Outcome, Result, RunConfig};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// The axes of a sweep; the other settings come from `base`.
#[derive(Debug, Clone)]
pub struct Grid {
    pub controllers: Vec<vpd_control::Controller>,
    pub tracks: Vec<String>,
    pub speeds_kmh: Vec<f64>,
    pub latencies: Vec<LatencyProfile>,
    pub perceptions: Vec<crate::Perception>,
    pub base: RunConfig,
}

/// One run of the grid.
#[derive(Debug, Clone)]
pub struct Cell {
    pub config: RunConfig,
    /// Where its metrics go.
    pub path: PathBuf,
}

/// The partition folder of a configuration below `root`.
pub fn cell_dir(root: &Path, c: &RunConfig) -> PathBuf {
    root.join(format!("controller={}", c.controller))
        .join(format!("track={}", sanitize(&c.track)))
        .join(format!("speed={}", fmt_num(c.speed_kmh)))
        .join(format!("latency={}", c.latency.label()))
        .join(format!("perception={}", c.perception))
}

impl Grid {
    /// Every cell, in a stable order (controllers outermost).
    pub fn cells(&self, root: &Path) -> Result<Vec<Cell>> {
        for (axis, n) in [
            ("controllers", self.controllers.len()),
            ("tracks", self.tracks.len()),
            ("speeds", self.speeds_kmh.len()),
            ("latency profiles", self.latencies.len()),
            ("perception sources", self.perceptions.len()),
        ] {
            if n == 0 {
                return Err(Error::Config(format!("sweep: no {axis} given")));
            }
        }
        let mut out = Vec::new();
        for ctl in &self.controllers {
            for track in &self.tracks {
                for &speed in &self.speeds_kmh {
                    for &lat in &self.latencies {
                        for per in &self.perceptions {
                            let config = RunConfig {
                                controller: *ctl,
                                track: track.clone(),
                                speed_kmh: speed,
                                latency: lat,
                                perception: *per,
                                ..self.base.clone()
                            };
                            let path = cell_dir(root, &config).join("part-0.parquet");
                            out.push(Cell { config, path });
                        }
                    }
                }
            }
        }
        Ok(out)
    }
}

/// Where a cell stands before a sweep.
#[derive(Debug, Clone, PartialEq)]
pub enum CellState {
    /// No file yet.
    Missing,
    /// Its file holds a run of the cell's configuration: not run again.
    Finished,
    /// Its file holds a run of another configuration, or one whose configuration cannot be read:
    /// run again. What differs, one entry per setting (`"max_distance_m 800 -> 900"`).
    Changed(Vec<String>),
}

impl CellState {
    /// Whether the cell has to run.
    pub fn runs(&self) -> bool {
        !matches!(self, CellState::Finished)
    }
}

/// Where `cell` stands: its file's recorded configuration against the cell's.
pub fn cell_state(cell: &Cell) -> CellState {
    if !cell.path.exists() {
        return CellState::Missing;
    }
    let recorded = match read_metadata(&cell.path) {
        Ok(m) => m,
        Err(e) => return CellState::Changed(vec![format!("its file cannot be read ({e})")]),
    };
    let Some(json) = recorded.get(meta::CONFIG) else {
        return CellState::Changed(vec![format!("no {} in its metadata", meta::CONFIG)]);
    };
    match serde_json::from_str::<RunConfig>(json) {
        Err(e) => CellState::Changed(vec![format!("its {} does not parse ({e})", meta::CONFIG)]),
        Ok(old) => {
            let changes = config_changes(&old, &cell.config);
            if changes.is_empty() {
                CellState::Finished
            } else {
                CellState::Changed(changes)
            }
        }
    }
}

/// Every cell's state, in order.
pub fn plan(cells: &[Cell]) -> Vec<CellState> {
    cells.iter().map(cell_state).collect()
}

/// The settings in which `new` differs from `old`, as `"name old -> new"`, by name (the JSON keys
/// of [`RunConfig`], as stored in `vpd.config`).
pub fn config_changes(old: &RunConfig, new: &RunConfig) -> Vec<String> {
    let as_map = |c: &RunConfig| match serde_json::to_value(c).expect("config serialises") {
        serde_json::Value::Object(m) => m,
        _ => unreachable!("RunConfig serialises to a JSON object"),
    };
    let (a, b) = (as_map(old), as_map(new));
    let null = serde_json::Value::Null;
    b.iter()
        .filter(|(k, v)| a.get(*k).unwrap_or(&null) != *v)
        .map(|(k, v)| format!("{k} {} -> {}", show(a.get(k).unwrap_or(&null)), show(v)))
        .collect()
}

fn show(v: &serde_json::Value) -> String {
    match v {
        serde_json::Value::Null => "none".into(),
        serde_json::Value::String(s) => s.clone(),
        serde_json::Value::Number(n) if n.is_f64() => fmt_num(n.as_f64().expect("an f64")),
        other => other.to_string(),
    }
}

/// What a sweep did.
#[derive(Debug, Default)]
pub struct SweepSummary {
    pub cells: usize,
    /// Finished before this sweep started, with the configuration they have now.
    pub skipped: usize,
    /// Cells run again because their file holds another configuration, with what differed.
    pub changed: Vec<(PathBuf, Vec<String>)>,
    pub ran: Vec<(PathBuf, Outcome)>,
    pub failed: Vec<(PathBuf, String)>,
}

/// Runs the cells that `states` (from [`plan`]) says have to run on `jobs` threads; `run` writes
/// one cell's file, `done` is called after each (for progress). A failing cell is reported and
/// the others go on.
pub fn run_cells<R, D>(
    cells: &[Cell],
    states: &[CellState],
    jobs: usize,
    run: R,
    done: D,
) -> Result<SweepSummary>
where
    R: Fn(&Cell) -> Result<Outcome> + Sync,
    D: Fn(&Cell, &std::result::Result<Outcome, String>) + Sync,
{
    use rayon::prelude::*;
    assert_eq!(cells.len(), states.len(), "one state per cell");
    let todo: Vec<&Cell> = cells
        .iter()
        .zip(states)
        .filter(|(_, s)| s.runs())
        .map(|(c, _)| c)
        .collect();
    let changed = cells
        .iter()
        .zip(states)
        .filter_map(|(c, s)| match s {
            CellState::Changed(d) => Some((c.path.clone(), d.clone())),
            _ => None,
        })
        .collect();
    let summary = Mutex::new(SweepSummary {
        cells: cells.len(),
        skipped: cells.len() - todo.len(),
        changed,
        ..Default::default()
    });
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(jobs.max(1))
        .build()
        .map_err(|e| Error::Config(format!("sweep: cannot start {jobs} threads: {e}")))?;
    pool.install(|| {
        todo.par_iter().for_each(|cell| {
            let r = std::fs::create_dir_all(cell.path.parent().expect("cell path has a folder"))
                .map_err(|e| Error::io(cell.path.parent().unwrap(), e))
                .and_then(|_| run(cell))
                .map_err(|e| e.to_string());
            done(cell, &r);
            let mut s = summary.lock().expect("no panics while holding the lock");
            match r {
                Ok(o) => s.ran.push((cell.path.clone(), o)),
                Err(e) => s.failed.push((cell.path.clone(), e)),
            }
        })
    });
    let mut s = summary.into_inner().expect("no panics while holding the lock");
    s.ran.sort_by(|a, b| a.0.cmp(&b.0));
    s.failed.sort();
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::EndReason;
    use std::collections::BTreeMap;
    use std::sync::atomic::{AtomicUsize, Ordering};

    fn grid() -> Grid {
        Grid {
            controllers: vec![vpd_control::Controller::VpcCilqr, vpd_control::Controller::Sqp],
            tracks: vec!["track-a".into(), "torcs:/x/y/g-track-3.xml".into()],
            speeds_kmh: vec![76.0, 80.5],
            latencies: vec![LatencyProfile::Paper, LatencyProfile::Fixed { ms: 20.0 }],
            perceptions: vec![crate::Perception::Oracle],
            base: RunConfig::default(),
        }
    }

    #[test]
    fn hive_layout() {
        let cells = grid().cells(Path::new("out")).unwrap();
        assert_eq!(cells.len(), 16);
        let p = cells[3].path.to_string_lossy().into_owned();
        assert_eq!(p, "out/controller=vpc-cilqr/track=track-a/speed=80.5/latency=fixed-20/perception=oracle/part-0.parquet");
        assert!(cells
            .iter()
            .any(|c| c.path.to_string_lossy().contains("track=torcs-g-track-3/")));
        let mut g = grid();
        g.speeds_kmh.clear();
        assert!(g
            .cells(Path::new("out"))
            .unwrap_err()
            .to_string()
            .contains("no speeds"));
    }

    /// Writes an empty metrics file recording `config`, as a finished run would.
    fn finished(path: &Path, config: &RunConfig) {
        crate::MetricsWriter::create(path, &crate::run_metadata(config, None))
            .unwrap()
            .finish(&BTreeMap::new())
            .unwrap();
    }

    #[test]
    fn finished_cells_are_skipped_and_failures_reported() {
        let dir = tempfile::tempdir().unwrap();
        let cells = grid().cells(dir.path()).unwrap();
        let calls = AtomicUsize::new(0);
        let run = |c: &Cell| {
            calls.fetch_add(1, Ordering::Relaxed);
            if c.config.controller == vpd_control::Controller::Sqp && c.config.speed_kmh > 80.0 {
                return Err(Error::Config("boom".into()));
            }
            finished(&c.path, &c.config);
            Ok(Outcome {
                end: EndReason::Finish,
                frames: 1,
                t_s: 0.0,
                s_m: 0.0,
                offset_m: 0.0,
            })
        };
        let s = run_cells(&cells, &plan(&cells), 3, run, |_, _| {}).unwrap();
        assert_eq!((s.cells, s.skipped, s.ran.len(), s.failed.len()), (16, 0, 12, 4));
        assert_eq!(calls.load(Ordering::Relaxed), 16);
        let s = run_cells(&cells, &plan(&cells), 3, run, |_, _| {}).unwrap();
        assert_eq!(
            (s.skipped, s.ran.len(), s.failed.len()),
            (12, 0, 4),
            "only the failed cells run again"
        );
        assert!(s.changed.is_empty());
    }

    #[test]
    fn a_cell_of_another_configuration_runs_again() {
        let dir = tempfile::tempdir().unwrap();
        let mut g = grid();
        g.base.max_distance_m = 800.0;
        let cells = g.cells(dir.path()).unwrap();
        let c = &cells[0];
        std::fs::create_dir_all(c.path.parent().unwrap()).unwrap();
        assert_eq!(cell_state(c), CellState::Missing);
        finished(&c.path, &c.config);
        assert_eq!(cell_state(c), CellState::Finished);
        let mut now = c.clone();
        now.config.max_distance_m = 900.0;
        now.config.steer_delay_ms = Some(10.0);
        assert_eq!(
            cell_state(&now),
            CellState::Changed(vec![
                "max_distance_m 800 -> 900".into(),
                "steer_delay_ms none -> 10".into()
            ])
        );
        std::fs::write(&c.path, b"not parquet").unwrap();
        match cell_state(c) {
            CellState::Changed(d) => assert!(d[0].contains("cannot be read"), "{d:?}"),
            s => panic!("{s:?}"),
        }
    }
}
