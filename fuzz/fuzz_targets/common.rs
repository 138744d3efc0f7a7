//! What the targets share: a scratch folder of this process (the readers take paths, as the
//! commands do), removed and made again for each input.
#![allow(dead_code)]
use std::path::PathBuf;

pub fn scratch() -> PathBuf {
    let d = std::env::temp_dir().join(format!("vpd-fuzz-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch folder");
    d
}

pub fn write(path: &std::path::Path, data: &[u8]) {
    if let Some(p) = path.parent() {
        std::fs::create_dir_all(p).expect("scratch subfolder");
    }
    std::fs::write(path, data).expect("scratch file");
}
