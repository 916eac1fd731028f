//! Absolute fix sources. Each turns a camera frame and a reference map into a position fix.
//!
//! - [`ncc`] (feature `vision`): normalised cross-correlation of gradient magnitude between the
//!   frame and a window of the reference map rendered around a prior. Robust across dates.
//! - retrieval (descriptors + kNN) and direct regression: issues 6 and 7.

#[cfg(feature = "vision")]
pub mod ncc;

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
    #[error("{field} = {value} is invalid: {reason}")]
    BadConfig { field: &'static str, value: String, reason: &'static str },
}
