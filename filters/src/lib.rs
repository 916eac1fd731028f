//! pilotage-filters: the navigation EKF of pilotage, for flight controllers to embed.
//!
//! It fuses visual odometry (body-frame displacement and heading change over an interval) with
//! occasional absolute fixes (position, heading, velocity) into a horizontal position, velocity,
//! heading and VO scale with an honest covariance. Every fuse call returns a typed
//! [`FuseOutcome`] and leaves the state untouched unless the measurement was accepted.
//! Measurements stamped up to [`Config::delay_horizon`] in the past are fused at their own time
//! and replayed to now. No I/O, no allocation, `no_std` without the default `std` feature.
//! Equations are numbered in `EQUATIONS.md`; the code cites them.
#![cfg_attr(not(feature = "std"), no_std)]
#![deny(missing_debug_implementations)]

mod config;
mod ekf;
mod fuse;
mod history;
mod math;
mod measurement;
mod outcome;
pub mod predict;
mod reset;
pub mod state;

pub use config::{Config, ConfigError};
pub use ekf::{Ekf, InitialState};
pub use math::wrap_pi;
pub use measurement::{HeadingFix, LocalProjection, Odometry, PositionFix, VelocityFix};
pub use outcome::{FuseOutcome, Health, PredictOutcome, Source, SourceStats};
pub use state::{Covariance, N, NavState, StateVector};
