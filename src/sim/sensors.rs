//! Simulated sensor readings with configurable noise and bias: attitude, barometric altitude,
//! compass heading. Seeded: the same seed gives the same readings.

use super::trajectory::Sample;
use crate::geo::wrap_pi;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Noise (σ) and constant bias of each sensor; degrees and metres at this edge.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SensorConfig {
    /// Roll and pitch noise σ, ° (default 0.2, a MEMS AHRS).
    pub attitude_std_deg: f64,
    /// Roll and pitch bias, ° (default 0).
    pub attitude_bias_deg: f64,
    /// Barometric altitude noise σ, m (default 0.5).
    pub baro_std_m: f64,
    /// Barometric altitude bias, m (default 0).
    pub baro_bias_m: f64,
    /// Compass heading noise σ, ° (default 2).
    pub compass_std_deg: f64,
    /// Compass heading bias, ° (default 0).
    pub compass_bias_deg: f64,
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self {
            attitude_std_deg: 0.2,
            attitude_bias_deg: 0.0,
            baro_std_m: 0.5,
            baro_bias_m: 0.0,
            compass_std_deg: 2.0,
            compass_bias_deg: 0.0,
        }
    }
}

/// One set of readings, taken at the sample's time.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SensorReading {
    pub t: f64,
    /// rad
    pub roll: f64,
    /// rad
    pub pitch: f64,
    /// Barometric height above the ground, m.
    pub baro_alt: f64,
    /// Magnetic-free compass heading, rad clockwise from north.
    pub compass_heading: f64,
}

/// A seeded sensor simulator.
#[derive(Debug, Clone)]
pub struct Sensors {
    cfg: SensorConfig,
    rng: ChaCha8Rng,
}

impl Sensors {
    pub fn new(cfg: SensorConfig, seed: u64) -> Result<Self, super::RouteError> {
        let vals = [
            ("attitude_std_deg", cfg.attitude_std_deg),
            ("baro_std_m", cfg.baro_std_m),
            ("compass_std_deg", cfg.compass_std_deg),
        ];
        for (field, value) in vals {
            if !(value.is_finite() && value >= 0.0) {
                return Err(super::RouteError::Setting { field, value, reason: "must be finite and ≥ 0" });
            }
        }
        for (field, value) in [
            ("attitude_bias_deg", cfg.attitude_bias_deg),
            ("baro_bias_m", cfg.baro_bias_m),
            ("compass_bias_deg", cfg.compass_bias_deg),
        ] {
            if !value.is_finite() {
                return Err(super::RouteError::Setting { field, value, reason: "must be finite" });
            }
        }
        Ok(Self { cfg, rng: ChaCha8Rng::seed_from_u64(seed) })
    }

    fn n(&mut self, std: f64) -> f64 {
        if std == 0.0 { 0.0 } else { Normal::new(0.0, std).map(|d| d.sample(&mut self.rng)).unwrap_or(0.0) }
    }

    /// Readings for one true sample.
    pub fn read(&mut self, s: &Sample) -> SensorReading {
        let c = self.cfg;
        let att = |x: f64| x.to_radians();
        SensorReading {
            t: s.t,
            roll: s.roll + att(c.attitude_bias_deg) + self.n(att(c.attitude_std_deg)),
            pitch: s.pitch + att(c.attitude_bias_deg) + self.n(att(c.attitude_std_deg)),
            baro_alt: s.alt_agl + c.baro_bias_m + self.n(c.baro_std_m),
            compass_heading: wrap_pi(s.yaw + att(c.compass_bias_deg) + self.n(att(c.compass_std_deg))),
        }
    }
}
