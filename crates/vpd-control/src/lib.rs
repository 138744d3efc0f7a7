//! vpd-control owns the controllers of the paper's sections II-B and II-C: a CILQR solver generic
//! over state and control dimension, the lateral (lane-keeping) and longitudinal (car-following)
//! problems built on it, the PI cruise controller and brake ramp, VPC, and the baselines (SQP
//! on Clarabel, Stanley). It is a pure library: no logging, no files, no MCAP; a solve allocates
//! nothing once its controller exists (the SQP baselines excepted: Clarabel builds its own
//! workspace for every QP).
//!
//! # Sign conventions
//!
//! - Offset Δ: metres from the lane centre to the car, positive when the car is left of centre.
//! - Heading θ: rad, the car's heading minus the road tangent's, positive counter-clockwise (left).
//! - Steer δ and SteerCmd: positive to the left. SteerCmd = δ / (π/6) lies in [-1, 1] (eq. 22).
//! - Curvature κ: 1/m, positive for a left turn.
//! - Gap D: metres from the ego car to the lead car; jerk j = da/dt; AccelCmd in [-1, 1]
//!   (negative asks for deceleration) and BrakeCmd in [0, 1].
//!
//! With these, eq. 19's B column is positive: steering left moves the car left.
//!
//! # Where the parameters are
//!
//! [`params::ControlParams`] holds every value: `Default` is the paper's Table VII and section II;
//! the values the paper leaves open are named there and documented as our choice.
//!
//! # Using it
//!
//! [`controller_by_name`] gives the lateral and longitudinal controller pair for `vpc-cilqr`,
//! `cilqr`, `vpc-sqp`, `sqp` or `stanley`; call `step` with a [`ControlInput`] each tick. For one
//! problem at a time, [`LateralProblem`] / [`LongitudinalProblem`] with [`Cilqr`] or
//! [`sqp::SqpPlanner`], and `objective()` for the exact statement of what was solved.

pub mod barrier;
pub mod bench;
pub mod cilqr;
pub mod controller;
pub mod lateral;
pub mod longitudinal;
pub mod objective;
pub mod params;
pub mod sqp;
pub mod stanley;
pub mod vpc;

pub use cilqr::{Cilqr, CilqrProblem, SolveReport, StageExpansion};
pub use controller::{
    controller_by_name, ControlInput, Controller, ControllerPair, LateralCommand, LateralController,
    LeadObservation, LongitudinalCommand, LongitudinalController, UnknownController, CONTROLLER_NAMES,
};
pub use lateral::{lateral_model, LateralCilqr, LateralProblem};
pub use longitudinal::{
    longitudinal_model, CruiseLogic, LongitudinalCilqr, LongitudinalProblem, LongitudinalSqp, PiController,
};
pub use objective::{ObjectiveSpec, PlanSpec, TermSpec};
pub use params::{
    AccelBarrier, CilqrSettings, ControlParams, FollowParams, LateralModelForm, LateralParams,
    LongitudinalParams, PiParams, StanleyParams, Vehicle, VpcParams,
};
pub use sqp::{LateralSqp, SqpPlanner};
pub use stanley::Stanley;
pub use vpc::Vpc;
