//! An independent solver for the tests: the objective rebuilt from the published `ObjectiveSpec`
//! alone (not from the problem code), minimised by Newton's method on the stacked control vector
//! with a backtracking line search.
#![allow(dead_code)]

use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use vpd_control::ObjectiveSpec;

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// A random in-lane lateral state and a speed.
pub fn lateral_state(r: &mut ChaCha8Rng) -> ([f64; 4], f64) {
    (
        [
            r.gen_range(-1.8..1.8),
            r.gen_range(-1.0..1.0),
            r.gen_range(-0.15..0.15),
            r.gen_range(-0.3..0.3),
        ],
        r.gen_range(8.0..35.0),
    )
}

/// A random car-following state [gap, speed, accel] and lead speed: a lead at 5-30 m/s, the ego
/// car between 3 m/s slower and 6 m/s faster, 8-60 m behind, accelerating within ±2 m/s².
pub fn longitudinal_state(r: &mut ChaCha8Rng) -> ([f64; 3], f64) {
    let vl = r.gen_range(5.0..30.0);
    (
        [
            r.gen_range(8.0..60.0),
            (vl + r.gen_range(-3.0..6.0f64)).max(0.0),
            r.gen_range(-2.0..2.0),
        ],
        vl,
    )
}

/// Anything the sensors could report: gaps from 0.5 to 120 m, speeds 0-40 m/s, accelerations
/// within the bounds, including unavoidable collisions.
pub fn wide_longitudinal_state(r: &mut ChaCha8Rng) -> ([f64; 3], f64) {
    (
        [
            r.gen_range(0.5..120.0),
            r.gen_range(0.0..40.0),
            r.gen_range(-4.99..4.99),
        ],
        r.gen_range(0.0..40.0),
    )
}

/// Wide lateral states: up to 3 m off centre, 0.5 rad of heading, 2-40 m/s.
pub fn wide_lateral_state(r: &mut ChaCha8Rng) -> ([f64; 4], f64) {
    (
        [
            r.gen_range(-3.0..3.0),
            r.gen_range(-3.0..3.0),
            r.gen_range(-0.5..0.5),
            r.gen_range(-1.0..1.0),
        ],
        r.gen_range(2.0..40.0),
    )
}

/// x_k = xbar_k + Phi_k U for k = 0..N.
pub struct Affine {
    pub xbar: Vec<DVector<f64>>,
    pub phi: Vec<DMatrix<f64>>,
}

pub fn affine(spec: &ObjectiveSpec) -> Affine {
    let nx = spec.states.len();
    let n = spec.horizon;
    let a = DMatrix::from_fn(nx, nx, |i, j| spec.a[i][j]);
    let b = DVector::from_vec(spec.b.clone());
    let c = DVector::from_vec(spec.c.clone());
    let mut xbar = vec![DVector::from_vec(spec.x0.clone())];
    let mut phi = vec![DMatrix::zeros(nx, n)];
    for k in 0..n {
        xbar.push(&a * &xbar[k] + &c);
        let mut p = &a * &phi[k];
        for i in 0..nx {
            p[(i, k)] += b[i];
        }
        phi.push(p);
    }
    Affine { xbar, phi }
}

/// One scalar term φ(wᵀU + w0) of the objective.
struct Term {
    w: DVector<f64>,
    w0: f64,
    f: Box<dyn Fn(f64) -> (f64, f64, f64)>,
}

/// q1 exp(z) continued quadratically beyond z = cap, as a function of z.
fn capped_exp(z: f64, q1: f64, cap: f64) -> (f64, f64, f64) {
    if z <= cap {
        (q1 * z.exp(), q1 * z.exp(), q1 * z.exp())
    } else {
        let e = q1 * cap.exp();
        (
            e * (1.0 + (z - cap) + 0.5 * (z - cap).powi(2)),
            e * (1.0 + (z - cap)),
            e,
        )
    }
}

fn relaxed(s: f64, d: f64) -> (f64, f64, f64) {
    if d == 0.0 && s <= 0.0 {
        (f64::INFINITY, 0.0, 0.0)
    } else if s >= d {
        (-s.ln(), -1.0 / s, 1.0 / (s * s))
    } else {
        (
            0.5 * (((s - 2.0 * d) / d).powi(2) - 1.0) - d.ln(),
            (s - 2.0 * d) / (d * d),
            1.0 / (d * d),
        )
    }
}

/// The objective of `spec` as a sum of scalar functions of affine forms of U.
pub struct Objective {
    terms: Vec<Term>,
    pub n: usize,
}

impl Objective {
    pub fn new(spec: &ObjectiveSpec) -> Self {
        let n = spec.horizon;
        let nx = spec.states.len();
        let af = affine(spec);
        let t = spec.t.unwrap_or(f64::INFINITY);
        let mut terms = Vec::new();
        let state = |k: usize, i: usize| (af.phi[k].row(i).transpose().into_owned(), af.xbar[k][i]);
        let control = |k: usize| {
            let mut w = DVector::zeros(n);
            w[k] = 1.0;
            (w, 0.0)
        };
        for term in &spec.terms {
            let p = |name: &str| term.params[name];
            match term.name.as_str() {
                "tracking" => {
                    for k in 0..=n {
                        for i in 0..nx {
                            let (w, w0) = state(k, i);
                            let (q, r) = (spec.q_diag[i], spec.x_ref[i]);
                            terms.push(Term {
                                w,
                                w0: w0 - r,
                                f: Box::new(move |z| (q * z * z, 2.0 * q * z, 2.0 * q)),
                            });
                        }
                    }
                }
                "effort" => {
                    for k in 0..n {
                        let (w, w0) = control(k);
                        let r = spec.r;
                        terms.push(Term {
                            w,
                            w0,
                            f: Box::new(move |z| (r * z * z, 2.0 * r * z, 2.0 * r)),
                        });
                    }
                }
                "steer_log_barrier" | "jerk_log_barrier" => {
                    let (lo, hi) = (p("lo"), p("hi"));
                    for k in 0..n {
                        let (w, w0) = control(k);
                        terms.push(Term {
                            w,
                            w0,
                            f: Box::new(move |z| {
                                if z <= lo || z >= hi {
                                    return (f64::INFINITY, 0.0, 0.0);
                                }
                                (
                                    -((z - lo).ln() + (hi - z).ln()) / t,
                                    (-1.0 / (z - lo) + 1.0 / (hi - z)) / t,
                                    (1.0 / (z - lo).powi(2) + 1.0 / (hi - z).powi(2)) / t,
                                )
                            }),
                        });
                    }
                }
                "offset_exp_barrier" => {
                    let (q1, q2, s, cap) = (p("q1"), p("q2"), p("s"), p("cap"));
                    for k in 0..n {
                        let (w1, a1) = state(k + 1, 0);
                        let (w0v, a0) = state(k, 0);
                        terms.push(Term {
                            w: (w1 - w0v) * s,
                            w0: (a1 - a0) * s,
                            f: Box::new(move |z| {
                                let (v, d, h) = capped_exp(q2 * z, q1, cap);
                                (v, q2 * d, q2 * q2 * h)
                            }),
                        });
                    }
                }
                "gap_exp_barrier" => {
                    let (q1, q2, dr, cap) = (p("q1"), p("q2"), p("D_r"), p("cap"));
                    for k in 0..=n {
                        let (w, w0) = state(k, 0);
                        // q1 exp(q2 (D_r - D)): write z = D - D_r.
                        terms.push(Term {
                            w,
                            w0: w0 - dr,
                            f: Box::new(move |z| {
                                let (v, d, h) = capped_exp(-q2 * z, q1, cap);
                                (v, -q2 * d, q2 * q2 * h)
                            }),
                        });
                    }
                }
                "accel_relaxed_log_barrier" => {
                    let (lo, hi, d) = (p("lo"), p("hi"), p("delta"));
                    for k in 0..=n {
                        let (w, w0) = state(k, 2);
                        terms.push(Term {
                            w,
                            w0,
                            f: Box::new(move |z| {
                                let (va, da, ha) = relaxed(z - lo, d);
                                let (vb, db, hb) = relaxed(hi - z, d);
                                ((va + vb) / t, (da - db) / t, (ha + hb) / t)
                            }),
                        });
                    }
                }
                other => panic!("the test's objective does not know the term {other}"),
            }
        }
        Self { terms, n }
    }

    pub fn value(&self, u: &DVector<f64>) -> f64 {
        self.terms.iter().map(|t| (t.f)(t.w.dot(u) + t.w0).0).sum()
    }

    pub fn grad_hess(&self, u: &DVector<f64>) -> (f64, DVector<f64>, DMatrix<f64>) {
        let mut g = DVector::zeros(self.n);
        let mut h = DMatrix::zeros(self.n, self.n);
        let mut v = 0.0;
        for t in &self.terms {
            let (f, d, dd) = (t.f)(t.w.dot(u) + t.w0);
            v += f;
            g.axpy(d, &t.w, 1.0);
            h.ger(dd, &t.w, &t.w, 1.0);
        }
        (v, g, h)
    }

    /// Newton's method with backtracking from u; returns (U*, J*).
    pub fn newton_from(&self, mut u: DVector<f64>) -> (DVector<f64>, f64) {
        let mut j = self.value(&u);
        for _ in 0..500 {
            let (_, g, h) = self.grad_hess(&u);
            let d = h
                .cholesky()
                .expect("the objective is strictly convex")
                .solve(&(-&g));
            let dec = -g.dot(&d);
            if dec <= 1e-15 * (1.0 + j.abs()) {
                break;
            }
            let mut alpha = 1.0;
            let mut moved = false;
            for _ in 0..60 {
                let un = &u + &d * alpha;
                let jn = self.value(&un);
                if jn.is_finite() && jn <= j - 1e-4 * alpha * dec {
                    u = un;
                    j = jn;
                    moved = true;
                    break;
                }
                alpha *= 0.5;
            }
            if !moved {
                break;
            }
        }
        (u, j)
    }
}

/// The optimum of `spec`'s objective by the barrier method: Newton's method at t = t_final 10^-k
/// for k = 6..0, each from the previous solution, so that the final Newton iteration starts near
/// its optimum (Newton alone from U = 0 at a large t crawls along the log barrier's boundary).
pub fn newton_optimum(spec: &ObjectiveSpec) -> f64 {
    let t_final = spec.t.expect("a barrier objective");
    let mut u = DVector::zeros(spec.horizon);
    let mut j = f64::NAN;
    for k in (0..=6).rev() {
        let mut s = spec.clone();
        s.t = Some(t_final / 10f64.powi(k));
        (u, j) = Objective::new(&s).newton_from(u);
    }
    j
}
