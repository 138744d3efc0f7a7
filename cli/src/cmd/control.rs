//! `vpd control solve`: one lateral or longitudinal problem, solved and stated exactly.

use anyhow::{bail, Context};
use clap::{Args as ClapArgs, Subcommand};
use serde_json::json;
use std::path::PathBuf;
use std::process::ExitCode;
use vpd_control::sqp::{lateral_sqp_objective, longitudinal_sqp_objective};
use vpd_control::{
    ControlInput, ControlParams, LateralCilqr, LateralSqp, LongitudinalCilqr, LongitudinalSqp, SolveReport,
    Vpc,
};

#[derive(ClapArgs)]
pub struct Args {
    #[command(subcommand)]
    pub command: Cmd,
}

#[derive(Subcommand)]
pub enum Cmd {
    /// Solve one problem from a state and print the plan, the cost, the solver's report and the
    /// exact objective (weights, bounds, barrier forms, final t), so another solver can re-solve it.
    Solve(SolveArgs),
}

#[derive(ClapArgs)]
#[command(group(clap::ArgGroup::new("problem").required(true).args(["lateral", "longitudinal"])))]
pub struct SolveArgs {
    /// The lane-keeping problem (eqs. 19-21): --state offset,heading or
    /// offset,offset_rate,heading,heading_rate (m, m/s, rad, rad/s; left positive).
    #[arg(long)]
    pub lateral: bool,
    /// The car-following problem (eqs. 25-27): --state gap,speed,accel (m, m/s, m/s²), or
    /// gap,accel with --speed or --speed-mps.
    #[arg(long)]
    pub longitudinal: bool,
    /// The initial state, comma-separated.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true, required = true)]
    pub state: Vec<f64>,
    /// Ego speed, km/h, as in every other command (or --speed-mps; one is required for
    /// --lateral).
    #[arg(long, conflicts_with = "speed_mps")]
    pub speed: Option<f64>,
    /// Ego speed, m/s (the unit of the problem and its --state).
    #[arg(long)]
    pub speed_mps: Option<f64>,
    /// Lead speed, km/h (or --lead-speed-mps; one is required for --longitudinal).
    #[arg(long, conflicts_with = "lead_speed_mps")]
    pub lead_speed: Option<f64>,
    /// Lead speed, m/s.
    #[arg(long)]
    pub lead_speed_mps: Option<f64>,
    /// Lead acceleration, m/s² (the paper assumes 0).
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub lead_accel: f64,
    /// The solver; VPC changes only the lateral command, from --curvature (`vpd replay`'s stanley
    /// is a feedback law and solves no problem).
    #[arg(long, default_value = "cilqr", value_parser = ["cilqr", "sqp", "vpc-cilqr", "vpc-sqp"])]
    pub controller: String,
    /// Curvature at the car and 10 m ahead, 1/m, for the VPC correction.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub curvature: Option<Vec<f64>>,
    /// Controller parameters as JSON (any subset of vpd_control::ControlParams; the rest default
    /// to the paper's).
    #[arg(long)]
    pub params: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> anyhow::Result<ExitCode> {
    match a.command {
        Cmd::Solve(s) => solve(s),
    }
}

fn finite(name: &str, v: f64) -> anyhow::Result<f64> {
    if !v.is_finite() {
        bail!("{name} must be a finite number, got {v}");
    }
    Ok(v)
}

/// A speed in m/s from the km/h flag or the m/s one.
fn mps(kmh: Option<f64>, mps: Option<f64>, flag: &str) -> anyhow::Result<Option<f64>> {
    Ok(match (kmh, mps) {
        (Some(k), _) => Some(finite(&format!("--{flag}"), k)? / 3.6),
        (None, Some(m)) => Some(finite(&format!("--{flag}-mps"), m)?),
        (None, None) => None,
    })
}

fn solve(a: SolveArgs) -> anyhow::Result<ExitCode> {
    let ego_speed = mps(a.speed, a.speed_mps, "speed")?;
    let lead_speed = mps(a.lead_speed, a.lead_speed_mps, "lead-speed")?;
    let params: ControlParams = match &a.params {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            serde_json::from_str(&text).with_context(|| {
                format!(
                    "{}: expected controller parameters as JSON (vpd_control::ControlParams)",
                    p.display()
                )
            })?
        }
        None => ControlParams::default(),
    };
    if let Err(e) = params.validate() {
        bail!(
            "{}: invalid controller parameters: {e}",
            a.params
                .as_deref()
                .map_or("the defaults".into(), |p| p.display().to_string())
        );
    }
    for (i, v) in a.state.iter().enumerate() {
        finite(&format!("--state value {}", i + 1), *v)?;
    }
    let (sqp, vpc) = match a.controller.as_str() {
        "cilqr" => (false, false),
        "vpc-cilqr" => (false, true),
        "sqp" => (true, false),
        "vpc-sqp" => (true, true),
        other => unreachable!("clap admits no controller {other:?}"),
    };
    let out = if a.lateral {
        let speed = ego_speed.context("--lateral needs --speed (km/h) or --speed-mps")?;
        if speed <= 0.0 {
            bail!("--speed must be positive, got {speed} m/s");
        }
        let x0 = match a.state[..] {
            [o, h] => nalgebra::Vector4::new(o, 0.0, h, 0.0),
            [o, or, h, hr] => nalgebra::Vector4::new(o, or, h, hr),
            _ => bail!("--lateral --state takes offset,heading or offset,offset_rate,heading,heading_rate; got {} values", a.state.len()),
        };
        let (k0, k10) = match a.curvature.as_deref() {
            Some([k0, k10]) => (finite("curvature", *k0)?, finite("curvature", *k10)?),
            _ => (0.0, 0.0),
        };
        let (report, plan, objective, first) = if sqp {
            let mut c = LateralSqp::new(&params, false);
            let r = c.solve(x0, speed);
            (
                r,
                c.plan_spec(),
                lateral_sqp_objective(&c.problem(x0, speed)),
                c.planner.controls()[0][0],
            )
        } else {
            let mut c = LateralCilqr::new(&params, false);
            let r = c.solve(x0, speed, false);
            (
                r,
                c.plan_spec(),
                c.problem(x0, speed).objective(r.final_t),
                c.first_steer_rad(),
            )
        };
        let steer_cmd = first / params.lateral.steer_max_rad;
        let input = ControlInput {
            curvature_0: k0,
            curvature_10: k10,
            ..ControlInput::default()
        };
        let (cmd, corr) = if vpc {
            Vpc::new(params.vpc).apply(steer_cmd, input.curvature_0, input.curvature_10)
        } else {
            (steer_cmd, 0.0)
        };
        json!({
            "problem": "lateral",
            "controller": a.controller,
            "speed_mps": speed,
            "plan": plan,
            "cost": report.cost,
            "report": report,
            "objective": objective,
            "command": { "steer_cmd": cmd, "steer_rad": cmd * params.lateral.steer_max_rad, "vpc_correction": corr },
        })
    } else {
        let x0 = match (&a.state[..], ego_speed) {
            ([d, v, acc], None) => nalgebra::Vector3::new(*d, *v, *acc),
            ([d, acc], Some(v)) => nalgebra::Vector3::new(*d, v, *acc),
            ([_, _, _], Some(_)) => bail!("--longitudinal --state gap,speed,accel already gives the speed: leave out --speed, or give --state gap,accel"),
            _ => bail!("--longitudinal --state takes gap,speed,accel (or gap,accel with --speed); got {} values", a.state.len()),
        };
        let vl = lead_speed.context("--longitudinal needs --lead-speed (km/h) or --lead-speed-mps")?;
        let al = finite("--lead-accel", a.lead_accel)?;
        if vpc {
            bail!("VPC corrects steering only: use --controller cilqr or sqp with --longitudinal");
        }
        let (report, plan, objective): (SolveReport, _, _) = if sqp {
            let mut c = LongitudinalSqp::new(&params);
            let r = c.solve(x0, vl, al);
            (
                r,
                c.plan_spec(),
                longitudinal_sqp_objective(&c.problem(x0, vl, al)),
            )
        } else {
            let mut c = LongitudinalCilqr::new(&params);
            let r = c.solve(x0, vl, al, false);
            (r, c.plan_spec(), c.problem(x0, vl, al).objective(r.final_t))
        };
        json!({
            "problem": "longitudinal",
            "controller": a.controller,
            "lead_speed_mps": vl,
            "plan": plan,
            "cost": report.cost,
            "report": report,
            "objective": objective,
            "command": { "jerk_mps3": plan.controls[0] },
        })
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        let r = &out["report"];
        println!("{} {} : cost {:.6} after {} iterations ({} outer), converged {}, max constraint {:.3e}, {:.1} us", out["problem"].as_str().unwrap_or(""), a.controller, r["cost"].as_f64().unwrap_or(f64::NAN), r["iterations"], r["outer_iterations"], r["converged"], r["max_constraint"].as_f64().unwrap_or(f64::NAN), r["solve_time_us"].as_f64().unwrap_or(f64::NAN));
        println!("command: {}", out["command"]);
        let controls: Vec<String> = out["plan"]["controls"]
            .as_array()
            .map(|v| {
                v.iter()
                    .map(|x| format!("{:.4}", x.as_f64().unwrap_or(f64::NAN)))
                    .collect()
            })
            .unwrap_or_default();
        println!("controls: {}", controls.join(" "));
        println!("(--json for the plan's states and the exact objective)");
    }
    Ok(ExitCode::SUCCESS)
}
