//! Criterion benchmarks of the hot paths: predict (both motion models), fuse_odometry,
//! fuse_position.
//! `cargo bench -p pilotage-filters` (numbers in docs/benchmarks.md).

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::{Matrix2, Matrix3};
use pilotage_filters::{Config, Ekf, InitialState, Odometry, PositionFix};
use std::hint::black_box;

fn filter() -> Ekf {
    Ekf::new(Config::default(), InitialState { v_n: 5.0, ..InitialState::default() }).unwrap()
}

fn bench(c: &mut Criterion) {
    c.bench_function("predict", |b| {
        let mut f = filter();
        let mut t = 0.0;
        b.iter(|| {
            t += 0.01;
            black_box(f.predict(black_box(t)))
        })
    });
    c.bench_function("predict_body_frame", |b| {
        let cfg = Config { body_frame_velocity: true, ..Config::default() };
        let mut f: Ekf = Ekf::new(cfg, InitialState { v_n: 5.0, ..InitialState::default() }).unwrap();
        let mut t = 0.0;
        b.iter(|| {
            t += 0.01;
            black_box(f.predict(black_box(t)))
        })
    });
    c.bench_function("fuse_odometry", |b| {
        let mut f = filter();
        let mut t = 0.0;
        let cov = Matrix3::from_diagonal(&nalgebra::Vector3::new(0.0025, 0.0025, 1e-5));
        b.iter(|| {
            let o = Odometry { t0: t, t1: t + 0.1, dx: 0.5, dy: 0.0, dtheta: 0.0, cov };
            t += 0.1;
            black_box(f.fuse_odometry(black_box(&o)))
        })
    });
    c.bench_function("fuse_position", |b| {
        let mut f = filter();
        let mut t = 0.0;
        b.iter(|| {
            t += 0.1;
            // Consistent with the 5 m/s the filter starts with, so every fix is accepted.
            let p = PositionFix {
                t,
                north: 5.0 * t,
                east: 0.0,
                cov: Matrix2::identity() * 25.0,
                shares_bias: false,
                bias_loading: 1.0,
            };
            black_box(f.fuse_position(black_box(&p)))
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
