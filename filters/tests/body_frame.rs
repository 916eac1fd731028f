//! The body-frame velocity model (`Config::body_frame_velocity`, EQUATIONS.md §2b).

use pilotage_filters::predict::transition_body;
use pilotage_filters::state::{P_E, P_N, V_E, V_N, YAW};
use pilotage_filters::{Config, Ekf, InitialState, Odometry, StateVector, wrap_pi};

fn step(x: &StateVector, dt: f64) -> StateVector {
    let mut y = *x;
    let (s, c) = x[YAW].sin_cos();
    y[P_N] += (c * x[V_N] - s * x[V_E]) * dt;
    y[P_E] += (s * x[V_N] + c * x[V_E]) * dt;
    y
}

#[test]
fn the_transition_is_the_jacobian_of_the_motion() {
    let cfg = Config { body_frame_velocity: true, ..Config::default() };
    let mut x = StateVector::zeros();
    x[P_N] = 10.0;
    x[P_E] = -4.0;
    x[V_N] = 11.5;
    x[V_E] = -0.7;
    x[YAW] = 0.9;
    x[5] = 1.0;
    let dt = 0.1;
    let (f, q) = transition_body(&x, dt, &cfg);
    // Central differences of the motion, state by state.
    for j in 0..pilotage_filters::N {
        let h = 1e-6;
        let (mut a, mut b) = (x, x);
        a[j] += h;
        b[j] -= h;
        let d = (step(&a, dt) - step(&b, dt)) / (2.0 * h);
        for i in 0..pilotage_filters::N {
            assert!((f[(i, j)] - d[i]).abs() < 1e-8, "F[{i},{j}] = {}, numeric {}", f[(i, j)], d[i]);
        }
    }
    // Q is symmetric and positive semi-definite.
    assert!((q - q.transpose()).abs().max() < 1e-15);
    assert!(q.symmetric_eigenvalues().iter().all(|&l| l > -1e-15));
}

/// Flies straight and turning legs (30°/s, as the simulator's drone) with odometry from the
/// truth plus small noise, and no absolute fix: dead reckoning. Returns the final heading
/// error (°) and position error (m).
fn dead_reckon(body: bool) -> (f64, f64) {
    let cfg = Config { body_frame_velocity: body, accel_noise: 1.0, yaw_noise: 0.1, ..Config::default() };
    let speed = 12.0;
    let init = InitialState { v_n: speed, std_velocity: 0.5, ..InitialState::default() };
    let mut f: Ekf = Ekf::new(cfg, init).unwrap();
    let (mut p, mut yaw, mut t) = ((0.0f64, 0.0f64), 0.0f64, 0.0);
    let dt = 0.1;
    // Deterministic pseudo-noise (no RNG dependency): ±1 cm, ±0.005°.
    let mut k = 0u64;
    let mut noise = || {
        k = k.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (k >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    for leg in 0..8 {
        let rate = if leg % 2 == 1 { 30f64.to_radians() } else { 0.0 };
        for _ in 0..60 {
            let (p0, y0) = (p, yaw);
            // Exact arc.
            let y1 = yaw + rate * dt;
            let (dn, de) = if rate == 0.0 {
                (speed * dt * yaw.cos(), speed * dt * yaw.sin())
            } else {
                let r = speed / rate;
                (r * (y1.sin() - yaw.sin()), r * (yaw.cos() - y1.cos()))
            };
            p = (p.0 + dn, p.1 + de);
            yaw = y1;
            let (s0, c0) = y0.sin_cos();
            let (bx, by) = (c0 * (p.0 - p0.0) + s0 * (p.1 - p0.1), -s0 * (p.0 - p0.0) + c0 * (p.1 - p0.1));
            let o = Odometry {
                t0: t,
                t1: t + dt,
                dx: bx + 0.02 * noise(),
                dy: by + 0.02 * noise(),
                dtheta: (yaw - y0) + 0.01f64.to_radians() * noise(),
                cov: nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::new(1e-4, 1e-4, 3e-8)),
            };
            t += dt;
            f.fuse_odometry(&o);
            f.predict(t);
        }
    }
    let s = f.state();
    (wrap_pi(s.yaw - yaw).abs().to_degrees(), (s.p_n - p.0).hypot(s.p_e - p.1))
}

#[test]
fn dead_reckoning_follows_turns_with_a_body_frame_velocity() {
    let (h_body, e_body) = dead_reckon(true);
    let (h_ned, e_ned) = dead_reckon(false);
    eprintln!(
        "body frame: heading {h_body:.3}°, position {e_body:.2} m; local frame: {h_ned:.3}°, {e_ned:.2} m"
    );
    // Four 180° turns and 576 m of path with 1 cm / 0.005° odometry noise: the heading within
    // a fraction of a degree and the position within 0.5% of the distance (2.9 m).
    assert!(h_body < 0.5, "{h_body}°");
    assert!(e_body < 2.9, "{e_body} m");
    // The local-frame model cannot turn its velocity: it cuts the corners (measured 8.7 m here
    // against 0.14 m).
    assert!(e_ned > 10.0 * e_body, "local-frame model {e_ned} m vs {e_body} m");
}
