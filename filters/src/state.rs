//! State vector layout (EQUATIONS.md eq. 1) and the filter's snapshot.

use nalgebra::{SMatrix, SVector};

/// Number of states.
pub const N: usize = 11;
/// North position, m.
pub const P_N: usize = 0;
/// East position, m.
pub const P_E: usize = 1;
/// North velocity, m/s.
pub const V_N: usize = 2;
/// East velocity, m/s.
pub const V_E: usize = 3;
/// Heading ψ, rad, clockwise from north, in (−π, π].
pub const YAW: usize = 4;
/// Visual-odometry scale factor s (VO translation = s · true translation).
pub const SCALE: usize = 5;
/// Stochastic clone of north position at the start of the current odometry interval, m.
pub const C_N: usize = 6;
/// Clone of east position, m.
pub const C_E: usize = 7;
/// Clone of heading, rad.
pub const C_YAW: usize = 8;
/// North offset shared by the position fixes that say so ([`PositionFix::shares_bias`]), m:
/// a first-order Gauss–Markov process over the distance flown (EQUATIONS.md §2c). Zero, and
/// never touched, when [`Config::fix_bias_std`] is 0 (the default).
///
/// [`PositionFix::shares_bias`]: crate::PositionFix::shares_bias
/// [`Config::fix_bias_std`]: crate::Config::fix_bias_std
pub const B_N: usize = 9;
/// East offset of the same, m.
pub const B_E: usize = 10;

/// Human-readable names of the states, by index.
pub const NAMES: [&str; N] = [
    "p_n",
    "p_e",
    "v_n",
    "v_e",
    "yaw",
    "vo_scale",
    "clone_p_n",
    "clone_p_e",
    "clone_yaw",
    "fix_bias_n",
    "fix_bias_e",
];

pub type StateVector = SVector<f64, N>;
pub type Covariance = SMatrix<f64, N, N>;

/// The navigation state in named fields (a view of the state vector without the clone).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct NavState {
    /// Time of validity, s.
    pub t: f64,
    pub p_n: f64,
    pub p_e: f64,
    pub v_n: f64,
    pub v_e: f64,
    /// rad, clockwise from north.
    pub yaw: f64,
    pub vo_scale: f64,
}

/// Everything that a replay has to restore: the estimate, its covariance, its time, and the
/// bookkeeping that measurement processing reads.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Snapshot {
    pub t: f64,
    pub x: StateVector,
    pub p: Covariance,
    /// Time the clone was taken; NaN when there is none yet.
    pub clone_t: f64,
    /// Time of the last accepted absolute position fix; NaN when none.
    pub last_fix_t: f64,
    /// Time of the last accepted measurement of any kind; NaN when none.
    pub last_aid_t: f64,
    pub reset_counter: u32,
    pub rejected: crate::reset::RejectedFixes,
}

impl Snapshot {
    /// The navigation state; `body` says the velocity states are in the body frame.
    pub fn nav(&self, body: bool) -> NavState {
        let (v_n, v_e) = if body {
            let (sn, cs) = crate::math::sin_cos(self.x[YAW]);
            (cs * self.x[V_N] - sn * self.x[V_E], sn * self.x[V_N] + cs * self.x[V_E])
        } else {
            (self.x[V_N], self.x[V_E])
        };
        NavState {
            t: self.t,
            p_n: self.x[P_N],
            p_e: self.x[P_E],
            v_n,
            v_e,
            yaw: self.x[YAW],
            vo_scale: self.x[SCALE],
        }
    }
}
