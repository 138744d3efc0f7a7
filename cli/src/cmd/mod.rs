//! One module per subcommand: its clap `Args` and a `run` that calls the library crates.
pub mod dataset;
pub mod info;
pub mod ingest;
