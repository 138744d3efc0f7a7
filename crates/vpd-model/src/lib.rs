//! The car that the rest of vpd models, defined once and without I/O:
//! - the vehicle parameters of the paper's eq. 19 (section II-B, section II-D's values) and eq. 19
//!   itself. vpd-sim's plant integrates its nonlinear bicycle model with them and vpd-control's
//!   controllers linearise eq. 19 with the same ones, so the car a controller believes in and the
//!   car it drives are one unless a user changes one of them (`--params` for the controllers);
//! - the front camera: its pinhole ([`camera::Intrinsics`]) and its two forms, the pitched
//!   [`camera::Camera`] that vpd-sim renders with and writes as calibration and /tf, and the
//!   [`camera::RoadCamera`] (any pose, road-plane homography) that vpd-perception's lane fit reads
//!   masks through, built from a log's messages or from the first (`RoadCamera::mounted`).

pub mod camera;

use serde::{Deserialize, Serialize};

/// The vehicle of eq. 19: the paper's values by default.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Vehicle {
    /// Mass, kg.
    pub mass_kg: f64,
    /// Yaw moment of inertia, kg m².
    pub iz_kgm2: f64,
    /// Centre of gravity to front axle, m.
    pub lf_m: f64,
    /// Centre of gravity to rear axle, m.
    pub lr_m: f64,
    /// Front cornering stiffness per tyre (eq. 19 doubles it: an axle has 2 C), N/rad.
    pub cf_npr: f64,
    /// Rear cornering stiffness per tyre, N/rad.
    pub cr_npr: f64,
}

impl Default for Vehicle {
    fn default() -> Self {
        Self {
            mass_kg: 1150.0,
            iz_kgm2: 2000.0,
            lf_m: 1.27,
            lr_m: 1.37,
            cf_npr: 80_000.0,
            cr_npr: 80_000.0,
        }
    }
}

impl Vehicle {
    /// Wheelbase lf + lr, m.
    pub fn wheelbase_m(&self) -> f64 {
        self.lf_m + self.lr_m
    }
}

/// Which heading-rate row of eq. 19 to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LateralModelForm {
    /// The lane-keeping error model of Rajamani (eq. 2.45), which eq. 19 transcribes: α42 =
    /// -2(Cf lf - Cr lr) dt/(Iz v) and α44 = 1 - 2(Cf lf² + Cr lr²) dt/(Iz v). Our default.
    Rajamani,
    /// Eq. 19 exactly as printed: α42 = +2(Cf lf - Cr lr) dt/(Iz v) and α44 = 1 - 2(Cf lf² - Cr lr²)
    /// dt/(Iz v). With the paper's vehicle the printed α44 exceeds 1 (an unstable yaw mode with no
    /// physical cause), which we read as two sign typos; kept so the difference can be measured.
    AsPrinted,
}

/// Eq. 19: the lane-keeping error model x_{k+1} = A x_k + B delta_k, x = (offset, offset rate,
/// heading error, heading-error rate), discretised with step `dt_s` at speed `speed_mps` on a
/// straight road (the controllers add the road's curvature themselves). Rows of A, then B.
pub fn lateral_error_model(
    vehicle: &Vehicle,
    form: LateralModelForm,
    speed_mps: f64,
    dt_s: f64,
) -> ([[f64; 4]; 4], [f64; 4]) {
    let (v, dt) = (speed_mps, dt_s);
    let Vehicle {
        mass_kg: m,
        iz_kgm2: iz,
        lf_m: lf,
        lr_m: lr,
        cf_npr: cf,
        cr_npr: cr,
    } = *vehicle;
    let (a42, a44) = match form {
        LateralModelForm::Rajamani => (
            -2.0 * (cf * lf - cr * lr) * dt / (iz * v),
            1.0 - 2.0 * (cf * lf * lf + cr * lr * lr) * dt / (iz * v),
        ),
        LateralModelForm::AsPrinted => (
            2.0 * (cf * lf - cr * lr) * dt / (iz * v),
            1.0 - 2.0 * (cf * lf * lf - cr * lr * lr) * dt / (iz * v),
        ),
    };
    let a = [
        [1.0, dt, 0.0, 0.0],
        [
            0.0,
            1.0 - 2.0 * (cf + cr) * dt / (m * v),
            2.0 * (cf + cr) * dt / m,
            2.0 * (-cf * lf + cr * lr) * dt / (m * v),
        ],
        [0.0, 0.0, 1.0, dt],
        [0.0, a42, 2.0 * (cf * lf - cr * lr) * dt / iz, a44],
    ];
    let b = [0.0, 2.0 * cf * dt / m, 0.0, 2.0 * cf * lf * dt / iz];
    (a, b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_names_the_fields_and_refuses_unknown_ones() {
        let v: Vehicle = serde_json::from_str("{\"mass_kg\": 1200.0}").unwrap();
        assert_eq!(v.mass_kg, 1200.0);
        assert_eq!(
            v.lf_m,
            Vehicle::default().lf_m,
            "missing keys keep the paper's values"
        );
        assert!(serde_json::from_str::<Vehicle>("{\"mass\": 1200.0}").is_err());
    }
}
