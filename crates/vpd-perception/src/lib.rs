//! vpd-perception owns the perception runtime: MTUNet (any model following DESIGN.md's model
//! contract, decoded as training/README.md documents) through ONNX Runtime ([`runtime`]: the `ort`
//! crate, libonnxruntime.so loaded at run time), pre-processing of camera frames ([`preprocess`]),
//! the lane post-processing of the paper's section II-C ([`lanes`], on the camera model of
//! [`camera`] and the grid DBSCAN of [`dbscan`]), detection decoding and radar association
//! ([`detect`]), the stateful per-frame perceiver that turns a frame's outputs into the estimate
//! the controllers get (the paper's 8-frame average or a Kalman filter with the ego's motion,
//! [`perceiver`]), the parallel batch pass over a log that `vpd infer` runs ([`engine`],
//! [`pipeline`]) and the measurements of `vpd bench perception` ([`bench`]).
//!
//! Where it departs from the paper, and why:
//! - The two ego-lane lines are fitted as concentric arcs plus a weak cubic
//!   (y = F + D x + a (x² + y²) + e x³, still one linear least-squares solve) rather than plain
//!   quadratics: over 20 m of a 30 m-radius bend a quadratic misses by 0.7 m, which moves the
//!   offset at the car by half a metre. The published vpd.LanePolynomial is the quadratic Taylor
//!   expansion of each line at the camera's ground point, so consumers see the paper's form.
//! - The 8-frame average is of the per-frame estimates (offset, curvature at 0 and 10 m) over the
//!   last 8 frames where both lines were found, in frame order, not of the mask images: the
//!   masks of a moving car do not line up from frame to frame, the estimates do.
pub mod bench;
pub mod camera;
pub mod dbscan;
pub mod detect;
pub mod engine;
mod error;
pub mod lanes;
pub mod perceiver;
pub mod pipeline;
pub mod preprocess;
pub mod render;
pub mod runtime;

pub use error::{Error, Result};
pub use runtime::{Model, ModelConventions, Outputs, SessionOptions};
