//! Vision predictive control (section II-C, eqs. 31-34): a steering correction from the change of
//! road curvature between the car and the look-ahead point 10 m ahead.

use crate::params::{VpcParams, VpcSign};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Vpc {
    pub params: VpcParams,
}

impl Vpc {
    pub fn new(params: VpcParams) -> Self {
        Self { params }
    }

    /// Δδ = atan(c κ1) - atan(c κ0) (eqs. 32-33), rad.
    #[inline]
    pub fn delta_delta(&self, curvature_0: f64, curvature_10: f64) -> f64 {
        let c = self.params.c_m;
        (c * curvature_10).atan() - (c * curvature_0).atan()
    }

    /// Eq. 34: SteerCmd + |Δδ| when SteerCmd >= 0, SteerCmd - |Δδ| otherwise, as the paper adds it
    /// (Δδ in rad to the normalised command; c absorbs the scale). The result is held within
    /// the steer bound [-1, 1]. Returns (VPC_SteerCmd, the correction actually applied).
    #[inline]
    pub fn apply(&self, steer_cmd: f64, curvature_0: f64, curvature_10: f64) -> (f64, f64) {
        let d = self.delta_delta(curvature_0, curvature_10);
        let d = if d.is_finite() { d } else { 0.0 };
        let corrected = match self.params.sign {
            VpcSign::AsPrinted if steer_cmd >= 0.0 => steer_cmd + d.abs(),
            VpcSign::AsPrinted => steer_cmd - d.abs(),
            VpcSign::Curvature => steer_cmd + d,
        };
        let out = corrected.clamp(-1.0, 1.0);
        (out, out - steer_cmd)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eq_34_adds_the_curvature_change_by_the_sign_of_the_command() {
        let vpc = Vpc::new(VpcParams {
            c_m: 2.0,
            look_ahead_m: 10.0,
            sign: VpcSign::AsPrinted,
        });
        let dd = (2.0f64 * 0.03).atan() - (2.0f64 * 0.01).atan();
        assert!((vpc.delta_delta(0.01, 0.03) - dd).abs() < 1e-15);
        let (l, cl) = vpc.apply(0.2, 0.01, 0.03);
        assert!((l - (0.2 + dd)).abs() < 1e-15 && (cl - dd).abs() < 1e-15);
        // The magnitude is added by the command's sign, whatever the curvature's direction.
        let (r, _) = vpc.apply(-0.2, 0.03, 0.01);
        assert!((r - (-0.2 - dd)).abs() < 1e-15);
        assert_eq!(vpc.apply(0.0, 0.0, 0.0), (0.0, 0.0));
        // Held within the bound.
        assert_eq!(vpc.apply(0.99, 0.0, 0.2).0, 1.0);
        assert_eq!(vpc.apply(-0.99, 0.2, 0.0).0, -1.0);
    }

    #[test]
    fn the_curvature_sign_steers_less_leaving_a_bend() {
        let vpc = Vpc::new(VpcParams {
            c_m: 2.0,
            look_ahead_m: 10.0,
            sign: VpcSign::Curvature,
        });
        // Leaving a left bend (kappa falls ahead) while steering left: the correction is to the right.
        let (out, corr) = vpc.apply(0.2, 0.03, 0.0);
        assert!(corr < 0.0 && out < 0.2, "{out} {corr}");
        // Entering it: to the left, whatever the command's sign.
        let (_, corr) = vpc.apply(-0.1, 0.0, 0.03);
        assert!(corr > 0.0);
    }
}
