//! One module per subcommand: its clap `Args` and a `run` that calls the library crates.
pub mod bench;
pub mod control;
pub mod info;
pub mod ingest;
