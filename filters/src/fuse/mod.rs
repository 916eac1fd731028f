//! Measurement updates, one file per kind of measurement (as PX4 EKF2's `aid_sources/`).
//! Each file linearises its measurement (innovation, Jacobian, noise); [`update`] does the
//! gating, the Joseph-form update and the covariance hygiene shared by all of them.

pub(crate) mod heading;
pub(crate) mod odometry;
pub(crate) mod position;
pub(crate) mod velocity;

use crate::config::Config;
use crate::math::wrap_pi;
use crate::state::*;
use nalgebra::{SMatrix, SVector};

/// A linearised measurement of dimension M: innovation ν = z − h(x̂) (angles wrapped), its
/// Jacobian H = ∂h/∂x at x̂, and the measurement noise R.
pub(crate) struct Linearized<const M: usize> {
    pub nu: SVector<f64, M>,
    pub h: SMatrix<f64, M, N>,
    pub r: SMatrix<f64, M, M>,
    /// When H only selects states (one 1 per row), their indices: the update then reads P's
    /// columns instead of multiplying by H (same values, a fraction of the flops).
    pub sel: Option<[usize; M]>,
}

/// What the shared update did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Update {
    Applied { nis: f64, test_ratio: f64 },
    Gated { nis: f64, test_ratio: f64 },
    NotPositiveDefinite,
}

/// Gated EKF update (eqs. 8–14). The snapshot changes only when the result is `Applied`.
pub(crate) fn update<const M: usize>(
    s: &mut Snapshot,
    lin: &Linearized<M>,
    gate: f64,
    cfg: &Config,
) -> Update {
    // eq. 8: S = H P Hᵀ + R (symmetrised).
    let ph_t: SMatrix<f64, N, M> = match lin.sel {
        Some(sel) => SMatrix::from_fn(|i, j| s.p[(i, sel[j])]),
        None => s.p * lin.h.transpose(),
    };
    let mut sm = match lin.sel {
        Some(sel) => SMatrix::<f64, M, M>::from_fn(|i, j| ph_t[(sel[i], j)]) + lin.r,
        None => lin.h * ph_t + lin.r,
    };
    sm = 0.5 * (sm + sm.transpose());
    let Some(chol) = sm.cholesky() else {
        return Update::NotPositiveDefinite;
    };
    // eq. 9–10: NIS = νᵀ S⁻¹ ν, test ratio = NIS / gate².
    let s_inv_nu = chol.solve(&lin.nu);
    let nis = lin.nu.dot(&s_inv_nu);
    let test_ratio = nis / (gate * gate);
    if !nis.is_finite() {
        return Update::NotPositiveDefinite;
    }
    if test_ratio > 1.0 {
        return Update::Gated { nis, test_ratio };
    }
    // eq. 11: K = P Hᵀ S⁻¹, computed as (S⁻¹ H P)ᵀ.
    let k = chol.solve(&ph_t.transpose()).transpose();
    // eq. 12: x ← x + K ν.
    let mut x = s.x + k * lin.nu;
    x[YAW] = wrap_pi(x[YAW]);
    x[C_YAW] = wrap_pi(x[C_YAW]);
    // eq. 13: Joseph form, P ← (I − K H) P (I − K H)ᵀ + K R Kᵀ, expanded (not simplified) as
    // A − (A Hᵀ) Kᵀ + K R Kᵀ with A = P − K (H P): the same expression, a third of the flops.
    let a = s.p - k * ph_t.transpose();
    let a_ht: SMatrix<f64, N, M> = match lin.sel {
        Some(sel) => SMatrix::from_fn(|i, j| a[(i, sel[j])]),
        None => a * lin.h.transpose(),
    };
    // One pass over the N×N entries, without N×N temporaries.
    let rk = lin.r * k.transpose();
    let mut p = a;
    for j in 0..N {
        for i in 0..N {
            let mut v = p[(i, j)];
            for m in 0..M {
                v += k[(i, m)] * rk[(m, j)] - a_ht[(i, m)] * k[(j, m)];
            }
            p[(i, j)] = v;
        }
    }
    if !condition(&mut p, cfg) || !x.iter().all(|v| v.is_finite()) {
        return Update::NotPositiveDefinite;
    }
    s.x = x;
    s.p = p;
    Update::Applied { nis, test_ratio }
}

/// Covariance hygiene (eq. 14): symmetrise, clamp the variances between their floors and
/// ceilings (a ceiling scales the row and column, which keeps P positive definite), and check
/// positive (semi-)definiteness by a Cholesky factorisation of P + 10⁻⁹·diag(P). Right after a
/// clone (eq. 6) P is singular by construction (the clone equals the state it copies), so the
/// check must accept semi-definite P; a negative eigenvalue larger than 10⁻⁹ of the variances
/// fails it. Returns false when P fails.
pub(crate) fn condition(p: &mut Covariance, cfg: &Config) -> bool {
    for j in 0..N {
        for i in j + 1..N {
            let mut v = 0.5 * (p[(i, j)] + p[(j, i)]);
            // Flush to zero what decays towards subnormal numbers (cross-covariances of states
            // no measurement touches, e.g. the clone while VO is out): subnormal arithmetic is
            // ~100× slower on x86, and the change is below 1e-290.
            if v.abs() < 1e-290 {
                v = 0.0;
            }
            p[(i, j)] = v;
            p[(j, i)] = v;
        }
    }
    for i in 0..N {
        let v = p[(i, i)];
        if !v.is_finite() {
            return false;
        }
        if v > cfg.variance_ceiling[i] {
            let f = crate::math::sqrt(cfg.variance_ceiling[i] / v);
            for j in 0..N {
                p[(i, j)] *= f;
                p[(j, i)] *= f;
            }
        }
        if p[(i, i)] < cfg.variance_floor[i] {
            p[(i, i)] = cfg.variance_floor[i];
        }
    }
    positive_definite_jittered(p)
}

/// Whether P + 10⁻⁹·diag(P) has a Cholesky factor: an in-place, allocation-free factorisation
/// on a copy (about four times faster than nalgebra's generic one, measured for 9×9).
fn positive_definite_jittered(p: &Covariance) -> bool {
    // The shared fix offset's block, when nothing couples it to the rest (no offset modelled,
    // §2c: its cross-covariances stay exactly 0), is positive definite on its own: factor the
    // other states only.
    let decoupled = (0..N).all(|j| j == B_N || j == B_E || (p[(B_N, j)] == 0.0 && p[(B_E, j)] == 0.0))
        && p[(B_N, B_E)] == 0.0;
    let n = if decoupled {
        if !(p[(B_N, B_N)] > 0.0 && p[(B_E, B_E)] > 0.0) {
            return false;
        }
        B_N
    } else {
        N
    };
    // Column-major lower factor in a flat array; plain index loops the compiler unrolls.
    let mut l = [0.0f64; N * N];
    for j in 0..n {
        let mut d = p[(j, j)] * (1.0 + 1e-9);
        for k in 0..j {
            d -= l[j * N + k] * l[j * N + k];
        }
        if d.is_nan() || d <= 0.0 {
            return false;
        }
        let djj = crate::math::sqrt(d);
        let inv = 1.0 / djj;
        l[j * N + j] = djj;
        for i in j + 1..n {
            let mut v = p[(i, j)];
            for k in 0..j {
                v -= l[i * N + k] * l[j * N + k];
            }
            l[i * N + j] = v * inv;
        }
    }
    true
}
