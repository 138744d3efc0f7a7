//! Outputs that never destroy an input: every command that writes a file or a folder checks its
//! outputs here before it reads or writes anything. An output is never one of the command's inputs
//! (the same path once resolved, or the same device and inode: a hard link or a symbolic link to
//! an input counts), and an existing output is replaced only with `--force`. A refusal is a usage
//! error (exit code 2) that names the paths. The writers then build each output beside its target
//! and rename it into place (`vpd_log::AtomicFile`), so a refused or failed run leaves the target
//! as it was.
use std::path::{Path, PathBuf};

/// A mistake in how vpd was called: `main` prints it and exits with 2, as clap does for its own.
#[derive(Debug)]
pub struct UsageError(pub String);

impl std::fmt::Display for UsageError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for UsageError {}

/// A usage error (exit code 2) as an `anyhow::Error`.
pub fn usage(message: impl Into<String>) -> anyhow::Error {
    UsageError(message.into()).into()
}

/// What an existing output folder means to its command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Folder {
    /// The command replaces the whole folder: an existing one needs `--force`, and one that holds
    /// an input is refused.
    Replaced,
    /// As `Replaced`, but an existing empty folder is used without `--force`.
    ReplacedUnlessEmpty,
    /// The command writes files of its own naming into the folder: one that is not empty needs
    /// `--force`.
    FilledUnlessEmpty,
    /// The command adds to the folder, checking each file it writes with [`file`] or resuming
    /// what is there (`vpd sweep`): no `--force` for the folder.
    Added,
}

/// `p` made absolute with every link resolved: the path itself when it exists, else its folder
/// resolved and its name added, else `p` made absolute as written.
fn resolved(p: &Path) -> PathBuf {
    if let Ok(c) = std::fs::canonicalize(p) {
        return c;
    }
    let parent = match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    match (std::fs::canonicalize(parent), p.file_name()) {
        (Ok(d), Some(name)) => d.join(name),
        _ => std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf()),
    }
}

/// Whether `a` and `b` name one file: the same device and inode when both exist (which catches
/// hard links), else the same resolved path.
pub fn same_file(a: &Path, b: &Path) -> bool {
    if let (Ok(x), Ok(y)) = (std::fs::metadata(a), std::fs::metadata(b)) {
        #[cfg(unix)]
        {
            use std::os::unix::fs::MetadataExt;
            return x.dev() == y.dev() && x.ino() == y.ino();
        }
        #[cfg(not(unix))]
        {
            let _ = (x, y);
        }
    }
    resolved(a) == resolved(b)
}

/// Checks that `out` is none of `inputs` (for a file updated in place, such as a label store).
pub fn not_an_input(out: &Path, inputs: &[&Path]) -> anyhow::Result<()> {
    if let Some(i) = inputs.iter().find(|i| same_file(out, i)) {
        return Err(usage(if out == *i {
            format!(
                "{} is both an input and the output: vpd never writes over an input; choose another output",
                out.display()
            )
        } else {
            format!(
                "output {} is the input {} (the same file): vpd never writes over an input; choose another output",
                out.display(),
                i.display()
            )
        }));
    }
    Ok(())
}

/// Checks an output file: not one of `inputs`, not a folder, and not already there unless `force`.
pub fn file(out: &Path, inputs: &[&Path], force: bool) -> anyhow::Result<()> {
    not_an_input(out, inputs)?;
    // symlink_metadata: a dangling link is there too.
    if std::fs::symlink_metadata(out).is_ok() {
        if std::fs::metadata(out).is_ok_and(|m| m.is_dir()) {
            return Err(usage(format!(
                "output {} is a folder: expected a file name",
                out.display()
            )));
        }
        if !force {
            return Err(usage(format!(
                "output {} exists: pass --force to overwrite it",
                out.display()
            )));
        }
    }
    Ok(())
}

/// Checks an output folder: not one of `inputs`, holding none of them when the command replaces it
/// (`--force` would delete them), and not already there unless `force` (as `kind` says).
pub fn folder(out: &Path, inputs: &[&Path], force: bool, kind: Folder) -> anyhow::Result<()> {
    not_an_input(out, inputs)?;
    let Ok(meta) = std::fs::metadata(out) else {
        return Ok(());
    };
    if !meta.is_dir() {
        return Err(usage(format!(
            "output {} exists and is not a folder{}",
            out.display(),
            if matches!(kind, Folder::Replaced | Folder::ReplacedUnlessEmpty) {
                ": vpd replaces only a folder"
            } else {
                ""
            }
        )));
    }
    let root = resolved(out);
    if matches!(kind, Folder::Replaced | Folder::ReplacedUnlessEmpty) {
        if let Some(i) = inputs.iter().find(|i| resolved(i).starts_with(&root)) {
            return Err(usage(format!(
                "the input {} lies in the output folder {}, which the output replaces: choose another output",
                i.display(),
                out.display()
            )));
        }
    }
    let needs_force = match kind {
        Folder::Replaced => true,
        Folder::ReplacedUnlessEmpty | Folder::FilledUnlessEmpty => std::fs::read_dir(out)
            .map_err(|e| anyhow::anyhow!("{}: {e}", out.display()))?
            .next()
            .is_some(),
        Folder::Added => false,
    };
    if needs_force && !force {
        return Err(usage(format!(
            "output {} exists{}: pass --force to overwrite it{}",
            out.display(),
            if kind == Folder::Replaced {
                ""
            } else {
                " and is not empty"
            },
            if kind == Folder::FilledUnlessEmpty {
                " (its files of the same names)"
            } else {
                " (the folder is replaced)"
            }
        )));
    }
    Ok(())
}

/// Checks that a command's outputs are different files (`-o X --record X` would lose one).
pub fn distinct(outputs: &[&Path]) -> anyhow::Result<()> {
    for (i, a) in outputs.iter().enumerate() {
        if let Some(b) = outputs[i + 1..].iter().find(|b| same_file(a, b)) {
            return Err(usage(format!(
                "outputs {} and {} are the same file: give each its own",
                a.display(),
                b.display()
            )));
        }
    }
    Ok(())
}

/// The file of a `torcs:PATH` track spec (an input), if it is one.
pub fn track_file(spec: &str) -> Option<&Path> {
    spec.strip_prefix("torcs:").map(Path::new)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn code(r: anyhow::Result<()>) -> Option<String> {
        r.err().map(|e| {
            assert!(e.downcast_ref::<UsageError>().is_some(), "{e}");
            e.to_string()
        })
    }

    #[test]
    fn refuses_an_input_by_path_link_and_inode() {
        let d = tempfile::tempdir().unwrap();
        let input = d.path().join("in.mcap");
        std::fs::write(&input, b"x").unwrap();
        let e = code(file(&input, &[&input], true)).unwrap();
        assert!(
            e.contains("in.mcap") && e.contains("never writes over an input"),
            "{e}"
        );
        // Another spelling of the same path.
        let dotted = d.path().join(".").join("in.mcap");
        assert!(code(file(&dotted, &[&input], true)).is_some());
        // A hard link and a symbolic link.
        let hard = d.path().join("hard.mcap");
        std::fs::hard_link(&input, &hard).unwrap();
        let e = code(file(&hard, &[&input], true)).unwrap();
        assert!(e.contains("hard.mcap") && e.contains("in.mcap"), "{e}");
        #[cfg(unix)]
        {
            let soft = d.path().join("soft.mcap");
            std::os::unix::fs::symlink(&input, &soft).unwrap();
            assert!(code(file(&soft, &[&input], true)).is_some());
        }
        assert_eq!(std::fs::read(&input).unwrap(), b"x");
    }

    #[test]
    fn an_existing_output_needs_force() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("out.mcap");
        assert!(code(file(&out, &[], false)).is_none(), "a new file is fine");
        std::fs::write(&out, b"old").unwrap();
        let e = code(file(&out, &[], false)).unwrap();
        assert!(
            e.contains("out.mcap") && e.contains("--force to overwrite"),
            "{e}"
        );
        assert!(code(file(&out, &[], true)).is_none());
        let e = code(file(d.path(), &[], true)).unwrap();
        assert!(e.contains("is a folder"), "{e}");
    }

    #[test]
    fn folders() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("ds");
        let input = out.join("a.mcap");
        assert!(code(folder(&out, &[&input], false, Folder::Replaced)).is_none());
        std::fs::create_dir(&out).unwrap();
        assert!(code(folder(&out, &[], false, Folder::ReplacedUnlessEmpty)).is_none());
        let e = code(folder(&out, &[], false, Folder::Replaced)).unwrap();
        assert!(e.contains("--force to overwrite"), "{e}");
        std::fs::write(&input, b"x").unwrap();
        let e = code(folder(&out, &[&input], true, Folder::Replaced)).unwrap();
        assert!(
            e.contains("a.mcap") && e.contains("lies in the output folder"),
            "{e}"
        );
        assert!(code(folder(&out, &[&input], false, Folder::Added)).is_none());
        let e = code(folder(&input, &[], true, Folder::Added)).unwrap();
        assert!(e.contains("not a folder"), "{e}");
        let e = code(distinct(&[&input, &out.join("./a.mcap")])).unwrap();
        assert!(e.contains("same file"), "{e}");
    }
}
