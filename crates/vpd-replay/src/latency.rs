//! The latency model: how long after a control tick its command reaches the actuator, and the
//! delay queue that holds commands until then.
//!
//! A command computed at time t from the perception estimate of the latest camera frame reaches
//! the actuator at t + delay (the plant's own actuator delay comes on top, inside the plant):
//!
//! - steering: perception (MTUNet inference) + VPC (when the controller uses it) + lateral solve;
//! - throttle and brake: the longitudinal solve (the radar gives the gap; no image is needed).
//!
//! `paper` takes the times of Table IX (MTUNet 24.52 ms, VPC 15.56 ms, CILQR 0.58 / 0.65 ms, SQP
//! 9.70 / 14.01 ms); `measured` this machine's times of each step as the run goes; `fixed:MS` one
//! delay for every command. The queue is a pipeline: a command never overtakes an earlier one
//! (with measured times a fast solve after a slow one waits for it), which is how a single
//! compute thread behaves.

use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;
use vpd_control::Controller;

/// Table IX of the paper, milliseconds.
pub mod paper {
    pub const MTUNET_MS: f64 = 24.52;
    pub const VPC_MS: f64 = 15.56;
    pub const CILQR_LATERAL_MS: f64 = 0.58;
    pub const CILQR_LONGITUDINAL_MS: f64 = 0.65;
    pub const SQP_LATERAL_MS: f64 = 9.70;
    pub const SQP_LONGITUDINAL_MS: f64 = 14.01;
}

/// `--latency measured|paper|fixed:MS`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LatencyProfile {
    Measured,
    Paper,
    Fixed { ms: f64 },
}

impl FromStr for LatencyProfile {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "measured" => Ok(LatencyProfile::Measured),
            "paper" => Ok(LatencyProfile::Paper),
            _ => {
                let ms = s
                    .strip_prefix("fixed:")
                    .or_else(|| s.strip_prefix("fixed-"))
                    .and_then(|v| v.trim_end_matches("ms").parse::<f64>().ok())
                    .filter(|v| v.is_finite() && *v >= 0.0)
                    .ok_or_else(|| {
                        Error::Config(format!(
                            "latency {s:?}: expected measured, paper or fixed:MS (MS >= 0 milliseconds)"
                        ))
                    })?;
                Ok(LatencyProfile::Fixed { ms })
            }
        }
    }
}

impl fmt::Display for LatencyProfile {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LatencyProfile::Measured => write!(f, "measured"),
            LatencyProfile::Paper => write!(f, "paper"),
            LatencyProfile::Fixed { ms } => write!(f, "fixed:{ms}"),
        }
    }
}

impl LatencyProfile {
    /// A label safe in a Hive partition value (no ':' or '/').
    pub fn label(&self) -> String {
        match self {
            LatencyProfile::Fixed { ms } => format!("fixed-{ms}"),
            other => other.to_string(),
        }
    }
}

/// Where the compute times of a profile sit in the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LatencyTiming {
    /// Each delay is a delay of what takes that long: a frame's estimate reaches the controllers
    /// after the perception (and, for VPC controllers, the lane fit VPC needs); a command reaches
    /// the actuator after its solve. The IMU (speed, yaw rate) is read fresh by each solve.
    #[default]
    Physical,
    /// The whole chain delays the command: the controllers see the latest frame's estimate at
    /// once and their command waits for perception + VPC + solve (the IMU is as old as the
    /// command). The same frame-to-actuator delay as `physical`; older inputs.
    Chain,
    /// The world waits for perception and control (a simulator stepping with its driver): no
    /// compute delay; the camera and control rates and the actuator's own delay remain.
    Sync,
}

impl LatencyTiming {
    pub const ALL: [LatencyTiming; 3] = [LatencyTiming::Physical, LatencyTiming::Chain, LatencyTiming::Sync];
    pub fn name(self) -> &'static str {
        match self {
            LatencyTiming::Physical => "physical",
            LatencyTiming::Chain => "chain",
            LatencyTiming::Sync => "sync",
        }
    }
}

impl fmt::Display for LatencyTiming {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for LatencyTiming {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|t| t.name() == s)
            .ok_or_else(|| Error::Config(format!("latency timing {s:?}: expected physical, chain or sync")))
    }
}

/// The delays of one tick, milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Delays {
    /// From a camera frame to its estimate reaching the controllers.
    pub estimate_ms: f64,
    /// From a lateral solve's start to its steering command reaching the actuator.
    pub steer_ms: f64,
    /// From a longitudinal solve's start to its command reaching the actuator.
    pub lon_ms: f64,
}

impl Delays {
    /// Camera frame to actuator (before the actuator's own delay).
    pub fn frame_to_steer_ms(&self) -> f64 {
        self.estimate_ms + self.steer_ms
    }
}

/// Which solver family a controller uses, for the paper's times.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SolverFamily {
    Cilqr,
    Sqp,
    /// Stanley: a closed-form law; Table IX has no time for it, so 0.
    Closed,
}

/// The family and VPC use of a controller.
pub fn controller_family(c: Controller) -> (SolverFamily, bool) {
    let family = match c {
        Controller::VpcCilqr | Controller::Cilqr => SolverFamily::Cilqr,
        Controller::VpcSqp | Controller::Sqp => SolverFamily::Sqp,
        Controller::Stanley => SolverFamily::Closed,
    };
    (family, c.uses_vpc())
}

/// The compute times of one tick, milliseconds, as measured.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepTimes {
    /// Perception of the frame the tick used (inference, or the oracle's noise model).
    pub perception_ms: f64,
    /// The lane fit VPC needs (post-processing).
    pub vpc_ms: f64,
    pub lateral_ms: f64,
    pub longitudinal_ms: f64,
}

/// Delays for one controller under a profile.
#[derive(Debug, Clone, Copy)]
pub struct LatencyModel {
    profile: LatencyProfile,
    family: SolverFamily,
    vpc: bool,
}

impl LatencyModel {
    pub fn new(profile: LatencyProfile, controller: Controller) -> Self {
        let (family, vpc) = controller_family(controller);
        LatencyModel { profile, family, vpc }
    }

    pub fn profile(&self) -> LatencyProfile {
        self.profile
    }

    /// The delays of a tick under `timing`, from the profile's times.
    pub fn delays(&self, measured: &StepTimes, timing: LatencyTiming) -> Delays {
        let (perception, vpc, lat, lon) = self.parts_ms(measured);
        match timing {
            LatencyTiming::Sync => Delays::default(),
            LatencyTiming::Chain => Delays {
                estimate_ms: 0.0,
                steer_ms: perception + vpc + lat,
                lon_ms: lon,
            },
            LatencyTiming::Physical => Delays {
                estimate_ms: perception + vpc,
                steer_ms: lat,
                lon_ms: lon,
            },
        }
    }

    /// (perception, VPC's lane fit when used, lateral solve, longitudinal solve), milliseconds.
    /// `fixed:MS` puts MS on the perception and on the longitudinal solve.
    fn parts_ms(&self, measured: &StepTimes) -> (f64, f64, f64, f64) {
        match self.profile {
            LatencyProfile::Fixed { ms } => (ms, 0.0, 0.0, ms),
            LatencyProfile::Paper => {
                let (lat, lon) = match self.family {
                    SolverFamily::Cilqr => (paper::CILQR_LATERAL_MS, paper::CILQR_LONGITUDINAL_MS),
                    SolverFamily::Sqp => (paper::SQP_LATERAL_MS, paper::SQP_LONGITUDINAL_MS),
                    // Stanley steers in closed form; its longitudinal side is the CILQR.
                    SolverFamily::Closed => (0.0, paper::CILQR_LONGITUDINAL_MS),
                };
                let vpc = if self.vpc { paper::VPC_MS } else { 0.0 };
                (paper::MTUNET_MS, vpc, lat, lon)
            }
            LatencyProfile::Measured => {
                let vpc = if self.vpc { measured.vpc_ms } else { 0.0 };
                (
                    measured.perception_ms,
                    vpc,
                    measured.lateral_ms,
                    measured.longitudinal_ms,
                )
            }
        }
    }

    /// (steering delay, longitudinal delay), milliseconds, with the whole chain on the command
    /// (`LatencyTiming::Chain`).
    pub fn delays_ms(&self, measured: &StepTimes) -> (f64, f64) {
        let d = self.delays(measured, LatencyTiming::Chain);
        (d.steer_ms, d.lon_ms)
    }
}

/// A fixed-capacity FIFO of timed values: values go in with the time they become due and come
/// out, in order, once due. Allocated once; pushing into a full queue drops the oldest value
/// (which can only happen when the delay exceeds capacity x tick).
#[derive(Debug, Clone)]
pub struct DelayQueue<T: Copy> {
    buf: Vec<(u64, T)>,
    head: usize,
    len: usize,
    last_due: u64,
}

impl<T: Copy + Default> DelayQueue<T> {
    pub fn with_capacity(cap: usize) -> Self {
        DelayQueue {
            buf: vec![(0, T::default()); cap.max(1)],
            head: 0,
            len: 0,
            last_due: 0,
        }
    }

    /// Enqueues `value` due at `due_ns`; a value never becomes due before an earlier one.
    pub fn push(&mut self, due_ns: u64, value: T) {
        let due = due_ns.max(self.last_due);
        self.last_due = due;
        let cap = self.buf.len();
        if self.len == cap {
            self.head = (self.head + 1) % cap;
            self.len -= 1;
        }
        let tail = (self.head + self.len) % cap;
        self.buf[tail] = (due, value);
        self.len += 1;
    }

    /// The latest value due at `now_ns`, removing it and every earlier one; None when nothing
    /// became due.
    pub fn pop_due(&mut self, now_ns: u64) -> Option<T> {
        let cap = self.buf.len();
        let mut out = None;
        while self.len > 0 && self.buf[self.head].0 <= now_ns {
            out = Some(self.buf[self.head].1);
            self.head = (self.head + 1) % cap;
            self.len -= 1;
        }
        out
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

/// Milliseconds to nanoseconds, rounded (negative values clamp to 0).
pub fn ms_to_ns(ms: f64) -> u64 {
    (ms.max(0.0) * 1e6).round() as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_profiles() {
        assert_eq!("paper".parse::<LatencyProfile>().unwrap(), LatencyProfile::Paper);
        assert_eq!(
            "measured".parse::<LatencyProfile>().unwrap(),
            LatencyProfile::Measured
        );
        assert_eq!(
            "fixed:12.5".parse::<LatencyProfile>().unwrap(),
            LatencyProfile::Fixed { ms: 12.5 }
        );
        assert_eq!(
            "fixed-3".parse::<LatencyProfile>().unwrap(),
            LatencyProfile::Fixed { ms: 3.0 }
        );
        for bad in ["", "fixed:", "fixed:-1", "fixed:nan", "slow"] {
            let e = bad.parse::<LatencyProfile>().unwrap_err().to_string();
            assert!(e.contains("expected measured, paper or fixed:MS"), "{bad}: {e}");
        }
        let f = LatencyProfile::Fixed { ms: 20.0 };
        assert_eq!(f.to_string().parse::<LatencyProfile>().unwrap(), f);
        assert_eq!(f.label().parse::<LatencyProfile>().unwrap(), f);
    }

    #[test]
    fn paper_delays_are_table_ix() {
        let z = StepTimes::default();
        let (lat, lon) = LatencyModel::new(LatencyProfile::Paper, Controller::VpcCilqr).delays_ms(&z);
        assert!((lat - (24.52 + 15.56 + 0.58)).abs() < 1e-12);
        assert!((lon - 0.65).abs() < 1e-12);
        let (lat, lon) = LatencyModel::new(LatencyProfile::Paper, Controller::Sqp).delays_ms(&z);
        assert!((lat - (24.52 + 9.70)).abs() < 1e-12);
        assert!((lon - 14.01).abs() < 1e-12);
        let (lat, _) = LatencyModel::new(LatencyProfile::Paper, Controller::VpcSqp).delays_ms(&z);
        assert!((lat - (24.52 + 15.56 + 9.70)).abs() < 1e-12);
    }

    #[test]
    fn timings_split_the_same_chain() {
        let z = StepTimes::default();
        let m = LatencyModel::new(LatencyProfile::Paper, Controller::VpcCilqr);
        let p = m.delays(&z, LatencyTiming::Physical);
        let c = m.delays(&z, LatencyTiming::Chain);
        assert!((p.estimate_ms - (24.52 + 15.56)).abs() < 1e-12 && (p.steer_ms - 0.58).abs() < 1e-12);
        assert!((p.frame_to_steer_ms() - c.frame_to_steer_ms()).abs() < 1e-12);
        assert_eq!(c.estimate_ms, 0.0);
        assert_eq!(m.delays(&z, LatencyTiming::Sync), Delays::default());
        for t in LatencyTiming::ALL {
            assert_eq!(t.name().parse::<LatencyTiming>().unwrap(), t);
        }
    }

    #[test]
    fn measured_adds_vpc_only_for_vpc_controllers() {
        let t = StepTimes {
            perception_ms: 2.0,
            vpc_ms: 1.0,
            lateral_ms: 0.5,
            longitudinal_ms: 0.25,
        };
        assert_eq!(
            LatencyModel::new(LatencyProfile::Measured, Controller::VpcCilqr).delays_ms(&t),
            (3.5, 0.25)
        );
        assert_eq!(
            LatencyModel::new(LatencyProfile::Measured, Controller::Cilqr).delays_ms(&t),
            (2.5, 0.25)
        );
    }

    #[test]
    fn queue_delivers_in_order_once_due() {
        let mut q = DelayQueue::<f64>::with_capacity(4);
        assert_eq!(q.pop_due(0), None);
        q.push(10, 1.0);
        q.push(20, 2.0);
        // A later command due earlier waits for the one before it.
        q.push(15, 3.0);
        assert_eq!(q.pop_due(9), None);
        assert_eq!(q.pop_due(10), Some(1.0));
        assert_eq!(q.pop_due(19), None);
        assert_eq!(q.pop_due(25), Some(3.0), "both due: the newest wins");
        assert!(q.is_empty());
    }

    #[test]
    fn full_queue_drops_the_oldest() {
        let mut q = DelayQueue::<u32>::with_capacity(2);
        q.push(1, 1);
        q.push(2, 2);
        q.push(3, 3);
        assert_eq!(q.len(), 2);
        assert_eq!(q.pop_due(2), Some(2));
        assert_eq!(q.pop_due(3), Some(3));
    }
}
