//! vpd-sim owns vpd's synthetic TORCS-style world: tracks (a curvature profile along arc length
//! integrated to x, y and heading; built-in `track-a` = TORCS g-track-3 and `track-b` = TORCS
//! Brondehach, the paper's Tracks A and B; any TORCS track XML; seeded random tracks), the ego vehicle plant (nonlinear dynamic bicycle with the
//! paper's parameters), a lead car, the front camera and its scanline renderer, the front radar,
//! per-frame ground truth, the data-generation driver and `vpd synth`'s log writer.
//!
//! # Conventions
//! - Axes are ISO 8855: world x, y on the ground, z up; the car's `base_link` has x forward,
//!   y left, z up, on the ground under the centre of gravity. Angles are CCW-positive.
//! - Track coordinates (s, n): s is arc length along the centreline (the centre of the middle
//!   lane), n the lateral distance along the left normal (positive to the left).
//! - Ground truth (schemas/vpd/GroundTruth.proto): `offset` is the car's n minus the centre of
//!   its lane (positive left of the lane centre); `heading` is the car's yaw minus the road's
//!   tangent (positive CCW); curvature is positive for a left turn; road type is left / straight /
//!   right by [`world::ROAD_TYPE_THRESHOLD`] on the curvature at the car.
//! - Steering: wheel angle positive to the left; [`ActuatorCommand::steer_cmd`] is normalised to
//!   [-1, 1] of the +-pi/6 bound.
//! - Camera: see [`camera`] for the optical frame and pixel conventions.
//!
//! Randomness comes from vpd-sim's own generator, so a seed gives the same bytes everywhere.
//!
//! # Closed loop
//! ```
//! use std::sync::Arc;
//! use vpd_sim::{ActuatorCommand, Frame, Track, World, WorldConfig};
//! let track = Arc::new(Track::builtin("track-a")?);
//! let mut world = World::new(track, &WorldConfig { start_speed: 20.0, ..Default::default() });
//! let mut frame = Frame::new(world.camera.intrinsics.width, world.camera.intrinsics.height);
//! let mut rng = vpd_sim::rng::Rng::new(1);
//! for i in 0..40u64 {
//!     world.render(&mut frame); // RGB in frame.rgb, ego-lane mask in frame.mask
//!     let _scan = world.radar_scan(&mut rng, i * 50_000_000);
//!     let gt = world.ground_truth(); // what perfect perception would report
//!     let delta = -0.1 * gt.offset - 0.5 * gt.heading + 2.64 * gt.curvature_10;
//!     let cmd = ActuatorCommand { steer_cmd: delta / world.plant.params.max_steer, accel_cmd: 0.15, brake_cmd: 0.0 };
//!     world.step(0.05, &cmd); // the plant integrates at 1 kHz inside
//!     assert!(!world.departed() && !world.collided());
//! }
//! assert!(world.progress() > 30.0);
//! # Ok::<(), vpd_sim::Error>(())
//! ```

pub mod camera;
pub mod driver;
mod error;
pub mod plant;
pub mod plot;
pub mod render;
pub mod rng;
pub mod synth;
pub mod torcs;
pub mod track;
pub mod world;

pub use camera::{Camera, CameraMsgs};
pub use driver::{Driver, DriverParams};
pub use error::{Error, Result};
pub use plant::{ActuatorCommand, Plant, PlantParams, PlantState};
pub use render::{Frame, Renderer, Scene, Style};
pub use track::{Layout, Pose2, Segment, Track, TrackSummary};
pub use world::{GroundTruthState, LeadCar, RadarParams, SpeedProfile, World, WorldConfig};
