//! 100 000 calls of one filter operation, for instruction counts that do not depend on the
//! machine's load: `valgrind --tool=callgrind target/release/examples/ircount pos|odo|predict`
//! (docs/benchmarks.md).
use nalgebra::{Matrix2, Matrix3};
use pilotage_filters::{Config, Ekf, InitialState, Odometry, PositionFix};
fn main() {
    let which = std::env::args().nth(1).unwrap_or_default();
    let mut f: Ekf =
        Ekf::new(Config::default(), InitialState { v_n: 5.0, ..InitialState::default() }).unwrap();
    let mut t = 0.0;
    let cov = Matrix3::from_diagonal(&nalgebra::Vector3::new(0.0025, 0.0025, 1e-5));
    for _ in 0..100_000 {
        t += 0.1;
        match which.as_str() {
            "pos" => {
                std::hint::black_box(f.fuse_position(&PositionFix {
                    t,
                    north: 5.0 * t,
                    east: 0.0,
                    cov: Matrix2::identity() * 25.0,
                    shares_bias: false,
                    bias_loading: 1.0,
                }));
            }
            "odo" => {
                std::hint::black_box(f.fuse_odometry(&Odometry {
                    t0: t - 0.1,
                    t1: t,
                    dx: 0.5,
                    dy: 0.0,
                    dtheta: 0.0,
                    cov,
                }));
            }
            _ => {
                std::hint::black_box(f.predict(t));
            }
        }
    }
    let tiny = f.covariance().iter().filter(|v| **v != 0.0 && v.abs() < f64::MIN_POSITIVE).count();
    let small = f.covariance().iter().filter(|v| **v != 0.0 && v.abs() < 1e-200).count();
    eprintln!("{tiny} subnormal and {small} below 1e-200 covariance entries after the run");
}
