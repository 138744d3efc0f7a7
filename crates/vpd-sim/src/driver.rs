//! The data-generation driver: pure pursuit on ground truth along a seeded weaving path, with
//! seeded speed changes, so that logs cover offsets of about +-1.5 m and a spread of headings;
//! and in car following, a gap keeper (IDM) on the true gap.

use crate::plant::{drive_force, resistance, ActuatorCommand};
use crate::rng::Rng;
use crate::world::World;
use std::f64::consts::PI;

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct DriverParams {
    /// Cruise speed, m/s.
    pub speed: f64,
    /// Peak weaving offset from the lane centre, m (0: follow the centre).
    pub weave: f64,
    /// Relative amplitude of the seeded speed changes (0.1 = +-10 %).
    pub speed_variation: f64,
    /// Follow the lead car with this time gap, s (car following).
    pub time_gap: f64,
    /// Standstill gap, m.
    pub min_gap: f64,
    /// Scale of the weaving's wavelengths (1: 25-300 m; shorter weaves with larger headings).
    pub weave_wavelength: f64,
    /// The weave shrinks by 1 + this x curvature (1/m) in bends (25: to 44 % in a 20 m bend, where
    /// pure pursuit cuts the corner anyway; 0: the full weave in bends too, the offsets and
    /// headings a closed loop that runs wide in a hairpin meets).
    pub bend_damping: f64,
}

impl Default for DriverParams {
    fn default() -> Self {
        DriverParams {
            speed: 20.0,
            weave: 1.5,
            speed_variation: 0.1,
            time_gap: 1.0,
            min_gap: 5.0,
            weave_wavelength: 1.0,
            bend_damping: 25.0,
        }
    }
}

/// The driver's seeded plan: weaving and speed components.
#[derive(Debug, Clone)]
pub struct Driver {
    pub params: DriverParams,
    /// (amplitude fraction, wavelength m, phase) of the weaving terms.
    weave: [(f64, f64, f64); 3],
    speed_terms: [(f64, f64, f64); 2],
    integ: f64,
}

impl Driver {
    pub fn new(params: DriverParams, seed: u64) -> Self {
        let mut r = Rng::new(seed ^ 0x4452_4956_4552);
        let weave = [
            (0.6, r.uniform(150.0, 300.0), r.uniform(0.0, 2.0 * PI)),
            (0.3, r.uniform(60.0, 120.0), r.uniform(0.0, 2.0 * PI)),
            (0.1, r.uniform(25.0, 45.0), r.uniform(0.0, 2.0 * PI)),
        ];
        let speed_terms = [
            (0.7, r.uniform(20.0, 40.0), r.uniform(0.0, 2.0 * PI)),
            (0.3, r.uniform(7.0, 13.0), r.uniform(0.0, 2.0 * PI)),
        ];
        Driver {
            params,
            weave,
            speed_terms,
            integ: 0.0,
        }
    }

    /// Target lateral offset from the lane centre at arc length s, m.
    pub fn weave_at(&self, s: f64) -> f64 {
        let mut w = 0.0;
        let scale = self.params.weave_wavelength.max(0.05);
        for &(a, l, ph) in &self.weave {
            w += a * (2.0 * PI * s / (l * scale) + ph).sin();
        }
        // Soft-clipped so the path spends time out near the peak, and a slow envelope.
        let w = (1.8 * w).tanh() / 1.8f64.tanh();
        let env = 0.8 + 0.2 * (2.0 * PI * s / 900.0).sin();
        self.params.weave * w * env
    }

    /// Target speed at time t, m/s.
    pub fn speed_at(&self, t: f64) -> f64 {
        let mut v = 0.0;
        for &(a, p, ph) in &self.speed_terms {
            v += a * (2.0 * PI * t / p + ph).sin();
        }
        self.params.speed * (1.0 + self.params.speed_variation * v)
    }

    /// The command for the world now, for a step of `dt`.
    pub fn command(&mut self, world: &World, dt: f64) -> ActuatorCommand {
        let p = world.plant.params;
        let st = world.plant.state;
        let s = world.s();
        let v = st.vx.max(1.0);
        // Pure pursuit towards a point on the weaving path ahead.
        let ld = (0.8 * v).clamp(7.0, 30.0);
        let lane = world.track.layout.lane_centre(world.lane_index);
        // The goal point's arc length: the look-ahead measured from the rear axle.
        // Weave less in tight bends, where pure pursuit cuts the corner anyway.
        let k_near = world
            .track
            .curvature(s)
            .abs()
            .max(world.track.curvature(s + ld).abs());
        let weave = self.weave_at(s + ld) / (1.0 + self.params.bend_damping.max(0.0) * k_near);
        let goal = world.track.pose_at(s + ld, lane + weave);
        let (sp, cp) = st.psi.sin_cos();
        let (rx, ry) = (st.x - p.vehicle.lr_m * cp, st.y - p.vehicle.lr_m * sp);
        let (dx, dy) = (goal.x - rx, goal.y - ry);
        let gx = dx * cp + dy * sp;
        let gy = -dx * sp + dy * cp;
        let l = p.vehicle.wheelbase_m();
        let d2 = (gx * gx + gy * gy).max(1.0);
        let delta = (2.0 * l * gy / d2).atan();
        // Longitudinal: speed target, capped by the gap to the lead car (IDM) and by the curve.
        let gt = world.ground_truth();
        let mut v_target = self.speed_at(world.time());
        let k = gt.curvature_0.abs().max(world.track.curvature(s + 30.0).abs());
        if k > 1e-4 {
            v_target = v_target.min((0.55 * p.mu * 9.81 / k).sqrt());
        }
        self.integ = (self.integ + (v_target - st.vx) * dt).clamp(-2.0, 2.0);
        let mut a_des = 1.2 * (v_target - st.vx) + 0.2 * self.integ;
        if gt.lead_present {
            // Constant time-gap policy on the true gap and relative speed.
            let g_des = self.params.min_gap + st.vx * self.params.time_gap;
            let a_gap = 0.25 * (gt.lead_distance - g_des) + 0.8 * (gt.lead_speed - st.vx);
            if a_gap < a_des {
                a_des = a_gap;
                // Cruise integral must not wind up while the gap holds the car back.
                self.integ *= 0.99;
            }
        }
        let a_des = a_des.clamp(-6.0, 3.0);
        // Invert the plant's longitudinal model.
        let f = p.vehicle.mass_kg * a_des + resistance(&p, st.vx);
        let (accel_cmd, brake_cmd) = if f >= 0.0 {
            ((f / drive_force(&p, st.vx)).min(1.0), 0.0)
        } else {
            (0.0, (-f / p.max_brake_force).min(1.0))
        };
        ActuatorCommand {
            steer_cmd: delta / p.max_steer,
            accel_cmd,
            brake_cmd,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{Scenario, SynthConfig};
    use crate::Track;
    use std::sync::Arc;

    fn run(cfg: &SynthConfig, secs: f64, mut each: impl FnMut(&World)) -> World {
        let mut world = World::new(cfg.track.clone(), &cfg.world_config());
        let mut d = cfg.driver();
        let dt = 0.01;
        for _ in 0..(secs / dt) as usize {
            let c = d.command(&world, dt);
            world.step(dt, &c);
            each(&world);
        }
        world
    }

    /// Training logs need offsets out to about +-1.5 m and a spread of headings, without
    /// leaving the lane.
    #[test]
    fn weaving_covers_offsets_and_headings() {
        for (track, seed) in [("track-a", 1), ("track-b", 2), ("track-a", 3)] {
            let mut cfg = SynthConfig::new(Arc::new(Track::builtin(track).unwrap()));
            cfg.seed = seed;
            cfg.speed_kmh = if track == "track-a" { 76.0 } else { 50.0 };
            let (mut lo, mut hi, mut hmax, mut hsum2, mut n) = (0.0f64, 0.0f64, 0.0f64, 0.0, 0.0);
            let world = run(&cfg, 120.0, |w| {
                let g = w.ground_truth();
                assert!(
                    g.offset.abs() < 2.0,
                    "{track}: left the lane at s {} (offset {})",
                    g.s,
                    g.offset
                );
                lo = lo.min(g.offset);
                hi = hi.max(g.offset);
                hmax = hmax.max(g.heading.abs());
                hsum2 += g.heading * g.heading;
                n += 1.0;
            });
            let hstd = (hsum2 / n).sqrt();
            eprintln!(
                "{track} seed {seed}: offset {lo:.2}..{hi:.2}, heading rms {hstd:.3} max {hmax:.3}, s {:.0}",
                world.s()
            );
            assert!(lo < -1.25 && hi > 1.25, "{track}: offsets {lo}..{hi}");
            assert!(
                hstd > 0.01 && hmax < 0.25,
                "{track}: heading rms {hstd}, max {hmax}"
            );
            assert!(world.s() > 1000.0, "{track}: the car made progress");
        }
    }

    /// `bend_damping` 0 and short wavelengths: the offsets and headings a closed loop meets when
    /// it runs wide in a bend (what finetune_bends.sh trains on), still inside the lane.
    #[test]
    fn sharp_weaving_in_bends_reaches_large_headings() {
        let in_bends = |wavelength: f64, damping: f64| {
            let mut cfg = SynthConfig::new(Arc::new(Track::builtin("track-b").unwrap()));
            cfg.seed = 4;
            cfg.speed_kmh = 45.0;
            cfg.weave_wavelength = wavelength;
            cfg.bend_damping = damping;
            let (mut omax, mut hmax) = (0.0f64, 0.0f64);
            run(&cfg, 120.0, |w| {
                let g = w.ground_truth();
                assert!(g.offset.abs() < 2.0, "left the lane at s {}", g.s);
                if g.curvature_0.abs() > 0.03 {
                    omax = omax.max(g.offset.abs());
                    hmax = hmax.max(g.heading.abs());
                }
            });
            (omax, hmax)
        };
        let (o0, h0) = in_bends(1.0, 25.0);
        let (o1, h1) = in_bends(0.3, 0.0);
        eprintln!("in bends: default {o0:.2} m {h0:.3} rad; sharp {o1:.2} m {h1:.3} rad");
        // Measured: 0.72 m / 0.072 rad by default, 0.88 m / 0.118 rad sharp.
        assert!(h1 > 0.1 && h1 > 1.4 * h0, "headings {h0} -> {h1}");
        assert!(o1 > o0, "offsets {o0} -> {o1}");
    }

    /// The paper's Fig. 14: the ego car at 76 km/h closes on a lead car at 63-64 km/h and
    /// settles behind it without a collision.
    #[test]
    fn car_following_settles_behind_the_lead() {
        let mut cfg = SynthConfig::new(Arc::new(Track::builtin("track-b").unwrap()));
        cfg.scenario = Scenario::CarFollowing;
        let mut min_gap = f64::INFINITY;
        let world = run(&cfg, 40.0, |w| {
            assert!(!w.collided());
            min_gap = min_gap.min(w.ground_truth().lead_distance);
        });
        let g = world.ground_truth();
        eprintln!(
            "gap {:.1} m (min {min_gap:.1}), ego {:.1} km/h, lead {:.1} km/h",
            g.lead_distance,
            g.speed * 3.6,
            g.lead_speed * 3.6
        );
        assert!(min_gap > 10.0);
        assert!(
            (g.speed - g.lead_speed).abs() < 1.0,
            "speed {} lead {}",
            g.speed,
            g.lead_speed
        );
        assert!(
            g.lead_distance > 15.0 && g.lead_distance < 50.0,
            "{}",
            g.lead_distance
        );
    }
}
