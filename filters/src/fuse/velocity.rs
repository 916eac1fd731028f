//! Horizontal velocity in the local frame (eq. 16): h(x) = (v_n, v_e).

use super::Linearized;
use crate::measurement::VelocityFix;
use crate::state::*;
use nalgebra::{SMatrix, Vector2};

pub(crate) fn linearize(s: &Snapshot, m: &VelocityFix) -> Linearized<2> {
    let mut h = SMatrix::<f64, 2, N>::zeros();
    h[(0, V_N)] = 1.0;
    h[(1, V_E)] = 1.0;
    Linearized { nu: Vector2::new(m.v_n - s.x[V_N], m.v_e - s.x[V_E]), h, r: m.cov, sel: Some([V_N, V_E]) }
}
