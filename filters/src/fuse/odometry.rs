//! Visual odometry over [t0, t1] against the stochastic clone taken at t0 (eq. 7):
//!
//! h(x) = ( s·( cos ψc·Δn + sin ψc·Δe ),
//!          s·(−sin ψc·Δn + cos ψc·Δe ),
//!          ψ − ψc ),          Δn = p_n − c_n, Δe = p_e − c_e,
//!
//! the body-frame (x forward, y right) displacement at the start of the interval, scaled by
//! the VO scale factor s, and the heading change.

use super::Linearized;
use crate::math::{sin_cos, wrap_pi};
use crate::measurement::Odometry;
use crate::state::*;
use nalgebra::{SMatrix, Vector3};

/// Predicted measurement h(x̂).
pub(crate) fn predict(x: &StateVector) -> Vector3<f64> {
    let (sc, cc) = sin_cos(x[C_YAW]);
    let (dn, de) = (x[P_N] - x[C_N], x[P_E] - x[C_E]);
    let s = x[SCALE];
    Vector3::new(s * (cc * dn + sc * de), s * (-sc * dn + cc * de), wrap_pi(x[YAW] - x[C_YAW]))
}

pub(crate) fn linearize(snap: &Snapshot, m: &Odometry) -> Linearized<3> {
    let x = &snap.x;
    let (sc, cc) = sin_cos(x[C_YAW]);
    let (dn, de) = (x[P_N] - x[C_N], x[P_E] - x[C_E]);
    let s = x[SCALE];
    let zhat = predict(x);
    let nu = Vector3::new(m.dx - zhat.x, m.dy - zhat.y, wrap_pi(m.dtheta - zhat.z));
    // eq. 7b: Jacobian.
    let mut h = SMatrix::<f64, 3, N>::zeros();
    h[(0, P_N)] = s * cc;
    h[(0, P_E)] = s * sc;
    h[(0, C_N)] = -s * cc;
    h[(0, C_E)] = -s * sc;
    h[(0, SCALE)] = cc * dn + sc * de;
    h[(0, C_YAW)] = s * (-sc * dn + cc * de);
    h[(1, P_N)] = -s * sc;
    h[(1, P_E)] = s * cc;
    h[(1, C_N)] = s * sc;
    h[(1, C_E)] = -s * cc;
    h[(1, SCALE)] = -sc * dn + cc * de;
    h[(1, C_YAW)] = s * (-cc * dn - sc * de);
    h[(2, YAW)] = 1.0;
    h[(2, C_YAW)] = -1.0;
    Linearized { nu, h, r: m.cov, sel: None }
}
