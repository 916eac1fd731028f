//! Absolute horizontal position (eq. 15): h(x) = (p_n, p_e).

use super::Linearized;
use crate::measurement::PositionFix;
use crate::state::*;
use nalgebra::{SMatrix, Vector2};

pub(crate) fn linearize(s: &Snapshot, m: &PositionFix) -> Linearized<2> {
    let mut h = SMatrix::<f64, 2, N>::zeros();
    h[(0, P_N)] = 1.0;
    h[(1, P_E)] = 1.0;
    Linearized { nu: Vector2::new(m.north - s.x[P_N], m.east - s.x[P_E]), h, r: m.cov, sel: Some([P_N, P_E]) }
}
