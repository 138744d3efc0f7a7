//! One module per subcommand: its clap `Args` and a `run` that calls the library crates.
pub mod bench;
pub mod info;
pub mod ingest;
pub mod synth;
pub mod track;
