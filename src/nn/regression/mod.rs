//! Direct position regression (issue 7, after the direct aerial geolocalisation paper): a
//! network that maps one north-up camera view to a position in the area it was trained on, with
//! a bivariate Gaussian uncertainty, and no map or database read at run time.
//!
//! - **Network** ([`RegressionNet`]): the ResNet-18-style backbone of the place descriptor (the
//!   same code and variable names, [`super::descriptor`]) → GeM pooling → optionally the
//!   descriptor's FC layer and L2 norm → a head that outputs (μx, μy) in ROI-normalised
//!   coordinates (min–max over the area: south-west (0, 0), north-east (1, 1)), log σx, log σy
//!   and ρ (the independent variant fixes ρ = 0). Three heads ([`Head`]):
//!   - `direct`: FC + ReLU + dropout, FC + ReLU + dropout, five linear outputs;
//!   - `grid`: the same FC layers, then a softmax over a K×K grid of the area; (μ, Σ) are its
//!     moments plus a learned within-cell spread;
//!   - `anchors` (shipped): a softmax over M learned places (a unit prototype descriptor and a
//!     position each, started from training views), logits = scale · cosine; (μ, Σ) its
//!     moments plus a learned spread; dropout on the logits.
//! - **Recipes**: end to end (everything trained, `frozen_backbone = false`), or the shipped one:
//!   the retrieval model's backbone and FC frozen (descriptors trained to agree across dates,
//!   issue 6), only the head trained, on a bank of training views rendered once. Measured
//!   (docs/regression.md): end to end the network had not learnt the area after 2 400 batches
//!   (same-date validation error 150–190 m, 25 min of CPU); an MLP over frozen features fits the
//!   same date (32 m median) but maps the other date to the wrong places (110 m median); the
//!   anchors head over frozen descriptors reaches 7 m same date and 25 m across dates.
//! - **Inputs are north-aligned**: the heading comes from the compass and the view is turned
//!   north-up before it is described ([`super::descriptor::north_up_view`]), exactly like a
//!   retrieval query; training views are rotated only by the compass error (uniform ±3°) and
//!   scaled by the altimeter error (±2%). A regressor of position has no use for rotation
//!   invariance when the heading is known.
//! - **Losses** ([`Loss`]): the Gaussian NLL (the paper's best), MSE and the Euclidean distance,
//!   for the comparison at one training budget. Adam, gradients clipped to a global norm.
//! - **Training data** ([`train`]): views of the map the vehicle carries (the WorldView-2
//!   date) over the whole area; validation on camera views of the *other* date (WorldView-3)
//!   through the camera path (full 320×240 frame, compass and altimeter errors, north-up), in
//!   the held-out east, where the frozen backbone never saw that date either.
//! - **Calibration** ([`Calibration`], [`fit_full_calibration`]): a temperature on the anchors
//!   posterior's logits, then a power law on σ with a familiarity term, fitted on the
//!   validation views so that the 1σ/2σ/3σ ellipses hold their nominal 39.3% / 86.5% / 98.9%,
//!   the sharpest of the fits that do.

use super::NnError;
use super::descriptor::{
    Backbone, DescriptorConfig, ViewDisc, frame_discs, gem, north_up_view, prepare_view, views_batch,
};
use super::pairs::{Effects, draw_effects};
use super::retrieval::{CameraSampling, CameraView, ViewSampler, common_bounds};
use super::train::{Progress, pair_seed};
use crate::geo::{Geodetic, LatLon, LocalFrame, Ned};
use crate::map::{GeoBounds, MapError, MapSource, RenderRequest};
use crate::stats::nearest_rank;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use tch::nn::{self, ModuleT, OptimizerConfig};
use tch::{Device, Kind, Tensor};

/// The card's `kind` for this network.
pub const CARD_KIND: &str = "pilotage.position-regressor";

/// Nominal coverage of the 1σ, 2σ, 3σ ellipses of a bivariate normal: 1 − exp(−k²/2).
pub const NOMINAL_COVERAGE: [f64; 3] =
    [0.393_469_340_287_366_6, 0.864_664_716_763_387_3, 0.988_891_003_461_758];

mod calibration;
mod card;
mod config;
mod looks;
mod net;
mod recalibrate;
mod roi;
mod train;
mod views;

pub use calibration::*;
pub use card::*;
pub use config::*;
pub use looks::*;
pub use net::*;
pub use recalibrate::*;
pub use roi::*;
pub use train::*;
pub use views::*;
