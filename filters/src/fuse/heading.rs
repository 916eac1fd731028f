//! Absolute heading (eq. 17): h(x) = ψ, innovation wrapped to (−π, π].

use super::Linearized;
use crate::math::wrap_pi;
use crate::measurement::HeadingFix;
use crate::state::*;
use nalgebra::{SMatrix, SVector};

pub(crate) fn linearize(s: &Snapshot, m: &HeadingFix) -> Linearized<1> {
    let mut h = SMatrix::<f64, 1, N>::zeros();
    h[(0, YAW)] = 1.0;
    Linearized {
        nu: SVector::<f64, 1>::new(wrap_pi(m.heading - s.x[YAW])),
        h,
        r: SMatrix::<f64, 1, 1>::new(m.var),
        sel: Some([YAW]),
    }
}
