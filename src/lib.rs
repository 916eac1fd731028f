//! pilotage: navigation for drones and boats without GNSS.
//!
//! Data flows one way (docs/architecture.md): `geo` and `map` at the bottom, then `vo` and `fix`
//! (measurement sources), `nav` (the navigator), and `eval` / `viz` downstream. The navigation
//! filter lives in its own crate, [`pilotage_filters`], re-exported here as [`filters`].

pub use pilotage_filters as filters;

pub mod area;
pub mod camera;
#[cfg(feature = "vision")]
mod cv;
pub mod eval;
pub mod fix;
pub mod geo;
pub mod map;
#[cfg(feature = "vision")]
pub mod nav;
#[cfg(feature = "nn")]
pub mod nn;
#[cfg(feature = "vision")]
pub mod plot;
pub mod sensor;
pub mod sim;
pub mod stats;
pub mod vo;
pub mod whiten;

/// The data folder: `$PILOTAGE_DATA`, or `data/` under the current directory.
pub fn data_dir() -> std::path::PathBuf {
    std::env::var_os("PILOTAGE_DATA")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::path::PathBuf::from("data"))
}
#[cfg(feature = "rerun")]
pub mod viz;
