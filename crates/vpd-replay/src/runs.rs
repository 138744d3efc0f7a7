//! Finding and loading runs: one metrics file, or every `part-*.parquet` under a sweep folder
//! with the `key=value` partition values of its path.

use crate::metrics::{meta, read_metrics, MetricsFile};
use crate::{Error, Outcome, Result, RunConfig};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One run read back.
#[derive(Debug, Clone)]
pub struct Run {
    pub file: MetricsFile,
    /// From the metadata; None when the file has none (not written by vpd replay).
    pub config: Option<RunConfig>,
    /// None when the run did not finish writing its trailer.
    pub outcome: Option<Outcome>,
    /// Hive partition values of the path below the sweep root (empty for a single file).
    pub partition: BTreeMap<String, String>,
}

impl Run {
    pub fn controller(&self) -> String {
        self.partition
            .get("controller")
            .cloned()
            .or_else(|| self.config.as_ref().map(|c| c.controller.to_string()))
            .unwrap_or_else(|| "?".into())
    }
    pub fn track(&self) -> String {
        self.partition
            .get("track")
            .cloned()
            .or_else(|| self.config.as_ref().map(|c| c.track.clone()))
            .unwrap_or_else(|| "?".into())
    }
    pub fn speed_kmh(&self) -> f64 {
        self.config.as_ref().map(|c| c.speed_kmh).unwrap_or(f64::NAN)
    }
    pub fn scenario(&self) -> String {
        self.config
            .as_ref()
            .map(|c| c.scenario.to_string())
            .unwrap_or_else(|| "free".into())
    }
    pub fn latency(&self) -> String {
        self.config
            .as_ref()
            .map(|c| c.latency.to_string())
            .unwrap_or_else(|| "?".into())
    }
    /// Where the latency's delays sit in closed loop (`sync`: the world waits, so Table IX's
    /// profile adds no compute delay); empty for open loop.
    pub fn timing(&self) -> String {
        self.config
            .as_ref()
            .filter(|c| c.mode == crate::Mode::Closed)
            .map(|c| c.timing.to_string())
            .unwrap_or_default()
    }
    pub fn perception(&self) -> String {
        self.config
            .as_ref()
            .map(|c| c.perception.to_string())
            .unwrap_or_else(|| "?".into())
    }
    /// A short label for file names and legends.
    pub fn label(&self) -> String {
        format!(
            "{}_{}_{}kmh_{}_{}",
            self.controller(),
            sanitize(&self.track()),
            fmt_num(self.speed_kmh()),
            sanitize(&self.latency()),
            self.perception()
        )
    }
}

/// Keeps a value usable in a file name or Hive partition: letters, digits, '.', '-', '_'.
pub fn sanitize(s: &str) -> String {
    let name = match s.strip_prefix("torcs:") {
        Some(p) => format!(
            "torcs-{}",
            Path::new(p)
                .file_stem()
                .map(|f| f.to_string_lossy().into_owned())
                .unwrap_or_default()
        ),
        None => s.to_string(),
    };
    name.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | '_') {
                c
            } else {
                '-'
            }
        })
        .collect()
}

/// 76 -> "76", 76.5 -> "76.5".
pub fn fmt_num(v: f64) -> String {
    if v.fract() == 0.0 && v.abs() < 1e15 {
        format!("{}", v as i64)
    } else {
        format!("{v}")
    }
}

/// Loads one run from a metrics file.
pub fn load_run(path: &Path, partition: BTreeMap<String, String>) -> Result<Run> {
    let file = read_metrics(path)?;
    let config = match file.metadata.get(meta::CONFIG) {
        Some(j) => Some(
            serde_json::from_str::<RunConfig>(j)
                .map_err(|e| Error::invalid(path, format!("metadata {}: {e}", meta::CONFIG)))?,
        ),
        None => None,
    };
    let outcome = match file.metadata.get(meta::OUTCOME) {
        Some(j) => Some(
            serde_json::from_str::<Outcome>(j)
                .map_err(|e| Error::invalid(path, format!("metadata {}: {e}", meta::OUTCOME)))?,
        ),
        None => None,
    };
    Ok(Run {
        file,
        config,
        outcome,
        partition,
    })
}

/// The metrics files of `path`: itself when it is a file, else every `*.parquet` below it
/// (sorted, hidden temporary files skipped), each with its partition values.
pub fn find_runs(path: &Path) -> Result<Vec<(PathBuf, BTreeMap<String, String>)>> {
    if path.is_file() {
        return Ok(vec![(path.to_path_buf(), BTreeMap::new())]);
    }
    if !path.is_dir() {
        return Err(Error::invalid(path, "no such file or folder"));
    }
    let mut out = Vec::new();
    walk(path, path, &mut out)?;
    out.sort();
    if out.is_empty() {
        return Err(Error::invalid(path, "no .parquet files below this folder"));
    }
    Ok(out)
}

fn walk(root: &Path, dir: &Path, out: &mut Vec<(PathBuf, BTreeMap<String, String>)>) -> Result<()> {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .collect();
    entries.sort();
    for p in entries {
        let name = p
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        if name.starts_with('.') {
            continue;
        }
        if p.is_dir() {
            walk(root, &p, out)?;
        } else if name.ends_with(".parquet") {
            let mut part = BTreeMap::new();
            if let Ok(rel) = p.strip_prefix(root) {
                for c in rel.parent().into_iter().flat_map(|d| d.components()) {
                    let c = c.as_os_str().to_string_lossy();
                    if let Some((k, v)) = c.split_once('=') {
                        part.insert(k.to_string(), v.to_string());
                    }
                }
            }
            out.push((p, part));
        }
    }
    Ok(())
}

/// Loads every run of a file or sweep folder.
pub fn load_runs(path: &Path) -> Result<Vec<Run>> {
    find_runs(path)?
        .into_iter()
        .map(|(p, part)| load_run(&p, part))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sanitizes_track_specs() {
        assert_eq!(sanitize("track-a"), "track-a");
        assert_eq!(
            sanitize("torcs:/usr/share/games/torcs/tracks/road/g-track-3/g-track-3.xml"),
            "torcs-g-track-3"
        );
        assert_eq!(sanitize("random:7"), "random-7");
        assert_eq!(fmt_num(76.0), "76");
        assert_eq!(fmt_num(76.5), "76.5");
    }

    #[test]
    fn missing_path_is_named() {
        let e = find_runs(Path::new("/no/such/sweep")).unwrap_err().to_string();
        assert!(e.contains("/no/such/sweep"), "{e}");
    }
}
