//! Simulation: routes, smooth trajectories along them, what a camera sees of a map (view
//! rendering), sensor readings with noise and bias, and photometric effects.

pub mod photometric;
pub mod route;
pub mod sensors;
pub mod trajectory;
pub mod view;

pub use photometric::Photometric;
pub use route::{Route, RouteError, Waypoint};
pub use sensors::{SensorConfig, SensorReading, Sensors};
pub use trajectory::{Sample, TrajectoryConfig, fly};
pub use view::render_view;
