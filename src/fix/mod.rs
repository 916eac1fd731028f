//! Absolute fix sources. Each turns a camera frame and a reference map into a position fix.
//!
//! - [`ncc`] (feature `vision`): normalised cross-correlation of gradient magnitude between the
//!   frame and a window of the reference map rendered around a prior. Robust across dates.
//! - [`index`]: the descriptor index of a reference map (memory-mapped, exact search).
//! - [`retrieval`] (features `vision` and `nn`): place descriptors → kNN candidates → NCC
//!   verification of each against the reference map → a refined fix, or a typed rejection.
//! - [`regression`] (feature `nn`): a network trained over the area regresses the position and
//!   its Gaussian from one north-up view, no map or database at run time; calibrated σ, typed
//!   rejections.
//!
//! Each source implements [`FixSource`] ([`source`]): the navigator asks through it and names
//! none of them.

pub mod hnsw;
pub mod index;
#[cfg(feature = "vision")]
pub mod ncc;
#[cfg(feature = "nn")]
pub mod regression;
#[cfg(all(feature = "vision", feature = "nn"))]
pub mod retrieval;
pub mod source;

pub use source::*;
use thiserror::Error;

/// Errors of the fix sources.
#[derive(Debug, Error)]
pub enum FixError {
    #[error(transparent)]
    Map(#[from] crate::map::MapError),
    #[cfg(feature = "vision")]
    #[error("opencv: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error("frame of {width}×{height} px with {len} bytes: expected width·height bytes")]
    BadFrame { width: u32, height: u32, len: usize },
    #[error("the frame has too little texture to match: {fraction:.2} of it is textured, {needed:.2} needed")]
    LowTexture { fraction: f64, needed: f64 },
    #[error("index {path}: {reason}")]
    BadIndex { path: std::path::PathBuf, reason: String },
    #[cfg(feature = "nn")]
    #[error(transparent)]
    Nn(#[from] crate::nn::NnError),
    #[error("{field} = {value} is invalid: {reason}")]
    BadConfig { field: &'static str, value: String, reason: &'static str },
}
