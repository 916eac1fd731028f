//! Direct position regression (issue 7, after the direct aerial geolocalisation paper): a
//! network that maps one north-up camera view to a position in the area it was trained on, with
//! a bivariate Gaussian uncertainty, and no map or database read at run time.
//!
//! - **Network** ([`RegressionNet`], `net.rs`): the place descriptor's ResNet-18-style
//!   backbone, GeM pooling, FC and L2 norm ([`super::descriptor`], frozen: descriptors trained
//!   to agree across dates), a whitening, then a softmax over M learned places (a unit prototype
//!   descriptor and a position each, started from training views), logits = scale · cosine;
//!   (μ, Σ) are its moments plus a learned spread, in ROI-normalised coordinates (`roi.rs`:
//!   min–max over the area, south-west (0, 0), north-east (1, 1)).
//! - **Reading a frame** (`config.rs`, `looks.rs`, `views.rs`): north-up by the compass, as a
//!   retrieval query ([`super::descriptor::north_up_view`]); flat-fielded, through its tone
//!   curve; three discs (the centre one and two along the frame), each also mirrored and turned
//!   a quarter either way, their logits summed at each anchor's place plus the disc's offset;
//!   the mean refined about the most likely anchor.
//! - **Training** ([`train`], `train.rs`): a bank of views of the map the vehicle carries (the
//!   WorldView-2 date) over the whole area, described once, and the head trained over it with
//!   the Gaussian NLL, MSE or the Euclidean distance ([`Loss`]); validation on camera views of
//!   the *other* date (WorldView-3) in the held-out east after every pass, the best pass kept.
//!   The epochs read without the looks; the end of the run fits them.
//! - **Calibration** (`calibration.rs`, `recalibrate.rs`): a logit scale and a σ map of least
//!   validation NLL, a quantile map of the Mahalanobis radius, and the deployed camera's stage.
//! - **Card** (`card.rs`): the head's weights (the backbone is named by file and fingerprint)
//!   and its JSON card.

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
use tch::nn::{self, OptimizerConfig};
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
