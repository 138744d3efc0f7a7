//! Files that ship with vpd (the default model, the training scripts), found at run time: the
//! binary may live in a shared target directory outside the clone, so no path is fixed at build
//! time.
use std::path::{Path, PathBuf};

/// The shipped default perception model, relative to a vpd tree.
pub const DEFAULT_MODEL: &str = "models/mtunet-compact.onnx";

/// Where a shipped file is looked for, in order: `$VPD_ROOT/REL`; REL in the working directory
/// and each of its parents (a clone's working tree); REL beside the binary and in each of its
/// parents, and `share/vpd/REL` beside them (an installed layout).
pub fn candidates(rel: &str) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Some(root) = std::env::var_os("VPD_ROOT") {
        out.push(Path::new(&root).join(rel));
    }
    if let Ok(cwd) = std::env::current_dir() {
        out.extend(cwd.ancestors().map(|d| d.join(rel)));
    }
    if let Some(dir) = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(Path::to_path_buf))
    {
        for d in dir.ancestors() {
            out.push(d.join(rel));
            out.push(d.join("share/vpd").join(rel));
        }
    }
    out
}

/// The first existing candidate of `rel`, or an error that lists where it looked.
pub fn find(rel: &str) -> anyhow::Result<PathBuf> {
    let c = candidates(rel);
    if let Some(p) = c.iter().find(|p| p.is_file()) {
        return Ok(p.clone());
    }
    let shown: Vec<String> = c.iter().take(6).map(|p| p.display().to_string()).collect();
    anyhow::bail!(
        "{rel} not found (looked in $VPD_ROOT, the working directory and its parents, and beside the binary: {}{}); \
         run vpd from a vpd checkout, set VPD_ROOT to one, or name the file",
        shown.join(", "),
        if c.len() > 6 { ", ..." } else { "" }
    )
}

/// The model to use: `--model`, else `$VPD_MODEL`, else the shipped default model.
pub fn model(flag: Option<&Path>) -> anyhow::Result<PathBuf> {
    if let Some(p) = flag {
        return Ok(p.to_path_buf());
    }
    if let Some(p) = std::env::var_os("VPD_MODEL") {
        return Ok(PathBuf::from(p));
    }
    find(DEFAULT_MODEL).map_err(|e| anyhow::anyhow!("no --model given and {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_shipped_model_from_the_working_tree() {
        // Tests run in the crate's folder (cli/), a child of the tree holding models/.
        let p = find(DEFAULT_MODEL).unwrap();
        assert!(p.ends_with(DEFAULT_MODEL), "{}", p.display());
        let e = find("models/no-such-model.onnx").unwrap_err().to_string();
        assert!(e.contains("no-such-model.onnx not found"), "{e}");
    }
}
