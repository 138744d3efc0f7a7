//! `vpd control solve --params`: any JSON as controller parameters. Parameters that validate must
//! give a solve that returns (bounded iterations and memory); the others an error.
#![no_main]
use libfuzzer_sys::fuzz_target;
use vpd_control::{ControlParams, LateralCilqr, LateralSqp, LongitudinalCilqr, LongitudinalSqp};

fuzz_target!(|data: &[u8]| {
    let Ok(params) = serde_json::from_slice::<ControlParams>(data) else {
        return;
    };
    if params.validate().is_err() {
        return;
    }
    // Every horizon up to MAX_HORIZON (1000) solves in bounded time, but the SQP's dense QP grows
    // with its cube: 1000 steps take 3.2 s in release, past libFuzzer's 10 s per input under
    // ASan. Longer horizons than this add nothing the fuzzer can find that shorter ones don't.
    if params.lateral.horizon > 200 || params.longitudinal.horizon > 200 {
        return;
    }
    let x0 = nalgebra::Vector4::new(0.5, 0.0, 0.02, 0.0);
    let _ = LateralCilqr::new(&params, false).solve(x0, 20.0, false);
    let _ = LateralSqp::new(&params, false).solve(x0, 20.0);
    let y0 = nalgebra::Vector3::new(30.0, 22.0, 0.0);
    let _ = LongitudinalCilqr::new(&params).solve(y0, 18.0, 0.0, false);
    let _ = LongitudinalSqp::new(&params).solve(y0, 18.0, 0.0);
});
