//! Neural networks (feature `nn`, tch/libtorch): the Siamese displacement network for visual
//! odometry, the training pairs it learns from (sampled from real map tiles), and its training
//! loop. The descriptor (issue 6) and regression (issue 7) networks will sit beside it.
//!
//! A model is two files: the weights, a tch `VarStore` in safetensors format (`*.safetensors`),
//! and beside it a JSON card (`*.json`: the architecture, the input size, how it was trained and
//! what it reached). Loading checks one against the other, so a file of another architecture is
//! an error that names it, never a silent partial load.

pub mod pairs;
pub mod siamese;
pub mod train;

pub use pairs::{Pair, PairConfig, PairSampler, Region};
pub use siamese::{SiameseConfig, SiameseDisplacementNet, SiameseOutput};

use std::path::PathBuf;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum NnError {
    #[error("{path}: {reason}")]
    File { path: PathBuf, reason: String },
    #[error("bad {field} = {value}: {reason}")]
    BadConfig { field: &'static str, value: String, reason: &'static str },
    #[error("input: {what} is {got}, the model needs {want}")]
    BadInput { what: &'static str, got: String, want: String },
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    #[error(transparent)]
    Map(#[from] crate::map::MapError),
    #[error(transparent)]
    View(#[from] crate::sim::view::ViewError),
    #[error("training diverged at epoch {epoch}, batch {batch}: loss {loss}")]
    Diverged { epoch: usize, batch: usize, loss: f64 },
}

/// Parses a device name: `cpu`, `cuda` (the first GPU) or `cuda:N`; `auto` takes CUDA when
/// libtorch sees one.
pub fn parse_device(s: &str) -> Result<tch::Device, NnError> {
    let bad = |reason| NnError::BadConfig { field: "device", value: s.to_string(), reason };
    match s {
        "cpu" => Ok(tch::Device::Cpu),
        "auto" => Ok(tch::Device::cuda_if_available()),
        "cuda" => {
            if tch::Cuda::is_available() {
                Ok(tch::Device::Cuda(0))
            } else {
                Err(bad("libtorch sees no CUDA device here"))
            }
        }
        _ => match s.strip_prefix("cuda:").and_then(|n| n.parse::<usize>().ok()) {
            Some(n) if (n as i64) < tch::Cuda::device_count() => Ok(tch::Device::Cuda(n)),
            Some(_) => Err(bad("no such CUDA device")),
            None => Err(bad("expected cpu, cuda, cuda:N or auto")),
        },
    }
}
