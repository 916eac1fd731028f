//! Time update: the constant-velocity process model (EQUATIONS.md eqs. 2–5).

use crate::config::Config;
use crate::state::*;

/// Propagates a snapshot to time `t` (≥ its time). Sparse form of P ← F P Fᵀ + Q (eq. 4),
/// which touches only the position rows and columns: O(N) instead of O(N³).
pub(crate) fn propagate(s: &mut Snapshot, t: f64, cfg: &Config) {
    let dt = t - s.t;
    if dt <= 0.0 {
        return;
    }
    if cfg.fix_bias_std > 0.0 {
        decay_fix_bias(s, dt, cfg);
    }
    if cfg.body_frame_velocity {
        propagate_body(s, dt, cfg);
        s.t = t;
        return;
    }
    // eq. 2: p ← p + v·dt; every other state is constant.
    s.x[P_N] += s.x[V_N] * dt;
    s.x[P_E] += s.x[V_E] * dt;
    // eq. 4, F P Fᵀ with F = I + dt·(e_pn e_vnᵀ + e_pe e_veᵀ): rows first, then columns.
    let p = &mut s.p;
    for j in 0..N {
        p[(P_N, j)] += dt * p[(V_N, j)];
        p[(P_E, j)] += dt * p[(V_E, j)];
    }
    for i in 0..N {
        p[(i, P_N)] += dt * p[(i, V_N)];
        p[(i, P_E)] += dt * p[(i, V_E)];
    }
    // eq. 5: discretised white-noise acceleration, heading and scale random walks.
    let qa = cfg.accel_noise * cfg.accel_noise;
    let (dt2, dt3) = (dt * dt, dt * dt * dt);
    for (pi, vi) in [(P_N, V_N), (P_E, V_E)] {
        p[(pi, pi)] += qa * dt3 / 3.0;
        p[(pi, vi)] += qa * dt2 / 2.0;
        p[(vi, pi)] += qa * dt2 / 2.0;
        p[(vi, vi)] += qa * dt;
    }
    p[(YAW, YAW)] += cfg.yaw_noise * cfg.yaw_noise * dt;
    p[(SCALE, SCALE)] += cfg.scale_noise * cfg.scale_noise * dt;
    s.t = t;
}

/// The shared fix offset over dt (EQUATIONS.md §2c): b ← φ b with φ = exp(−|v| dt / L), the
/// distance flown at the velocity of the interval's start; its rows and columns of P scale by
/// φ and its variance gains σ_b² (1 − φ²), so that a steady state keeps σ_b². ∂φ/∂v is
/// neglected (φ is a decorrelation, not a motion).
fn decay_fix_bias(s: &mut Snapshot, dt: f64, cfg: &Config) {
    let d = crate::math::hypot(s.x[V_N], s.x[V_E]) * dt;
    let phi = crate::math::exp(-d / cfg.fix_bias_length);
    if !phi.is_finite() || phi >= 1.0 {
        return;
    }
    for b in [B_N, B_E] {
        s.x[b] *= phi;
        for j in 0..N {
            s.p[(b, j)] *= phi;
        }
        for i in 0..N {
            s.p[(i, b)] *= phi;
        }
        s.p[(b, b)] += cfg.fix_bias_std * cfg.fix_bias_std * (1.0 - phi * phi);
    }
}

/// Body-frame velocity (EQUATIONS.md §2b): p ← p + R(ψ)·v_b·dt, with the dense F P Fᵀ.
fn propagate_body(s: &mut Snapshot, dt: f64, cfg: &Config) {
    let (f, q) = transition_body(&s.x, dt, cfg);
    let (sn, cs) = crate::math::sin_cos(s.x[YAW]);
    let (vx, vy) = (s.x[V_N], s.x[V_E]);
    s.x[P_N] += (cs * vx - sn * vy) * dt;
    s.x[P_E] += (sn * vx + cs * vy) * dt;
    s.p = f * s.p * f.transpose() + q;
}

/// F and Q of the body-frame model at state `x` (eqs. 2b–5b), without the fix bias's decay
/// (§2c: identity there, as with `fix_bias_std` 0).
pub fn transition_body(x: &StateVector, dt: f64, cfg: &Config) -> (Covariance, Covariance) {
    let (sn, cs) = crate::math::sin_cos(x[YAW]);
    let (vx, vy) = (x[V_N], x[V_E]);
    let mut f = Covariance::identity();
    f[(P_N, V_N)] = cs * dt;
    f[(P_N, V_E)] = -sn * dt;
    f[(P_E, V_N)] = sn * dt;
    f[(P_E, V_E)] = cs * dt;
    f[(P_N, YAW)] = (-sn * vx - cs * vy) * dt;
    f[(P_E, YAW)] = (cs * vx - sn * vy) * dt;
    let mut q = Covariance::zeros();
    let qa = cfg.accel_noise * cfg.accel_noise;
    let (a, b, c) = (qa * dt * dt * dt / 3.0, qa * dt * dt / 2.0, qa * dt);
    q[(P_N, P_N)] = a;
    q[(P_E, P_E)] = a;
    q[(V_N, V_N)] = c;
    q[(V_E, V_E)] = c;
    // cov(p_ned, v_body) = R(ψ)·q_a dt²/2.
    for (pi, r) in [(P_N, [cs, -sn]), (P_E, [sn, cs])] {
        for (k, vi) in [V_N, V_E].into_iter().enumerate() {
            q[(pi, vi)] = r[k] * b;
            q[(vi, pi)] = r[k] * b;
        }
    }
    q[(YAW, YAW)] = cfg.yaw_noise * cfg.yaw_noise * dt;
    q[(SCALE, SCALE)] = cfg.scale_noise * cfg.scale_noise * dt;
    (f, q)
}

/// The dense F and Q of eqs. 3 and 5, for checks against other implementations; the fix
/// bias's rows are the identity (its decay, §2c, depends on the velocity).
pub fn transition(dt: f64, cfg: &Config) -> (Covariance, Covariance) {
    let mut f = Covariance::identity();
    f[(P_N, V_N)] = dt;
    f[(P_E, V_E)] = dt;
    let mut q = Covariance::zeros();
    let qa = cfg.accel_noise * cfg.accel_noise;
    for (pi, vi) in [(P_N, V_N), (P_E, V_E)] {
        q[(pi, pi)] = qa * dt * dt * dt / 3.0;
        q[(pi, vi)] = qa * dt * dt / 2.0;
        q[(vi, pi)] = qa * dt * dt / 2.0;
        q[(vi, vi)] = qa * dt;
    }
    q[(YAW, YAW)] = cfg.yaw_noise * cfg.yaw_noise * dt;
    q[(SCALE, SCALE)] = cfg.scale_noise * cfg.scale_noise * dt;
    (f, q)
}

/// Stochastic cloning (eq. 6): copies position and heading into the clone states, with
/// P ← J P Jᵀ, where J replaces the clone rows by the position and heading rows.
pub(crate) fn clone_pose(s: &mut Snapshot) {
    s.x[C_N] = s.x[P_N];
    s.x[C_E] = s.x[P_E];
    s.x[C_YAW] = s.x[YAW];
    let p = &mut s.p;
    for (c, o) in [(C_N, P_N), (C_E, P_E), (C_YAW, YAW)] {
        for j in 0..N {
            p[(c, j)] = p[(o, j)];
        }
    }
    for (c, o) in [(C_N, P_N), (C_E, P_E), (C_YAW, YAW)] {
        for i in 0..N {
            p[(i, c)] = p[(i, o)];
        }
    }
    s.clone_t = s.t;
}
