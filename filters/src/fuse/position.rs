//! Absolute horizontal position (eq. 15): h(x) = (p_n, p_e), or (p_n + a·b_n, p_e + a·b_e) for
//! a fix that shares its source's offset with loading a (eq. 15b).

use super::Linearized;
use crate::config::Config;
use crate::measurement::PositionFix;
use crate::state::*;
use nalgebra::{SMatrix, Vector2};

/// Whether the fix is fused with the shared offset.
pub(crate) fn biased(m: &PositionFix, cfg: &Config) -> bool {
    m.shares_bias && cfg.fix_bias_std > 0.0
}

pub(crate) fn linearize(s: &Snapshot, m: &PositionFix, cfg: &Config) -> Linearized<2> {
    let mut h = SMatrix::<f64, 2, N>::zeros();
    h[(0, P_N)] = 1.0;
    h[(1, P_E)] = 1.0;
    if biased(m, cfg) {
        let a = m.bias_loading;
        h[(0, B_N)] = a;
        h[(1, B_E)] = a;
        let nu = Vector2::new(m.north - s.x[P_N] - a * s.x[B_N], m.east - s.x[P_E] - a * s.x[B_E]);
        return Linearized { nu, h, r: m.cov, sel: None };
    }
    Linearized { nu: Vector2::new(m.north - s.x[P_N], m.east - s.x[P_E]), h, r: m.cov, sel: Some([P_N, P_E]) }
}
