use crate::{Error, Result};
use std::fs::File;
use std::path::{Path, PathBuf};
use tempfile::TempPath;

/// An output file written beside its target under a temporary name and renamed into place by
/// [`AtomicFile::commit`]. Dropped without a commit, the temporary file is removed, so a failed run
/// never leaves a partial output (and never clobbers an older good one).
pub struct AtomicFile {
    target: PathBuf,
    temp: TempPath,
}

impl AtomicFile {
    /// Creates the temporary file beside `target`. Fails, naming the folder, when the target's
    /// folder does not exist.
    pub fn create(target: impl AsRef<Path>) -> Result<(Self, File)> {
        let target = target.as_ref().to_path_buf();
        let dir = match target.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        if !dir.is_dir() {
            return Err(Error::MissingOutputDir(dir));
        }
        let name = target
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        remove_stale(&dir, &name);
        let tmp = tempfile::Builder::new()
            .prefix(&format!(".{name}."))
            .suffix(".tmp")
            .tempfile_in(&dir)
            .map_err(|e| Error::io(&dir, e))?;
        let (file, temp) = tmp.into_parts();
        // Held until the file is closed (at commit, or by the process ending): the mark of a
        // temporary file still being written, which `remove_stale` leaves alone.
        file.lock().map_err(|e| Error::io(temp.to_path_buf(), e))?;
        Ok((AtomicFile { target, temp }, file))
    }

    /// The final path.
    pub fn target(&self) -> &Path {
        &self.target
    }

    /// The temporary path being written.
    pub fn temp_path(&self) -> &Path {
        &self.temp
    }

    /// Renames the temporary file onto the target. `file` must be flushed by the caller.
    pub fn commit(self, file: File) -> Result<()> {
        // tempfile creates 0600; an output is an ordinary file, readable by others as any file
        // the user writes (0644, as with the default umask).
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            file.set_permissions(std::fs::Permissions::from_mode(0o644))
                .map_err(|e| Error::io(self.temp.to_path_buf(), e))?;
        }
        file.sync_all()
            .map_err(|e| Error::io(self.temp.to_path_buf(), e))?;
        drop(file);
        let target = self.target;
        self.temp
            .persist(&target)
            .map_err(|e| Error::io(&target, e.error))?;
        Ok(())
    }
}

/// Temporary files older than this, unlocked, are taken as left by a run that was killed.
const STALE_AFTER: std::time::Duration = std::time::Duration::from_secs(5);

/// Removes temporary files `.NAME.XXXXXX.tmp` for the target `name` in `dir` that a killed or
/// aborted run left: regular files, not locked by a live writer, not modified in the last
/// [`STALE_AFTER`]. Failures are only logged: cleaning up never stops a run.
fn remove_stale(dir: &Path, name: &str) {
    let prefix = format!(".{name}.");
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let file_name = entry.file_name();
        let Some(f) = file_name.to_str() else {
            continue;
        };
        let Some(random) = f.strip_prefix(&prefix).and_then(|r| r.strip_suffix(".tmp")) else {
            continue;
        };
        if random.len() != 6 || !random.chars().all(|c| c.is_ascii_alphanumeric()) {
            continue;
        }
        let path = entry.path();
        let Ok(meta) = std::fs::symlink_metadata(&path) else {
            continue;
        };
        let old = meta
            .modified()
            .ok()
            .and_then(|m| m.elapsed().ok())
            .is_some_and(|age| age >= STALE_AFTER);
        if !meta.file_type().is_file() || !old {
            continue;
        }
        let Ok(file) = File::open(&path) else {
            continue;
        };
        if file.try_lock().is_err() {
            continue; // a live writer holds it
        }
        match std::fs::remove_file(&path) {
            Ok(()) => tracing::info!(
                "removed {}, left by an earlier run that did not finish",
                path.display()
            ),
            Err(e) => tracing::warn!("could not remove the stale {}: {e}", path.display()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, SystemTime};

    fn temps(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".tmp"))
            .collect();
        v.sort();
        v
    }

    fn age(path: &Path) {
        let f = File::options().write(true).open(path).unwrap();
        f.set_modified(SystemTime::now() - Duration::from_secs(60))
            .unwrap();
    }

    /// Before: a killed run's `.NAME.XXXXXX.tmp` stayed beside the target for good.
    #[test]
    fn a_stale_temporary_file_is_removed_by_the_next_run() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("out.mcap");
        let stale = dir.path().join(".out.mcap.aB3xYz.tmp");
        std::fs::write(&stale, b"partial").unwrap();
        age(&stale);
        // Another target's temporary file, and a user's file that merely looks alike, stay.
        let other = dir.path().join(".other.mcap.aB3xYz.tmp");
        std::fs::write(&other, b"x").unwrap();
        age(&other);
        let alike = dir.path().join(".out.mcap.not-ours.tmp");
        std::fs::write(&alike, b"x").unwrap();
        age(&alike);
        let (atomic, file) = AtomicFile::create(&target).unwrap();
        assert!(!stale.exists());
        assert!(other.exists() && alike.exists());
        atomic.commit(file).unwrap();
        assert!(target.exists());
        assert_eq!(temps(dir.path()).len(), 2);
    }

    #[test]
    fn a_live_writers_temporary_file_is_left_alone() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("out.mcap");
        let (first, file) = AtomicFile::create(&target).unwrap();
        age(first.temp_path());
        let (second, file2) = AtomicFile::create(&target).unwrap();
        assert!(first.temp_path().exists(), "a locked temporary file was removed");
        first.commit(file).unwrap();
        drop((second, file2));
        assert!(temps(dir.path()).is_empty());
    }

    #[test]
    fn a_failed_write_removes_its_temporary_file() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("out.mcap");
        {
            let (atomic, _file) = AtomicFile::create(&target).unwrap();
            assert!(atomic.temp_path().exists());
            // An error path drops the AtomicFile without commit.
        }
        assert!(temps(dir.path()).is_empty());
        assert!(!target.exists());
    }
}
