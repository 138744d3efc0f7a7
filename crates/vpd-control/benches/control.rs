//! Criterion benches of one solve each: CILQR and SQP, lateral and longitudinal, cold and warm,
//! and VPC. `vpd bench control` gives the percentiles; these give criterion's statistics.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use nalgebra::{Vector3, Vector4};
use vpd_control::{ControlParams, LateralCilqr, LateralSqp, LongitudinalCilqr, LongitudinalSqp, Vpc};

fn benches(c: &mut Criterion) {
    let p = ControlParams::default();
    let x = Vector4::new(0.6, 0.1, 0.02, 0.0);
    let y = Vector3::new(30.0, 22.0, 0.0);

    let mut lat = LateralCilqr::new(&p, false);
    c.bench_function("lateral_cilqr_cold", |b| {
        b.iter(|| lat.solve(black_box(x), 20.0, false))
    });
    // Warm: each solve starts from the previous plan shifted by one step, from the state it planned.
    lat.solve(x, 20.0, false);
    c.bench_function("lateral_cilqr_warm", |b| {
        b.iter(|| {
            let next = lat.solver().states()[1];
            let next = if next[0].abs() < 0.05 { x } else { next };
            lat.solve(black_box(next), 20.0, true)
        })
    });
    let mut lon = LongitudinalCilqr::new(&p);
    c.bench_function("longitudinal_cilqr_cold", |b| {
        b.iter(|| lon.solve(black_box(y), 18.0, 0.0, false))
    });
    lon.solve(y, 18.0, 0.0, false);
    c.bench_function("longitudinal_cilqr_warm", |b| {
        b.iter(|| {
            let next = lon.solver().states()[1];
            let next = if (next[0] - 11.0).abs() < 0.5 { y } else { next };
            lon.solve(black_box(next), 18.0, 0.0, true)
        })
    });
    let mut lsqp = LateralSqp::new(&p, false);
    c.bench_function("lateral_sqp", |b| b.iter(|| lsqp.solve(black_box(x), 20.0)));
    let mut gsqp = LongitudinalSqp::new(&p);
    c.bench_function("longitudinal_sqp", |b| {
        b.iter(|| gsqp.solve(black_box(y), 18.0, 0.0))
    });
    let vpc = Vpc::new(p.vpc);
    c.bench_function("vpc", |b| {
        b.iter(|| vpc.apply(black_box(0.3), black_box(0.01), black_box(0.03)))
    });
}

criterion_group! {
    name = control;
    config = Criterion::default().sample_size(50).measurement_time(std::time::Duration::from_secs(2));
    targets = benches
}
criterion_main!(control);
