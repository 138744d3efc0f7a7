//! A complete, solver-independent statement of an optimisation problem as solved, so that anyone
//! can re-solve it with another method and compare (`vpd control solve --json`).

use nalgebra::{SVector, Vector1};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// One term of the objective or one hard constraint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TermSpec {
    pub name: String,
    /// "cost" (added to the objective) or "constraint" (hard, SQP only).
    pub kind: String,
    /// The formula, in the spec's symbols: x_k (state), u_k (control), t (barrier parameter).
    pub form: String,
    /// Over which indices it is summed or imposed.
    pub applies: String,
    pub params: BTreeMap<String, f64>,
}

impl TermSpec {
    pub fn new(name: &str, kind: &str, form: &str, applies: &str, params: &[(&str, f64)]) -> Self {
        Self {
            name: name.into(),
            kind: kind.into(),
            form: form.into(),
            applies: applies.into(),
            params: params.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
        }
    }
}

/// min over u_0..u_{N-1} of Σ_k terms, subject to x_{k+1} = A x_k + B u_k + c from x_0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectiveSpec {
    pub problem: String,
    pub solver: String,
    pub states: Vec<String>,
    pub controls: Vec<String>,
    pub dt_s: f64,
    pub horizon: usize,
    pub dynamics: String,
    /// Row-major.
    pub a: Vec<Vec<f64>>,
    pub b: Vec<f64>,
    pub c: Vec<f64>,
    pub x0: Vec<f64>,
    pub x_ref: Vec<f64>,
    pub q_diag: Vec<f64>,
    pub r: f64,
    pub terms: Vec<TermSpec>,
    /// The barrier parameter t the objective is evaluated at (absent for hard-constraint solvers).
    pub t: Option<f64>,
}

/// A solved horizon: N controls and N+1 states.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlanSpec {
    pub dt_s: f64,
    pub controls: Vec<f64>,
    pub states: Vec<Vec<f64>>,
}

/// Copies a solved horizon into flat row-major buffers (the vpd.ControlPlan layout).
pub(crate) fn write_plan<const NX: usize>(
    controls: &[Vector1<f64>],
    states: &[SVector<f64, NX>],
    u_out: &mut Vec<f64>,
    x_out: &mut Vec<f64>,
) {
    u_out.clear();
    u_out.extend(controls.iter().map(|u| u[0]));
    x_out.clear();
    for x in states {
        x_out.extend(x.iter());
    }
}

pub(crate) fn plan_spec<const NX: usize>(
    dt_s: f64,
    controls: &[Vector1<f64>],
    states: &[SVector<f64, NX>],
) -> PlanSpec {
    PlanSpec {
        dt_s,
        controls: controls.iter().map(|u| u[0]).collect(),
        states: states.iter().map(|x| x.iter().copied().collect()).collect(),
    }
}
