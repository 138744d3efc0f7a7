//! The ego vehicle plant: a nonlinear dynamic bicycle model with saturating tyres, a steering
//! actuator with delay and rate limit, drive and brake limits, drag and rolling resistance,
//! integrated with RK4 at a fixed rate (1 kHz by default).
//!
//! State in ISO 8855 axes: world x, y, yaw `psi` (CCW); body-frame `vx` forward, `vy` left, yaw
//! rate `r` (CCW). The paper's cornering stiffness (80 000 N/rad) is per tyre, as in its eq. 19
//! (the factor 2 there): an axle has 2 C.

use std::collections::VecDeque;
pub use vpd_model::Vehicle;

/// Vehicle and actuator parameters. Defaults are the paper's (section II-D) where it gives them.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PlantParams {
    /// Mass, inertia, axle distances and cornering stiffnesses: the car of eq. 19 that the
    /// controllers model too.
    pub vehicle: Vehicle,
    /// Tyre-road friction coefficient (lateral force saturates at mu Fz per axle). TORCS's
    /// racing tyres grip about this much; the paper's 76 km/h on Track A's 30 m bend needs 1.5 g.
    pub mu: f64,
    /// Steering bound (front wheel angle), rad.
    pub max_steer: f64,
    /// Steering rate limit, rad/s.
    pub max_steer_rate: f64,
    /// Delay between a command and the actuator acting on it, s.
    pub steer_delay: f64,
    /// Drive force at full throttle (N) and power limit (W).
    pub max_drive_force: f64,
    pub max_power: f64,
    /// Brake force at full brake, N.
    pub max_brake_force: f64,
    /// Aerodynamic drag 0.5 rho Cd A, N/(m/s)^2.
    pub drag: f64,
    /// Rolling resistance coefficient (times m g).
    pub rolling: f64,
    /// Integration rate, Hz.
    pub rate_hz: f64,
    /// Body length and width, m (for the lead-car gap and collisions).
    pub length: f64,
    pub width: f64,
}

impl Default for PlantParams {
    fn default() -> Self {
        PlantParams {
            vehicle: Vehicle::default(),
            mu: 1.6,
            max_steer: std::f64::consts::FRAC_PI_6,
            max_steer_rate: 1.5,
            steer_delay: 0.00666,
            max_drive_force: 5000.0,
            max_power: 110_000.0,
            max_brake_force: 10_000.0,
            drag: 0.5 * 1.2 * 0.32 * 2.1,
            rolling: 0.012,
            rate_hz: 1000.0,
            length: 4.5,
            width: 1.8,
        }
    }
}

/// TORCS's `car1-trb1`, the paper's car (Debian torcs-data, cars/car1-trb1/car1-trb1.xml): the
/// front wheels turn to `steer command x steer lock`, 21 deg, rate-limited at the max steer speed,
/// 360 deg/s (simuv2 steer.cpp). With eq. 22's command (delta* normalised by pi/6) passed as is,
/// the wheels turn by 21/30 of delta*. The closed loop's defaults (vpd-replay's RunConfig).
pub const TORCS_STEER_LOCK_RAD: f64 = 21.0 * std::f64::consts::PI / 180.0;
pub const TORCS_MAX_STEER_RATE_RADPS: f64 = 2.0 * std::f64::consts::PI;
/// The grip TORCS gives car1-trb1 on asphalt: its tyres' mu 1.6 times the surface's friction 1.2
/// (data/tracks/surfaces.xml, "asphalt"; simuv2 wheel.cpp multiplies the two), before TORCS's
/// load sensitivity, which this plant does not model.
pub const TORCS_ASPHALT_MU: f64 = 1.6 * 1.2;

const G: f64 = 9.81;

/// What a driver or controller asks of the car.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ActuatorCommand {
    /// Normalised steering in [-1, 1], positive to the left; times `max_steer` is the wheel angle.
    pub steer_cmd: f64,
    /// Throttle in [0, 1].
    pub accel_cmd: f64,
    /// Brake in [0, 1].
    pub brake_cmd: f64,
}

/// Rigid-body state of the plant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlantState {
    pub x: f64,
    pub y: f64,
    pub psi: f64,
    pub vx: f64,
    pub vy: f64,
    pub r: f64,
}

/// The plant: state, actuator, delay line and odometer.
#[derive(Debug, Clone)]
pub struct Plant {
    pub params: PlantParams,
    pub state: PlantState,
    /// Actual front-wheel angle, rad.
    pub steer: f64,
    /// Longitudinal acceleration of the last step, m/s^2.
    pub accel: f64,
    pub odometer: f64,
    /// Time since the start, s.
    pub time: f64,
    /// Commands in flight: (time it takes effect, wheel angle target).
    delay_line: VecDeque<(f64, f64)>,
    steer_target: f64,
    throttle: f64,
    brake: f64,
}

impl Plant {
    pub fn new(params: PlantParams, state: PlantState) -> Self {
        Plant {
            params,
            state,
            steer: 0.0,
            accel: 0.0,
            odometer: 0.0,
            time: 0.0,
            delay_line: VecDeque::with_capacity(64),
            steer_target: 0.0,
            throttle: 0.0,
            brake: 0.0,
        }
    }

    /// Applies `cmd` (after the steering delay) and integrates `dt` seconds in fixed substeps.
    pub fn step(&mut self, dt: f64, cmd: &ActuatorCommand) {
        let p = self.params;
        let sc = if cmd.steer_cmd.is_finite() {
            cmd.steer_cmd.clamp(-1.0, 1.0)
        } else {
            0.0
        };
        self.delay_line
            .push_back((self.time + p.steer_delay, sc * p.max_steer));
        self.throttle = if cmd.accel_cmd.is_finite() {
            cmd.accel_cmd.clamp(0.0, 1.0)
        } else {
            0.0
        };
        self.brake = if cmd.brake_cmd.is_finite() {
            cmd.brake_cmd.clamp(0.0, 1.0)
        } else {
            0.0
        };
        let h = 1.0 / p.rate_hz;
        let n = ((dt / h).round() as usize).max(1);
        let h = dt / n as f64;
        for _ in 0..n {
            while let Some(&(t, target)) = self.delay_line.front() {
                if t <= self.time + 1e-12 {
                    self.steer_target = target;
                    self.delay_line.pop_front();
                } else {
                    break;
                }
            }
            let max_d = p.max_steer_rate * h;
            self.steer += (self.steer_target - self.steer).clamp(-max_d, max_d);
            self.steer = self.steer.clamp(-p.max_steer, p.max_steer);
            let vx0 = self.state.vx;
            self.state = rk4(&p, &self.state, self.steer, self.throttle, self.brake, h);
            if self.state.vx < 0.0 {
                // Brakes hold the car; no reverse.
                self.state.vx = 0.0;
                self.state.vy = 0.0;
                self.state.r = 0.0;
            }
            self.accel = (self.state.vx - vx0) / h;
            self.odometer += 0.5 * (vx0 + self.state.vx) * h;
            self.time += h;
        }
    }

    /// Speed along the heading, m/s.
    pub fn speed(&self) -> f64 {
        self.state.vx
    }
}

/// Force the drive can deliver at `vx` with throttle 1.
pub fn drive_force(p: &PlantParams, vx: f64) -> f64 {
    p.max_drive_force.min(p.max_power / vx.max(1.0))
}

/// Resistance (drag + rolling) at `vx`, N.
pub fn resistance(p: &PlantParams, vx: f64) -> f64 {
    if vx <= 0.0 {
        0.0
    } else {
        p.drag * vx * vx + p.rolling * p.vehicle.mass_kg * G
    }
}

/// Lateral tyre force of one axle: linear 2 C alpha at small slip, saturating at mu Fz.
#[inline]
fn tyre(c_axle: f64, alpha: f64, fmax: f64) -> f64 {
    fmax * (c_axle * alpha / fmax).tanh()
}

fn deriv(p: &PlantParams, s: &PlantState, delta: f64, throttle: f64, brake: f64) -> PlantState {
    let l = p.vehicle.wheelbase_m();
    let vx = s.vx.max(0.0);
    let fx = throttle * drive_force(p, vx)
        - if vx > 0.0 { brake * p.max_brake_force } else { 0.0 }
        - resistance(p, vx);
    let (sd, cd) = delta.sin_cos();
    let (sp, cp) = s.psi.sin_cos();
    // Below walking pace the slip angles are ill-defined: blend into the kinematic model.
    let w = ((vx - 1.0) / 2.0).clamp(0.0, 1.0);
    let (dvy, dr, fyf) = if w > 0.0 {
        let vxs = vx.max(0.5);
        let af = delta - ((s.vy + p.vehicle.lf_m * s.r) / vxs).atan();
        let ar = -((s.vy - p.vehicle.lr_m * s.r) / vxs).atan();
        let fzf = p.vehicle.mass_kg * G * p.vehicle.lr_m / l;
        let fzr = p.vehicle.mass_kg * G * p.vehicle.lf_m / l;
        let fyf = tyre(2.0 * p.vehicle.cf_npr, af, p.mu * fzf);
        let fyr = tyre(2.0 * p.vehicle.cr_npr, ar, p.mu * fzr);
        let dvy = (fyr + fyf * cd) / p.vehicle.mass_kg - vx * s.r;
        let dr = (p.vehicle.lf_m * fyf * cd - p.vehicle.lr_m * fyr) / p.vehicle.iz_kgm2;
        (dvy, dr, fyf)
    } else {
        (0.0, 0.0, 0.0)
    };
    let (dvy, dr) = if w < 1.0 {
        // Kinematic: r follows vx tan(delta) / L, vy decays.
        let rk = vx * delta.tan() / l;
        let kdvy = -s.vy * 20.0;
        let kdr = (rk - s.r) * 20.0;
        (w * dvy + (1.0 - w) * kdvy, w * dr + (1.0 - w) * kdr)
    } else {
        (dvy, dr)
    };
    let dvx = (fx - fyf * sd) / p.vehicle.mass_kg + s.vy * s.r;
    PlantState {
        x: vx * cp - s.vy * sp,
        y: vx * sp + s.vy * cp,
        psi: s.r,
        vx: dvx,
        vy: dvy,
        r: dr,
    }
}

fn rk4(p: &PlantParams, s: &PlantState, delta: f64, th: f64, br: f64, h: f64) -> PlantState {
    let add = |a: &PlantState, k: &PlantState, f: f64| PlantState {
        x: a.x + f * k.x,
        y: a.y + f * k.y,
        psi: a.psi + f * k.psi,
        vx: a.vx + f * k.vx,
        vy: a.vy + f * k.vy,
        r: a.r + f * k.r,
    };
    let k1 = deriv(p, s, delta, th, br);
    let k2 = deriv(p, &add(s, &k1, 0.5 * h), delta, th, br);
    let k3 = deriv(p, &add(s, &k2, 0.5 * h), delta, th, br);
    let k4 = deriv(p, &add(s, &k3, h), delta, th, br);
    PlantState {
        x: s.x + h / 6.0 * (k1.x + 2.0 * k2.x + 2.0 * k3.x + k4.x),
        y: s.y + h / 6.0 * (k1.y + 2.0 * k2.y + 2.0 * k3.y + k4.y),
        psi: s.psi + h / 6.0 * (k1.psi + 2.0 * k2.psi + 2.0 * k3.psi + k4.psi),
        vx: s.vx + h / 6.0 * (k1.vx + 2.0 * k2.vx + 2.0 * k3.vx + k4.vx),
        vy: s.vy + h / 6.0 * (k1.vy + 2.0 * k2.vy + 2.0 * k3.vy + k4.vy),
        r: s.r + h / 6.0 * (k1.r + 2.0 * k2.r + 2.0 * k3.r + k4.r),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// At small steering the plant agrees with eq. 19 within 2 % over 2 s at 20 m/s.
    #[test]
    fn plant_matches_eq19_at_small_steering() {
        // eq. 19 holds speed constant and has no actuator: so does the plant here.
        let p = PlantParams {
            drag: 0.0,
            rolling: 0.0,
            steer_delay: 0.0,
            max_steer_rate: 100.0,
            ..Default::default()
        };
        let v = 20.0;
        let mut plant = Plant::new(
            p,
            PlantState {
                vx: v,
                ..Default::default()
            },
        );
        let mut lin = [0.0; 4];
        let dt = 0.001;
        let (a, b) = vpd_model::lateral_error_model(&p.vehicle, vpd_model::LateralModelForm::Rajamani, v, dt);
        let mut max_off: f64 = 0.0;
        let mut max_head: f64 = 0.0;
        let mut err_off: f64 = 0.0;
        let mut err_head: f64 = 0.0;
        for i in 0..2000 {
            let t = i as f64 * dt;
            let delta = 0.01 * (2.0 * std::f64::consts::PI * 0.4 * t).sin();
            plant.step(
                dt,
                &ActuatorCommand {
                    steer_cmd: delta / p.max_steer,
                    ..Default::default()
                },
            );
            // Eq. 19 itself (vpd-model, the controllers' model) stepped with the same input.
            lin = std::array::from_fn(|r| (0..4).map(|c| a[r][c] * lin[c]).sum::<f64>() + b[r] * delta);
            max_off = max_off.max(lin[0].abs());
            max_head = max_head.max(lin[2].abs());
            err_off = err_off.max((plant.state.y - lin[0]).abs());
            err_head = err_head.max((plant.state.psi - lin[2]).abs());
        }
        eprintln!("eq. 19 vs plant over 2 s at 20 m/s: offset {:.3} % of {max_off:.3} m, heading {:.3} % of {max_head:.4} rad", 100.0 * err_off / max_off, 100.0 * err_head / max_head);
        assert!(
            max_off > 0.1 && max_head > 0.01,
            "the manoeuvre must move the car: {max_off} {max_head}"
        );
        assert!(err_off / max_off < 0.02, "offset {err_off} of {max_off}");
        assert!(err_head / max_head < 0.02, "heading {err_head} of {max_head}");
    }

    #[test]
    fn steering_is_delayed_rate_limited_and_bounded() {
        let p = PlantParams::default();
        let mut plant = Plant::new(
            p,
            PlantState {
                vx: 10.0,
                ..Default::default()
            },
        );
        let full = ActuatorCommand {
            steer_cmd: 5.0,
            ..Default::default()
        };
        plant.step(0.005, &full);
        assert_eq!(plant.steer, 0.0, "nothing before the delay");
        plant.step(0.1, &full);
        let expect = p.max_steer_rate * (0.105 - p.steer_delay);
        assert!((plant.steer - expect).abs() < 2e-3, "{} vs {expect}", plant.steer);
        plant.step(2.0, &full);
        assert!((plant.steer - p.max_steer).abs() < 1e-12);
    }

    #[test]
    fn tyres_saturate_and_brakes_stop() {
        let p = PlantParams::default();
        // Full lock at 25 m/s: lateral acceleration is bounded by mu g.
        let mut plant = Plant::new(
            p,
            PlantState {
                vx: 25.0,
                ..Default::default()
            },
        );
        let cmd = ActuatorCommand {
            steer_cmd: 1.0,
            ..Default::default()
        };
        let mut max_ay: f64 = 0.0;
        for _ in 0..300 {
            plant.step(0.01, &cmd);
            max_ay = max_ay.max((plant.state.vx * plant.state.r).abs());
        }
        assert!(max_ay < 1.3 * p.mu * G, "ay {max_ay}");
        let mut plant = Plant::new(
            p,
            PlantState {
                vx: 20.0,
                ..Default::default()
            },
        );
        for _ in 0..1000 {
            plant.step(
                0.01,
                &ActuatorCommand {
                    brake_cmd: 1.0,
                    ..Default::default()
                },
            );
        }
        assert_eq!(plant.state.vx, 0.0);
        assert!(
            plant.odometer > 10.0 && plant.odometer < 40.0,
            "{}",
            plant.odometer
        );
        // Throttle accelerates; drag limits the top speed.
        let mut plant = Plant::new(
            p,
            PlantState {
                vx: 20.0,
                ..Default::default()
            },
        );
        plant.step(
            1.0,
            &ActuatorCommand {
                accel_cmd: 1.0,
                ..Default::default()
            },
        );
        assert!(plant.state.vx > 22.0);
    }
}
