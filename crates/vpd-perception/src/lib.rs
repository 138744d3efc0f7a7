//! vpd-perception owns the perception runtime: MTUNet (any model following DESIGN.md's model
//! contract) through ONNX Runtime ([`runtime`], the `ort` crate with the library loaded at run
//! time), pre-processing of camera frames ([`preprocess`]), the lane post-processing of the
//! paper's section II-C ([`lanes`], on the camera model of [`camera`] and the grid DBSCAN of
//! [`dbscan`]), detection decoding and radar association ([`detect`]), the batch pass over a log
//! that `vpd infer` runs ([`pipeline`]) and the measurements of `vpd bench perception` ([`bench`]).
pub mod bench;
pub mod camera;
pub mod dbscan;
pub mod detect;
pub mod engine;
mod error;
pub mod lanes;
pub mod pipeline;
pub mod preprocess;
pub mod render;
pub mod runtime;

pub use error::{Error, Result};
pub use runtime::{Model, ModelConventions, Outputs, SessionOptions};
