//! The two controller traits replay drives, their input and outputs, and the constructor by name.

use crate::cilqr::SolveReport;
use crate::lateral::LateralCilqr;
use crate::longitudinal::{LongitudinalCilqr, LongitudinalSqp};
use crate::params::ControlParams;
use crate::sqp::LateralSqp;
use crate::stanley::Stanley;
use serde::{Deserialize, Serialize};

/// What the lead car looks like to the radar.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LeadObservation {
    /// Distance from the ego car to the lead car, m.
    pub gap_m: f64,
    /// Lead speed, m/s.
    pub speed_mps: f64,
    /// Lead acceleration, m/s² (the paper assumes 0).
    pub accel_mps2: f64,
}

/// One control tick's view of the world (the perception estimate, ego state and radar).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct ControlInput {
    /// Offset of the car from the lane centre, m, positive to the left.
    pub offset_m: f64,
    /// Heading relative to the road tangent, rad, positive counter-clockwise (to the left).
    pub heading_rad: f64,
    /// Offset and heading rates. The paper assumes both 0 (section II-B); replay leaves them 0.
    pub offset_rate_mps: f64,
    pub heading_rate_radps: f64,
    /// Road curvature at the car and 10 m ahead, 1/m, positive for a left turn.
    pub curvature_0: f64,
    pub curvature_10: f64,
    /// The sharpest curvature the perception saw within its view ahead, 1/m, for the
    /// curve-speed limit only (0 or NaN: none beyond the two above).
    pub curvature_ahead: f64,
    /// Ego speed, m/s, and acceleration, m/s².
    pub speed_mps: f64,
    pub accel_mps2: f64,
    /// Cruise speed the PI controller tracks, m/s.
    pub target_speed_mps: f64,
    pub lead: Option<LeadObservation>,
    /// Time since the previous tick, s (integrates the PI term).
    pub dt_s: f64,
}

impl ControlInput {
    /// The perceived curvatures the curve-speed limit reads: at the car, at the look-ahead and
    /// the sharpest within the view ahead.
    pub fn perceived_curvatures(&self) -> [f64; 3] {
        [self.curvature_0, self.curvature_10, self.curvature_ahead]
    }
}

/// A lateral controller's command.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LateralCommand {
    /// Normalised steering command in [-1, 1] (eq. 22, or eq. 34 with VPC), positive to the left.
    pub steer_cmd: f64,
    /// steer_cmd times the steer bound (π/6), rad.
    pub steer_rad: f64,
    /// What VPC added to steer_cmd (eq. 34), normalised units; 0 without VPC.
    pub vpc_correction: f64,
    /// The solve's report; None for controllers that do not optimise (Stanley).
    pub report: Option<SolveReport>,
}

/// A longitudinal controller's command.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct LongitudinalCommand {
    /// Normalised acceleration command, tanh(PI) (eq. 24) plus j0* when following (eq. 28),
    /// clamped to [-1, 1]; negative asks for deceleration. Held at or below 0 while braking.
    pub accel_cmd: f64,
    /// Brake command in [0, 1]: 0 at `brake_gap_m`, rising linearly to 1 at `full_brake_gap_m`.
    pub brake_cmd: f64,
    /// First planned jerk j0*, m/s³ (0 when not following).
    pub jerk_mps3: f64,
    /// Whether a slower lead within range was being followed (the CILQR/SQP ran).
    pub following: bool,
    /// The cruise speed of this tick, m/s: the set speed held to the curve-speed limit of the
    /// perceived curvature (the PI's reference unless a slower lead is followed).
    pub cruise_speed_mps: f64,
    /// The solve's report when the planner ran.
    pub report: Option<SolveReport>,
}

/// A steering controller, called once per control tick.
pub trait LateralController: Send {
    fn name(&self) -> &'static str;
    fn step(&mut self, input: &ControlInput) -> LateralCommand;
    /// The last planned horizon: fills N steer angles (rad) and N+1 states [offset, offset rate,
    /// heading, heading rate] row-major, reusing the buffers; returns dt, or None without a plan.
    fn plan(&self, steer_rad: &mut Vec<f64>, states: &mut Vec<f64>) -> Option<f64>;
    /// Forget all state (warm start); the next step starts cold.
    fn reset(&mut self);
}

/// A speed and gap controller, called once per control tick.
pub trait LongitudinalController: Send {
    fn name(&self) -> &'static str;
    fn step(&mut self, input: &ControlInput) -> LongitudinalCommand;
    /// The last planned horizon: N jerks (m/s³) and N+1 states [gap, speed, acceleration]
    /// row-major; returns dt, or None when no plan was made (cruising).
    fn plan(&self, jerk_mps3: &mut Vec<f64>, states: &mut Vec<f64>) -> Option<f64>;
    /// Forget all state (warm start, PI integral).
    fn reset(&mut self);
}

/// The controller names replay accepts.
pub const CONTROLLER_NAMES: [&str; 5] = {
    let mut names = [""; 5];
    let mut i = 0;
    while i < names.len() {
        names[i] = Controller::ALL[i].name();
        i += 1;
    }
    names
};

#[derive(Debug, thiserror::Error)]
#[error("unknown controller {0:?}: expected one of vpc-cilqr, cilqr, vpc-sqp, sqp, stanley")]
pub struct UnknownController(pub String);

/// A controller pair.
pub type ControllerPair = (Box<dyn LateralController>, Box<dyn LongitudinalController>);

/// The controller pairs of the paper's Table VIII, and Stanley steering as a classical reference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Controller {
    /// Lateral CILQR with VPC's look-ahead correction; longitudinal CILQR.
    #[default]
    VpcCilqr,
    /// Lateral CILQR; longitudinal CILQR.
    Cilqr,
    /// The SQP baselines (Clarabel QPs), lateral with VPC.
    VpcSqp,
    /// The SQP baselines.
    Sqp,
    /// Stanley steering; longitudinal CILQR.
    Stanley,
}

impl Controller {
    pub const ALL: [Controller; 5] = [
        Controller::VpcCilqr,
        Controller::Cilqr,
        Controller::VpcSqp,
        Controller::Sqp,
        Controller::Stanley,
    ];

    /// The name on the command line and in the metadata.
    pub const fn name(self) -> &'static str {
        match self {
            Controller::VpcCilqr => "vpc-cilqr",
            Controller::Cilqr => "cilqr",
            Controller::VpcSqp => "vpc-sqp",
            Controller::Sqp => "sqp",
            Controller::Stanley => "stanley",
        }
    }

    /// VPC corrects the lateral command (its lane fit is on the latency chain).
    pub fn uses_vpc(self) -> bool {
        matches!(self, Controller::VpcCilqr | Controller::VpcSqp)
    }

    /// The SQP baselines (Table IX's SQP solve times).
    pub fn is_sqp(self) -> bool {
        matches!(self, Controller::VpcSqp | Controller::Sqp)
    }

    /// The lateral and longitudinal controllers: `vpc-cilqr` and `cilqr` pair the lateral CILQR
    /// (with or without VPC) with the longitudinal CILQR; `vpc-sqp` and `sqp` the SQP baselines;
    /// `stanley` pairs Stanley steering with the longitudinal CILQR.
    pub fn pair(self, params: &ControlParams) -> ControllerPair {
        match self {
            Controller::VpcCilqr => (
                Box::new(LateralCilqr::new(params, true)),
                Box::new(LongitudinalCilqr::new(params)),
            ),
            Controller::Cilqr => (
                Box::new(LateralCilqr::new(params, false)),
                Box::new(LongitudinalCilqr::new(params)),
            ),
            Controller::VpcSqp => (
                Box::new(LateralSqp::new(params, true)),
                Box::new(LongitudinalSqp::new(params)),
            ),
            Controller::Sqp => (
                Box::new(LateralSqp::new(params, false)),
                Box::new(LongitudinalSqp::new(params)),
            ),
            Controller::Stanley => (
                Box::new(Stanley::new(params)),
                Box::new(LongitudinalCilqr::new(params)),
            ),
        }
    }
}

impl std::fmt::Display for Controller {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Controller {
    type Err = UnknownController;
    fn from_str(s: &str) -> Result<Self, UnknownController> {
        Controller::ALL
            .into_iter()
            .find(|c| c.name() == s)
            .ok_or_else(|| UnknownController(s.to_string()))
    }
}

/// The controller pair of a name (see [`Controller::pair`]).
pub fn controller_by_name(name: &str, params: &ControlParams) -> Result<ControllerPair, UnknownController> {
    Ok(name.parse::<Controller>()?.pair(params))
}
