//! Scalar math that works with and without std (through nalgebra's `ComplexField`, which
//! uses libm when std is off).

use core::f64::consts::{PI, TAU};
use nalgebra::ComplexField;

#[inline]
pub fn sin_cos(x: f64) -> (f64, f64) {
    (ComplexField::sin(x), ComplexField::cos(x))
}

#[inline]
pub fn sqrt(x: f64) -> f64 {
    ComplexField::sqrt(x)
}

#[inline]
pub fn exp(x: f64) -> f64 {
    ComplexField::exp(x)
}

#[inline]
pub fn hypot(x: f64, y: f64) -> f64 {
    ComplexField::hypot(x, y)
}

/// Wraps an angle to (−π, π].
#[inline]
pub fn wrap_pi(a: f64) -> f64 {
    if !a.is_finite() {
        return a;
    }
    let r = a - TAU * ComplexField::floor((a + PI) / TAU);
    // floor() puts r in [−π, π); move −π to π.
    if r <= -PI {
        r + TAU
    } else if r > PI {
        r - TAU
    } else {
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_stays_in_range() {
        for k in -50..50 {
            let a = 0.37 * k as f64;
            let w = wrap_pi(a);
            assert!(w > -PI && w <= PI, "{a} -> {w}");
            assert!(((a - w) / TAU - ((a - w) / TAU).round()).abs() < 1e-9);
        }
        assert_eq!(wrap_pi(-PI), PI);
        assert_eq!(wrap_pi(PI), PI);
    }
}
