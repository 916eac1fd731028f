//! Measurement types. Every measurement carries the time it was taken (not when it arrived).

use nalgebra::{Matrix2, Matrix3, Vector2};

/// Visual odometry over [t0, t1]: the displacement in the body frame at t0 (x forward, y right,
/// metres, scaled by the VO scale factor) and the heading change, with their 3×3 covariance
/// (order dx, dy, dθ).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Odometry {
    pub t0: f64,
    pub t1: f64,
    pub dx: f64,
    pub dy: f64,
    pub dtheta: f64,
    pub cov: Matrix3<f64>,
}

/// An absolute horizontal position in the filter's local frame (north, east, metres).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct PositionFix {
    pub t: f64,
    pub north: f64,
    pub east: f64,
    /// Covariance of (north, east), m²: with `shares_bias`, of the fix's own (white) error.
    pub cov: Matrix2<f64>,
    /// The fix also carries the offset its source's fixes have in common (states
    /// [`B_N`](crate::state::B_N), [`B_E`](crate::state::B_E); [`Config::fix_bias_std`]): its
    /// model is p + b + w with w ~ N(0, `cov`). Without a modelled offset (`fix_bias_std` 0)
    /// it is fused as independent, as a fix with `shares_bias` false always is.
    ///
    /// [`Config::fix_bias_std`]: crate::Config::fix_bias_std
    #[cfg_attr(feature = "serde", serde(default))]
    pub shares_bias: bool,
    /// How much of the shared offset this fix carries (eq. 15b: p + a·b + w), finite and > 0
    /// when `shares_bias`; 1 (the default) for a source whose fixes all share one offset of
    /// σ [`Config::fix_bias_std`]. A source whose fixes' σ vary widely gives each its own
    /// share: the navigator's `fix_bias_share` ρ₀ sets a² σ_b² = ρ₀ × the fix's smallest
    /// variance, so that a precise fix and a coarse one share the same fraction of their
    /// error.
    ///
    /// [`Config::fix_bias_std`]: crate::Config::fix_bias_std
    #[cfg_attr(feature = "serde", serde(default = "unit_loading"))]
    pub bias_loading: f64,
}

#[cfg(feature = "serde")]
fn unit_loading() -> f64 {
    1.0
}

/// A heading measurement (compass, map-matching), rad clockwise from north.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct HeadingFix {
    pub t: f64,
    pub heading: f64,
    /// rad²
    pub var: f64,
}

/// A velocity measurement in the local frame (north, east), m/s.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct VelocityFix {
    pub t: f64,
    pub v_n: f64,
    pub v_e: f64,
    pub cov: Matrix2<f64>,
}

/// Maps latitude/longitude (radians) to the filter's local north/east (metres). The
/// `pilotage` crate implements it for its WGS84 local tangent frame; the filter itself stays
/// free of geodesy.
pub trait LocalProjection {
    fn to_north_east(&self, lat: f64, lon: f64) -> Vector2<f64>;
}

impl PositionFix {
    /// A fix given as latitude/longitude (radians) through a local projection.
    pub fn from_lat_lon(t: f64, lat: f64, lon: f64, cov: Matrix2<f64>, proj: &impl LocalProjection) -> Self {
        let ne = proj.to_north_east(lat, lon);
        Self { t, north: ne.x, east: ne.y, cov, shares_bias: false, bias_loading: 1.0 }
    }
}

/// The filter's record of an input, for replay.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Input {
    Odometry(Odometry),
    Position(PositionFix),
    Heading(HeadingFix),
    Velocity(VelocityFix),
}

impl Input {
    /// The time at which the input is fused.
    pub fn t(&self) -> f64 {
        match self {
            Input::Odometry(o) => o.t1,
            Input::Position(p) => p.t,
            Input::Heading(h) => h.t,
            Input::Velocity(v) => v.t,
        }
    }

    pub fn source(&self) -> crate::Source {
        match self {
            Input::Odometry(_) => crate::Source::Odometry,
            Input::Position(_) => crate::Source::Position,
            Input::Heading(_) => crate::Source::Heading,
            Input::Velocity(_) => crate::Source::Velocity,
        }
    }

    /// All values finite and the covariance symmetric positive definite.
    pub fn is_valid(&self) -> bool {
        match self {
            Input::Odometry(o) => {
                let vals = [o.t0, o.t1, o.dx, o.dy, o.dtheta];
                vals.iter().all(|v| v.is_finite()) && o.t1 >= o.t0 && spd3(&o.cov)
            }
            Input::Position(p) => {
                [p.t, p.north, p.east].iter().all(|v| v.is_finite())
                    && spd2(&p.cov)
                    && (!p.shares_bias || (p.bias_loading.is_finite() && p.bias_loading > 0.0))
            }
            Input::Heading(h) => [h.t, h.heading, h.var].iter().all(|v| v.is_finite()) && h.var > 0.0,
            Input::Velocity(v) => [v.t, v.v_n, v.v_e].iter().all(|x| x.is_finite()) && spd2(&v.cov),
        }
    }
}

fn spd2(m: &Matrix2<f64>) -> bool {
    m.iter().all(|v| v.is_finite())
        && (m - m.transpose()).abs().max() <= 1e-9 * m.abs().max()
        && m.cholesky().is_some()
}

fn spd3(m: &Matrix3<f64>) -> bool {
    m.iter().all(|v| v.is_finite())
        && (m - m.transpose()).abs().max() <= 1e-9 * m.abs().max()
        && m.cholesky().is_some()
}
