//! The Stanley lateral baseline (Hoffmann et al., 2007): heading error plus atan of the front
//! axle's cross-track error over speed. It plans nothing and reports no solve.

use crate::controller::{ControlInput, LateralCommand, LateralController};
use crate::params::{ControlParams, StanleyParams};

pub struct Stanley {
    pub params: StanleyParams,
    /// Distance from the centre of gravity (where the offset is measured) to the front axle, m.
    pub lf_m: f64,
}

impl Stanley {
    pub fn new(params: &ControlParams) -> Self {
        Self {
            params: params.stanley,
            lf_m: params.vehicle.lf_m,
        }
    }

    /// δ = -θ - atan(k e_f / (v + v_soft)), e_f = Δ + lf sin θ the front axle's offset (left
    /// positive), clamped to the steer bound; rad, positive to the left.
    pub fn steer_rad(&self, offset_m: f64, heading_rad: f64, speed_mps: f64) -> f64 {
        let p = &self.params;
        let ef = offset_m + self.lf_m * heading_rad.sin();
        let d = -heading_rad - (p.gain * ef / (speed_mps.max(0.0) + p.soft_speed_mps)).atan();
        if d.is_finite() {
            d.clamp(-p.steer_max_rad, p.steer_max_rad)
        } else {
            0.0
        }
    }
}

impl LateralController for Stanley {
    fn name(&self) -> &'static str {
        "stanley"
    }

    fn step(&mut self, input: &ControlInput) -> LateralCommand {
        let d = self.steer_rad(input.offset_m, input.heading_rad, input.speed_mps);
        LateralCommand {
            steer_cmd: d / self.params.steer_max_rad,
            steer_rad: d,
            vpc_correction: 0.0,
            report: None,
        }
    }

    fn plan(&self, _steer_rad: &mut Vec<f64>, _states: &mut Vec<f64>) -> Option<f64> {
        None
    }

    fn reset(&mut self) {}
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steers_back_toward_the_centre_and_stays_bounded() {
        let s = Stanley::new(&ControlParams::default());
        assert!(s.steer_rad(1.0, 0.0, 20.0) < 0.0, "left of centre steers right");
        assert!(s.steer_rad(-1.0, 0.0, 20.0) > 0.0);
        assert!(s.steer_rad(0.0, 0.1, 20.0) < 0.0, "heading left steers right");
        assert_eq!(s.steer_rad(0.0, 0.0, 20.0), 0.0);
        assert!(s.steer_rad(-100.0, 1.0, 0.0).abs() <= std::f64::consts::PI / 6.0);
        assert_eq!(s.steer_rad(f64::NAN, 0.0, 1.0), 0.0);
    }
}
