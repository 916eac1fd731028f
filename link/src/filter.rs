//! A pose straight from the filter, for a companion computer that runs `pilotage-filters` on
//! its own odometry and fixes and puts the estimate on the wire with this crate alone (no
//! OpenCV, libtorch or rerun). `pilotage run` builds its poses the same way.

use crate::mav::Pose;
use crate::solution::{Quality, Solution};
use pilotage_filters::state::YAW;
use pilotage_filters::{Ekf, Health};

/// What the filter does not know about the frame behind its estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameInfo {
    /// The frame's exposure on this computer's monotonic clock (the link's), µs.
    pub exposure_us: u64,
    /// The exposure in UTC, s since the Unix epoch.
    pub utc_s: f64,
    /// The body's roll and pitch, rad (the autopilot's ATTITUDE).
    pub roll_rad: f64,
    pub pitch_rad: f64,
    /// Altitude above mean sea level, m, and its variance, m² (NaN: unknown).
    pub alt_msl_m: f64,
    pub var_alt: f64,
    /// The caller's own judgement that the estimate is lost (a navigator's, say): quality
    /// Invalid whatever the filter's health.
    pub lost: bool,
}

fn m2(m: &impl std::ops::Index<(usize, usize), Output = f64>) -> [[f64; 2]; 2] {
    [[m[(0, 0)], m[(0, 1)]], [m[(1, 0)], m[(1, 1)]]]
}

/// The pose of `ekf`'s current estimate: its position through `to_lat_lon` (the filter's
/// local north/east, m, to latitude/longitude, degrees: the inverse of the projection its
/// fixes came through), its velocity and heading with their covariances
/// ([`Ekf::velocity_covariance_ne`], the heading's variance), its reset counter; quality
/// Valid while the filter is Healthy, DeadReckoning otherwise (aligning, dead reckoning or
/// degraded), Invalid when `frame.lost`.
pub fn pose(ekf: &Ekf, to_lat_lon: impl Fn(f64, f64) -> (f64, f64), frame: &FrameInfo) -> Pose {
    let s = ekf.state();
    let (lat_deg, lon_deg) = to_lat_lon(s.p_n, s.p_e);
    let quality = match (frame.lost, ekf.health()) {
        (true, _) => Quality::Invalid,
        (false, Health::Healthy) => Quality::Valid,
        (false, _) => Quality::DeadReckoning,
    };
    Pose {
        solution: Solution {
            utc_s: frame.utc_s,
            lat_deg,
            lon_deg,
            alt_msl_m: frame.alt_msl_m,
            vel_n: s.v_n,
            vel_e: s.v_e,
            heading_rad: s.yaw,
            cov_ne: m2(&ekf.position_covariance()),
            var_alt: frame.var_alt,
            quality,
        },
        exposure_us: frame.exposure_us,
        roll_rad: frame.roll_rad,
        pitch_rad: frame.pitch_rad,
        var_heading: ekf.covariance()[(YAW, YAW)].max(0.0),
        cov_vel_ne: m2(&ekf.velocity_covariance_ne()),
        resets: ekf.reset_counter(),
    }
}
