//! Generates the Rust message types from `schemas/*.proto` with prost, and keeps the compiled
//! FileDescriptorSet so every MCAP channel can carry its schema.
use std::path::PathBuf;

fn main() {
    // Read at run time, not compiled in: the build script's binary is reused when the workspace
    // moves (cargo hashes workspace paths relatively), and a baked-in path would point at the old place.
    let manifest_dir = std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR");
    let schemas = PathBuf::from(manifest_dir).join("../../schemas");
    let mut files = Vec::new();
    for pkg in ["foxglove", "vpd"] {
        let dir = schemas.join(pkg);
        let mut entries: Vec<_> = std::fs::read_dir(&dir)
            .unwrap_or_else(|e| panic!("reading {}: {e}", dir.display()))
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|x| x == "proto"))
            .collect();
        entries.sort();
        files.extend(entries);
    }
    println!("cargo:rerun-if-changed={}", schemas.display());
    let out = PathBuf::from(std::env::var("OUT_DIR").unwrap());
    let mut config = prost_build::Config::new();
    config.file_descriptor_set_path(out.join("vpd_descriptors.bin"));
    if let Err(e) = config.compile_protos(&files, &[schemas]) {
        panic!(
            "compiling schemas/*.proto failed: {e}\n\
             vpd needs `protoc` (Debian: apt-get install protobuf-compiler; scripts/setup does this),\n\
             or set PROTOC to its path."
        );
    }
}
