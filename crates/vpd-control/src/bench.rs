//! Solve-time measurement behind `vpd bench control` and the criterion benches: percentiles per
//! solve, cold (every solve from zero controls) and warm (a closed loop on the linear model, each
//! solve warm-started from the previous one), beside the paper's Table IX.

use crate::lateral::{LatState, LateralCilqr};
use crate::longitudinal::{LonState, LongitudinalCilqr, LongitudinalSqp};
use crate::params::ControlParams;
use crate::sqp::LateralSqp;
use crate::vpc::Vpc;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// A small deterministic generator (SplitMix64), so the library needs no `rand`.
#[derive(Debug, Clone)]
pub struct SplitMix(pub u64);

impl SplitMix {
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [lo, hi).
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
    }
}

/// A random lateral state [offset, offset rate, heading, heading rate] and speed of a car in its lane.
pub fn random_lateral(rng: &mut SplitMix) -> (LatState, f64) {
    (
        LatState::new(
            rng.uniform(-1.8, 1.8),
            rng.uniform(-1.0, 1.0),
            rng.uniform(-0.15, 0.15),
            rng.uniform(-0.3, 0.3),
        ),
        rng.uniform(8.0, 35.0),
    )
}

/// A random car-following state [gap, speed, acceleration] and lead speed: a lead at 5-30 m/s,
/// the ego car between 3 m/s slower and 6 m/s faster, 8-60 m behind.
pub fn random_longitudinal(rng: &mut SplitMix) -> (LonState, f64) {
    let vl = rng.uniform(5.0, 30.0);
    (
        LonState::new(
            rng.uniform(8.0, 60.0),
            (vl + rng.uniform(-3.0, 6.0)).max(0.0),
            rng.uniform(-2.0, 2.0),
        ),
        vl,
    )
}

#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Percentiles {
    pub p50_us: f64,
    pub p99_us: f64,
    pub mean_us: f64,
    pub samples: usize,
}

impl Percentiles {
    pub fn of(times_us: &mut [f64]) -> Self {
        if times_us.is_empty() {
            return Self::default();
        }
        times_us.sort_by(f64::total_cmp);
        let at = |q: f64| times_us[((times_us.len() - 1) as f64 * q).round() as usize];
        Self {
            p50_us: at(0.5),
            p99_us: at(0.99),
            mean_us: times_us.iter().sum::<f64>() / times_us.len() as f64,
            samples: times_us.len(),
        }
    }
}

/// One solver's timings. `p50_us` / `p99_us` are the warm-started (operating) figures.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct BenchEntry {
    pub p50_us: f64,
    pub p99_us: f64,
    pub cold: Percentiles,
    pub warm: Percentiles,
    /// The paper's Table IX average, ms (i9-9900K; SQP there is ACADO).
    pub paper_ms: Option<f64>,
    /// Mean iterations per solve, warm.
    pub mean_iterations: f64,
}

#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct BenchReport {
    pub lateral_cilqr: BenchEntry,
    pub longitudinal_cilqr: BenchEntry,
    pub lateral_sqp: BenchEntry,
    pub longitudinal_sqp: BenchEntry,
    /// The SQP baselines with every solve through Clarabel (no active-set iteration):
    /// the QP solver's own speed on the same states.
    pub lateral_sqp_clarabel: BenchEntry,
    pub longitudinal_sqp_clarabel: BenchEntry,
    /// Share of the warm SQP solves that the active-set iteration settled (no Clarabel call).
    pub lateral_sqp_guess_share: f64,
    pub longitudinal_sqp_guess_share: f64,
    /// VPC's own computation (eqs. 32-34). The paper's 15.56 ms includes the lane post-processing
    /// that produces the curvature, which is not part of this crate.
    pub vpc: BenchEntry,
    pub samples: usize,
    pub seed: u64,
}

fn entry(mut cold: Vec<f64>, mut warm: Vec<f64>, iters: f64, paper_ms: Option<f64>) -> BenchEntry {
    let warm_p = Percentiles::of(&mut warm);
    BenchEntry {
        p50_us: warm_p.p50_us,
        p99_us: warm_p.p99_us,
        cold: Percentiles::of(&mut cold),
        warm: warm_p,
        paper_ms,
        mean_iterations: iters,
    }
}

fn time_us(f: impl FnOnce()) -> f64 {
    let t = Instant::now();
    f();
    t.elapsed().as_secs_f64() * 1e6
}

/// Episodes of this many warm-started ticks, each from a fresh random state.
const EPISODE: usize = 50;

/// Times `samples` cold solves from random states, then `samples` warm ones along closed loops on
/// the model (episodes of EPISODE ticks, each tick from the state the previous plan predicted;
/// an episode's first tick is cold). `solve(state, warm)` returns its iterations and next state.
fn measure<S: Copy>(
    samples: usize,
    rng: &mut SplitMix,
    draw: fn(&mut SplitMix) -> S,
    mut solve: impl FnMut(S, bool) -> (u32, S),
    paper_ms: f64,
) -> BenchEntry {
    let cold: Vec<f64> = (0..samples)
        .map(|_| {
            let s = draw(rng);
            time_us(|| {
                solve(s, false);
            })
        })
        .collect();
    let (mut warm, mut iters) = (Vec::with_capacity(samples), 0u64);
    let mut s = draw(rng);
    for i in 0..samples {
        if i % EPISODE == 0 {
            s = draw(rng);
        }
        let mut out = (0, s);
        warm.push(time_us(|| out = solve(s, i % EPISODE != 0)));
        iters += out.0 as u64;
        s = out.1;
    }
    entry(cold, warm, iters as f64 / samples as f64, Some(paper_ms))
}

/// Times an SQP controller twice on the same states (the generator restarted at the same point):
/// as it runs (`new(true)`: the active-set iteration first) and with every QP through Clarabel
/// (`new(false)`). Clarabel has no warm start: the "warm" figures are the same closed loop, for
/// comparison. Returns both and the share of warm solves the active-set iteration settled (no
/// Clarabel iterations).
fn measure_sqp<S: Copy, C>(
    samples: usize,
    rng: &mut SplitMix,
    draw: fn(&mut SplitMix) -> S,
    paper_ms: f64,
    new: impl Fn(bool) -> C,
    solve: impl Fn(&mut C, S) -> (u32, S),
) -> (BenchEntry, BenchEntry, f64) {
    let at = rng.clone();
    let mut run = |active_set_first: bool| {
        *rng = at.clone();
        let mut sqp = new(active_set_first);
        let (mut settled, mut ticks) = (0usize, 0usize);
        let entry = measure(
            samples,
            rng,
            draw,
            |s, warm| {
                let (it, next) = solve(&mut sqp, s);
                settled += (warm && it == 0) as usize;
                ticks += warm as usize;
                (it, next)
            },
            paper_ms,
        );
        (entry, settled as f64 / ticks.max(1) as f64)
    };
    let (as_run, share) = run(true);
    let (clarabel, _) = run(false);
    (as_run, clarabel, share)
}

/// Times `samples` solves of each kind, cold and warm. Deterministic states for a seed.
pub fn run(params: &ControlParams, samples: usize, seed: u64) -> BenchReport {
    let mut rng = SplitMix(seed);
    let samples = samples.max(1);

    let mut lat = LateralCilqr::new(params, false);
    let lateral_cilqr = measure(
        samples,
        &mut rng,
        random_lateral,
        |(x, v), warm| (lat.solve(x, v, warm).iterations, (lat.solver().states()[1], v)),
        0.58,
    );
    let (lateral_sqp, lateral_sqp_clarabel, lateral_sqp_guess_share) = measure_sqp(
        samples,
        &mut rng,
        random_lateral,
        9.70,
        |first| {
            let mut sqp = LateralSqp::new(params, false);
            sqp.planner.active_set_first = first;
            sqp
        },
        |sqp, (x, v)| (sqp.solve(x, v).iterations, (sqp.planner.states()[1], v)),
    );
    let mut lon = LongitudinalCilqr::new(params);
    let longitudinal_cilqr = measure(
        samples,
        &mut rng,
        random_longitudinal,
        |(y, vl), warm| {
            (
                lon.solve(y, vl, 0.0, warm).iterations,
                (lon.solver().states()[1], vl),
            )
        },
        0.65,
    );
    let (longitudinal_sqp, longitudinal_sqp_clarabel, longitudinal_sqp_guess_share) = measure_sqp(
        samples,
        &mut rng,
        random_longitudinal,
        14.01,
        |first| {
            let mut sqp = LongitudinalSqp::new(params);
            sqp.planner.active_set_first = first;
            sqp
        },
        |sqp, (y, vl)| (sqp.solve(y, vl, 0.0).iterations, (sqp.planner.states()[1], vl)),
    );

    // VPC: too fast for one call per timing; time batches of 1000 and divide.
    let vpc = Vpc::new(params.vpc);
    let inputs: Vec<(f64, f64, f64)> = (0..1000)
        .map(|_| {
            (
                rng.uniform(-1.0, 1.0),
                rng.uniform(-0.05, 0.05),
                rng.uniform(-0.05, 0.05),
            )
        })
        .collect();
    let batches: Vec<f64> = (0..samples.div_ceil(100).max(10))
        .map(|_| {
            let mut acc = 0.0;
            let t = time_us(|| {
                for &(s, k0, k1) in &inputs {
                    acc += std::hint::black_box(vpc.apply(std::hint::black_box(s), k0, k1)).0;
                }
            });
            std::hint::black_box(acc);
            t / inputs.len() as f64
        })
        .collect();
    let vpc = entry(batches.clone(), batches, 0.0, Some(15.56));

    BenchReport {
        lateral_cilqr,
        longitudinal_cilqr,
        lateral_sqp,
        longitudinal_sqp,
        lateral_sqp_clarabel,
        longitudinal_sqp_clarabel,
        lateral_sqp_guess_share,
        longitudinal_sqp_guess_share,
        vpc,
        samples,
        seed,
    }
}
