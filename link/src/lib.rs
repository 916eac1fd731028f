//! pilotage-link: a navigation solution to an autopilot. [`mav`] builds the MAVLink 2 frames
//! that PX4 and ArduPilot read (ODOMETRY, GLOBAL_POSITION_SENSOR, the EKF origin, HEARTBEAT,
//! TIMESYNC); [`nmea`] writes the NMEA 0183 sentences that any autopilot which reads a GPS
//! receiver takes (GGA, RMC, GST, GBS, GSA, VTG, HDT); [`filter`] turns a `pilotage-filters`
//! estimate into the pose both take; [`session`] is one live MAVLink link.
//! The crate depends on no OpenCV, libtorch or rerun, so that a companion computer builds it
//! alone.

pub mod autopilot;
pub mod filter;
pub mod inbound;
pub mod mav;
pub mod nmea;
pub mod session;
pub mod solution;

pub use solution::{Quality, Solution, SolutionError};
