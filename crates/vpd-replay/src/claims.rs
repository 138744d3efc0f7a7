//! The paper's claims about its controllers, checked against a set of runs: each claim is marked
//! agree, disagree or untested (no runs that test it), with the numbers that decide it.
//!
//! A claim compares controllers on the same work, so runs are grouped by maneuver, track, speed,
//! latency (profile and timing) and perception; a group tests a claim when it holds the
//! controllers the claim names. "Lower" allows a tie within half a percent.
use crate::report::{AccuracyRow, TimingRow};
use crate::EndReason;
use serde::Serialize;

/// How a set of runs stands to one claim.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    Agree,
    Disagree,
    /// No run tests it.
    Untested,
}

impl Verdict {
    fn of(tested: usize, held: usize) -> Self {
        match (tested, held) {
            (0, _) => Verdict::Untested,
            (t, h) if t == h => Verdict::Agree,
            _ => Verdict::Disagree,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Verdict::Agree => "agree",
            Verdict::Disagree => "disagree",
            Verdict::Untested => "untested",
        }
    }
}

/// One claim of the paper and what the runs say.
#[derive(Debug, Clone, Serialize)]
pub struct Claim {
    pub id: &'static str,
    /// The claim, in the paper's words or close to them, with where it is made.
    pub claim: &'static str,
    pub verdict: Verdict,
    /// The groups or controllers that decided it, with their numbers.
    pub evidence: Vec<String>,
}

/// Values within this fraction of each other tie: with the world waiting (sync timing) an SQP
/// controller and its CILQR counterpart solve the same problem to the same optimum, and their
/// MAEs differ in the fourth digit.
const TIE: f64 = 0.005;

type Key<'a> = (&'a str, &'a str, u64, &'a str, &'a str, &'a str);

/// Runs of the same work, by (maneuver, track, speed, latency, perception).
fn groups(rows: &[AccuracyRow]) -> Vec<(Key<'_>, Vec<&AccuracyRow>)> {
    let mut out: Vec<(Key<'_>, Vec<&AccuracyRow>)> = Vec::new();
    for r in rows {
        let k = (
            r.maneuver.as_str(),
            r.track.as_str(),
            r.speed_kmh.to_bits(),
            r.latency.as_str(),
            r.timing.as_str(),
            r.perception.as_str(),
        );
        match out.iter_mut().find(|(g, _)| *g == k) {
            Some((_, v)) => v.push(r),
            None => out.push((k, vec![r])),
        }
    }
    out
}

fn label(r: &AccuracyRow) -> String {
    format!(
        "{} {} km/h ({}, {})",
        r.track,
        crate::runs::fmt_num(r.speed_kmh),
        r.latency_label(),
        r.perception
    )
}

fn finished(r: &AccuracyRow) -> bool {
    matches!(r.end, Some(EndReason::Finish) | Some(EndReason::DistanceLimit))
}

fn departed(r: &AccuracyRow) -> bool {
    r.end == Some(EndReason::Departure)
}

fn find<'a>(g: &[&'a AccuracyRow], controller: &str) -> Option<&'a AccuracyRow> {
    g.iter().copied().find(|r| r.controller == controller)
}

/// Claim: `better` has a lower `metric` than each of `worse` in every group holding it and one of
/// them. A lap left early has no comparable MAE: a controller that left the lane loses to one that
/// finished, and a group where none finished tests nothing.
fn lower(
    rows: &[AccuracyRow],
    maneuver: &str,
    better: &str,
    worse: &[&str],
    metric: impl Fn(&AccuracyRow) -> Option<f64>,
    unit: &str,
) -> (Verdict, Vec<String>) {
    let (mut tested, mut held, mut evidence) = (0, 0, Vec::new());
    let value = |r: &AccuracyRow| {
        if departed(r) {
            Err(format!("left at {:.0} m", r.end_s_m.unwrap_or(f64::NAN)))
        } else if finished(r) {
            metric(r).ok_or_else(|| "no value".to_string())
        } else {
            Err("did not finish".to_string())
        }
    };
    for ((m, ..), g) in groups(rows) {
        if m != maneuver {
            continue;
        }
        let Some(b) = find(&g, better) else { continue };
        let others: Vec<&AccuracyRow> = worse.iter().filter_map(|w| find(&g, w)).collect();
        let vb = value(b);
        let vo: Vec<Result<f64, String>> = others.iter().map(|r| value(r)).collect();
        if others.is_empty() || (vb.is_err() && vo.iter().all(|v| v.is_err())) {
            continue;
        }
        tested += 1;
        let ok = match &vb {
            Ok(b) => vo
                .iter()
                .all(|v| v.as_ref().map_or(true, |v| *b <= v * (1.0 + TIE))),
            Err(_) => false,
        };
        held += usize::from(ok);
        let show = |v: &Result<f64, String>| match v {
            Ok(x) => format!("{x:.4}"),
            Err(e) => e.clone(),
        };
        let vs: Vec<String> = others
            .iter()
            .zip(&vo)
            .map(|(r, v)| {
                let tie = match (&vb, v) {
                    (Ok(b), Ok(v)) if (b - v).abs() <= v.abs() * TIE => " (tie)",
                    _ => "",
                };
                format!("{} {}{tie}", r.controller, show(v))
            })
            .collect();
        let unit = if vb.is_ok() {
            format!(" {unit}")
        } else {
            String::new()
        };
        evidence.push(format!(
            "{}: {better} {}{unit} vs {}{}",
            label(b),
            show(&vb),
            vs.join(", "),
            if ok { "" } else { " (not lower)" }
        ));
    }
    (Verdict::of(tested, held), evidence)
}

/// Checks the paper's claims that `rows` and `timing` can test.
pub fn check(rows: &[AccuracyRow], timing: &[TimingRow]) -> Vec<Claim> {
    let mut out = Vec::new();
    let lk = "lane-keeping";
    let (v, e) = lower(
        rows,
        lk,
        "vpc-cilqr",
        &["cilqr", "vpc-sqp", "sqp"],
        |r| r.mae_b,
        "m",
    );
    out.push(Claim {
        id: "vpc-cilqr-lowest-offset",
        claim: "VPC-CILQR has the lowest offset MAE of the four controllers on both tracks (Sec. IV, Table VIII)",
        verdict: v,
        evidence: e,
    });
    let (v, e) = lower(rows, lk, "cilqr", &["vpc-cilqr"], |r| r.mae_a, "rad");
    out.push(Claim {
        id: "cilqr-lower-heading-than-vpc-cilqr",
        claim: "CILQR's heading MAE is below VPC-CILQR's (Sec. IV: 0.0003 and 0.0005 rad on Tracks A and B)",
        verdict: v,
        evidence: e,
    });
    let (v, e) = lower(rows, lk, "vpc-sqp", &["sqp"], |r| r.mae_b, "m");
    out.push(Claim {
        id: "vpc-improves-sqp",
        claim: "VPC-SQP outperforms SQP alone: a lower offset MAE (Sec. IV, Figs. 8-9)",
        verdict: v,
        evidence: e,
    });

    // Figs. 10-13: at 80 km/h on Track A the SQP-based controllers leave the lane, the CILQR-based
    // ones finish.
    let (mut tested, mut held, mut evidence) = (0, 0, Vec::new());
    for ((m, track, speed, ..), g) in groups(rows) {
        if m != lk || track != "track-a" || f64::from_bits(speed) != 80.0 {
            continue;
        }
        let want: Vec<(&AccuracyRow, bool)> = g
            .iter()
            .filter_map(|r| match r.controller.as_str() {
                "vpc-sqp" | "sqp" => Some((*r, true)),
                "vpc-cilqr" | "cilqr" => Some((*r, false)),
                _ => None,
            })
            .collect();
        if !want.iter().any(|w| w.1) || !want.iter().any(|w| !w.1) {
            continue;
        }
        tested += 1;
        let ok = want
            .iter()
            .all(|(r, sqp)| if *sqp { departed(r) } else { finished(r) });
        held += usize::from(ok);
        let what: Vec<String> = want
            .iter()
            .map(|(r, _)| {
                let end = if departed(r) {
                    format!("left at {:.0} m", r.end_s_m.unwrap_or(f64::NAN))
                } else if finished(r) {
                    "finished".into()
                } else {
                    "did not finish".into()
                };
                format!("{} {end}", r.controller)
            })
            .collect();
        evidence.push(format!("{}: {}", label(want[0].0), what.join(", ")));
    }
    out.push(Claim {
        id: "sqp-leaves-track-a-at-80",
        claim: "At 80 km/h on Track A the SQP-based controllers leave the lane and the CILQR-based ones finish (Sec. IV, Figs. 10-13)",
        verdict: Verdict::of(tested, held),
        evidence,
    });

    let (v, e) = lower(rows, "car-following", "cilqr", &["sqp"], |r| r.mae_b, "m");
    out.push(Claim {
        id: "cilqr-follows-closer",
        claim: "The longitudinal CILQR holds the gap better than SQP: a lower D MAE (Sec. IV, Fig. 14)",
        verdict: v,
        evidence: e,
    });

    // Table IX: CILQR solves within the 6.66 ms control period, SQP does not, and is 16.7 times
    // slower in lane keeping.
    const PERIOD_MS: f64 = 1e3 / 150.0;
    let med = |c: &str| {
        timing
            .iter()
            .find(|t| t.controller == c)
            .and_then(|t| t.lateral_median_ms)
    };
    let mut evidence = Vec::new();
    let verdict = match (med("cilqr"), med("sqp")) {
        (Some(c), Some(s)) => {
            evidence.push(format!(
                "lateral solve, median: CILQR {c:.3} ms, SQP {s:.3} ms ({:.1}x; the paper's 16.7x), period {PERIOD_MS:.2} ms",
                s / c
            ));
            if c < PERIOD_MS && s > PERIOD_MS {
                Verdict::Agree
            } else {
                Verdict::Disagree
            }
        }
        _ => Verdict::Untested,
    };
    out.push(Claim {
        id: "cilqr-within-control-period",
        claim:
            "The CILQR solves faster than the control period (6.66 ms) and the SQP solver slower (Table IX)",
        verdict,
        evidence,
    });
    out
}
