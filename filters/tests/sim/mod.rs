//! A simulated flight that matches the filter's own model (EQUATIONS.md eqs. 2–7, 15): white-
//! noise acceleration sampled exactly at the odometry rate, a heading random walk, a constant
//! VO scale, Gaussian odometry and fix noise. On such data a consistent filter's NEES follows a
//! chi-square distribution.
#![allow(dead_code)]

use nalgebra::{Matrix2, Matrix3};
use pilotage_filters::{Config, InitialState, Odometry, PositionFix};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

#[derive(Debug, Clone, Copy)]
pub struct Truth {
    pub t: f64,
    pub p_n: f64,
    pub p_e: f64,
    pub v_n: f64,
    pub v_e: f64,
    pub yaw: f64,
}

#[derive(Debug, Clone)]
pub struct Flight {
    pub truth: Vec<Truth>,
    pub odometry: Vec<Odometry>,
    /// Fix times coincide with odometry ends: fixes[k] is fused after odometry[fix_after[k]].
    pub fixes: Vec<PositionFix>,
    pub fix_after: Vec<usize>,
    pub init: InitialState,
    pub vo_scale: f64,
}

pub struct FlightSpec {
    pub seconds: f64,
    pub odo_rate: f64,
    pub fix_every: f64,
    pub fix_sigma: f64,
    pub odo_sigma_xy: f64,
    pub odo_sigma_theta: f64,
    pub init: InitialState,
    pub cfg: Config,
    /// An offset the fixes share on top of their white error (`fix_sigma`): a first-order
    /// Gauss–Markov process over the distance flown, σ per axis (m; 0 = none) and 1/e length
    /// (m), the filter's §2c model. The fixes' `cov` stays the white part's.
    pub fix_bias_std: f64,
    pub fix_bias_length: f64,
}

impl Default for FlightSpec {
    fn default() -> Self {
        Self {
            seconds: 600.0,
            odo_rate: 10.0,
            fix_every: 5.0,
            fix_sigma: 5.0,
            // VO at 10 Hz: 5 cm per axis per frame pair, 0.2° of heading change.
            odo_sigma_xy: 0.05,
            odo_sigma_theta: 0.2f64.to_radians(),
            init: InitialState { v_n: 4.0, v_e: 3.0, ..InitialState::default() },
            cfg: Config::default(),
            fix_bias_std: 0.0,
            fix_bias_length: 100.0,
        }
    }
}

pub fn n01(rng: &mut ChaCha8Rng) -> f64 {
    Normal::new(0.0, 1.0).unwrap().sample(rng)
}

pub fn fly(spec: &FlightSpec, seed: u64) -> Flight {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let cfg = &spec.cfg;
    let dt = 1.0 / spec.odo_rate;
    let steps = (spec.seconds * spec.odo_rate).round() as usize;
    let fix_stride = (spec.fix_every * spec.odo_rate).round() as usize;
    let i = &spec.init;
    // The truth starts at the filter's initial guess minus an error drawn from its covariance.
    let vo_scale = i.vo_scale + i.std_scale * n01(&mut rng);
    let mut x = Truth {
        t: i.t,
        p_n: i.p_n + i.std_position * n01(&mut rng),
        p_e: i.p_e + i.std_position * n01(&mut rng),
        v_n: i.v_n + i.std_velocity * n01(&mut rng),
        v_e: i.v_e + i.std_velocity * n01(&mut rng),
        yaw: pilotage_filters::wrap_pi(i.yaw + i.std_yaw * n01(&mut rng)),
    };
    let qa = cfg.accel_noise * cfg.accel_noise;
    // Exact discrete white-noise-acceleration sample per axis: Cholesky of
    // qa·[[dt³/3, dt²/2], [dt²/2, dt]].
    let q = Matrix2::new(dt * dt * dt / 3.0, dt * dt / 2.0, dt * dt / 2.0, dt) * qa;
    let l = q.cholesky().unwrap().l();
    let mut truth = vec![x];
    // The shared fix offset (drawn only when there is one, so that other flights keep their
    // random sequence).
    let sb = spec.fix_bias_std;
    let mut bias = if sb > 0.0 { (sb * n01(&mut rng), sb * n01(&mut rng)) } else { (0.0, 0.0) };
    let mut odometry = Vec::with_capacity(steps);
    let mut fixes = Vec::new();
    let mut fix_after = Vec::new();
    let odo_cov = Matrix3::from_diagonal(&nalgebra::Vector3::new(
        spec.odo_sigma_xy.powi(2),
        spec.odo_sigma_xy.powi(2),
        spec.odo_sigma_theta.powi(2),
    ));
    for k in 0..steps {
        let x0 = x;
        for (p, v) in [(&mut x.p_n, &mut x.v_n), (&mut x.p_e, &mut x.v_e)] {
            let (a, b) = (n01(&mut rng), n01(&mut rng));
            *p += *v * dt + l[(0, 0)] * a;
            *v += l[(1, 0)] * a + l[(1, 1)] * b;
        }
        x.yaw = pilotage_filters::wrap_pi(x.yaw + cfg.yaw_noise * dt.sqrt() * n01(&mut rng));
        x.t = x0.t + dt;
        let (dn, de) = (x.p_n - x0.p_n, x.p_e - x0.p_e);
        let (s, c) = x0.yaw.sin_cos();
        odometry.push(Odometry {
            t0: x0.t,
            t1: x.t,
            dx: vo_scale * (c * dn + s * de) + spec.odo_sigma_xy * n01(&mut rng),
            dy: vo_scale * (-s * dn + c * de) + spec.odo_sigma_xy * n01(&mut rng),
            dtheta: pilotage_filters::wrap_pi(x.yaw - x0.yaw + spec.odo_sigma_theta * n01(&mut rng)),
            cov: odo_cov,
        });
        truth.push(x);
        if sb > 0.0 {
            let phi = (-dn.hypot(de) / spec.fix_bias_length).exp();
            let w = sb * (1.0 - phi * phi).sqrt();
            bias = (phi * bias.0 + w * n01(&mut rng), phi * bias.1 + w * n01(&mut rng));
        }
        if (k + 1) % fix_stride == 0 {
            fixes.push(PositionFix {
                t: x.t,
                north: x.p_n + bias.0 + spec.fix_sigma * n01(&mut rng),
                east: x.p_e + bias.1 + spec.fix_sigma * n01(&mut rng),
                cov: Matrix2::identity() * spec.fix_sigma.powi(2),
                shares_bias: false,
                bias_loading: 1.0,
            });
            fix_after.push(k);
        }
    }
    Flight { truth, odometry, fixes, fix_after, init: spec.init, vo_scale }
}

/// Two-sided 95% band of the average of `k` independent χ²(dof) samples, by the Wilson–
/// Hilferty approximation of the χ² quantiles (relative error < 1e-3 for k·dof ≥ 30).
pub fn chi2_mean_band(dof: usize, k: usize) -> (f64, f64) {
    let n = (dof * k) as f64;
    let q = |z: f64| n * (1.0 - 2.0 / (9.0 * n) + z * (2.0 / (9.0 * n)).sqrt()).powi(3);
    (q(-1.959_964) / k as f64, q(1.959_964) / k as f64)
}

/// χ²(2) 95% quantile.
pub const CHI2_2_95: f64 = 5.991_464_547_107_979;
