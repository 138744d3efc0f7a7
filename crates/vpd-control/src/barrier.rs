//! The barrier terms of eqs. 17 and 18, each as (value, first derivative, second derivative) in
//! its scalar argument.

/// -(1/t)(ln(z - lo) + ln(hi - z)) (eqs. 21a, 27a); +inf outside (lo, hi).
#[inline]
pub fn log_box(z: f64, lo: f64, hi: f64, t: f64) -> (f64, f64, f64) {
    let (a, b) = (z - lo, hi - z);
    if !(a > 0.0 && b > 0.0) {
        return (f64::INFINITY, 0.0, 0.0);
    }
    let inv_t = 1.0 / t;
    (
        -(a.ln() + b.ln()) * inv_t,
        (-1.0 / a + 1.0 / b) * inv_t,
        (1.0 / (a * a) + 1.0 / (b * b)) * inv_t,
    )
}

/// -ln(s) for s >= delta, continued below delta by the quadratic that matches its value, slope and
/// curvature at delta (the relaxed barrier of Hauser and Saccon, k = 2): finite everywhere, convex.
/// With delta = 0 it is -ln(s), +inf for s <= 0.
#[inline]
pub fn relaxed_neg_log(s: f64, delta: f64) -> (f64, f64, f64) {
    if delta <= 0.0 && s <= 0.0 {
        (f64::INFINITY, 0.0, 0.0)
    } else if s >= delta {
        (-s.ln(), -1.0 / s, 1.0 / (s * s))
    } else {
        let r = (s - 2.0 * delta) / delta;
        (
            0.5 * (r * r - 1.0) - delta.ln(),
            (s - 2.0 * delta) / (delta * delta),
            1.0 / (delta * delta),
        )
    }
}

/// (1/t)(ψ(z - lo) + ψ(hi - z)) with ψ the relaxed -ln.
#[inline]
pub fn relaxed_log_box(z: f64, lo: f64, hi: f64, t: f64, delta: f64) -> (f64, f64, f64) {
    let (va, da, ha) = relaxed_neg_log(z - lo, delta);
    let (vb, db, hb) = relaxed_neg_log(hi - z, delta);
    let inv_t = 1.0 / t;
    ((va + vb) * inv_t, (da - db) * inv_t, (ha + hb) * inv_t)
}

/// Where the exponential barrier's exponent q2 c is continued by its second-order Taylor
/// polynomial (our choice). Only a plan through a collision (a gap 15 m under D_r) reaches it; it
/// keeps the cost's scale within what a double can factorise (e^15 is about 3e6, where the
/// paper's form would reach e^80 and make Q_uu numerically indefinite).
pub const EXP_CAP: f64 = 15.0;

/// q1 exp(q2 c) (eq. 17), continued quadratically in q2 c beyond [`EXP_CAP`].
#[inline]
pub fn exp_barrier(c: f64, q1: f64, q2: f64) -> (f64, f64, f64) {
    let z = q2 * c;
    if z <= EXP_CAP {
        let e = q1 * z.exp();
        (e, q2 * e, q2 * q2 * e)
    } else {
        let e = q1 * EXP_CAP.exp();
        let y = z - EXP_CAP;
        (e * (1.0 + y + 0.5 * y * y), q2 * e * (1.0 + y), q2 * q2 * e)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(f: impl Fn(f64) -> (f64, f64, f64), z: f64) {
        let h = 1e-6;
        let (_, d, dd) = f(z);
        let fd = (f(z + h).0 - f(z - h).0) / (2.0 * h);
        let fdd = (f(z + h).1 - f(z - h).1) / (2.0 * h);
        assert!((d - fd).abs() <= 1e-5 * (1.0 + d.abs()), "d {d} fd {fd} at {z}");
        assert!(
            (dd - fdd).abs() <= 1e-4 * (1.0 + dd.abs()),
            "dd {dd} fdd {fdd} at {z}"
        );
    }

    #[test]
    fn derivatives_match_finite_differences() {
        for z in [-0.4, -0.1, 0.0, 0.2, 0.5] {
            check(|z| log_box(z, -0.52, 0.52, 7.0), z);
            check(|z| exp_barrier(z, 1.5, 2.0), z);
            check(|z| exp_barrier(z + 8.0, 1.5, 2.0), z);
            check(|z| relaxed_log_box(z, -0.52, 0.52, 3.0, 0.1), z);
        }
        // Either side of the switch, and outside the bounds.
        for s in [0.05, 0.1 + 1e-3, 0.3, -0.2] {
            check(|s| relaxed_neg_log(s, 0.1), s);
        }
        assert!(log_box(0.6, -0.52, 0.52, 1.0).0.is_infinite());
        assert!(relaxed_log_box(0.6, -0.52, 0.52, 1.0, 1e-3).0.is_finite());
    }
}
