//! The navigation solution a link sends, and the error ellipse of its horizontal covariance.

/// How far the solution can be trusted, from the filter's health.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quality {
    /// Position fixes are being fused.
    Valid,
    /// No position fix for a while: odometry only (NMEA's "estimated", mode E).
    DeadReckoning,
    /// Lost: the autopilot must not use it.
    Invalid,
}

/// One estimate, in the units an autopilot link carries.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Solution {
    /// UTC time of the frame behind the estimate (its exposure), s since the Unix epoch.
    pub utc_s: f64,
    /// WGS84 latitude and longitude, degrees.
    pub lat_deg: f64,
    pub lon_deg: f64,
    /// Altitude above mean sea level, m (NaN: unknown).
    pub alt_msl_m: f64,
    /// Velocity north and east, m/s.
    pub vel_n: f64,
    pub vel_e: f64,
    /// Heading of the vehicle's nose, rad clockwise from true north.
    pub heading_rad: f64,
    /// Horizontal position covariance, (north, east), m².
    pub cov_ne: [[f64; 2]; 2],
    /// Altitude variance, m² (NaN: unknown).
    pub var_alt: f64,
    pub quality: Quality,
}

/// A solution that cannot be sent: the field and its value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("solution field {field} = {value}: {reason}")]
pub struct SolutionError {
    pub field: &'static str,
    pub value: String,
    pub reason: &'static str,
}

/// The horizontal error ellipse: semi-axes as standard deviations, m, and the major axis's
/// direction, rad clockwise from north in [0, π).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ellipse {
    pub major: f64,
    pub minor: f64,
    pub orientation_rad: f64,
}

impl Solution {
    /// Every field finite where it must be, in range, and the covariance symmetric positive
    /// semi-definite.
    pub fn validate(&self) -> Result<(), SolutionError> {
        let bad = |field, value: f64, reason| Err(SolutionError { field, value: value.to_string(), reason });
        for (field, v) in [
            ("utc_s", self.utc_s),
            ("lat_deg", self.lat_deg),
            ("lon_deg", self.lon_deg),
            ("vel_n", self.vel_n),
            ("vel_e", self.vel_e),
            ("heading_rad", self.heading_rad),
            ("cov_ne[0][0]", self.cov_ne[0][0]),
            ("cov_ne[0][1]", self.cov_ne[0][1]),
            ("cov_ne[1][0]", self.cov_ne[1][0]),
            ("cov_ne[1][1]", self.cov_ne[1][1]),
        ] {
            if !v.is_finite() {
                return bad(field, v, "must be finite");
            }
        }
        if self.utc_s < 0.0 {
            return bad("utc_s", self.utc_s, "must be at or after 1970-01-01");
        }
        if self.lat_deg.abs() > 90.0 {
            return bad("lat_deg", self.lat_deg, "must be within ±90°");
        }
        if self.lon_deg.abs() > 180.0 {
            return bad("lon_deg", self.lon_deg, "must be within ±180°");
        }
        if self.alt_msl_m.is_infinite() {
            return bad("alt_msl_m", self.alt_msl_m, "must be finite or NaN (unknown)");
        }
        if self.var_alt.is_infinite() || self.var_alt < 0.0 {
            return bad("var_alt", self.var_alt, "must be ≥ 0 or NaN (unknown)");
        }
        let c = &self.cov_ne;
        let scale = c[0][0].abs().max(c[1][1].abs()).max(1e-300);
        if (c[0][1] - c[1][0]).abs() > 1e-9 * scale {
            return bad("cov_ne[0][1]", c[0][1], "must equal cov_ne[1][0] (symmetric)");
        }
        if c[0][0] < 0.0 || c[1][1] < 0.0 || c[0][0] * c[1][1] - c[0][1] * c[1][0] < -1e-12 * scale * scale {
            return bad("cov_ne", c[0][0], "must be positive semi-definite");
        }
        Ok(())
    }

    /// The eigen-decomposition of the horizontal covariance.
    pub fn ellipse(&self) -> Ellipse {
        let (a, b, d) = (self.cov_ne[0][0], 0.5 * (self.cov_ne[0][1] + self.cov_ne[1][0]), self.cov_ne[1][1]);
        let mean = 0.5 * (a + d);
        let r = (0.25 * (a - d) * (a - d) + b * b).sqrt();
        let (l1, l2) = (mean + r, (mean - r).max(0.0));
        // The major axis (n, e) ∝ (b, l1 − a) or (l1 − d, b); its angle from north towards east.
        let theta = 0.5 * (2.0 * b).atan2(a - d);
        let orientation_rad = theta.rem_euclid(std::f64::consts::PI);
        Ellipse { major: l1.sqrt(), minor: l2.sqrt(), orientation_rad }
    }

    /// The conservative horizontal σ that an autopilot without the N–E cross term should take
    /// for each axis: √λmax of the 2×2 block, m.
    pub fn horizontal_sigma(&self) -> f64 {
        self.ellipse().major
    }

    /// Ground speed, m/s, and course over ground, rad clockwise from true north in [0, 2π).
    pub fn speed_course(&self) -> (f64, f64) {
        let speed = self.vel_n.hypot(self.vel_e);
        (speed, self.vel_e.atan2(self.vel_n).rem_euclid(std::f64::consts::TAU))
    }
}
