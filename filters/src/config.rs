//! Filter configuration with documented defaults.

/// Tuning and behaviour of the filter. Every field has a default (see [`Config::default`]).
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(default, deny_unknown_fields))]
pub struct Config {
    /// White acceleration noise of the constant-velocity model, per axis, m/s²/√Hz
    /// (default 0.5: a multirotor cruising with gentle manoeuvres). EQUATIONS.md eq. 4.
    pub accel_noise: f64,
    /// Heading random-walk noise, rad/s/√Hz (default 0.05, about 3°/s/√Hz).
    pub yaw_noise: f64,
    /// Random-walk noise of the VO scale factor, 1/s/√Hz (default 1e-3).
    pub scale_noise: f64,
    /// Innovation gate for odometry, in standard deviations (default 5). The test ratio is
    /// NIS / gate², accepted when ≤ 1; +∞ turns gating off.
    pub odometry_gate: f64,
    /// Innovation gate for position fixes, in standard deviations (default 5).
    pub position_gate: f64,
    /// Innovation gate for heading fixes, in standard deviations (default 5).
    pub heading_gate: f64,
    /// Innovation gate for velocity measurements, in standard deviations (default 5).
    pub velocity_gate: f64,
    /// Measurements stamped more than this far behind the filter's time are refused as
    /// `TooOld`; younger ones are fused at their own time and replayed to now, s (default 2).
    pub delay_horizon: f64,
    /// A reset needs this many position fixes in a row that were rejected but agree with one
    /// another (default 3).
    pub reset_min_fixes: u32,
    /// ... and no position fix accepted for at least this long, s (default 10). Together:
    /// "the fixes agree, the filter does not, and it has not been confirmed for a while".
    pub reset_after: f64,
    /// Or the filter's own horizontal position σ above this, m (default 50), which also counts
    /// as lost.
    pub lost_position_std: f64,
    /// Health: dead reckoning when no position fix was accepted for this long, s (default 15).
    pub dead_reckoning_after: f64,
    /// Health: degraded when the horizontal position σ exceeds this, m (default 100).
    pub degraded_position_std: f64,
    /// Motion model (EQUATIONS.md §2b). `false` (default): states 2–3 are the velocity in the
    /// local frame (north, east), constant between updates. `true`: they are the velocity in
    /// the body frame of the heading ψ (forward, right), so that the predicted motion turns
    /// with the heading. A vehicle that turns (a fixed-wing, a boat, a multirotor flying a
    /// survey) keeps its velocity along its nose; with the local-frame model, dead reckoning
    /// from VO alone lost 6–9° of heading in every 180° turn (pilotage docs/results.md),
    /// because the lagging velocity was explained by rotating the heading instead.
    /// [`NavState::v_n`](crate::NavState) and `v_e` are in the local frame in both models.
    pub body_frame_velocity: bool,
    /// σ of the offset that the position fixes marked [`PositionFix::shares_bias`] have in
    /// common, per axis, m (default 0: no such offset; the bias states stay at zero and those
    /// fixes are fused as independent). A fix source whose consecutive errors are correlated
    /// (its views of overlapping ground, a map's registration) gives the filter the white part
    /// of its error as the fix's covariance and this as the shared part: the innovation's
    /// covariance then carries the correlation, which a filter that takes the fixes as
    /// independent reads as agreement. EQUATIONS.md §2c.
    ///
    /// [`PositionFix::shares_bias`]: crate::PositionFix::shares_bias
    pub fix_bias_std: f64,
    /// Distance flown over which that offset decorrelates to 1/e, m (default 100: about the
    /// ground a downward camera's view covers at 150 m). A vehicle that hovers keeps it.
    pub fix_bias_length: f64,
    /// Variance floors per state (position m², velocity m²/s², heading rad², scale, clones,
    /// fix bias m²).
    pub variance_floor: [f64; crate::N],
    /// Variance ceilings per state.
    pub variance_ceiling: [f64; crate::N],
}

impl Default for Config {
    fn default() -> Self {
        Self {
            accel_noise: 0.5,
            yaw_noise: 0.05,
            scale_noise: 1e-3,
            odometry_gate: 5.0,
            position_gate: 5.0,
            heading_gate: 5.0,
            velocity_gate: 5.0,
            delay_horizon: 2.0,
            reset_min_fixes: 3,
            reset_after: 10.0,
            lost_position_std: 50.0,
            dead_reckoning_after: 15.0,
            degraded_position_std: 100.0,
            body_frame_velocity: false,
            fix_bias_std: 0.0,
            fix_bias_length: 100.0,
            variance_floor: [1e-6, 1e-6, 1e-8, 1e-8, 1e-10, 1e-10, 1e-6, 1e-6, 1e-10, 1e-6, 1e-6],
            variance_ceiling: [1e12, 1e12, 1e6, 1e6, 1e2, 1.0, 1e12, 1e12, 1e2, 1e12, 1e12],
        }
    }
}

/// A configuration value that cannot work.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConfigError {
    pub field: &'static str,
    pub value: f64,
    pub reason: &'static str,
}

impl core::fmt::Display for ConfigError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "filter config: {} = {} is invalid: {}", self.field, self.value, self.reason)
    }
}

#[cfg(feature = "std")]
impl std::error::Error for ConfigError {}

impl Config {
    /// Checks every field; the error names the field and its value.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let pos = |field: &'static str, value: f64| {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(ConfigError { field, value, reason: "must be finite and > 0" })
            }
        };
        let nonneg = |field: &'static str, value: f64| {
            if value.is_finite() && value >= 0.0 {
                Ok(())
            } else {
                Err(ConfigError { field, value, reason: "must be finite and ≥ 0" })
            }
        };
        nonneg("accel_noise", self.accel_noise)?;
        nonneg("yaw_noise", self.yaw_noise)?;
        nonneg("scale_noise", self.scale_noise)?;
        // A gate may be +∞: gating off (used to compare with textbook filters).
        let gate = |field: &'static str, value: f64| {
            if value > 0.0 {
                Ok(())
            } else {
                Err(ConfigError { field, value, reason: "must be > 0 (or +inf to turn gating off)" })
            }
        };
        gate("odometry_gate", self.odometry_gate)?;
        gate("position_gate", self.position_gate)?;
        gate("heading_gate", self.heading_gate)?;
        gate("velocity_gate", self.velocity_gate)?;
        nonneg("delay_horizon", self.delay_horizon)?;
        nonneg("fix_bias_std", self.fix_bias_std)?;
        pos("fix_bias_length", self.fix_bias_length)?;
        if self.reset_min_fixes < 2 {
            return Err(ConfigError {
                field: "reset_min_fixes",
                value: self.reset_min_fixes as f64,
                reason: "must be ≥ 2 (fixes must agree with one another)",
            });
        }
        if self.reset_min_fixes as usize > crate::reset::MAX_REJECTED {
            return Err(ConfigError {
                field: "reset_min_fixes",
                value: self.reset_min_fixes as f64,
                reason: "must be ≤ 8",
            });
        }
        nonneg("reset_after", self.reset_after)?;
        pos("lost_position_std", self.lost_position_std)?;
        pos("dead_reckoning_after", self.dead_reckoning_after)?;
        pos("degraded_position_std", self.degraded_position_std)?;
        for i in 0..crate::N {
            pos("variance_floor", self.variance_floor[i])?;
            pos("variance_ceiling", self.variance_ceiling[i])?;
            if self.variance_floor[i] >= self.variance_ceiling[i] {
                return Err(ConfigError {
                    field: "variance_floor",
                    value: self.variance_floor[i],
                    reason: "must be below variance_ceiling",
                });
            }
        }
        Ok(())
    }
}
