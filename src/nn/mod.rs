//! Neural networks (feature `nn`, tch/libtorch): the Siamese displacement network for visual
//! odometry, the training pairs it learns from (sampled from real map tiles), and its training
//! loop; the place descriptor network for retrieval fixes and its triplet training. The
//! direct position regression network (issue 7) and its training.
//!
//! A model is two files: the weights, a tch `VarStore` in safetensors format (`*.safetensors`),
//! and beside it a JSON card (`*.json`: the architecture, the input size, how it was trained and
//! what it reached). Loading checks one against the other, so a file of another architecture is
//! an error that names it, never a silent partial load.

pub mod cache;
pub mod descriptor;
pub mod pairs;
pub mod regression;
pub mod regression_pair;
pub mod retrieval;
pub mod siamese;
pub mod train;

pub use descriptor::{DescriptorConfig, DescriptorNet};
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
    #[error(
        "none of the {views} validation views of the deployed camera passes max_sigma_m = {max_sigma_m} m: nothing to fit the fix source's scale on"
    )]
    NothingToFit { views: usize, max_sigma_m: f64 },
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

/// Writes a model: the weights (`path`, safetensors) through a temporary name, then the JSON
/// card beside them (`path` with extension `json`).
pub(crate) fn save_model(
    vs: &tch::nn::VarStore,
    path: &std::path::Path,
    card: &impl serde::Serialize,
) -> Result<(), NnError> {
    if path.extension().and_then(|e| e.to_str()) != Some("safetensors") {
        return Err(NnError::File { path: path.into(), reason: "model files end in .safetensors".into() });
    }
    // tch picks the format from the extension: write NAME.tmp.safetensors, then rename, so
    // that a crash never leaves a half-written model under the real name.
    let tmp = path.with_extension("tmp.safetensors");
    vs.save(&tmp).map_err(|e| NnError::File { path: tmp.clone(), reason: e.to_string() })?;
    commit_model(&tmp, path, card)
}

/// Puts a model's weights, written in full at `tmp`, and its card in place: the card is written
/// in full under NAME.tmp.json first, then the weights and the card are renamed over the old
/// ones, so that a failed write leaves the old model whole.
pub(crate) fn commit_model(
    tmp: &std::path::Path,
    path: &std::path::Path,
    card: &impl serde::Serialize,
) -> Result<(), NnError> {
    let (cp, card_tmp) = (path.with_extension("json"), path.with_extension("tmp.json"));
    let text = serde_json::to_string_pretty(card).expect("a card serialises");
    std::fs::write(&card_tmp, text + "\n")
        .map_err(|e| NnError::File { path: card_tmp.clone(), reason: e.to_string() })?;
    std::fs::rename(tmp, path).map_err(|e| NnError::File { path: path.into(), reason: e.to_string() })?;
    std::fs::rename(&card_tmp, &cp).map_err(|e| NnError::File { path: cp, reason: e.to_string() })
}

/// The format of the model cards this build writes and reads: the `"format"` field beside
/// `"kind"` in every card (Siamese VO, place descriptor, position regressor, regression pair).
/// A card of another format, or of none, is refused on load, naming the file and the value:
/// its fields may not mean what this build reads them as. Bump it whenever a card field is
/// added, removed or changes meaning, and rewrite the shipped cards with it.
pub const CARD_FORMAT: u32 = 3;

/// Reads the JSON card beside a weights file (`weights` with extension `json`) as the card
/// `kind` names: its `kind` and its `format` ([`CARD_FORMAT`]) are checked before any other
/// field is parsed, so that another model's card or an older card is refused with a message
/// that says which, not with a missing field. `what` names the model in that message.
pub(crate) fn read_card<T: serde::de::DeserializeOwned>(
    weights: &std::path::Path,
    kind: &str,
    what: &str,
) -> Result<T, NnError> {
    let cp = weights.with_extension("json");
    let text = std::fs::read_to_string(&cp).map_err(|e| NnError::File {
        path: cp.clone(),
        reason: format!("cannot read the model card ({e}); a model is NAME.safetensors + NAME.json"),
    })?;
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| NnError::File { path: cp.clone(), reason: e.to_string() })?;
    check_card_header(&value, kind, what).map_err(|reason| NnError::File { path: cp.clone(), reason })?;
    serde_json::from_value(value).map_err(|e| NnError::File { path: cp, reason: e.to_string() })
}

/// The card's `kind` is `kind` and its `format` is [`CARD_FORMAT`]; else why not.
pub(crate) fn check_card_header(value: &serde_json::Value, kind: &str, what: &str) -> Result<(), String> {
    let got = value.get("kind").and_then(|k| k.as_str()).unwrap_or("(none)");
    if got != kind {
        return Err(format!("kind is {got:?}, not a {what} ({kind:?})"));
    }
    match value.get("format") {
        Some(f) if f.as_u64() == Some(CARD_FORMAT as u64) => Ok(()),
        Some(f) => Err(format!(
            "format = {f}: this build reads card format {CARD_FORMAT} only (refit or retrain the model with it)"
        )),
        None => Err(format!(
            "no format: a card from before card format {CARD_FORMAT} (refit or retrain the model with this build)"
        )),
    }
}

/// `target` as a path relative to the folder of `file` when it lies under it (how a card names
/// the files beside it), else absolute when it can be made so, else as given.
pub(crate) fn relative_to(target: &std::path::Path, file: &std::path::Path) -> String {
    let t = std::fs::canonicalize(target).ok();
    let dir = file.parent().map(|d| if d.as_os_str().is_empty() { std::path::Path::new(".") } else { d });
    let d = dir.and_then(|d| std::fs::canonicalize(d).ok());
    match (t, d) {
        (Some(t), Some(d)) => match t.strip_prefix(&d) {
            Ok(rel) => rel.display().to_string(),
            Err(_) => t.display().to_string(),
        },
        _ => target.display().to_string(),
    }
}

/// Keeps freed memory in the process's heap instead of handing it back to the kernel at once
/// (glibc's `mallopt`: blocks up to 32 MiB come from the heap, and the heap's free top is
/// returned only above 512 MiB). libtorch's CPU tensors are large and short-lived: with glibc's
/// defaults every batch's outputs are mapped afresh and their pages faulted in, which took 8 s
/// of system time of the 41 s of `pilotage eval regress --no-compare` (3.1 M page faults), and
/// none with this (docs/benchmarks.md). The peak memory stays the same.
///
/// Process-wide, so the library never calls it: the `pilotage` binary does at start, and an
/// application that embeds the networks may. Elsewhere than Linux with glibc it does nothing.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        unsafe extern "C" {
            fn mallopt(param: std::ffi::c_int, value: std::ffi::c_int) -> std::ffi::c_int;
        }
        // glibc's malloc.h: M_TRIM_THRESHOLD -1, M_MMAP_THRESHOLD -3 (at most 32 MiB there).
        const M_TRIM_THRESHOLD: std::ffi::c_int = -1;
        const M_MMAP_THRESHOLD: std::ffi::c_int = -3;
        // SAFETY: mallopt only sets two of the allocator's tuning parameters; it takes no
        // pointer and is safe to call at any time from any thread.
        unsafe {
            mallopt(M_MMAP_THRESHOLD, 32 << 20);
            mallopt(M_TRIM_THRESHOLD, 512 << 20);
        }
    }
}
