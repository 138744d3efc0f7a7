//! Sweeps: a grid of closed-loop runs (controllers x tracks x speeds x latency profiles x
//! perception), run in parallel, each written to its own Hive partition
//! `controller=…/track=…/speed=…/latency=…/perception=…/part-0.parquet`, so Polars, DuckDB and
//! Spark read the folder as one table. A cell whose file exists is finished (files appear only by
//! an atomic rename) and is not run again, so an interrupted sweep resumes where it stopped.
//!
//! Every cell gets the sweep's seed: the controllers then face the same perception noise, which
//! makes their differences the controllers' own.

use crate::latency::LatencyProfile;
use crate::runs::{fmt_num, sanitize};
use crate::{Error, Outcome, Result, RunConfig};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// The axes of a sweep; the other settings come from `base`.
#[derive(Debug, Clone)]
pub struct Grid {
    pub controllers: Vec<String>,
    pub tracks: Vec<String>,
    pub speeds_kmh: Vec<f64>,
    pub latencies: Vec<LatencyProfile>,
    pub perceptions: Vec<String>,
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
    root.join(format!("controller={}", sanitize(&c.controller)))
        .join(format!("track={}", sanitize(&c.track)))
        .join(format!("speed={}", fmt_num(c.speed_kmh)))
        .join(format!("latency={}", c.latency.label()))
        .join(format!("perception={}", sanitize(&c.perception)))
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
                                controller: ctl.clone(),
                                track: track.clone(),
                                speed_kmh: speed,
                                latency: lat,
                                perception: per.clone(),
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

/// What a sweep did.
#[derive(Debug, Default)]
pub struct SweepSummary {
    pub cells: usize,
    /// Already finished before this sweep started.
    pub skipped: usize,
    pub ran: Vec<(PathBuf, Outcome)>,
    pub failed: Vec<(PathBuf, String)>,
}

/// Runs the unfinished cells on `jobs` threads; `run` writes one cell's file, `done` is called
/// after each (for progress). A failing cell is reported and the others go on.
pub fn run_cells<R, D>(cells: &[Cell], jobs: usize, run: R, done: D) -> Result<SweepSummary>
where
    R: Fn(&Cell) -> Result<Outcome> + Sync,
    D: Fn(&Cell, &std::result::Result<Outcome, String>) + Sync,
{
    use rayon::prelude::*;
    let todo: Vec<&Cell> = cells.iter().filter(|c| !c.path.exists()).collect();
    let summary = Mutex::new(SweepSummary {
        cells: cells.len(),
        skipped: cells.len() - todo.len(),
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
    use std::sync::atomic::{AtomicUsize, Ordering};

    fn grid() -> Grid {
        Grid {
            controllers: vec!["vpc-cilqr".into(), "sqp".into()],
            tracks: vec!["track-a".into(), "torcs:/x/y/g-track-3.xml".into()],
            speeds_kmh: vec![76.0, 80.5],
            latencies: vec![LatencyProfile::Paper, LatencyProfile::Fixed { ms: 20.0 }],
            perceptions: vec!["oracle".into()],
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

    #[test]
    fn finished_cells_are_skipped_and_failures_reported() {
        let dir = tempfile::tempdir().unwrap();
        let cells = grid().cells(dir.path()).unwrap();
        let calls = AtomicUsize::new(0);
        let run = |c: &Cell| {
            calls.fetch_add(1, Ordering::Relaxed);
            if c.config.controller == "sqp" && c.config.speed_kmh > 80.0 {
                return Err(Error::Config("boom".into()));
            }
            std::fs::write(&c.path, b"done").unwrap();
            Ok(Outcome {
                end: EndReason::Finish,
                frames: 1,
                t_s: 0.0,
                s_m: 0.0,
                offset_m: 0.0,
            })
        };
        let s = run_cells(&cells, 3, run, |_, _| {}).unwrap();
        assert_eq!((s.cells, s.skipped, s.ran.len(), s.failed.len()), (16, 0, 12, 4));
        assert_eq!(calls.load(Ordering::Relaxed), 16);
        let s = run_cells(&cells, 3, run, |_, _| {}).unwrap();
        assert_eq!(
            (s.skipped, s.ran.len(), s.failed.len()),
            (12, 0, 4),
            "only the failed cells run again"
        );
    }
}
