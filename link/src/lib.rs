//! pilotage-link: a navigation solution to an autopilot. [`nmea`] writes the NMEA 0183
//! sentences that any autopilot which reads a GPS receiver takes (GGA, RMC, GST, GSA, VTG, HDT).
//! The crate depends on no OpenCV, libtorch or rerun, so that a companion computer builds it
//! alone.

pub mod nmea;
pub mod solution;

pub use solution::{Quality, Solution, SolutionError};
