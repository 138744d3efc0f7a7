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
        let tmp = tempfile::Builder::new()
            .prefix(&format!(".{name}."))
            .suffix(".tmp")
            .tempfile_in(&dir)
            .map_err(|e| Error::io(&dir, e))?;
        let (file, temp) = tmp.into_parts();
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
