//! Simulation: routes, smooth trajectories along them, and what a camera sees of a map (view
//! rendering). Sensor noise and photometric effects are the next parts of issue 3.

pub mod route;
pub mod trajectory;
pub mod view;

pub use route::{Route, RouteError, Waypoint};
pub use trajectory::{Sample, TrajectoryConfig, fly};
pub use view::render_view;
