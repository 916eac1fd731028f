//! Horizontal velocity in the local frame (eq. 16): h(x) = (v_n, v_e).

use super::Linearized;
use crate::measurement::VelocityFix;
use crate::state::*;
use nalgebra::{SMatrix, Vector2};

pub(crate) fn linearize(s: &Snapshot, m: &VelocityFix, body: bool) -> Linearized<2> {
    let mut h = SMatrix::<f64, 2, N>::zeros();
    if body {
        // h = R(ψ)·v_b (EQUATIONS.md §2b).
        let (sn, cs) = crate::math::sin_cos(s.x[YAW]);
        let (vx, vy) = (s.x[V_N], s.x[V_E]);
        h[(0, V_N)] = cs;
        h[(0, V_E)] = -sn;
        h[(1, V_N)] = sn;
        h[(1, V_E)] = cs;
        h[(0, YAW)] = -sn * vx - cs * vy;
        h[(1, YAW)] = cs * vx - sn * vy;
        let pred = Vector2::new(cs * vx - sn * vy, sn * vx + cs * vy);
        return Linearized { nu: Vector2::new(m.v_n, m.v_e) - pred, h, r: m.cov, sel: None };
    }
    h[(0, V_N)] = 1.0;
    h[(1, V_E)] = 1.0;
    Linearized { nu: Vector2::new(m.v_n - s.x[V_N], m.v_e - s.x[V_E]), h, r: m.cov, sel: Some([V_N, V_E]) }
}
