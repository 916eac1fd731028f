//! Simulation: what a camera sees of a map (view rendering). Routes, trajectories, sensor
//! noise and photometric effects come with issue 3's remaining parts.

pub mod view;

pub use view::render_view;
