//! Typed outcomes, health and per-source diagnostics.

/// What a fuse call did. Unless the outcome is `Accepted` or `Reset`, the filter's state,
/// covariance and bookkeeping are exactly (bit for bit) what they were before the call.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum FuseOutcome {
    /// Fused. `test_ratio` = NIS / gate² (PX4's convention, ≤ 1 when accepted);
    /// `nis` = νᵀ S⁻¹ ν (EQUATIONS.md eq. 9–10).
    Accepted { test_ratio: f64, nis: f64 },
    /// Failed the innovation gate: test_ratio > 1.
    Rejected { test_ratio: f64 },
    /// Position and covariance were reset to agreeing fixes (eq. 17); `counter` counts resets
    /// since start, as autopilots expect (PX4 `reset_counter`, ArduPilot `getLastPosNorthEastReset`).
    Reset { counter: u32 },
    /// Stamped `age` seconds behind the filter's time, beyond the delay horizon (or before the
    /// oldest state the history still holds).
    TooOld { age: f64 },
    /// A value of the measurement or its covariance is NaN or infinite, or the covariance is
    /// not symmetric positive definite.
    NotFinite,
    /// The update would have produced a covariance that is not positive definite (a
    /// numerical failure, for example an innovation covariance that cannot be inverted). The
    /// update was not applied; the filter goes on from its previous, valid state.
    NotPositiveDefinite,
}

impl FuseOutcome {
    /// Whether the measurement changed the state.
    pub fn changed_state(&self) -> bool {
        matches!(self, Self::Accepted { .. } | Self::Reset { .. })
    }
}

/// Outcome of a time update.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum PredictOutcome {
    /// Propagated by `dt` seconds (0 when already at that time).
    Propagated {
        dt: f64,
    },
    /// The time is before the filter's time; nothing changed (the filter never runs backwards).
    InPast {
        by: f64,
    },
    NotFinite,
    /// The step is so long that the covariance would overflow; nothing changed.
    Overflow {
        dt: f64,
    },
}

/// Overall health, the equivalent of PX4's `estimator_status` flags.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum Health {
    /// No absolute position has been accepted yet (and no `reset_to`).
    Aligning,
    /// Absolute fixes are being accepted and the uncertainty is within bounds.
    Healthy,
    /// No position fix accepted for `dead_reckoning_after` seconds: odometry only.
    DeadReckoning,
    /// Position σ above `degraded_position_std`, or the last position fixes were rejected.
    Degraded,
}

/// The measurement sources, one counter set each (PX4 `estimator_aid_src_*`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum Source {
    Odometry = 0,
    Position = 1,
    Heading = 2,
    Velocity = 3,
}

/// Number of [`Source`]s.
pub const SOURCES: usize = 4;

/// Per-source counters and innovation statistics.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct SourceStats {
    pub fused: u64,
    pub rejected: u64,
    pub too_old: u64,
    pub not_finite: u64,
    pub not_positive_definite: u64,
    pub resets: u64,
    /// Of the measurements that reached the gate (fused or rejected).
    pub nis_sum: f64,
    pub nis_count: u64,
    /// Test ratio of the last gated measurement.
    pub last_test_ratio: f64,
    /// Time of the last fused measurement, s (NaN before the first).
    pub last_fused_t: f64,
}

impl SourceStats {
    pub(crate) fn new() -> Self {
        Self { last_fused_t: f64::NAN, last_test_ratio: f64::NAN, ..Default::default() }
    }

    /// Mean NIS over the gated measurements (NaN before the first).
    pub fn mean_nis(&self) -> f64 {
        if self.nis_count == 0 { f64::NAN } else { self.nis_sum / self.nis_count as f64 }
    }

    pub(crate) fn record(&mut self, outcome: &FuseOutcome, nis: Option<f64>, t: f64) {
        match *outcome {
            FuseOutcome::Accepted { test_ratio, .. } => {
                self.fused += 1;
                self.last_test_ratio = test_ratio;
                self.last_fused_t = t;
            }
            FuseOutcome::Rejected { test_ratio } => {
                self.rejected += 1;
                self.last_test_ratio = test_ratio;
            }
            FuseOutcome::Reset { .. } => {
                self.resets += 1;
                self.last_fused_t = t;
            }
            FuseOutcome::TooOld { .. } => self.too_old += 1,
            FuseOutcome::NotFinite => self.not_finite += 1,
            FuseOutcome::NotPositiveDefinite => self.not_positive_definite += 1,
        }
        if let Some(nis) = nis {
            self.nis_sum += nis;
            self.nis_count += 1;
        }
    }
}
