//! One module per subcommand: its clap `Args` and a `run` that calls the library crates.
pub mod bench;
pub mod control;
pub mod dataset;
pub mod export;
pub mod infer;
pub mod info;
pub mod ingest;
pub mod label;
pub mod logtools;
pub mod replay;
pub mod report;
pub mod select;
pub mod sweep;
pub mod synth;
pub mod track;
