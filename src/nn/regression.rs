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

/// The uncertainty the head outputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Uncertainty {
    /// σx, σy, ρ = 0.
    Independent,
    /// σx, σy, ρ.
    Bivariate,
}

/// How the head turns features into the Gaussian.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Head {
    /// Five linear outputs: μx, μy, log σx, log σy, ρ (through tanh).
    Direct,
    /// A softmax over a `grid_cells`² grid of places covering the ROI; (μ, Σ) are the
    /// moments of that distribution plus a learned within-cell spread (σ₀x, σ₀y): still a
    /// bivariate normal out, still trained end to end by the loss on (μ, Σ), but each output is
    /// a detector of one part of the area, which a network learns far faster than a
    /// coordinate.
    Grid,
    /// A softmax over `anchors` learned places, each a unit prototype descriptor and a
    /// position: logits = scale · cos(descriptor, prototype). (μ, Σ) are the moments plus a
    /// learned spread, as for the grid. A nearest-prototype rule degrades like a nearest
    /// neighbour when the date changes the descriptor, where an MLP extrapolates. Needs
    /// `descriptor_dim` > 0; with a frozen backbone the prototypes start from training views.
    Anchors,
}

/// The training loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Loss {
    /// Gaussian negative log-likelihood of the position under the predicted normal.
    Nll,
    /// Mean squared error of (x, y); the σ outputs are not trained.
    Mse,
    /// Mean Euclidean distance; the σ outputs are not trained.
    Euclidean,
}

impl Loss {
    pub fn name(&self) -> &'static str {
        match self {
            Loss::Nll => "nll",
            Loss::Mse => "mse",
            Loss::Euclidean => "euclidean",
        }
    }
}

/// Architecture and view geometry (part of the model card).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RegressionConfig {
    /// Network input, px (square, a multiple of 16; default 96, the place descriptor's).
    pub input: u32,
    /// Channels of the backbone's first stage, c (default 16; output 8c).
    pub base_channels: u32,
    /// Width of the two hidden FC layers (default 512).
    pub hidden: u32,
    /// Dropout after each hidden layer (default 0.2).
    pub dropout: f64,
    /// Ground diameter of the north-up view disc, m (default 112, the place descriptor's: the
    /// disc inside a 320×240 frame at 0.47 m/px or coarser, 130 m AGL and up with the 60°
    /// camera).
    pub view_m: f64,
    pub uncertainty: Uncertainty,
    pub head: Head,
    /// Cells per side of the grid head (default 16).
    pub grid_cells: u32,
    /// Prototypes of the anchors head (default 2048).
    pub anchors: u32,
    /// The backbone (and GeM) are a place descriptor model's, frozen: only the FC layers and
    /// the head are trained (default true; see [`RegressionTrainConfig::init_backbone`]).
    pub frozen_backbone: bool,
    /// Read the place descriptor (the backbone model's FC layer to D, L2-normalised: the
    /// features trained to agree across dates) instead of the pooled backbone (default 128;
    /// 0 = the pooled backbone).
    pub descriptor_dim: u32,
    /// Whiten the descriptor before the head with this shrinkage: by default the whitening
    /// learnt from matched pairs ([`RegressionTrainConfig::matched_pairs`],
    /// [`crate::whiten::fit_matched`]; the shipped card's 0.01), else a PCA whitening fitted on
    /// the bank's views of the carried map, as the retrieval index whitens on its reference
    /// views ([`crate::whiten::fit`]). Default 0.04 for new heads; 0 = none, which is what a
    /// card written before the option holds.
    #[serde(default = "no_whitening")]
    pub whitening: f64,
    /// Read three view discs of a camera frame, the centre one and two shifted along the
    /// frame (`nn::descriptor::frame_discs`), and place the camera where all three agree:
    /// each side disc's logits are read off the anchors at its own ground offset by a
    /// Gaussian kernel of [`DISC_KERNEL_M`], and the three are summed (their likelihoods
    /// multiplied) before the softmax. Training is unchanged (one disc per bank view); the
    /// calibration is fitted on what the head then predicts. Default true for new heads;
    /// false, the centre disc alone, for a card written before the option.
    #[serde(default)]
    pub side_discs: bool,
    /// Weight of the mirror images' look (0: none, what a card written before the option
    /// holds; anchors head with side discs only): each disc is also described mirrored
    /// east–west and compared with `anchors/mirror_prototypes`, the descriptors of the
    /// carried map's mirrored views at the anchors' places (fitted after training by
    /// [`RegressionNet::fit_mirror_prototypes`], stored in the head: no map is read at run
    /// time); its logits, times this weight, are added to the disc's. The retrieval index's
    /// mirror images, for the head (docs/regression.md).
    #[serde(default)]
    pub mirror_weight: f64,
    /// Weight of the quarter turns' looks (0: none, what a card written before the option
    /// holds; anchors head with side discs only): each north-up disc is also described turned
    /// a quarter left and a quarter right ([`TURNS`]) and compared with
    /// `anchors/turn_prototypes`, the descriptors of the carried map's north-up views at the
    /// anchors' places turned alike (fitted after training by
    /// [`RegressionNet::fit_turn_prototypes`], stored in the head); their logits, times this
    /// weight, are added to the disc's. The backbone never saw turned ground in training (its
    /// augmentation is the mirror image), so each turn is a weaker but different look at the
    /// same place. Measured at 0.4 (docs/regression.md, "Quarter turns": chosen on the
    /// validation views, 0.3–0.5 within 0.3 m; at 0.7 and 1 they add more confusions than they
    /// take away): with the refinement, test mean 17.1 → 14.5 m. Not in the shipped card: in
    /// the regression-alone flight they let a run of confident fixes of another place through
    /// while the filter is lost (NIS 2.5–2.6). Default 0 (none).
    #[serde(default)]
    pub turn_weight: f64,
    /// Take the vignetting out of each camera frame before its discs are cut
    /// ([`crate::camera::flatten_vignetting`], a per-frame flat field). Camera frames only: the
    /// bank's views of the map have no lens. Default false, what a card written before the
    /// option holds and the shipped card's (docs/regression.md, "Vignetting", says why).
    #[serde(default)]
    pub flat_field: bool,
    /// The tone curve the camera frame is read through, after the flat field ([`FrameTone`]).
    /// Camera frames only, as the flat field. The identity, the default and what a card
    /// written before the option holds: the frame as it is. A pair sets it per member
    /// ([`crate::nn::regression_pair::PairCard::tone`]; docs/regression.md, "Reading the
    /// frame's exposure").
    #[serde(default)]
    pub tone: FrameTone,
    /// Sub-anchor refinement of the point estimate (anchors head; 0 = none, what a card written
    /// before the option holds): the trained posterior sits almost whole on one anchor (median
    /// top-1 mass 0.995 on the validation views), so its mean is quantised to the anchors'
    /// spacing (about 24 m; a nearest anchor lies 9 m away on average). At prediction the mean
    /// is instead the softmax of the logits times this scale over the anchors within
    /// [`refine_radius_m`](Self::refine_radius_m) of the most likely one: its neighbours weigh
    /// by how well they too explain the view. Training and its loss are unchanged; the
    /// calibration's spread is the second moment about this mean. Measured at 0.1 within 50 m
    /// (docs/regression.md, "Sub-anchor refinement"): test mean 19.0 → 17.1 m, median 9.2 → 6.1
    /// m; not in the shipped card, because the regression-alone flight's NIS then falls to
    /// 1.36–1.43 (three seeds), below issue 7's 2 ± 0.5: the fixes' errors are correlated along
    /// the route, and the filter takes them as independent. Default 0 (none).
    #[serde(default)]
    pub refine_scale: f64,
    /// Radius of the refinement about the most likely anchor, m (default 50).
    #[serde(default = "refine_radius")]
    pub refine_radius_m: f64,
}

fn refine_radius() -> f64 {
    50.0
}

/// A tone curve over a grey frame: each level g becomes 255 (g / 255)^γ, γ either fixed
/// (`gamma`) or, with `mean_grey` > 0, the one that takes the frame's mean level to
/// `mean_grey` (γ = ln(mean_grey / 255) / ln(mean / 255), held to [`TONE_GAMMA_RANGE`], or to
/// at most 1 with `lift_only`): a software exposure, lifting the shadows of a frame the camera
/// under-exposed (γ < 1) and, unless `lift_only`, pressing a bright one (γ > 1). The default
/// is the identity (γ 1, no mean). Written `none`, `gamma:G`, `mean:M` or `lift:M`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FrameTone {
    pub gamma: f64,
    /// The mean grey level the frame is taken to, in [16, 240]; 0: off (the fixed gamma).
    pub mean_grey: f64,
    /// With `mean_grey`: only lift (γ ≤ 1), a frame already brighter than `mean_grey` read
    /// as it is.
    pub lift_only: bool,
}

/// The adaptive gamma's range ([`FrameTone::mean_grey`]).
pub const TONE_GAMMA_RANGE: (f64, f64) = (0.4, 1.6);

impl Default for FrameTone {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl std::str::FromStr for FrameTone {
    type Err = String;
    /// `none`, `gamma:G`, `mean:M` (the mean grey level the frame is taken to) or `lift:M`,
    /// checked.
    fn from_str(s: &str) -> Result<Self, String> {
        let t = s.trim();
        let num = |v: &str| v.parse::<f64>().map_err(|e| format!("{t:?}: {v:?} is not a number ({e})"));
        let tone = match t.split_once(':') {
            None if t == "none" => Self::IDENTITY,
            Some(("gamma", v)) => Self { gamma: num(v)?, ..Self::IDENTITY },
            Some(("mean", v)) => Self { mean_grey: num(v)?, ..Self::IDENTITY },
            Some(("lift", v)) => Self { mean_grey: num(v)?, lift_only: true, ..Self::IDENTITY },
            _ => return Err(format!("{t:?}: not one of none, gamma:G, mean:M, lift:M")),
        };
        tone.check().map_err(|(f, v, why)| format!("{t:?}: {f} = {v} {why}"))?;
        Ok(tone)
    }
}

impl std::fmt::Display for FrameTone {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match (self.gamma, self.mean_grey) {
            (_, m) if m > 0.0 && self.lift_only => write!(f, "lift:{m}"),
            (_, m) if m > 0.0 => write!(f, "mean:{m}"),
            (1.0, _) => write!(f, "none"),
            (g, _) => write!(f, "gamma:{g}"),
        }
    }
}

impl FrameTone {
    pub const IDENTITY: Self = Self { gamma: 1.0, mean_grey: 0.0, lift_only: false };

    /// The refusal of a gamma outside [0.25, 4], a mean grey neither 0 nor in [16, 240] (NaN
    /// included), a gamma other than 1 beside a mean grey, or `lift_only` without one, naming
    /// the field.
    pub fn check(&self) -> Result<(), (&'static str, f64, &'static str)> {
        if !(self.gamma.is_finite() && (0.25..=4.0).contains(&self.gamma)) {
            return Err(("tone.gamma", self.gamma, "must lie in [0.25, 4] (1: the frame as it is)"));
        }
        if !(self.mean_grey == 0.0 || (16.0..=240.0).contains(&self.mean_grey)) {
            return Err(("tone.mean_grey", self.mean_grey, "must be 0 (off) or a grey level in [16, 240]"));
        }
        if self.mean_grey > 0.0 && self.gamma != 1.0 {
            return Err((
                "tone.gamma",
                self.gamma,
                "is unused with a mean grey (the gamma is the frame's): leave it 1",
            ));
        }
        if self.lift_only && self.mean_grey == 0.0 {
            return Err((
                "tone.mean_grey",
                0.0,
                "lift_only lifts towards a mean grey: give one in [16, 240]",
            ));
        }
        Ok(())
    }

    /// The gamma this curve applies to `frame` (1 for an empty one).
    pub fn gamma_of(&self, frame: &[u8]) -> f64 {
        if self.mean_grey <= 0.0 {
            return self.gamma;
        }
        if frame.is_empty() {
            return 1.0;
        }
        let mean = frame.iter().map(|&p| p as f64).sum::<f64>() / frame.len() as f64;
        // A frame all black or all white has no exposure to fix: the nearest bound.
        let m = mean.clamp(1.0, 254.0) / 255.0;
        let top = if self.lift_only { 1.0 } else { TONE_GAMMA_RANGE.1 };
        ((self.mean_grey / 255.0).ln() / m.ln()).clamp(TONE_GAMMA_RANGE.0, top)
    }

    /// `frame` through the curve (borrowed as it is where the gamma is 1).
    pub fn apply<'a>(&self, frame: std::borrow::Cow<'a, [u8]>) -> std::borrow::Cow<'a, [u8]> {
        let g = self.gamma_of(&frame);
        if g == 1.0 {
            return frame;
        }
        let lut: Vec<u8> = (0..256u32).map(|i| (255.0 * (i as f64 / 255.0).powf(g)).round() as u8).collect();
        std::borrow::Cow::Owned(frame.iter().map(|&p| lut[p as usize]).collect())
    }
}

/// σ of the Gaussian kernel (cut at 3σ) that reads a side disc's logits between anchors, m:
/// the anchors lie about 24 m apart. Chosen on the validation views (400, the calibration's):
/// mean error 85.0 m with the centre disc alone, 54.4 / 36.2 / 35.0 m at σ 6 / 10 / 14 m, logits
/// summed; averaged instead of summed 53.1–59.7 m.
pub const DISC_KERNEL_M: f64 = 10.0;

/// The looks of a disc fitted on the carried map after training.
#[derive(Clone, Copy)]
enum Look {
    /// Mirrored east–west ([`RegressionConfig::mirror_weight`]).
    Mirror,
    /// Turned by each of [`TURNS`] ([`RegressionConfig::turn_weight`]).
    Turns,
}

impl Look {
    /// The look's transforms of views [N, 1, S, S], one per block of its prototypes: the one
    /// place where a camera disc and the carried map's views are transformed, so the two agree.
    fn views(self, x: &Tensor) -> Vec<Tensor> {
        match self {
            Look::Mirror => vec![x.flip([3i64].as_slice())],
            Look::Turns => TURNS.iter().map(|k| x.rot90(*k, [2i64, 3].as_slice())).collect(),
        }
    }
}

/// Each disc's cosines to the anchors' prototypes, for a set of multi-disc views
/// ([`RegressionNet::disc_cosines`]): the backbone's work of a prediction, kept so that the
/// cheap rest ([`RegressionNet::predict_cosines`]) can be read several ways.
pub struct DiscCosines {
    /// Each view's count of discs, view after view.
    counts: Vec<usize>,
    /// [D, M]: the D discs of all views in order, against the M anchors' prototypes.
    plain: Tensor,
    /// Per look (the mirror image, then the quarter turns), the cosines [D, M] of each of its
    /// views against its block of prototypes; empty where the config did not read the look.
    looks: [Vec<Tensor>; 2],
}

impl DiscCosines {
    /// How many views they describe.
    pub fn views(&self) -> usize {
        self.counts.len()
    }

    /// The cosines of the first `n` views (all of them where there are fewer).
    pub fn first(&self, n: usize) -> DiscCosines {
        let n = n.min(self.counts.len());
        let rows = self.counts[..n].iter().sum::<usize>() as i64;
        let cut = |t: &Tensor| t.narrow(0, 0, rows);
        DiscCosines {
            counts: self.counts[..n].to_vec(),
            plain: cut(&self.plain),
            looks: [0, 1].map(|k| self.looks[k].iter().map(cut).collect()),
        }
    }
}

/// The quarter turns of [`RegressionConfig::turn_weight`]'s looks, as `rot90` counts over a
/// view's image axes (rows, columns): 1 turns it a quarter counter-clockwise, 3 clockwise.
/// `anchors/turn_prototypes` holds one block of M rows per entry, in this order.
pub const TURNS: [i64; 2] = [1, 3];

fn no_whitening() -> f64 {
    0.0
}

impl Default for RegressionConfig {
    fn default() -> Self {
        Self {
            input: 96,
            base_channels: 16,
            hidden: 512,
            dropout: 0.2,
            view_m: 112.0,
            uncertainty: Uncertainty::Bivariate,
            head: Head::Anchors,
            grid_cells: 16,
            anchors: 2048,
            frozen_backbone: true,
            descriptor_dim: 128,
            whitening: 0.04,
            side_discs: true,
            mirror_weight: 0.0,
            turn_weight: 0.0,
            flat_field: false,
            tone: FrameTone::IDENTITY,
            refine_scale: 0.0,
            refine_radius_m: refine_radius(),
        }
    }
}

impl RegressionConfig {
    pub fn validate(&self) -> Result<(), NnError> {
        let bad = |field, value: String, reason| Err(NnError::BadConfig { field, value, reason });
        self.view().validate()?;
        if !(8..=4096).contains(&self.hidden) {
            return bad("hidden", self.hidden.to_string(), "must be in 8..=4096");
        }
        if !(2..=65536).contains(&self.anchors) {
            return bad("anchors", self.anchors.to_string(), "must be in 2..=65536");
        }
        if self.head == Head::Anchors && self.descriptor_dim == 0 {
            return bad("head", "anchors".into(), "needs descriptor_dim > 0 (unit descriptors)");
        }
        if !(2..=64).contains(&self.grid_cells) {
            return bad("grid_cells", self.grid_cells.to_string(), "must be in 2..=64");
        }
        if !(0.0..0.9).contains(&self.dropout) {
            return bad("dropout", self.dropout.to_string(), "must be in [0, 0.9)");
        }
        if !(self.whitening.is_finite() && self.whitening >= 0.0) {
            return bad("whitening", self.whitening.to_string(), "must be 0 (none) or a positive shrinkage");
        }
        if self.whitening > 0.0 && (self.descriptor_dim == 0 || !self.frozen_backbone) {
            return bad(
                "whitening",
                self.whitening.to_string(),
                "whitens a frozen place descriptor only (descriptor_dim > 0, frozen_backbone)",
            );
        }
        let looks = [
            (
                "mirror_weight",
                self.mirror_weight,
                "the mirror images' look is read by the anchors head with side discs only",
            ),
            (
                "turn_weight",
                self.turn_weight,
                "the quarter turns' looks are read by the anchors head with side discs only",
            ),
        ];
        for (field, w, needs) in looks {
            if !(w.is_finite() && (0.0..=4.0).contains(&w)) {
                return bad(field, w.to_string(), "must be finite, from 0 (none) to 4");
            }
            if w > 0.0 && !(self.head == Head::Anchors && self.side_discs) {
                return bad(field, w.to_string(), needs);
            }
        }
        if let Err((field, v, why)) = self.tone.check() {
            return bad(field, v.to_string(), why);
        }
        let k = self.refine_scale;
        if !(k.is_finite() && (0.0..=10.0).contains(&k)) {
            return bad("refine_scale", k.to_string(), "must be finite, from 0 (none) to 10");
        }
        let r = self.refine_radius_m;
        if !(r.is_finite() && r > 0.0 && r <= 1000.0) {
            return bad("refine_radius_m", r.to_string(), "must be a radius in (0, 1000] m");
        }
        if k > 0.0 && self.head != Head::Anchors {
            return bad("refine_scale", k.to_string(), "refines the anchors head's estimate only");
        }
        Ok(())
    }
    /// The view geometry in the descriptor's terms (the same view code serves both).
    pub fn view(&self) -> DescriptorConfig {
        DescriptorConfig {
            input: self.input,
            base_channels: self.base_channels,
            fc_dim: 0,
            view_m: self.view_m,
        }
    }
}

/// The region of interest: the box the normalised coordinates span.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Roi {
    pub bounds: GeoBounds,
    /// East–west and north–south extent, m (at the box's centre).
    pub width_m: f64,
    pub height_m: f64,
}

impl Roi {
    pub fn new(bounds: GeoBounds) -> Self {
        let c = bounds.centre();
        let lf = LocalFrame::new(Geodetic::new(c.lat, c.lon, 0.0));
        let w = lf.latlon_to_ned(LatLon::new(c.lat, bounds.east)).e
            - lf.latlon_to_ned(LatLon::new(c.lat, bounds.west)).e;
        let h = lf.latlon_to_ned(LatLon::new(bounds.north, c.lon)).n
            - lf.latlon_to_ned(LatLon::new(bounds.south, c.lon)).n;
        Self { bounds, width_m: w, height_m: h }
    }
    /// (x, y) of a position: 0 at the west/south edge, 1 at the east/north edge.
    pub fn normalise(&self, p: LatLon) -> (f64, f64) {
        let b = &self.bounds;
        ((p.lon - b.west) / (b.east - b.west), (p.lat - b.south) / (b.north - b.south))
    }
    pub fn denormalise(&self, x: f64, y: f64) -> LatLon {
        let b = &self.bounds;
        LatLon::new(b.south + y * (b.north - b.south), b.west + x * (b.east - b.west))
    }
    /// The larger side, m (the paper's normalised error divides by the area's extent).
    pub fn extent_m(&self) -> f64 {
        self.width_m.max(self.height_m)
    }
    /// Whether a ROI read from a file is one [`Roi::new`] could have made: finite bounds on the
    /// globe (radians) with south < north and west < east, and the extents those bounds give
    /// (to 1e-6). A box of zero or NaN size would make every normalised coordinate NaN or
    /// infinite; extents that disagree with the bounds would scale σ and errors wrongly.
    pub fn check(&self) -> Result<(), String> {
        let b = &self.bounds;
        let half_pi = std::f64::consts::FRAC_PI_2;
        let pi = std::f64::consts::PI;
        for (name, v, lim, what) in [
            ("south", b.south, half_pi, "latitude"),
            ("north", b.north, half_pi, "latitude"),
            ("west", b.west, pi, "longitude"),
            ("east", b.east, pi, "longitude"),
        ] {
            if !(v.is_finite() && v.abs() <= lim) {
                return Err(format!("roi.bounds.{name} = {v}: not a {what} in radians"));
            }
        }
        if b.south >= b.north || b.west >= b.east {
            return Err(format!(
                "roi.bounds: south {} .. north {}, west {} .. east {}: an empty box (south < north and west < east)",
                b.south, b.north, b.west, b.east
            ));
        }
        let want = Roi::new(self.bounds);
        for (name, v, w) in
            [("width_m", self.width_m, want.width_m), ("height_m", self.height_m, want.height_m)]
        {
            if !(v.is_finite() && (v - w).abs() <= 1e-6 * w) {
                return Err(format!("roi.{name} = {v}: its bounds give {w:.3} m"));
            }
        }
        Ok(())
    }
}

/// The reference σ of the power-law calibration, m.
pub const SIGMA_REF_M: f64 = 10.0;
/// The reference familiarity of the calibration (about the median of camera-date views).
pub const FAMILIARITY_REF: f64 = 0.75;

/// A recalibration of σ fitted on validation views: each axis's σ (in metres) becomes
/// `temperature · σ_ref · (σ / σ_ref)^exponent`, σ_ref = 10 m, ρ kept. With exponent 1 it is
/// a plain temperature. The second parameter is there because the network's errors are a
/// mixture: views it recognises, whose σ it overstates, and views it mistakes for another
/// place, where σ is large but not large enough: one factor cannot shrink the first and widen
/// the second (measured: the best single temperature left the 1σ/2σ/3σ coverage 12, 9 and 12
/// points off on the validation views; see docs/regression.md).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Calibration {
    pub temperature: f64,
    #[serde(default = "one")]
    pub exponent: f64,
    /// σ is also multiplied by exp(gain · (0.75 − familiarity)): views unlike any trained
    /// place get wider ellipses (default 0).
    #[serde(default)]
    pub familiarity_gain: f64,
    /// The anchors head's covariance is the second moment, about the trained posterior's mean,
    /// of the posterior with its logits multiplied by this (default 1: the trained moments).
    /// It is the classifier's temperature scaling, applied to the spread only: below 1 a view
    /// that a distant place could also explain gets a σ reaching it, while the mean stays the
    /// trained posterior's (softening the mean too pulled it towards the area's centre: test
    /// mean error 94 → 148 m). The date change makes such views common; the same-date
    /// training never showed them.
    #[serde(default = "one")]
    pub logit_scale: f64,
    /// Soften the posterior for the mean as well (`true`), or only for the spread about the
    /// trained mean (`false`, default). See [`fit_full_calibration`] for which is chosen.
    #[serde(default)]
    pub soften_mean: bool,
    /// Views it was fitted on.
    pub views: usize,
    /// Coverage of the 1σ/2σ/3σ ellipses on those views before and after.
    pub coverage_before: [f64; 3],
    pub coverage_after: [f64; 3],
    /// Quantile recalibration of the ellipses' size ([`RadialMap`], `--calibration-mode
    /// quantile`): None keeps the normal's kσ ellipses.
    #[serde(default)]
    pub radial: Option<RadialMap>,
}

fn one() -> f64 {
    1.0
}

/// Radii ρ (in σ of the χ²(2) normal) of the knots of a [`RadialMap`]: 0.25, 0.5, … 3.5.
pub const RADIAL_KNOTS: usize = 14;

/// The knot radius j (0-based), in σ.
pub fn radial_knot(j: usize) -> f64 {
    0.25 * (j + 1) as f64
}

/// Quantile recalibration of a bivariate normal's ellipses (Kuleshov et al. 2018's recipe,
/// in its radial form for two dimensions): the ellipse that holds a normal's kσ probability,
/// 1 − exp(−k²/2), is the calibrated covariance's ellipse of Mahalanobis radius
/// `radius(k)`, the validation views' quantile of that probability. The normal's shape (ρ,
/// σx/σy) and centre stay; only the radial profile follows the errors' own: a narrow core of
/// recognised views and a heavy tail of mistaken ones, which no single σ scale fits at 1σ,
/// 2σ and 3σ together (docs/regression.md).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RadialMap {
    /// Mahalanobis radius under the calibrated covariance at each knot ρ_j = 0.25 (j + 1),
    /// strictly increasing.
    pub radius: [f64; RADIAL_KNOTS],
}

fn knot_radii() -> [f64; RADIAL_KNOTS] {
    std::array::from_fn(radial_knot)
}

/// The piecewise-linear map through (0, 0) and the increasing knots (xs, ys), the last
/// knot's ratio ys/xs beyond it.
fn piecewise(x: f64, xs: &[f64; RADIAL_KNOTS], ys: &[f64; RADIAL_KNOTS]) -> f64 {
    let mut prev = (0.0, 0.0);
    for (&xj, &yj) in xs.iter().zip(ys) {
        if x <= xj {
            return prev.1 + (yj - prev.1) * (x - prev.0) / (xj - prev.0);
        }
        prev = (xj, yj);
    }
    prev.1 * x / prev.0
}

impl RadialMap {
    /// The map fitted on `d2` (squared Mahalanobis distances under the calibrated covariance
    /// of the validation views): knot j at the empirical quantile of probability
    /// 1 − exp(−ρ_j²/2) (Hazen plotting positions, linear between order statistics). None for
    /// fewer than 20 finite values. Knots past the largest value extend its radius ratio.
    pub fn fit(d2: &[f64]) -> Option<Self> {
        let mut r: Vec<f64> = d2.iter().filter(|d| d.is_finite() && **d >= 0.0).map(|d| d.sqrt()).collect();
        if r.len() < 20 {
            return None;
        }
        r.sort_by(f64::total_cmp);
        let n = r.len() as f64;
        let mut radius = [0.0; RADIAL_KNOTS];
        let mut last = 0.0f64;
        for j in 0..RADIAL_KNOTS {
            let rho = radial_knot(j);
            let p = 1.0 - (-0.5 * rho * rho).exp();
            // Position of p among the order statistics: (i + 0.5) / n for the i-th (0-based).
            let x = p * n - 0.5;
            let q = if x <= 0.0 {
                // Below the first order statistic: linear from (0, 0).
                r[0] * p * n / 0.5
            } else if x >= n - 1.0 {
                // Beyond the sample: the previous knot's ratio carries on.
                if j > 0 { radius[j - 1] * rho / radial_knot(j - 1) } else { r[r.len() - 1] }
            } else {
                let i = x.floor() as usize;
                let f = x - i as f64;
                r[i] * (1.0 - f) + r[i + 1] * f
            };
            let q = q.max(last * (1.0 + 1e-9) + 1e-12);
            radius[j] = q;
            last = q;
        }
        Some(Self { radius })
    }

    /// The calibrated radius, in σ, of a Mahalanobis radius `r` under the calibrated
    /// covariance: linear between (0, 0) and the knots, the last knots' ratio beyond.
    pub fn rho(&self, r: f64) -> f64 {
        piecewise(r, &self.radius, &knot_radii())
    }

    /// The Mahalanobis radius (under the calibrated covariance) of the calibrated kσ
    /// ellipse: the inverse of [`rho`](Self::rho).
    pub fn radius(&self, k: f64) -> f64 {
        piecewise(k, &knot_radii(), &self.radius)
    }

    /// Checks a map read from a card: finite, positive, strictly increasing radii.
    pub fn validate(&self) -> Result<(), String> {
        let mut last = 0.0;
        for (j, &r) in self.radius.iter().enumerate() {
            if !(r.is_finite() && r > last) {
                return Err(format!(
                    "radius[{j}] = {r}: the radii must be finite and strictly increasing from 0"
                ));
            }
            last = r;
        }
        Ok(())
    }
}

impl Calibration {
    /// No change.
    pub const IDENTITY: Calibration = Calibration {
        temperature: 1.0,
        exponent: 1.0,
        familiarity_gain: 0.0,
        logit_scale: 1.0,
        soften_mean: false,
        views: 0,
        coverage_before: [0.0; 3],
        coverage_after: [0.0; 3],
        radial: None,
    };
    /// A calibrated σ, m, of a raw one of a view of this familiarity.
    pub fn sigma(&self, sigma_m: f64, familiarity: f64) -> f64 {
        let g = if self.familiarity_gain == 0.0 {
            1.0
        } else {
            (self.familiarity_gain * (FAMILIARITY_REF - familiarity)).exp()
        };
        self.temperature * SIGMA_REF_M * (sigma_m / SIGMA_REF_M).powf(self.exponent) * g
    }

    /// The squared calibrated radius of a squared Mahalanobis distance `d2` under the
    /// calibrated covariance: `d2` itself without a [`RadialMap`]. A truth lies in the
    /// calibrated kσ ellipse when this is ≤ k².
    pub fn radial_d2(&self, d2: f64) -> f64 {
        match &self.radial {
            Some(m) => m.rho(d2.max(0.0).sqrt()).powi(2),
            None => d2,
        }
    }

    /// The factor on the calibrated covariance's σ (its Mahalanobis radius) of the ellipse
    /// that holds the normal's kσ probability: k without a [`RadialMap`].
    pub fn ellipse_radius(&self, k: f64) -> f64 {
        match &self.radial {
            Some(m) => m.radius(k),
            None => k,
        }
    }
}

/// Coverage of the 1σ/2σ/3σ ellipses: the share of squared Mahalanobis distances ≤ k².
pub fn coverage(d2: &[f64], temperature: f64) -> [f64; 3] {
    let n = d2.len().max(1) as f64;
    let t2 = temperature * temperature;
    let mut out = [0.0; 3];
    for (k, o) in out.iter_mut().enumerate() {
        let lim = ((k + 1) * (k + 1)) as f64;
        *o = d2.iter().filter(|&&d| d / t2 <= lim).count() as f64 / n;
    }
    out
}

fn worst_gap(c: &[f64; 3]) -> f64 {
    (0..3).map(|k| (c[k] - NOMINAL_COVERAGE[k]).abs()).fold(0.0, f64::max)
}

/// The temperature whose 1σ/2σ/3σ coverage is closest to the nominal (the least worst of the
/// three absolute gaps, on a log grid from 0.05 to 50 with 0.5% steps): the issue's criterion
/// itself, where the maximum-likelihood temperature (mean d² / 2) is dragged by a few gross
/// errors into too wide 1σ ellipses. Exponent 1.
pub fn fit_temperature(d2: &[f64]) -> Calibration {
    let mut best = (f64::INFINITY, 1.0);
    let mut t = 0.05;
    while t <= 50.0 {
        let g = worst_gap(&coverage(d2, t));
        if g < best.0 - 1e-12 {
            best = (g, t);
        }
        t *= 1.005;
    }
    Calibration {
        temperature: best.1,
        exponent: 1.0,
        familiarity_gain: 0.0,
        logit_scale: 1.0,
        soften_mean: false,
        views: d2.len(),
        coverage_before: coverage(d2, 1.0),
        coverage_after: coverage(d2, best.1),
        radial: None,
    }
}

/// Mean NLL (m, with ln 2π) of the truth under the recalibrated normals.
pub fn calibrated_nll(scored: &[Scored], roi: &Roi, cal: &Calibration) -> f64 {
    scored
        .iter()
        .map(|s| {
            let m = s.prediction.covariance_ne(roi, cal);
            (2.0 * std::f64::consts::PI).ln()
                + 0.5 * m.determinant().max(1e-300).ln()
                + 0.5 * s.d2_calibrated(roi, cal)
        })
        .sum::<f64>()
        / scored.len().max(1) as f64
}

/// The (temperature, exponent, familiarity gain) of least NLL on `scored` (same grid as
/// [`fit_calibration`]): a proper score, which rewards covering the gross errors and sharp
/// ellipses around the good ones together.
pub fn fit_calibration_nll(scored: &[Scored], roi: &Roi) -> Calibration {
    fit_calibration_nll_at(scored, roi, None)
}

/// [`fit_calibration_nll`] with the familiarity gain held at `gain` (`None`: fitted on its
/// grid like the temperature and exponent).
pub fn fit_calibration_nll_at(scored: &[Scored], roi: &Roi, gain: Option<f64>) -> Calibration {
    let mut best = (f64::INFINITY, Calibration::IDENTITY);
    let grid = shapes(scored);
    // A held gain: the grid's exponents at that gain (on the grid or off it).
    let grid: Vec<Calibration> = match gain {
        None => grid,
        Some(g) => grid
            .into_iter()
            .filter(|c| c.familiarity_gain == 0.0)
            .map(|c| Calibration { familiarity_gain: g, ..c })
            .collect(),
    };
    for base in grid {
        let mut t = 0.05;
        while t <= 50.0 {
            let c = Calibration { temperature: t, ..base };
            let nll = calibrated_nll(scored, roi, &c);
            if nll < best.0 {
                best = (nll, c);
            }
            t *= 1.03;
        }
    }
    with_coverage(scored, roi, best.1)
}

/// `cal` with its view count and its coverage before and after on `scored`.
fn with_coverage(scored: &[Scored], roi: &Roi, cal: Calibration) -> Calibration {
    let raw: Vec<f64> = scored.iter().map(|s| s.d2).collect();
    let after: Vec<f64> = scored.iter().map(|s| s.d2_calibrated(roi, &cal)).collect();
    Calibration {
        views: scored.len(),
        coverage_before: coverage(&raw, 1.0),
        coverage_after: coverage(&after, 1.0),
        ..cal
    }
}

/// The (familiarity gain, exponent) shapes of the calibration grids: gains 0–32 in steps of 4
/// (anchors head only), exponents 0.5–4 in steps of 0.1.
fn shapes(scored: &[Scored]) -> Vec<Calibration> {
    let anchors = scored.iter().any(|s| s.prediction.familiarity != 1.0);
    let gains: Vec<f64> = if anchors { (0..=8).map(|g| 4.0 * g as f64).collect() } else { vec![0.0] };
    let mut out = Vec::new();
    for &gain in &gains {
        for bi in 0..=35 {
            out.push(Calibration {
                exponent: 0.5 + 0.1 * bi as f64,
                familiarity_gain: gain,
                ..Calibration::IDENTITY
            });
        }
    }
    out
}

/// The (temperature, exponent, familiarity gain) whose 1σ/2σ/3σ coverage on `scored` is
/// closest to the nominal (least worst gap, then least summed gap): exponents 0.5–4 in steps
/// of 0.1, gains 0–32 in steps of 4 (anchors head only), temperatures on a log grid 0.02–50 in
/// 1% steps. The logit scale is the network's (see [`fit_full_calibration`]).
pub fn fit_calibration(scored: &[Scored], roi: &Roi) -> Calibration {
    let mut best = (f64::INFINITY, f64::INFINITY, Calibration::IDENTITY);
    for base in shapes(scored) {
        // d² under this shape and temperature 1; a temperature then divides it by T².
        let d2: Vec<f64> = scored.iter().map(|s| s.d2_calibrated(roi, &base)).collect();
        let mut t = 0.02;
        while t <= 50.0 {
            let c = coverage(&d2, t);
            let (g, sum) = (worst_gap(&c), (0..3).map(|k| (c[k] - NOMINAL_COVERAGE[k]).abs()).sum::<f64>());
            if g < best.0 - 1e-12 || (g < best.0 + 1e-12 && sum < best.1) {
                best = (g, sum, Calibration { temperature: t, ..base });
            }
            t *= 1.01;
        }
    }
    with_coverage(scored, roi, best.2)
}

/// Which logit softening a calibration may use.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum CalibrationMode {
    /// The spread only, the mean staying the trained posterior's; the σ map and the logit scale
    /// of least validation NLL (default: the better navigator, measured in docs/regression.md).
    #[default]
    Spread,
    /// The whole posterior, mean included, by the coverage criterion (least NLL of the fits
    /// within [`CALIBRATION_TOLERANCE`] at 1σ/2σ/3σ).
    Posterior,
    /// Both, by the coverage criterion: the least NLL within tolerance.
    Auto,
    /// The spread only, by the coverage criterion: the σ map fitted to the 1σ/2σ/3σ coverage
    /// at each logit scale, the least NLL within tolerance, else the least worst gap. The mean
    /// stays the trained posterior's.
    Coverage,
    /// `Spread`'s normal (least NLL), then a quantile recalibration of its ellipses' size
    /// ([`RadialMap`]) on the same views.
    Quantile,
}

/// Largest coverage gap (absolute, at 1σ, 2σ and 3σ) a calibration may leave on the validation
/// views to be preferred for its sharpness: 3 points, inside the issue's ±5 with room for the
/// difference between validation and test views.
pub const CALIBRATION_TOLERANCE: f64 = 0.03;

/// The full recalibration of a network on a view set: for each logit scale 0.1–1.5 (anchors
/// head; 1 for the others), softening the spread only and then the mean too, the σ map of
/// [`fit_calibration`] on the predictions at that scale; of those within
/// [`CALIBRATION_TOLERANCE`], the one of least NLL (else the least worst gap). Leaves the
/// network at logit scale 1.
pub fn fit_full_calibration(
    net: &mut RegressionNet,
    set: &ViewSet,
    mode: CalibrationMode,
) -> Result<Calibration, NnError> {
    let input = head_input(net, set)?;
    fit_full_calibration_of(net, &input, set, mode)
}

/// [`fit_full_calibration`] from the head's input of the set, computed once by the caller.
fn fit_full_calibration_of(
    net: &mut RegressionNet,
    input: &HeadInput,
    set: &ViewSet,
    mode: CalibrationMode,
) -> Result<Calibration, NnError> {
    let raw = score_input(net, input, set)?;
    let scales: Vec<f64> =
        if net.config.head == Head::Anchors { (1..=15).map(|k| 0.1 * k as f64).collect() } else { vec![1.0] };
    // (worst gap, NLL, calibration) of each scale, softening the spread only, then the mean too.
    let mut fits: Vec<(f64, f64, Calibration)> = Vec::new();
    let modes: &[bool] = match mode {
        CalibrationMode::Spread | CalibrationMode::Coverage | CalibrationMode::Quantile => &[false],
        CalibrationMode::Posterior => &[true],
        CalibrationMode::Auto => &[false, true],
    };
    for &soften_mean in modes {
        for &k in &scales {
            if soften_mean && k == 1.0 && mode == CalibrationMode::Auto {
                continue;
            }
            net.set_logit_scale(k, soften_mean);
            let sc = score_input(net, input, set)?;
            let inner = if matches!(mode, CalibrationMode::Spread | CalibrationMode::Quantile) {
                fit_calibration_nll(&sc, &net.roi)
            } else {
                fit_calibration(&sc, &net.roi)
            };
            let c = Calibration { logit_scale: k, soften_mean, ..inner };
            let g = worst_gap(&c.coverage_after);
            let nll = calibrated_nll(&sc, &net.roi, &c);
            if std::env::var_os("PILOTAGE_DEBUG_CALIBRATION").is_some() {
                eprintln!(
                    "logit scale {k:.1} (mean too: {soften_mean}): worst gap {g:.3}, NLL {nll:.2}, {c:?}"
                );
            }
            fits.push((g, nll, c));
        }
    }
    // The sharpest (least NLL) of the scales whose coverage is within CALIBRATION_TOLERANCE of
    // the nominal at 1σ, 2σ and 3σ; when none is, the least worst gap. Coverage alone would
    // pick a posterior so soft that every mean sits near the area's centre.
    let within: Vec<&(f64, f64, Calibration)> =
        fits.iter().filter(|f| f.0 <= CALIBRATION_TOLERANCE).collect();
    let pick = if matches!(mode, CalibrationMode::Spread | CalibrationMode::Quantile) {
        fits.iter().min_by(|a, b| a.1.total_cmp(&b.1))
    } else if within.is_empty() {
        fits.iter().min_by(|a, b| a.0.total_cmp(&b.0))
    } else {
        within.into_iter().min_by(|a, b| a.1.total_cmp(&b.1))
    };
    let best = pick.map(|p| (p.0, p.1, p.2));
    let mut c = best.expect("at least one scale").2;
    if mode == CalibrationMode::Quantile {
        net.set_logit_scale(c.logit_scale, c.soften_mean);
        let sc = score_input(net, input, set);
        net.set_logit_scale(1.0, false);
        let d2: Vec<f64> = sc?.iter().map(|s| s.d2_calibrated(&net.roi, &c)).collect();
        let map = RadialMap::fit(&d2).ok_or_else(|| NnError::BadConfig {
            field: "val_views",
            value: d2.len().to_string(),
            reason: "a quantile recalibration needs at least 20 validation views with a finite distance",
        })?;
        c.radial = Some(map);
        let after: Vec<f64> = d2.iter().map(|&d| c.radial_d2(d)).collect();
        c.coverage_after = coverage(&after, 1.0);
    }
    net.set_logit_scale(1.0, false);
    let raw_d2: Vec<f64> = raw.iter().map(|s| s.d2).collect();
    Ok(Calibration { coverage_before: coverage(&raw_d2, 1.0), ..c })
}

/// The major semi-axis of a 2×2 covariance's 1σ ellipse (square root of its larger
/// eigenvalue).
pub fn major_sigma(c: &nalgebra::Matrix2<f64>) -> f64 {
    let (a, b, d) = (c[(0, 0)], 0.5 * (c[(0, 1)] + c[(1, 0)]), c[(1, 1)]);
    let mid = 0.5 * (a + d);
    (mid + (0.25 * (a - d).powi(2) + b * b).sqrt()).max(0.0).sqrt()
}

/// A second calibration stage, for the fix source only: one factor on the calibrated σ,
/// fitted on validation views rendered like the deployed camera (`effects`), so that the
/// fixes the source returns and a filter would take (σ within `max_sigma_m`, inside a
/// `gate_sigma` innovation gate) have a mean squared Mahalanobis distance of 2, the χ²(2)
/// mean a filter's NIS test expects.
///
/// Why a second stage: the card's [`Calibration`] is fitted on the validation camera's
/// photometric mix (blur, haze, clouds) over all views, where the population of errors has a
/// heavy tail; a clean camera's returned fixes are much better than their σ says (measured on
/// the shipped model: 83% inside the 1σ ellipse against the nominal 39%, and a flight's mean
/// NIS of 0.57).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeployedScale {
    /// Multiplies the calibrated σ of every fix.
    pub scale: f64,
    /// The photometric effects of the views it was fitted on.
    pub effects: crate::nn::pairs::Effects,
    /// The fix source's limit and the filter's gate it was fitted for.
    pub max_sigma_m: f64,
    pub gate_sigma: f64,
    /// Validation views, how many of them the fit kept (returned and inside the gate), and how
    /// many were returned but fell outside the gate (a filter would reject them).
    pub views: usize,
    pub kept: usize,
    pub gated: usize,
    /// Mean squared Mahalanobis distance of all returned fixes after, gated ones included
    /// (the heavy tail a Gaussian cannot carry: views mistaken for another place).
    pub mean_d2_returned: f64,
    /// Mean squared Mahalanobis distance of the kept fixes before (scale 1, the views the
    /// source returns at scale 1) and after.
    pub mean_d2_before: f64,
    pub mean_d2_after: f64,
    /// Coverage of the 1σ/2σ/3σ ellipses of the kept fixes after.
    pub coverage_after: [f64; 3],
}

/// Fits [`DeployedScale::scale`] on scored views: `major` is each view's calibrated 1σ major
/// semi-axis (m) and `d2` its squared Mahalanobis distance under the calibrated covariance.
/// The kept set depends on the scale (a smaller σ lets more views pass `max_sigma_m`, and
/// moves the gate), so the fit is a fixed point: s ← s·√(mean d²(s) / 2), from s = 1.
/// Returns None when no view is kept.
pub fn fit_deployed_scale(
    major: &[f64],
    d2: &[f64],
    max_sigma_m: f64,
    gate_sigma: f64,
    effects: crate::nn::pairs::Effects,
) -> Option<DeployedScale> {
    // d² at scale s of the fixes the source returns (σ within the limit), and of those the
    // filter's gate keeps.
    let returned = |s: f64| -> Vec<f64> {
        major
            .iter()
            .zip(d2)
            .filter(|(m, d)| m.is_finite() && d.is_finite() && **m * s <= max_sigma_m)
            .map(|(_, d)| d / (s * s))
            .collect()
    };
    let kept =
        |s: f64| -> Vec<f64> { returned(s).into_iter().filter(|d| *d <= gate_sigma * gate_sigma).collect() };
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let before = kept(1.0);
    let mut s = 1.0f64;
    let mut k = before.clone();
    for _ in 0..200 {
        if k.is_empty() {
            return None;
        }
        let next = s * (mean(&k) / 2.0).sqrt();
        let done = (next / s - 1.0).abs() < 1e-6;
        s = next;
        k = kept(s);
        if done {
            break;
        }
    }
    if k.is_empty() {
        return None;
    }
    let returned = returned(s);
    Some(DeployedScale {
        scale: s,
        effects,
        max_sigma_m,
        gate_sigma,
        views: major.len(),
        kept: k.len(),
        gated: returned.len() - k.len(),
        mean_d2_returned: mean(&returned),
        mean_d2_before: mean(&before),
        mean_d2_after: mean(&k),
        coverage_after: coverage(&k, 1.0),
    })
}

/// The JSON card beside the weights.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct RegressionCard {
    pub kind: String,
    pub config: RegressionConfig,
    pub roi: Roi,
    pub loss: Loss,
    /// A frozen backbone is not stored again: the card names the place descriptor model it
    /// comes from (a file name beside this model, or a path) and that file's fingerprint.
    #[serde(default)]
    pub backbone: Option<BackboneRef>,
    #[serde(default)]
    pub calibration: Option<Calibration>,
    /// The fix source's second calibration stage, for the deployed camera (absent: 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deployed: Option<DeployedScale>,
    #[serde(default)]
    pub training: serde_json::Value,
}

/// Where a frozen backbone's weights live.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct BackboneRef {
    /// The descriptor model's weights: a path relative to this model's folder (or absolute).
    pub file: String,
    /// FNV-1a 64 of that file, checked on load.
    pub fingerprint: u64,
}

/// Whether a variable belongs to the head (trained) rather than the backbone (shared with the
/// place descriptor).
fn is_head_var(name: &str) -> bool {
    ["mlp", "head", "feat_bn", "anchors", "whiten"].iter().any(|p| name.starts_with(p))
}

/// One prediction, in ROI-normalised units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prediction {
    pub x: f64,
    pub y: f64,
    pub sigma_x: f64,
    pub sigma_y: f64,
    pub rho: f64,
    /// How familiar the view looks: the anchors head's largest cosine between the descriptor
    /// and a prototype (1 for the other heads). A view of another date or season that
    /// resembles no trained place scores low, and its σ deserves less trust.
    pub familiarity: f64,
}

impl Prediction {
    /// Squared Mahalanobis distance of a normalised (x, y) from this prediction.
    pub fn mahalanobis2(&self, x: f64, y: f64) -> f64 {
        let (zx, zy) = ((x - self.x) / self.sigma_x, (y - self.y) / self.sigma_y);
        let q = 1.0 - self.rho * self.rho;
        (zx * zx - 2.0 * self.rho * zx * zy + zy * zy) / q
    }
    /// The covariance in metres, (north, east) order, σ recalibrated by `cal`.
    pub fn covariance_ne(&self, roi: &Roi, cal: &Calibration) -> nalgebra::Matrix2<f64> {
        let sn = cal.sigma(self.sigma_y * roi.height_m, self.familiarity);
        let se = cal.sigma(self.sigma_x * roi.width_m, self.familiarity);
        let c = self.rho * sn * se;
        nalgebra::Matrix2::new(sn * sn, c, c, se * se)
    }
}

/// Feature batch norm → FC + ReLU + dropout → FC + ReLU + dropout → linear outputs.
struct Mlp {
    feat_bn: nn::BatchNorm,
    fc1: nn::Linear,
    fc2: nn::Linear,
    head: nn::Linear,
}

/// The regression network and its weights.
pub struct RegressionNet {
    pub config: RegressionConfig,
    pub roi: Roi,
    vs: nn::VarStore,
    backbone: Backbone,
    gem_p: Tensor,
    /// The place descriptor's FC layer (to D, then L2 norm), when `descriptor_dim` > 0.
    desc_fc: Option<nn::Linear>,
    /// The FC layers with dropout and the linear head (direct and grid heads).
    mlp: Option<Mlp>,
    /// Grid head: the cell centres' x and y [K²] (constants); anchors head: the learned
    /// positions.
    cells: Option<(Tensor, Tensor)>,
    /// Anchors head: prototypes [M, D], log of the logit scale [1], log σ₀ [2].
    anchors: Option<(Tensor, Tensor, Tensor)>,
    /// Anchors head with `mirror_weight` > 0: the unit descriptors of the carried map's
    /// mirrored views at the anchors' places [M, D] (not trained).
    mirror: Option<Tensor>,
    /// Anchors head with `turn_weight` > 0: the unit descriptors of the carried map's views at
    /// the anchors' places, turned by each of [`TURNS`] [2M, D] (not trained).
    turns: Option<Tensor>,
    /// The descriptor's whitening, mean [D] and matrix [D, D] (not trained: fitted on the bank),
    /// when `config.whitening` > 0.
    whiten: Option<(Tensor, Tensor)>,
    /// FNV-1a 64 of the weights file it was loaded from (0 for a fresh network).
    pub fingerprint: u64,
    /// The descriptor model the backbone was copied from, and its fingerprint.
    backbone_source: Option<(PathBuf, u64)>,
    /// Multiplies the anchors head's logits (a calibration's `logit_scale`; 1 = raw), for the
    /// spread only or for the mean too.
    logit_scale: f64,
    soften_mean: bool,
}

/// Bounds of log σ in normalised units: e^−9 of a 1 km area is 0.1 m, e^0 the whole area.
const LOG_SIGMA_RANGE: (f64, f64) = (-9.0, 0.0);

/// (μ, log σ, ρ) of a softmax `p` [N, K] over places at (px, py) [K], plus a spread σ₀²
/// [N or 1, 2].
fn moments(p: &Tensor, px: &Tensor, py: &Tensor, s0: &Tensor) -> (Tensor, Tensor, Tensor) {
    let (lo, hi) = LOG_SIGMA_RANGE;
    let m = |c: &Tensor| p.matmul(&c.unsqueeze(1));
    let (mx, my) = (m(px), m(py));
    let vx = (m(&px.square()) - mx.square()).clamp_min(0.0) + s0.narrow(1, 0, 1);
    let vy = (m(&py.square()) - my.square()).clamp_min(0.0) + s0.narrow(1, 1, 1);
    let cov = m(&(px * py)) - &mx * &my;
    let rho = (cov / (&vx * &vy).sqrt()).clamp(-0.95, 0.95);
    let ls = (Tensor::cat(&[vx, vy], 1).log() * 0.5).clamp(lo, hi);
    (Tensor::cat(&[mx, my], 1), ls, rho)
}

impl RegressionNet {
    pub fn new(config: RegressionConfig, roi: Roi, device: Device) -> Result<Self, NnError> {
        config.validate()?;
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let backbone = Backbone::new(&root, config.base_channels as i64);
        let ch = backbone.out_channels;
        let h = config.hidden as i64;
        let gem_p = root.var("gem_p", &[1], nn::Init::Const(3.0));
        let desc_fc = (config.descriptor_dim > 0)
            .then(|| nn::linear(&root / "fc", ch, config.descriptor_dim as i64, Default::default()));
        let fdim = if config.descriptor_dim > 0 { config.descriptor_dim as i64 } else { ch };
        let whiten = (config.whitening > 0.0).then(|| {
            let w = &root / "whiten";
            (w.zeros_no_train("mean", &[fdim]), w.zeros_no_train("matrix", &[fdim, fdim]))
        });
        let k = config.grid_cells as i64;
        let mut anchors = None;
        let mut mirror = None;
        let mut turns = None;
        let mut mlp = None;
        let mut cells = None;
        if config.head == Head::Anchors {
            let m = config.anchors as i64;
            let a = &root / "anchors";
            let w = a.var("prototypes", &[m, fdim], nn::Init::Randn { mean: 0.0, stdev: 1.0 });
            let px = a.var("x", &[m], nn::Init::Uniform { lo: 0.0, up: 1.0 });
            let py = a.var("y", &[m], nn::Init::Uniform { lo: 0.0, up: 1.0 });
            let scale = a.var("log_scale", &[1], nn::Init::Const(20f64.ln()));
            let s0 = a.var("log_sigma0", &[2], nn::Init::Const(-4.0));
            anchors = Some((w, scale, s0));
            cells = Some((px, py));
            if config.mirror_weight > 0.0 {
                mirror = Some(a.zeros_no_train("mirror_prototypes", &[m, fdim]));
            }
            if config.turn_weight > 0.0 {
                turns = Some(a.zeros_no_train("turn_prototypes", &[TURNS.len() as i64 * m, fdim]));
            }
        } else {
            let outs = if config.head == Head::Grid { k * k + 2 } else { 5 };
            // The direct head starts near the centre of the area with σ ≈ 0.14 of it; the grid
            // head uniform over the cells, σ₀ half a cell.
            let head = nn::linear(
                &root / "head",
                h,
                outs,
                nn::LinearConfig {
                    ws_init: nn::Init::Randn { mean: 0.0, stdev: 1e-3 },
                    bs_init: Some(nn::Init::Const(0.0)),
                    bias: true,
                },
            );
            let bias = head.bs.as_ref().expect("the head has a bias");
            if config.head == Head::Direct {
                tch::no_grad(|| {
                    let _ = bias.narrow(0, 2, 2).fill_(-2.0);
                });
            } else {
                tch::no_grad(|| {
                    let _ = bias.narrow(0, k * k, 2).fill_((0.5 / k as f64).ln());
                });
                let c: Vec<f32> = (0..k).map(|i| (i as f32 + 0.5) / k as f32).collect();
                // Cell (row j, column i) at index j·K + i: x = c[i], y = c[j].
                let xs: Vec<f32> = (0..k * k).map(|n| c[(n % k) as usize]).collect();
                let ys: Vec<f32> = (0..k * k).map(|n| c[(n / k) as usize]).collect();
                cells = Some((
                    Tensor::from_slice(&xs).to_device(device),
                    Tensor::from_slice(&ys).to_device(device),
                ));
            }
            mlp = Some(Mlp {
                feat_bn: nn::batch_norm1d(&root / "feat_bn", fdim, Default::default()),
                fc1: nn::linear(&root / "mlp1", fdim, h, Default::default()),
                fc2: nn::linear(&root / "mlp2", h, h, Default::default()),
                head,
            });
        }
        Ok(Self {
            config,
            roi,
            vs,
            backbone,
            gem_p,
            desc_fc,
            mlp,
            cells,
            anchors,
            mirror,
            turns,
            whiten,
            fingerprint: 0,
            backbone_source: None,
            logit_scale: 1.0,
            soften_mean: false,
        })
    }

    pub fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }
    /// Multiplies the anchors head's logits from now on (1 = the trained network): for the
    /// covariance only, or with `soften_mean` for the mean too.
    pub fn set_logit_scale(&mut self, k: f64, soften_mean: bool) {
        self.logit_scale = k;
        self.soften_mean = soften_mean;
    }
    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Copies the backbone's and GeM's weights from another model's file (a place descriptor
    /// model): every variable of this network whose name starts `stem`, `s1b1` … or is `gem_p`
    /// must be in the file with the same shape.
    pub fn init_backbone_from(&mut self, path: &Path) -> Result<(), NnError> {
        let file_err = |reason: String| NnError::File { path: path.into(), reason };
        let card: super::descriptor::DescriptorCard = super::read_card(path)?;
        let v = self.config.view();
        if card.config.input != v.input || card.config.view_m != v.view_m {
            return Err(file_err(format!(
                "its views are {} px over {} m, this network's {} px over {} m: the features would not match",
                card.config.input, card.config.view_m, v.input, v.view_m
            )));
        }
        let copied = copy_tensors(&self.vs, path, |n| !is_head_var(n), false)?;
        if copied == 0 {
            return Err(file_err("no backbone tensor to copy".into()));
        }
        self.backbone_source = Some((path.to_path_buf(), super::descriptor::file_fingerprint(path)?));
        Ok(())
    }

    /// Anchors head: the prototypes and positions start from a random subset of training
    /// features and their targets (no-op for the other heads).
    pub fn init_anchors(&mut self, features: &Tensor, targets: &Tensor, seed: u64) {
        if let (Some((w, _, _)), Some((px, py))) = (&self.anchors, &self.cells) {
            tch::manual_seed(seed as i64);
            let n = features.size()[0];
            let m = w.size()[0].min(n);
            let idx = Tensor::randperm(n, (Kind::Int64, features.device())).narrow(0, 0, m);
            tch::no_grad(|| {
                w.shallow_clone().narrow(0, 0, m).copy_(&features.index_select(0, &idx));
                let t = targets.index_select(0, &idx);
                px.shallow_clone().narrow(0, 0, m).copy_(&t.select(1, 0));
                py.shallow_clone().narrow(0, 0, m).copy_(&t.select(1, 1));
            });
        }
    }

    /// Anchors head with side discs: fits the mirror images' prototypes on `map`, the carried
    /// map the bank was rendered from (the descriptor of each anchor's place, viewed north-up
    /// and mirrored east–west, as a camera disc is mirrored in
    /// [`disc_logits`](Self::disc_logits)), and sets `mirror_weight` to `weight`. The learned
    /// prototypes stay as trained. An anchor whose view is not wholly on the map's data gets a
    /// zero prototype (its mirror look adds nothing); returns how many did.
    pub fn fit_mirror_prototypes(&mut self, map: &dyn MapSource, weight: f64) -> Result<usize, NnError> {
        self.fit_look(map, Look::Mirror, weight)
    }

    /// Anchors head with side discs: fits the quarter turns' prototypes on `map`, the carried
    /// map (each anchor's north-up view turned by each of [`TURNS`], as a camera disc is turned
    /// in [`disc_logits`](Self::disc_logits)), and sets `turn_weight` to `weight`. Off-map
    /// anchors get zero prototypes, as in [`fit_mirror_prototypes`](Self::fit_mirror_prototypes);
    /// returns how many did.
    pub fn fit_turn_prototypes(&mut self, map: &dyn MapSource, weight: f64) -> Result<usize, NnError> {
        self.fit_look(map, Look::Turns, weight)
    }

    /// Fits one look's prototypes on the carried map and sets its weight.
    fn fit_look(&mut self, map: &dyn MapSource, look: Look, weight: f64) -> Result<usize, NnError> {
        let mut cfg = self.config;
        let (field, name, reason) = match look {
            Look::Mirror => {
                cfg.mirror_weight = weight;
                ("mirror_weight", "mirror_prototypes", "must be > 0 to fit the mirror images' prototypes")
            }
            Look::Turns => {
                cfg.turn_weight = weight;
                ("turn_weight", "turn_prototypes", "must be > 0 to fit the quarter turns' prototypes")
            }
        };
        cfg.validate()?;
        if weight <= 0.0 {
            return Err(NnError::BadConfig { field, value: weight.to_string(), reason });
        }
        let (x, on) = self.anchor_views(map)?;
        let blocks: Vec<Tensor> = look.views(&x).iter().map(|v| bank_features(self, v) * &on).collect();
        let f = Tensor::cat(&blocks, 0);
        let slot = match look {
            Look::Mirror => &mut self.mirror,
            Look::Turns => &mut self.turns,
        };
        let var = match slot {
            Some(t) => t.shallow_clone(),
            None => (self.vs.root() / "anchors").zeros_no_train(name, &f.size()),
        };
        tch::no_grad(|| var.shallow_clone().copy_(&f));
        *slot = Some(var);
        self.config = cfg;
        Ok(on.size()[0] as usize - on.sum(Kind::Double).double_value(&[]).round() as usize)
    }

    /// The carried map's north-up views at the anchors' learned places [M, 1, S, S], and which
    /// of them lie wholly on the map's data [M, 1] (1, or 0 with a zero view). Anchors head.
    fn anchor_views(&self, map: &dyn MapSource) -> Result<(Tensor, Tensor), NnError> {
        let Some((px, py)) = &self.cells else {
            unreachable!("a validated look weight implies the anchors head");
        };
        let cpu =
            |t: &Tensor| Vec::<f64>::try_from(t.clamp(0.0, 1.0).to_kind(Kind::Double).to_device(Device::Cpu));
        let (xs, ys) = (cpu(px)?, cpu(py)?);
        let vc = self.config.view();
        let n = vc.input as usize;
        let (mut inputs, mut on) = (Vec::with_capacity(xs.len()), Vec::with_capacity(xs.len()));
        for (x, y) in xs.iter().zip(&ys) {
            match super::retrieval::reference_view(map, &vc, self.roi.denormalise(*x, *y)) {
                Ok(v) => {
                    inputs.push(v);
                    on.push(1f32);
                }
                Err(NnError::Map(MapError::OutsideMap { .. })) => {
                    inputs.push(vec![0f32; n * n]);
                    on.push(0f32);
                }
                Err(e) => return Err(e),
            }
        }
        let dev = self.device();
        Ok((
            views_batch(&inputs, vc.input)?,
            Tensor::from_slice(&on).view([on.len() as i64, 1]).to_device(dev),
        ))
    }

    /// The head's outputs [N, 6]: μx, μy (normalised), log σx, log σy (clamped), ρ, and the
    /// view's familiarity (see [`Prediction::familiarity`]).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let bn_train = train && !self.config.frozen_backbone;
        self.head_t(&self.features_t(x, bn_train), train)
    }

    /// The features the head reads, of views [N, 1, S, S]: the pooled backbone [N, 8c] or,
    /// with `descriptor_dim`, the unit place descriptor [N, D], whitened when the config says so.
    pub fn features_t(&self, x: &Tensor, train: bool) -> Tensor {
        self.whiten_t(&self.raw_features_t(x, train))
    }

    /// [`features_t`](Self::features_t) before the whitening.
    fn raw_features_t(&self, x: &Tensor, train: bool) -> Tensor {
        let f = gem(&self.backbone.forward_t(x, train), &self.gem_p);
        match &self.desc_fc {
            Some(fc) => {
                let d = f.apply(fc);
                &d / (d.norm_scalaropt_dim(2, [1i64].as_slice(), true) + 1e-12)
            }
            None => f,
        }
    }

    /// Whitened unit descriptors of unit descriptors `f` [N, D] (`f` itself without whitening).
    fn whiten_t(&self, f: &Tensor) -> Tensor {
        match &self.whiten {
            Some((mean, matrix)) => {
                let y = (f - mean).matmul(&matrix.transpose(0, 1));
                &y / (y.norm_scalaropt_dim(2, [1i64].as_slice(), true) + 1e-12)
            }
            None => f.shallow_clone(),
        }
    }

    /// Fits the whitening on unwhitened descriptors `f` [N, D] (the bank's views of the carried
    /// map) with the retrieval index's fit ([`crate::whiten::fit`]); with `matched` (unwhitened
    /// descriptors of camera views and of the carried map at the same places, [M, D] each), the
    /// whitening learnt from those pairs instead ([`crate::whiten::fit_matched`]), centred on
    /// the bank's mean.
    fn fit_whitening(&mut self, f: &Tensor, matched: Option<(&Tensor, &Tensor)>) -> Result<(), NnError> {
        let Some((mean, matrix)) = &mut self.whiten else { return Ok(()) };
        let s = self.config.whitening;
        let (n, d) = (f.size()[0], f.size()[1]);
        let rows_of =
            |t: &Tensor| Vec::<f32>::try_from(t.to_device(Device::Cpu).to_kind(Kind::Float).flatten(0, -1));
        let rows = rows_of(f)?;
        let fitted = match matched {
            None => crate::whiten::fit(&rows, d as usize, s),
            Some((q, r)) => crate::whiten::fit_matched(&rows_of(q)?, &rows_of(r)?, &rows, d as usize, s),
        };
        let what = if matched.is_some() { "matched pairs" } else { "bank views" };
        let m = matched.map_or(n, |(q, _)| q.size()[0]);
        let w = fitted.map_err(|e| {
            let (value, reason) = match e {
                crate::whiten::WhitenError::TooFewRows { .. } => {
                    (format!("{s} with {m} {what} of D {d}"), "a whitening needs more views than D")
                }
                crate::whiten::WhitenError::NoVariance => {
                    (format!("{s}"), "the descriptors (or their differences) do not vary")
                }
                _ => (format!("{s}"), "the descriptors are not finite, or the shrinkage is not positive"),
            };
            NnError::BadConfig { field: "whitening", value, reason }
        })?;
        let dev = mean.device();
        tch::no_grad(|| {
            mean.copy_(&Tensor::from_slice(&w.mean).to_device(dev));
            matrix.copy_(&Tensor::from_slice(&w.matrix).view([d, d]).to_device(dev));
        });
        Ok(())
    }

    /// The head's outputs from pooled features (see [`forward_t`](Self::forward_t)).
    pub fn head_t(&self, f: &Tensor, train: bool) -> Tensor {
        let (lo, hi) = LOG_SIGMA_RANGE;
        let mut familiarity = None;
        let (mu, ls, rho) = if let (Some((w, scale, _)), Some(_)) = (&self.anchors, &self.cells) {
            let wn = w / (w.norm_scalaropt_dim(2, [1i64].as_slice(), true) + 1e-12);
            let cos = f.matmul(&wn.transpose(0, 1));
            familiarity = Some(cos.amax([1i64].as_slice(), true));
            let logits = (cos * scale.exp()).dropout(self.config.dropout, train);
            self.anchors_posterior_t(&logits, !train)
        } else {
            let m = self.mlp.as_ref().expect("a direct or grid head has its MLP");
            let p = self.config.dropout;
            let h = f
                .apply_t(&m.feat_bn, train)
                .apply(&m.fc1)
                .relu()
                .dropout(p, train)
                .apply(&m.fc2)
                .relu()
                .dropout(p, train);
            let o = m.head.forward_t(&h, train);
            match &self.cells {
                None => (
                    o.narrow(1, 0, 2) + 0.5,
                    o.narrow(1, 2, 2).clamp(lo, hi),
                    o.narrow(1, 4, 1).tanh() * 0.95,
                ),
                Some((px, py)) => {
                    let kk = px.size()[0];
                    let p = o.narrow(1, 0, kk).softmax(1, Kind::Float);
                    let s0 = (o.narrow(1, kk, 2) * 2.0).clamp(2.0 * lo, 2.0 * hi).exp();
                    moments(&p, px, py, &s0)
                }
            }
        };
        let fam = familiarity.unwrap_or_else(|| mu.narrow(1, 0, 1).ones_like());
        self.outputs_t(mu, ls, rho, fam)
    }

    /// The network's output columns ([`OUTPUTS`]) of a posterior's (μ, log σ, ρ) and the
    /// views' familiarity.
    fn outputs_t(&self, mu: Tensor, ls: Tensor, rho: Tensor, fam: Tensor) -> Tensor {
        let rho = match self.config.uncertainty {
            Uncertainty::Bivariate => rho,
            Uncertainty::Independent => rho * 0.0,
        };
        Tensor::cat(&[mu, ls, rho, fam], 1)
    }

    /// The anchors head's (μ, log σ, ρ) of logits over its places [N, M]: the moments of
    /// their softmax (at the calibration's logit scale) plus the learned spread σ₀². With
    /// `refine` and [`RegressionConfig::refine_scale`] > 0 the mean is the refined one
    /// ([`refined_mean_t`](Self::refined_mean_t)) and the spread its second moment about it.
    fn anchors_posterior_t(&self, logits: &Tensor, refine: bool) -> (Tensor, Tensor, Tensor) {
        let (lo, hi) = LOG_SIGMA_RANGE;
        let (Some((_, _, s0)), Some((px, py))) = (&self.anchors, &self.cells) else {
            unreachable!("called for the anchors head only")
        };
        let p = if self.soften_mean { logits * self.logit_scale } else { logits.shallow_clone() }
            .softmax(1, Kind::Float);
        let s0 = (s0.clamp(lo, hi) * 2.0).exp().unsqueeze(0);
        let (px, py) = (px.clamp(0.0, 1.0), py.clamp(0.0, 1.0));
        let refine = refine && self.config.refine_scale > 0.0;
        if !refine && (self.logit_scale == 1.0 || self.soften_mean) {
            return moments(&p, &px, &py, &s0);
        }
        // The mean from the trained posterior (or refined), the covariance the second moment
        // of the softened posterior (the trained one uncalibrated) about that mean.
        let (mx, my) = if refine {
            self.refined_mean_t(logits, &px, &py)
        } else {
            let m = |c: &Tensor| p.matmul(&c.unsqueeze(1));
            (m(&px), m(&py))
        };
        let ps = if self.logit_scale == 1.0 || self.soften_mean {
            p
        } else {
            (logits * self.logit_scale).softmax(1, Kind::Float)
        };
        let (dx, dy) = (px.unsqueeze(0) - &mx, py.unsqueeze(0) - &my);
        let sum = |t: Tensor| (&ps * t).sum_dim_intlist([1i64].as_slice(), true, Kind::Float);
        let vx = sum(dx.square()) + s0.narrow(1, 0, 1);
        let vy = sum(dy.square()) + s0.narrow(1, 1, 1);
        let cov = sum(&dx * &dy);
        let rho = (cov / (&vx * &vy).sqrt()).clamp(-0.95, 0.95);
        let ls = (Tensor::cat(&[vx, vy], 1).log() * 0.5).clamp(lo, hi);
        (Tensor::cat(&[mx, my], 1), ls, rho)
    }

    /// The refined mean [N, 1] × 2 of logits [N, M] ([`RegressionConfig::refine_scale`]): the
    /// softmax of the logits times the refinement's scale over the anchors (at `px`, `py`,
    /// normalised) within [`RegressionConfig::refine_radius_m`] of each row's most likely one.
    fn refined_mean_t(&self, logits: &Tensor, px: &Tensor, py: &Tensor) -> (Tensor, Tensor) {
        let best = logits.argmax(1, false);
        let (cx, cy) = (px.index_select(0, &best).unsqueeze(1), py.index_select(0, &best).unsqueeze(1));
        let d2 = ((px.unsqueeze(0) - cx) * self.roi.width_m).square()
            + ((py.unsqueeze(0) - cy) * self.roi.height_m).square();
        let r = self.config.refine_radius_m;
        let w = (logits * self.config.refine_scale)
            .masked_fill(&d2.gt(r * r), f64::NEG_INFINITY)
            .softmax(1, Kind::Float);
        (w.matmul(&px.unsqueeze(1)), w.matmul(&py.unsqueeze(1)))
    }

    /// The anchors head's output ([`OUTPUTS`] columns) for logits it did not compute itself
    /// (the combined logits of [`disc_logits`](Self::disc_logits)) and the views'
    /// familiarity [N, 1]. No dropout.
    pub fn head_from_logits_t(&self, logits: &Tensor, familiarity: &Tensor) -> Tensor {
        let (mu, ls, rho) = self.anchors_posterior_t(logits, true);
        self.outputs_t(mu, ls, rho, familiarity.shallow_clone())
    }

    /// Whether predictions read the side discs ([`RegressionConfig::side_discs`], anchors head).
    pub fn uses_side_discs(&self) -> bool {
        self.config.side_discs && self.anchors.is_some()
    }

    /// The combined logits of multi-disc views [N, M] and their familiarity [N, 1] (the
    /// centre disc's largest cosine to a prototype), for [`head_from_logits_t`](Self::head_from_logits_t).
    /// Anchor a's logit is the sum over the view's discs of each disc's logit at a's place plus
    /// the disc's offset: the centre disc's own logit at a, a side disc's read off the anchors
    /// around that point by a Gaussian kernel of [`DISC_KERNEL_M`] (cut at 3σ); a disc with no
    /// anchor there is left out, the others scaled up to the view's count of discs. A view
    /// of one disc gets the centre disc's logits. Anchors head only.
    pub fn disc_logits(&self, views: &[Vec<ViewDisc>]) -> Result<(Tensor, Tensor), NnError> {
        let cos = self.disc_cosines(views)?;
        self.combined_logits(views, &cos, 0, views.len(), false)
    }

    /// The backbone's share of [`disc_logits`](Self::disc_logits): each disc's cosines to the
    /// anchors' prototypes, plainly and in each look the config reads now (mirror image,
    /// quarter turns), before the looks' weights and the logit scale. Read back by
    /// [`predict_cosines`](Self::predict_cosines), they let one set of views be read with the
    /// looks' weights, the side discs, the refinement or the calibration changed, without
    /// describing the discs again. Anchors head only.
    pub fn disc_cosines(&self, views: &[Vec<ViewDisc>]) -> Result<DiscCosines, NnError> {
        let Some((w, _, _)) = &self.anchors else {
            return Err(NnError::BadConfig {
                field: "side_discs",
                value: format!("{:?} head", self.config.head),
                reason: "only the anchors head reads several discs",
            });
        };
        if let Some(i) = views.iter().position(|v| v.is_empty()) {
            return Err(NnError::BadInput {
                what: "view discs",
                got: format!("view {i} has none"),
                want: "the centre disc at least".into(),
            });
        }
        let wn = w / (w.norm_scalaropt_dim(2, [1i64].as_slice(), true) + 1e-12);
        let looks = [(&self.mirror, self.config.mirror_weight), (&self.turns, self.config.turn_weight)];
        let read = looks.map(|(p, w)| p.is_some() && w > 0.0);
        let (mut plain, mut per_look) = (Vec::new(), [Vec::new(), Vec::new()]);
        // 64 views a batch, as the views were always described: a batch's size may change
        // the backbone's float32 in the last bits.
        for chunk in views.chunks(64) {
            let inputs: Vec<Vec<f32>> = chunk.iter().flatten().map(|d| d.input.clone()).collect();
            let x = views_batch(&inputs, self.config.input)?.to_device(self.device());
            tch::no_grad(|| {
                plain.push(self.features_t(&x, false).matmul(&wn.transpose(0, 1)));
                for (k, look) in [Look::Mirror, Look::Turns].into_iter().enumerate() {
                    let Some(p) = looks[k].0.as_ref().filter(|_| read[k]) else { continue };
                    let tv = look.views(&x);
                    let m = p.size()[0] / tv.len() as i64;
                    let blocks: Vec<Tensor> = tv
                        .iter()
                        .enumerate()
                        .map(|(i, v)| {
                            let block = p.narrow(0, i as i64 * m, m);
                            self.features_t(v, false).matmul(&block.transpose(0, 1))
                        })
                        .collect();
                    per_look[k].push(blocks);
                }
            });
        }
        let cat = |v: &[Tensor]| Tensor::cat(v, 0);
        let looks = per_look.map(|chunks| {
            let n = chunks.first().map_or(0, Vec::len);
            (0..n).map(|i| cat(&chunks.iter().map(|c| c[i].shallow_clone()).collect::<Vec<_>>())).collect()
        });
        Ok(DiscCosines { counts: views.iter().map(Vec::len).collect(), plain: cat(&plain), looks })
    }

    /// Predictions for multi-disc views from their cosines ([`disc_cosines`](Self::disc_cosines)),
    /// read under the config as it is now: the looks' weights, the logit scale, the refinement,
    /// and the side discs (without them, each view's centre disc alone and plainly, as
    /// [`predict`](Self::predict) reads it). A look the config reads must have been computed.
    pub fn predict_cosines(
        &self,
        views: &[Vec<ViewDisc>],
        cos: &DiscCosines,
    ) -> Result<Vec<Prediction>, NnError> {
        if cos.counts.len() != views.len() || cos.counts.iter().zip(views).any(|(c, v)| *c != v.len()) {
            return Err(NnError::BadInput {
                what: "disc cosines",
                got: format!("{} views' cosines", cos.counts.len()),
                want: format!("the cosines of these {} views", views.len()),
            });
        }
        let centre_only = !self.uses_side_discs();
        let mut out = Vec::with_capacity(views.len());
        for start in (0..views.len()).step_by(64) {
            let n = 64.min(views.len() - start);
            let (l, fam) = self.combined_logits(views, cos, start, n, centre_only)?;
            let o = tch::no_grad(|| self.head_from_logits_t(&l, &fam));
            let v = Vec::<f64>::try_from(o.to_kind(Kind::Double).to_device(Device::Cpu).flatten(0, -1))?;
            out.extend(v.chunks(OUTPUTS).map(prediction_of));
        }
        Ok(out)
    }

    /// The combined logits and familiarity (as [`disc_logits`](Self::disc_logits)) of views
    /// `start..start + n` from their cosines, the looks weighted as the config says now; with
    /// `centre_only`, each view's centre disc alone.
    fn combined_logits(
        &self,
        views: &[Vec<ViewDisc>],
        cos: &DiscCosines,
        start: usize,
        n: usize,
        centre_only: bool,
    ) -> Result<(Tensor, Tensor), NnError> {
        let (Some((_, scale, _)), Some((px, py))) = (&self.anchors, &self.cells) else {
            return Err(NnError::BadConfig {
                field: "side_discs",
                value: format!("{:?} head", self.config.head),
                reason: "only the anchors head reads several discs",
            });
        };
        let weights = [
            ("mirror_weight", &self.mirror, self.config.mirror_weight),
            ("turn_weight", &self.turns, self.config.turn_weight),
        ];
        for (k, (field, protos, w)) in weights.iter().enumerate() {
            if !centre_only && protos.is_some() && *w > 0.0 && cos.looks[k].is_empty() {
                return Err(NnError::BadConfig {
                    field,
                    value: w.to_string(),
                    reason: "the disc cosines were computed without this look",
                });
            }
        }
        let views = &views[start..start + n];
        let first: usize = cos.counts[..start].iter().sum();
        let rows: usize = views.iter().map(Vec::len).sum();
        // The rows read: every disc of the views, or each view's first.
        let centres = centre_only.then(|| {
            let at: Vec<i64> = views
                .iter()
                .scan(0i64, |r, v| {
                    let at = *r;
                    *r += v.len() as i64;
                    Some(at)
                })
                .collect();
            Tensor::from_slice(&at).to_device(cos.plain.device())
        });
        let pick = |t: &Tensor| {
            let t = t.narrow(0, first as i64, rows as i64);
            match &centres {
                Some(at) => t.index_select(0, at),
                None => t,
            }
        };
        let views: Vec<&[ViewDisc]> =
            views.iter().map(|v| if centre_only { &v[..1] } else { &v[..] }).collect();
        let (logits, cos_max) = tch::no_grad(|| {
            let plain = pick(&cos.plain);
            let fam = plain.amax([1i64].as_slice(), true);
            // A copy: the rows picked may be a view of the kept cosines, which stay as they are.
            let mut c = plain.copy();
            for (k, (_, _, w)) in weights.iter().enumerate() {
                if *w <= 0.0 || centre_only {
                    continue;
                }
                for t in &cos.looks[k] {
                    c += pick(t) * *w;
                }
            }
            (c * scale.exp(), fam)
        });
        let m = logits.size()[1] as usize;
        let flat = Vec::<f32>::try_from(logits.to_kind(Kind::Float).to_device(Device::Cpu).flatten(0, -1))?;
        let fam_all =
            Vec::<f32>::try_from(cos_max.to_kind(Kind::Float).to_device(Device::Cpu).flatten(0, -1))?;
        let cpu =
            |t: &Tensor| Vec::<f64>::try_from(t.clamp(0.0, 1.0).to_kind(Kind::Double).to_device(Device::Cpu));
        // Anchor places, m north and east of the ROI's south-west corner, hashed by 3σ cells.
        let (ax, ay) = (cpu(px)?, cpu(py)?);
        let pos: Vec<(f64, f64)> =
            ax.iter().zip(&ay).map(|(x, y)| (y * self.roi.height_m, x * self.roi.width_m)).collect();
        let (sigma, reach) = (DISC_KERNEL_M, 3.0 * DISC_KERNEL_M);
        let cell_of = |p: (f64, f64)| ((p.0 / reach).floor() as i64, (p.1 / reach).floor() as i64);
        let mut cells: std::collections::HashMap<(i64, i64), Vec<usize>> = Default::default();
        for (b, p) in pos.iter().enumerate() {
            cells.entry(cell_of(*p)).or_default().push(b);
        }
        let mut out = Vec::with_capacity(views.len() * m);
        let mut fam = Vec::with_capacity(views.len());
        let mut row = 0;
        for v in &views {
            let disc_logits = |k: usize| &flat[(row + k) * m..(row + k + 1) * m];
            fam.push(fam_all[row]);
            let (mut sum, mut count) = (vec![0f64; m], vec![0u32; m]);
            for (k, d) in v.iter().enumerate() {
                let l = disc_logits(k);
                if d.offset_ne == [0.0, 0.0] {
                    for a in 0..m {
                        sum[a] += l[a] as f64;
                        count[a] += 1;
                    }
                    continue;
                }
                for a in 0..m {
                    let q = (pos[a].0 + d.offset_ne[0], pos[a].1 + d.offset_ne[1]);
                    let (ci, cj) = cell_of(q);
                    let (mut ws, mut acc) = (0.0, 0.0);
                    for di in -1..=1 {
                        for dj in -1..=1 {
                            for &b in cells.get(&(ci + di, cj + dj)).map_or(&[][..], |c| &c[..]) {
                                let r = (pos[b].0 - q.0).hypot(pos[b].1 - q.1);
                                if r <= reach {
                                    let wgt = (-0.5 * (r / sigma).powi(2)).exp();
                                    ws += wgt;
                                    acc += wgt * l[b] as f64;
                                }
                            }
                        }
                    }
                    if ws > 1e-12 {
                        sum[a] += acc / ws;
                        count[a] += 1;
                    }
                }
            }
            let n = v.len() as f64;
            out.extend(
                sum.iter().zip(&count).map(|(s, c)| if *c > 0 { (n * s / *c as f64) as f32 } else { 0.0 }),
            );
            row += v.len();
        }
        let nv = views.len() as i64;
        let logits = Tensor::from_slice(&out).view([nv, m as i64]).to_device(self.device());
        let fam = Tensor::from_slice(&fam).view([nv, 1]).to_device(self.device());
        Ok((logits, fam))
    }

    /// Predictions for multi-disc views ([`disc_logits`](Self::disc_logits)).
    pub fn predict_discs(&self, views: &[Vec<ViewDisc>]) -> Result<Vec<Prediction>, NnError> {
        let mut out = Vec::with_capacity(views.len());
        for chunk in views.chunks(64) {
            let (l, fam) = self.disc_logits(chunk)?;
            let o = tch::no_grad(|| self.head_from_logits_t(&l, &fam));
            let v = Vec::<f64>::try_from(o.to_kind(Kind::Double).to_device(Device::Cpu).flatten(0, -1))?;
            out.extend(v.chunks(OUTPUTS).map(prediction_of));
        }
        Ok(out)
    }

    /// Predictions for prepared views (from [`prepare_view`] with [`RegressionConfig::view`]).
    pub fn predict(&self, views: &[Vec<f32>]) -> Result<Vec<Prediction>, NnError> {
        let mut out = Vec::with_capacity(views.len());
        for chunk in views.chunks(128) {
            let x = views_batch(chunk, self.config.input)?.to_device(self.device());
            let o = tch::no_grad(|| self.forward_t(&x, false));
            let v = Vec::<f64>::try_from(o.to_kind(Kind::Double).to_device(Device::Cpu).flatten(0, -1))?;
            out.extend(v.chunks(OUTPUTS).map(prediction_of));
        }
        Ok(out)
    }

    /// Writes the weights (atomically) and the card.
    pub fn save(
        &self,
        path: &Path,
        loss: Loss,
        calibration: Option<Calibration>,
        training: serde_json::Value,
    ) -> Result<(), NnError> {
        let shared = match (&self.backbone_source, self.config.frozen_backbone) {
            (Some((p, fp)), true) => Some(BackboneRef { file: relative_to(p, path), fingerprint: *fp }),
            _ => None,
        };
        let card = RegressionCard {
            kind: CARD_KIND.into(),
            config: self.config,
            roi: self.roi,
            loss,
            backbone: shared.clone(),
            calibration,
            deployed: None,
            training,
        };
        if shared.is_none() {
            return super::save_model(&self.vs, path, &card);
        }
        // Only the head's variables: the backbone is the descriptor model's file.
        if path.extension().and_then(|e| e.to_str()) != Some("safetensors") {
            return Err(NnError::File {
                path: path.into(),
                reason: "model files end in .safetensors".into(),
            });
        }
        let mut vars: Vec<(String, Tensor)> =
            self.vs.variables().into_iter().filter(|(n, _)| is_head_var(n)).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let tmp = path.with_extension("tmp.safetensors");
        Tensor::write_safetensors(&vars, &tmp)
            .map_err(|e| NnError::File { path: tmp.clone(), reason: e.to_string() })?;
        std::fs::rename(&tmp, path)
            .map_err(|e| NnError::File { path: path.into(), reason: e.to_string() })?;
        let cp = path.with_extension("json");
        let text = serde_json::to_string_pretty(&card).expect("a card serialises");
        std::fs::write(&cp, text + "\n").map_err(|e| NnError::File { path: cp, reason: e.to_string() })
    }

    /// Loads a model written by [`save`](Self::save), checking its kind, architecture, names and
    /// shapes (and, for a shared backbone, the descriptor file's fingerprint).
    pub fn load(path: &Path, device: Device) -> Result<(Self, RegressionCard), NnError> {
        let cp = path.with_extension("json");
        // The kind first: another model's card would fail to parse with a less useful error.
        let value: serde_json::Value = super::read_card(path)?;
        let kind = value.get("kind").and_then(|k| k.as_str()).unwrap_or("(none)");
        if kind != CARD_KIND {
            return Err(NnError::File {
                path: cp,
                reason: format!("kind is {kind:?}, not a position regressor ({CARD_KIND:?})"),
            });
        }
        let card: RegressionCard = serde_json::from_value(value)
            .map_err(|e| NnError::File { path: cp.clone(), reason: e.to_string() })?;
        card.config.validate().map_err(|e| NnError::File { path: cp.clone(), reason: e.to_string() })?;
        card.roi.check().map_err(|reason| NnError::File { path: cp.clone(), reason })?;
        if let Some(m) = card.calibration.and_then(|c| c.radial) {
            m.validate().map_err(|e| NnError::File {
                path: cp.clone(),
                reason: format!("calibration.radial: {e}"),
            })?;
        }
        let mut net = Self::new(card.config, card.roi, device)?;
        match &card.backbone {
            None => super::siamese::load_checked(&mut net.vs, path)?,
            Some(b) => {
                let bp = path.parent().unwrap_or(Path::new(".")).join(&b.file);
                let fp = super::descriptor::file_fingerprint(&bp)
                    .map_err(|e| NnError::File { path: cp.clone(), reason: format!("its backbone: {e}") })?;
                if fp != b.fingerprint {
                    return Err(NnError::File {
                        path: cp,
                        reason: format!(
                            "its backbone {} has changed (fingerprint {fp:016x}, the head was trained on {:016x}): retrain the head",
                            bp.display(),
                            b.fingerprint
                        ),
                    });
                }
                net.init_backbone_from(&bp)?;
                copy_tensors(&net.vs, path, is_head_var, true)?;
            }
        }
        net.fingerprint = super::descriptor::file_fingerprint(path)?;
        Ok((net, card))
    }
}

/// `target` as a path relative to the folder of `model` when they share it, else as given.
fn relative_to(target: &Path, model: &Path) -> String {
    let (t, m) =
        (std::fs::canonicalize(target).ok(), model.parent().and_then(|d| std::fs::canonicalize(d).ok()));
    match (t, m) {
        (Some(t), Some(m)) => match t.strip_prefix(&m) {
            Ok(rel) => rel.display().to_string(),
            Err(_) => t.display().to_string(),
        },
        _ => target.display().to_string(),
    }
}

/// Copies the variables of `vs` that `pick` names from the safetensors file at `path`: each
/// must be there with its shape; with `exact`, the file may hold nothing else. Returns how
/// many were copied.
fn copy_tensors(
    vs: &nn::VarStore,
    path: &Path,
    pick: impl Fn(&str) -> bool,
    exact: bool,
) -> Result<usize, NnError> {
    let file_err = |reason: String| NnError::File { path: path.into(), reason };
    let tensors =
        Tensor::read_safetensors(path).map_err(|e| file_err(format!("not a readable model: {e}")))?;
    let have: std::collections::HashMap<String, Tensor> = tensors.into_iter().collect();
    let want: std::collections::HashMap<String, Tensor> =
        vs.variables().into_iter().filter(|(n, _)| pick(n)).collect();
    for (name, var) in &want {
        let t = have
            .get(name)
            .ok_or_else(|| file_err(format!("has no tensor {name:?}: another architecture")))?;
        if t.size() != var.size() {
            return Err(file_err(format!(
                "tensor {name:?} is {:?}, this network needs {:?} (another width or head)",
                t.size(),
                var.size()
            )));
        }
        tch::no_grad(|| var.shallow_clone().copy_(&t.to_device(var.device())));
    }
    if exact && let Some(extra) = have.keys().find(|k| !want.contains_key(*k)) {
        return Err(file_err(format!("holds a tensor {extra:?} this head does not have")));
    }
    Ok(want.len())
}

/// The loss of a batch: `o` [N, 5] from [`RegressionNet::forward_t`], `y` [N, 2] normalised
/// targets. The NLL is per view (both coordinates together), with ln 2π dropped.
pub fn loss(o: &Tensor, y: &Tensor, kind: Loss) -> Tensor {
    let d = y - o.narrow(1, 0, 2);
    match kind {
        Loss::Mse => d.square().sum_dim_intlist([1i64].as_slice(), false, Kind::Float).mean(Kind::Float),
        Loss::Euclidean => (d.square().sum_dim_intlist([1i64].as_slice(), false, Kind::Float) + 1e-12)
            .sqrt()
            .mean(Kind::Float),
        Loss::Nll => {
            let ls = o.narrow(1, 2, 2);
            let z = &d * (-&ls).exp();
            let (zx, zy) = (z.narrow(1, 0, 1), z.narrow(1, 1, 1));
            let rho = o.narrow(1, 4, 1);
            let q = (-rho.square() + 1.0).clamp_min(1e-6);
            let m = (zx.square() - &rho * &zx * &zy * 2.0 + zy.square()) / (&q * 2.0);
            (ls.sum_dim_intlist([1i64].as_slice(), true, Kind::Float) + q.log() * 0.5 + m).mean(Kind::Float)
        }
    }
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RegressionTrainConfig {
    pub epochs: usize,
    /// Views per batch (default 32).
    pub batch: usize,
    pub batches_per_epoch: usize,
    /// Camera views of the other date validated after every epoch, and the temperature is
    /// fitted on (default 400).
    pub val_views: usize,
    /// Peak learning rate (default 1e-3), cosine-decayed to 5% of it.
    pub lr: f64,
    /// Adam's L2 weight decay (default 0).
    pub weight_decay: f64,
    pub clip_norm: f64,
    pub loss: Loss,
    /// Compass error of the training views, degrees (uniform ±; default 3) and altimeter
    /// scale error (±; default 0.02): the camera path's, so that the views look like queries.
    pub max_heading_error_deg: f64,
    pub max_scale_error: f64,
    /// Photometric effects of the training views (default clean: the bank views stand for the
    /// carried map, as the retrieval references do; with the frozen descriptor, views under the
    /// VO mix made worse prototypes, measured in docs/regression.md).
    pub effects: Effects,
    /// Fraction of the area's east–west extent, in the east, where the camera date is never
    /// trained on (default 0.35, the retrieval split): a checkerboard of 100 m squares there
    /// splits it into the validation (and calibration) views and the test of `eval regress`.
    pub held_out: f64,
    /// Share of each batch drawn from the camera date west of the held-out part, through the
    /// camera path (full frame, compass, altimeter, north-up); the rest are views of the
    /// carried map anywhere (default 0: the carried map alone; with half the batch from the
    /// camera date west of the split, the other date's held-out error doubled, 52 → 104 m
    /// median: the head learnt to recognise the date before the place).
    pub camera_share: f64,
    /// Matching pairs the head's whitening is learnt from (with the frozen descriptor and
    /// `net.whitening` > 0): camera views of the other date west of the held-out part, through
    /// the camera path with the validation camera's effects (and the card's flat field), each
    /// with the carried map's clean north-up view of the same place. The whitening then whitens
    /// their differences ([`crate::whiten::fit_matched`]): what the date and the camera change
    /// weighs little in the anchors' cosine (default 8 000, 1.5–2 min of rendering on 2 cores;
    /// docs/regression.md). 0: the PCA whitening of the bank's views (the cards trained before
    /// 2026-12-14 evening, none of them in the tree now). A settings file that leaves it out
    /// gets the default, as for every other field (until 2026-12-18 it got 0, the PCA).
    pub matched_pairs: usize,
    pub seed: u64,
    /// Start the backbone (and GeM p) from this model's (a place descriptor model with the same
    /// width, e.g. `fixtures/models/retrieval.safetensors`); the FC layers and the head start
    /// fresh. Default: none, everything from `seed`.
    pub init_backbone: Option<PathBuf>,
    /// With a frozen backbone: the training views rendered once, whose pooled features the
    /// head trains on for `epochs` passes (default 24 576); `batches_per_epoch` is then unused.
    pub bank_views: usize,
    /// How the σ recalibration fitted at the end may soften the posterior (default spread).
    pub calibration: CalibrationMode,
    /// The fix source's deployed-camera stage fitted at the end ([`DeployedScale`]; default
    /// the clean camera of the simulated flights, the fix source's 60 m limit and the
    /// filter's 5σ gate); none leaves the card without one.
    pub deployed: Option<DeployedFit>,
    pub net: RegressionConfig,
    /// The validation camera (default 320×240, 60°, 135–160 m AGL, retrieval's).
    pub camera: CameraSampling,
}

impl Default for RegressionTrainConfig {
    fn default() -> Self {
        Self {
            epochs: 10,
            batch: 64,
            batches_per_epoch: 150,
            val_views: 400,
            lr: 1e-3,
            weight_decay: 0.0,
            clip_norm: 5.0,
            loss: Loss::Nll,
            max_heading_error_deg: 3.0,
            max_scale_error: 0.02,
            effects: Effects::Clean,
            held_out: 0.35,
            camera_share: 0.0,
            matched_pairs: 8_000,
            seed: 1,
            init_backbone: None,
            net: RegressionConfig::default(),
            bank_views: 24_576,
            calibration: CalibrationMode::Spread,
            deployed: Some(DeployedFit::default()),
            camera: CameraSampling::default(),
        }
    }
}

impl RegressionTrainConfig {
    pub fn validate(&self) -> Result<(), NnError> {
        let bad = |field, value: String, reason| Err(NnError::BadConfig { field, value, reason });
        if self.epochs == 0 {
            return bad("epochs", "0".into(), "must be at least 1");
        }
        if !(2..=512).contains(&self.batch) {
            return bad("batch", self.batch.to_string(), "must be in 2..=512 (batch norm needs 2)");
        }
        if self.batches_per_epoch == 0 {
            return bad("batches_per_epoch", "0".into(), "must be at least 1");
        }
        if self.val_views < 10 {
            return bad("val_views", self.val_views.to_string(), "must be at least 10");
        }
        if !(self.lr > 0.0 && self.lr < 1.0) {
            return bad("lr", self.lr.to_string(), "must be in (0, 1)");
        }
        if !(self.weight_decay >= 0.0 && self.weight_decay.is_finite()) {
            return bad("weight_decay", self.weight_decay.to_string(), "must be ≥ 0");
        }
        if !(self.clip_norm > 0.0 && self.clip_norm.is_finite()) {
            return bad("clip_norm", self.clip_norm.to_string(), "must be > 0");
        }
        if !(0.0..=45.0).contains(&self.max_heading_error_deg) {
            return bad("max_heading_error_deg", self.max_heading_error_deg.to_string(), "must be in 0..=45");
        }
        if !(0.0..0.5).contains(&self.max_scale_error) {
            return bad("max_scale_error", self.max_scale_error.to_string(), "must be in [0, 0.5)");
        }
        if !(self.held_out > 0.0 && self.held_out < 1.0) {
            return bad("held_out", self.held_out.to_string(), "must be in (0, 1)");
        }
        if self.net.frozen_backbone && self.init_backbone.is_none() {
            return bad("net.frozen_backbone", "true".into(), "needs init_backbone (the model to freeze)");
        }
        if self.net.frozen_backbone && self.bank_views < self.batch {
            return bad("bank_views", self.bank_views.to_string(), "must hold at least one batch");
        }
        if self.matched_pairs > 0 && self.matched_pairs <= self.net.descriptor_dim as usize {
            return bad(
                "matched_pairs",
                self.matched_pairs.to_string(),
                "a learnt whitening needs more pairs than the descriptor has dimensions",
            );
        }
        if !(0.0..=1.0).contains(&self.camera_share) {
            return bad("camera_share", self.camera_share.to_string(), "must be in [0, 1]");
        }
        self.net.validate()?;
        self.camera.validate()
    }
}

/// Where the views of each part are centred (their view discs lie inside the part).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Regions {
    /// Camera-date training views: west of the held-out part.
    pub train_camera: GeoBounds,
    /// The held-out east, shrunk by the view radius: validation and test views are centred
    /// here, in a checkerboard of `block_m` squares (validation on one colour, test on the
    /// other), so that both sample the same kinds of ground.
    pub held_out: GeoBounds,
    pub block_m: f64,
    roi: Roi,
}

/// The two colours of the held-out checkerboard.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Part {
    Validation,
    Test,
}

/// Side of the held-out checkerboard's squares, m.
pub const BLOCK_M: f64 = 100.0;

/// `b` shrunk by `m` metres on every side (at its centre's scale).
pub fn shrink(b: GeoBounds, m: f64) -> GeoBounds {
    let c = b.centre();
    let lf = LocalFrame::new(Geodetic::new(c.lat, c.lon, 0.0));
    let d = lf.to_geodetic(Ned::new(m, m, 0.0)).latlon();
    let (dlat, dlon) = (d.lat - c.lat, d.lon - c.lon);
    GeoBounds { south: b.south + dlat, north: b.north - dlat, west: b.west + dlon, east: b.east - dlon }
}

impl Regions {
    pub fn of(roi: &Roi, held_out: f64, view_m: f64) -> Self {
        let b = roi.bounds;
        let m = b.west + (1.0 - held_out) * (b.east - b.west);
        let r = 0.5 * view_m;
        Self {
            train_camera: shrink(GeoBounds { east: m, ..b }, r),
            held_out: shrink(GeoBounds { west: m, ..b }, r),
            block_m: BLOCK_M,
            roi: *roi,
        }
    }
    /// Which colour of the checkerboard `p` lies on.
    pub fn part(&self, p: LatLon) -> Part {
        let (x, y) = self.roi.normalise(p);
        let (i, j) =
            ((x * self.roi.width_m / self.block_m).floor(), (y * self.roi.height_m / self.block_m).floor());
        if (i + j).rem_euclid(2.0) < 0.5 { Part::Validation } else { Part::Test }
    }
}

/// The network input of a camera view: turned north-up by the compass, scaled by the
/// altimeter, the `view_m` disc, prepared.
pub fn camera_input(cfg: &RegressionConfig, v: &CameraView) -> Result<Vec<f32>, NnError> {
    frame_input(cfg, &v.frame, v.width, v.height, v.mpp_measured, v.heading_measured)
}

/// A camera view's discs: the centre one and the two side discs ([`frame_discs`]).
pub fn camera_discs(cfg: &RegressionConfig, v: &CameraView) -> Result<Vec<ViewDisc>, NnError> {
    regression_discs(cfg, &v.frame, v.width, v.height, v.mpp_measured, v.heading_measured)
}

/// The frame the head reads: flattened ([`crate::camera::flatten_vignetting`]) when the card
/// says `flat_field`, then through the card's [`RegressionConfig::tone`] (the frame itself
/// when neither changes it).
pub fn head_frame<'a>(
    cfg: &RegressionConfig,
    frame: &'a [u8],
    width: u32,
    height: u32,
) -> std::borrow::Cow<'a, [u8]> {
    cfg.tone.apply(crate::camera::flat_fielded(cfg.flat_field, frame, width, height))
}

/// The three discs of a grey frame of `mpp` m/px whose image up points `heading` rad from
/// north, as the head reads them ([`head_frame`], then [`frame_discs`]).
pub fn regression_discs(
    cfg: &RegressionConfig,
    frame: &[u8],
    width: u32,
    height: u32,
    mpp: f64,
    heading: f64,
) -> Result<Vec<ViewDisc>, NnError> {
    let f = head_frame(cfg, frame, width, height);
    frame_discs(&cfg.view(), &f, width, height, mpp, heading, true)
}

/// The network input of a grey frame of `mpp` m/px whose image up points `heading` rad from
/// north (see [`north_up_view`]; flattened first when the card says `flat_field`).
pub fn frame_input(
    cfg: &RegressionConfig,
    frame: &[u8],
    width: u32,
    height: u32,
    mpp: f64,
    heading: f64,
) -> Result<Vec<f32>, NnError> {
    let vc = cfg.view();
    let f = head_frame(cfg, frame, width, height);
    let view = north_up_view(&f, width, height, mpp, heading, vc.view_m, vc.sample_px())?;
    prepare_view(&vc, &view)
}

/// One training view rendered from the carried map: a random place whose view disc lies on the
/// data, rotated by a compass error and scaled by an altimeter error, photometric effects.
/// Returns the prepared input and the normalised target.
pub fn training_view(
    map: &dyn MapSource,
    roi: &Roi,
    cfg: &RegressionTrainConfig,
    seed: u64,
) -> Result<(Vec<f32>, [f32; 2]), NnError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let vc = cfg.net.view();
    let sp = vc.sample_px();
    let b = roi.bounds;
    for _ in 0..400 {
        let p = LatLon::new(rng.random_range(b.south..=b.north), rng.random_range(b.west..=b.east));
        let he = cfg.max_heading_error_deg.to_radians();
        let rot = if he > 0.0 { rng.random_range(-he..=he) } else { 0.0 };
        let se = cfg.max_scale_error;
        let scale = 1.0 + if se > 0.0 { rng.random_range(-se..=se) } else { 0.0 };
        let req = RenderRequest::north_up(p, sp, sp, scale * vc.view_m / sp as f64).with_rotation(rot);
        let mut view = match map.render(&req) {
            Ok(w) => w.data,
            Err(MapError::OutsideMap { .. }) => continue,
            Err(e) => return Err(e.into()),
        };
        draw_effects(cfg.effects, &mut rng).apply(&mut view, sp, sp, rng.random());
        let (x, y) = roi.normalise(p);
        return Ok((prepare_view(&vc, &view)?, [x as f32, y as f32]));
    }
    Err(NnError::BadConfig {
        field: "map",
        value: map.name(),
        reason: "400 draws in a row fell off the map's data: the area is too small for the view",
    })
}

/// Camera views of a date at random places of the ROI, with their prepared inputs.
pub struct ViewSet {
    pub views: Vec<CameraView>,
    pub inputs: Vec<Vec<f32>>,
    /// Each view's discs ([`camera_discs`]) when the network reads side discs.
    pub discs: Option<Vec<Vec<ViewDisc>>>,
}

impl ViewSet {
    /// The set's first `n` views (all of them where there are fewer): the set of `n` views
    /// drawn from the same seed.
    pub fn first(&self, n: usize) -> ViewSet {
        let n = n.min(self.views.len());
        ViewSet {
            views: self.views[..n].to_vec(),
            inputs: self.inputs[..n].to_vec(),
            discs: self.discs.as_ref().map(|d| d[..n].to_vec()),
        }
    }

    /// `n` views centred in `within` (frames anywhere on the camera map), from `seed`'s
    /// sequence (view i from `pair_seed(seed, u64::MAX, i)`).
    pub fn sample(
        camera_map: &dyn MapSource,
        within: GeoBounds,
        sampling: CameraSampling,
        net: &RegressionConfig,
        seed: u64,
        n: usize,
    ) -> Result<Self, NnError> {
        Self::sample_where(camera_map, within, |_| true, sampling, net, seed, n)
    }

    /// `n` views of one part of the held-out checkerboard.
    pub fn sample_part(
        camera_map: &dyn MapSource,
        regions: &Regions,
        part: Part,
        sampling: CameraSampling,
        net: &RegressionConfig,
        seed: u64,
        n: usize,
    ) -> Result<Self, NnError> {
        Self::sample_where(camera_map, regions.held_out, |p| regions.part(p) == part, sampling, net, seed, n)
    }

    /// `n` views centred in `within` where `keep` holds (draws that fail it are skipped).
    pub fn sample_where(
        camera_map: &dyn MapSource,
        within: GeoBounds,
        keep: impl Fn(LatLon) -> bool,
        sampling: CameraSampling,
        net: &RegressionConfig,
        seed: u64,
        n: usize,
    ) -> Result<Self, NnError> {
        let sampler = ViewSampler::new(camera_map, sampling, camera_map.bounds())?;
        let mut views = Vec::with_capacity(n);
        let mut i = 0u64;
        while views.len() < n {
            if i > 20 * n as u64 + 100 {
                return Err(NnError::BadConfig {
                    field: "held_out",
                    value: format!("{n} views"),
                    reason: "too few draws land in the requested part of the area",
                });
            }
            let v = sampler.sample(pair_seed(seed, u64::MAX, i), Some(within))?;
            i += 1;
            if keep(v.position) {
                views.push(v);
            }
        }
        Self::read(views, net)
    }

    /// The same views' frames read again as `net` reads them (its flat field, tone and discs).
    pub fn read_as(&self, net: &RegressionConfig) -> Result<Self, NnError> {
        Self::read(self.views.clone(), net)
    }

    fn read(views: Vec<CameraView>, net: &RegressionConfig) -> Result<Self, NnError> {
        let inputs = views.iter().map(|v| camera_input(net, v)).collect::<Result<Vec<_>, _>>()?;
        let discs = (net.side_discs && net.head == Head::Anchors)
            .then(|| views.iter().map(|v| camera_discs(net, v)).collect::<Result<Vec<_>, _>>())
            .transpose()?;
        Ok(Self { views, inputs, discs })
    }
}

/// Errors and Mahalanobis distances of predictions against the truth.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RegressionMetrics {
    pub views: usize,
    pub mean_m: f64,
    pub median_m: f64,
    pub p95_m: f64,
    /// Mean NLL per view of the raw (uncalibrated) normal, metres, with ln 2π.
    pub nll: f64,
    /// Coverage of the raw 1σ/2σ/3σ ellipses.
    pub coverage: [f64; 3],
}

/// Per-view outcome of an evaluation.
#[derive(Debug, Clone, Copy)]
pub struct Scored {
    pub prediction: Prediction,
    /// Error east and north, m.
    pub error_e: f64,
    pub error_n: f64,
    /// Squared Mahalanobis distance under the raw σ.
    pub d2: f64,
}

impl Scored {
    /// A prediction over `roi` scored against the truth.
    pub fn at(roi: &Roi, p: Prediction, truth: LatLon) -> Self {
        let (x, y) = roi.normalise(truth);
        Scored {
            prediction: p,
            error_e: (p.x - x) * roi.width_m,
            error_n: (p.y - y) * roi.height_m,
            d2: p.mahalanobis2(x, y),
        }
    }
    pub fn error(&self) -> f64 {
        self.error_e.hypot(self.error_n)
    }
    /// Squared Mahalanobis distance of the truth under the recalibrated covariance.
    pub fn d2_calibrated(&self, roi: &Roi, cal: &Calibration) -> f64 {
        let c = self.prediction.covariance_ne(roi, cal);
        let det = c[(0, 0)] * c[(1, 1)] - c[(0, 1)] * c[(1, 0)];
        let (n, e) = (self.error_n, self.error_e);
        (c[(1, 1)] * n * n - 2.0 * c[(0, 1)] * n * e + c[(0, 0)] * e * e) / det
    }
}

/// Scores a network on a view set.
pub fn score(net: &RegressionNet, set: &ViewSet) -> Result<Vec<Scored>, NnError> {
    let preds = match &set.discs {
        Some(d) if net.uses_side_discs() => net.predict_discs(d)?,
        _ => net.predict(&set.inputs)?,
    };
    Ok(preds.into_iter().zip(&set.views).map(|(p, v)| scored(net, p, v.position)).collect())
}

/// Scores a network on a view set from the cosines of its discs
/// ([`RegressionNet::disc_cosines`] of `set.discs`), read under the network's config as it is
/// now: as [`score`] for a network that reads the side discs, without describing them again.
pub fn score_cosines(net: &RegressionNet, set: &ViewSet, cos: &DiscCosines) -> Result<Vec<Scored>, NnError> {
    let Some(discs) = &set.discs else {
        return Err(NnError::BadInput {
            what: "view set",
            got: "no discs".into(),
            want: "a set sampled for a network that reads the side discs".into(),
        });
    };
    let preds = net.predict_cosines(discs, cos)?;
    Ok(preds.into_iter().zip(&set.views).map(|(p, v)| scored(net, p, v.position)).collect())
}

/// The `q` quantile (0..=1, nearest rank) of unsorted values.
pub fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    v[((q * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)]
}

impl RegressionMetrics {
    pub fn of(scored: &[Scored], roi: &Roi) -> Self {
        let e: Vec<f64> = scored.iter().map(Scored::error).collect();
        let d2: Vec<f64> = scored.iter().map(|s| s.d2).collect();
        let n = scored.len().max(1) as f64;
        let nll = scored
            .iter()
            .map(|s| {
                let p = &s.prediction;
                let (sx, sy) = (p.sigma_x * roi.width_m, p.sigma_y * roi.height_m);
                (2.0 * std::f64::consts::PI * sx * sy * (1.0 - p.rho * p.rho).sqrt()).ln() + 0.5 * s.d2
            })
            .sum::<f64>()
            / n;
        Self {
            views: scored.len(),
            mean_m: e.iter().sum::<f64>() / n,
            median_m: quantile(&e, 0.5),
            p95_m: quantile(&e, 0.95),
            nll,
            coverage: coverage(&d2, 1.0),
        }
    }
}

/// One epoch's record.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct RegressionEpoch {
    pub epoch: usize,
    pub train_loss: f64,
    pub lr: f64,
    pub seconds: f64,
    /// Camera views of the other date in the validation part (the model selection).
    pub val: RegressionMetrics,
    /// The same places' views of the carried map's date through the camera path: what the
    /// network learnt of the area, without the change of date.
    pub val_same_date: RegressionMetrics,
}

/// What a checkpoint's card holds besides the model's.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct RegressionTrainState {
    pub config: RegressionTrainConfig,
    pub map: String,
    pub camera_map: String,
    pub epoch: usize,
    pub history: Vec<RegressionEpoch>,
    /// Best validation mean error so far (m) and its epoch.
    pub best_epoch: usize,
    pub best_mean_m: f64,
    pub device: String,
    pub threads: i32,
    pub command: String,
}

pub trait RegressionProgress: Progress {
    fn regression_epoch_end(&mut self, _rec: &RegressionEpoch) {}
}

impl RegressionProgress for () {}

pub fn checkpoint_path(out: &Path) -> PathBuf {
    out.with_extension("ckpt.safetensors")
}

/// The seed space of the validation views (the test views of `eval regress` use another).
pub const VAL_SEED: u64 = 0x7A11_DA7E;

/// Trains on views of `map` (the carried reference), validates on camera views of
/// `camera_map` after every epoch, keeps the best epoch (validation mean error) at `out` and,
/// for the NLL loss, fits the σ recalibration on the validation views into its card, then the
/// fix source's deployed-camera stage (`cfg.deployed`, [`DeployedScale`]).
#[allow(clippy::too_many_arguments)]
pub fn train(
    map: &dyn MapSource,
    camera_map: &dyn MapSource,
    cfg: &RegressionTrainConfig,
    device: Device,
    out: &Path,
    resume: bool,
    command: &str,
    progress: &mut dyn RegressionProgress,
) -> Result<RegressionTrainState, NnError> {
    cfg.validate()?;
    let ckpt = checkpoint_path(out);
    let roi = Roi::new(common_bounds(map, camera_map)?);
    tch::manual_seed(cfg.seed as i64);
    let mut net = RegressionNet::new(cfg.net, roi, device)?;
    let mut state = if resume {
        let (loaded, card) = RegressionNet::load(&ckpt, device)?;
        let st: RegressionTrainState =
            serde_json::from_value(card.training.clone()).map_err(|e| NnError::File {
                path: ckpt.with_extension("json"),
                reason: format!("not a regression training checkpoint: {e}"),
            })?;
        if st.config.net != cfg.net || st.config.seed != cfg.seed || st.config.loss != cfg.loss {
            return Err(NnError::File {
                path: ckpt.with_extension("json"),
                reason: "the checkpoint was trained with another network, loss or seed".into(),
            });
        }
        net = loaded;
        RegressionTrainState { config: cfg.clone(), command: command.into(), ..st }
    } else {
        if let Some(p) = &cfg.init_backbone {
            net.init_backbone_from(p)?;
        }
        RegressionTrainState {
            config: cfg.clone(),
            map: map.name(),
            camera_map: camera_map.name(),
            epoch: 0,
            history: Vec::new(),
            best_epoch: 0,
            best_mean_m: f64::INFINITY,
            device: format!("{device:?}"),
            threads: tch::get_num_threads(),
            command: command.into(),
        }
    };
    let regions = Regions::of(&roi, cfg.held_out, cfg.net.view_m);
    let val = ViewSet::sample_part(
        camera_map,
        &regions,
        Part::Validation,
        cfg.camera,
        &cfg.net,
        cfg.seed ^ VAL_SEED,
        cfg.val_views,
    )?;
    let val_same = ViewSet::sample_part(
        map,
        &regions,
        Part::Validation,
        cfg.camera,
        &cfg.net,
        cfg.seed ^ VAL_SEED ^ 0x5A3E,
        cfg.val_views / 2,
    )?;
    let matched = if state.epoch == 0 { matched_pair_inputs(map, camera_map, &regions, cfg)? } else { None };
    let cam_sampler = ViewSampler::new(camera_map, cfg.camera, camera_map.bounds())?;
    let mut opt = nn::adam(0.9, 0.999, cfg.weight_decay).build(net.var_store(), cfg.lr)?;
    let s = cfg.net.input as i64;
    let n_cam = (cfg.camera_share * cfg.batch as f64).round() as u64;
    let make = |epoch: u64, k: u64| -> Result<(Tensor, Tensor), NnError> {
        let mut xs = Vec::with_capacity(cfg.batch * (s * s) as usize);
        let mut ys = Vec::with_capacity(cfg.batch * 2);
        for i in 0..cfg.batch as u64 {
            let seed = pair_seed(cfg.seed, epoch, k * 4096 + i);
            if i < n_cam {
                let v = cam_sampler.sample(seed, Some(regions.train_camera))?;
                xs.extend(camera_input(&cfg.net, &v)?);
                let (x, y) = roi.normalise(v.position);
                ys.extend([x as f32, y as f32]);
            } else {
                let (v, y) = training_view(map, &roi, cfg, seed)?;
                xs.extend(v);
                ys.extend(y);
            }
        }
        let b = cfg.batch as i64;
        Ok((Tensor::from_slice(&xs).view([b, 1, s, s]), Tensor::from_slice(&ys).view([b, 2])))
    };
    if cfg.net.frozen_backbone {
        let state = train_head(
            &mut net,
            &mut opt,
            &make,
            matched.as_ref(),
            &val,
            &val_same,
            cfg,
            out,
            &ckpt,
            state,
            progress,
        )?;
        return finish(out, camera_map, cfg, state);
    }
    let batches = cfg.batches_per_epoch;
    for epoch in state.epoch + 1..=cfg.epochs {
        let t0 = std::time::Instant::now();
        let frac = (epoch - 1) as f64 / cfg.epochs.max(2) as f64;
        let lr = cfg.lr * (0.05 + 0.95 * 0.5 * (1.0 + (std::f64::consts::PI * frac).cos()));
        opt.set_lr(lr);
        progress.epoch_start(epoch, batches);
        let mut loss_sum = 0.0;
        let mut next = Some(make(epoch as u64, 0)?);
        for k in 0..batches {
            let (x, y) = next.take().expect("a batch is ready");
            let (l, rendered) = std::thread::scope(|sc| {
                let h = (k + 1 < batches).then(|| sc.spawn(|| make(epoch as u64, k as u64 + 1)));
                let o = net.forward_t(&x.to_device(device), true);
                let l = loss(&o, &y.to_device(device), cfg.loss);
                opt.backward_step_clip_norm(&l, cfg.clip_norm);
                (l.double_value(&[]), h.map(|h| h.join().expect("the batch renderer panicked")))
            });
            if !l.is_finite() {
                return Err(NnError::Diverged { epoch, batch: k, loss: l });
            }
            if let Some(r) = rendered {
                next = Some(r?);
            }
            loss_sum += l;
            progress.batch(k, loss_sum / (k + 1) as f64);
        }
        let scored = score(&net, &val)?;
        let rec = RegressionEpoch {
            epoch,
            train_loss: loss_sum / batches as f64,
            lr,
            seconds: t0.elapsed().as_secs_f64(),
            val: RegressionMetrics::of(&scored, &roi),
            val_same_date: RegressionMetrics::of(&score(&net, &val_same)?, &roi),
        };
        progress.regression_epoch_end(&rec);
        let mean = rec.val.mean_m;
        state.history.push(rec);
        state.epoch = epoch;
        if mean < state.best_mean_m {
            state.best_mean_m = mean;
            state.best_epoch = epoch;
            let cal = if cfg.loss == Loss::Nll {
                Some(fit_full_calibration(&mut net, &val, cfg.calibration)?)
            } else {
                None
            };
            net.save(out, cfg.loss, cal, serde_json::to_value(&state).expect("state serialises"))?;
        }
        net.save(&ckpt, cfg.loss, None, serde_json::to_value(&state).expect("state serialises"))?;
    }
    finish(out, camera_map, cfg, state)
}

/// Seeds of the matched pairs' camera views (`seed ^ PAIRS_SEED`).
pub const PAIRS_SEED: u64 = 0x9A1E_5EED;

/// The matched pairs' prepared inputs ([`RegressionTrainConfig::matched_pairs`]), [M, 1, S, S]
/// each: camera views west of the held-out part, and the carried map's clean north-up views
/// of the same places (places whose view falls off the carried map's data are left out).
/// None without matched pairs, an end-to-end backbone or a whitening.
fn matched_pair_inputs(
    map: &dyn MapSource,
    camera_map: &dyn MapSource,
    regions: &Regions,
    cfg: &RegressionTrainConfig,
) -> Result<Option<(Tensor, Tensor)>, NnError> {
    if cfg.matched_pairs == 0 || !cfg.net.frozen_backbone || cfg.net.whitening <= 0.0 {
        return Ok(None);
    }
    let net = RegressionConfig { side_discs: false, ..cfg.net };
    let set = ViewSet::sample(
        camera_map,
        regions.train_camera,
        cfg.camera,
        &net,
        cfg.seed ^ PAIRS_SEED,
        cfg.matched_pairs,
    )?;
    let vc = cfg.net.view();
    let sp = vc.sample_px();
    let (mut q, mut r) = (Vec::new(), Vec::new());
    for (v, input) in set.views.iter().zip(set.inputs) {
        let req = RenderRequest::north_up(v.position, sp, sp, vc.view_m / sp as f64);
        match map.render(&req) {
            Ok(w) => {
                r.push(prepare_view(&vc, &w.data)?);
                q.push(input);
            }
            Err(MapError::OutsideMap { .. }) => continue,
            Err(e) => return Err(e.into()),
        }
    }
    Ok(Some((views_batch(&q, cfg.net.input)?, views_batch(&r, cfg.net.input)?)))
}

/// The end of a training run: the kept model's fix-source stage for the deployed camera, on its
/// validation places. A head so poor that no view passes the fix source's limit keeps none (the
/// fix source then uses the calibrated σ as it is), which the card shows.
fn finish(
    out: &Path,
    camera_map: &dyn MapSource,
    cfg: &RegressionTrainConfig,
    state: RegressionTrainState,
) -> Result<RegressionTrainState, NnError> {
    if let (Loss::Nll, Some(d), true) = (cfg.loss, cfg.deployed, state.best_epoch > 0) {
        match fit_deployed(out, camera_map, d) {
            Ok(_) | Err(NnError::NothingToFit { .. }) => {}
            Err(e) => return Err(e),
        }
    }
    Ok(state)
}

/// [`bank_features`] before the whitening.
fn bank_raw_features(net: &RegressionNet, x: &Tensor) -> Tensor {
    in_chunks(x, |c| net.raw_features_t(&c.to_device(net.device()), false))
}

/// Pooled backbone features of prepared views, 256 at a time, no gradient, batch norm in
/// evaluation mode.
fn bank_features(net: &RegressionNet, x: &Tensor) -> Tensor {
    in_chunks(x, |c| net.features_t(&c.to_device(net.device()), false))
}

/// `f` over `x` [N, …] 256 rows at a time, without gradient, the results concatenated.
fn in_chunks(x: &Tensor, f: impl Fn(&Tensor) -> Tensor) -> Tensor {
    let n = x.size()[0];
    let mut parts = Vec::new();
    let mut i = 0;
    while i < n {
        let m = (n - i).min(256);
        parts.push(tch::no_grad(|| f(&x.narrow(0, i, m))));
        i += m;
    }
    Tensor::cat(&parts, 0)
}

/// What the head reads of a view set, computed once for the calibration's many scales (and
/// `eval regress`'s raw and calibrated readings): the features of its views, or with side
/// discs their combined logits and familiarity. The logit scale is applied after it.
pub(crate) enum HeadInput {
    Features(Tensor),
    Logits(Tensor, Tensor),
}

pub(crate) fn head_input(net: &RegressionNet, set: &ViewSet) -> Result<HeadInput, NnError> {
    Ok(match &set.discs {
        Some(d) if net.uses_side_discs() => {
            let (l, fam) = net.disc_logits(d)?;
            HeadInput::Logits(l, fam)
        }
        _ => HeadInput::Features(bank_features(net, &views_batch(&set.inputs, net.config.input)?)),
    })
}

pub(crate) fn score_input(
    net: &RegressionNet,
    input: &HeadInput,
    set: &ViewSet,
) -> Result<Vec<Scored>, NnError> {
    match input {
        HeadInput::Features(f) => score_features(net, f, set),
        HeadInput::Logits(l, fam) => {
            let o = tch::no_grad(|| net.head_from_logits_t(l, fam));
            scored_outputs(net, &o, set)
        }
    }
}

/// Scores the head on precomputed features of a view set.
fn score_features(net: &RegressionNet, f: &Tensor, set: &ViewSet) -> Result<Vec<Scored>, NnError> {
    let o = tch::no_grad(|| net.head_t(f, false));
    scored_outputs(net, &o, set)
}

fn scored_outputs(net: &RegressionNet, o: &Tensor, set: &ViewSet) -> Result<Vec<Scored>, NnError> {
    let v = Vec::<f64>::try_from(o.to_kind(Kind::Double).to_device(Device::Cpu).flatten(0, -1))?;
    Ok(v.chunks(OUTPUTS)
        .zip(&set.views)
        .map(|(r, view)| scored(net, prediction_of(r), view.position))
        .collect())
}

fn prediction_of(r: &[f64]) -> Prediction {
    Prediction { x: r[0], y: r[1], sigma_x: r[2].exp(), sigma_y: r[3].exp(), rho: r[4], familiarity: r[5] }
}

/// Columns of the network's output: μx, μy, log σx, log σy, ρ, familiarity.
pub const OUTPUTS: usize = 6;

fn scored(net: &RegressionNet, p: Prediction, truth: LatLon) -> Scored {
    Scored::at(&net.roi, p, truth)
}

/// The frozen-backbone recipe: `bank_views` training views rendered once and described by the
/// frozen backbone, then `epochs` shuffled passes of the FC layers and the head over them.
#[allow(clippy::too_many_arguments)]
fn train_head(
    net: &mut RegressionNet,
    opt: &mut nn::Optimizer,
    make: &(dyn Fn(u64, u64) -> Result<(Tensor, Tensor), NnError> + Sync),
    matched: Option<&(Tensor, Tensor)>,
    val: &ViewSet,
    val_same: &ViewSet,
    cfg: &RegressionTrainConfig,
    out: &Path,
    ckpt: &Path,
    mut state: RegressionTrainState,
    progress: &mut dyn RegressionProgress,
) -> Result<RegressionTrainState, NnError> {
    let t0 = std::time::Instant::now();
    // The bank: rendered in chunks of one batch (seeds of "epoch 0"), two threads rendering
    // while the backbone describes.
    let chunks = cfg.bank_views.div_ceil(cfg.batch) as u64;
    progress.epoch_start(0, chunks as usize);
    let (mut fs, mut ys) = (Vec::new(), Vec::new());
    let mut next = Some(make(0, 0)?);
    for k in 0..chunks {
        let (x, y) = next.take().expect("a chunk is ready");
        let (f, rendered) = std::thread::scope(|sc| {
            let h = (k + 1 < chunks).then(|| sc.spawn(|| make(0, k + 1)));
            (bank_raw_features(net, &x), h.map(|h| h.join().expect("the view renderer panicked")))
        });
        fs.push(f);
        ys.push(y.to_device(net.device()));
        if let Some(r) = rendered {
            next = Some(r?);
        }
        progress.batch(k as usize, 0.0);
    }
    let (bank, targets) = (Tensor::cat(&fs, 0), Tensor::cat(&ys, 0));
    // Views of the carried map only (the first `n_cam` of each chunk are camera-date views).
    let n_cam = (cfg.camera_share * cfg.batch as f64).round() as i64;
    let refs: Vec<i64> = (0..bank.size()[0]).filter(|r| r % cfg.batch as i64 >= n_cam).collect();
    let refs = Tensor::from_slice(&refs).to_device(bank.device());
    if state.epoch == 0 {
        // The whitening, like the retrieval index's, from the carried map's statistics.
        // (Or the whitening learnt from matching pairs, centred the same way.)
        let m = matched.map(|(q, r)| (bank_raw_features(net, q), bank_raw_features(net, r)));
        net.fit_whitening(&bank.index_select(0, &refs), m.as_ref().map(|(q, r)| (q, r)))?;
    }
    let bank = net.whiten_t(&bank);
    if state.epoch == 0 {
        // Prototypes from views of the carried map only: started from camera-date views, a
        // query of that date would find its date before its place.
        net.init_anchors(&bank.index_select(0, &refs), &targets.index_select(0, &refs), cfg.seed);
    }
    let fv = bank_features(net, &views_batch(&val.inputs, cfg.net.input)?);
    let fvs = bank_features(net, &views_batch(&val_same.inputs, cfg.net.input)?);
    let bank_seconds = t0.elapsed().as_secs_f64();
    let n = bank.size()[0];
    let b = cfg.batch as i64;
    let steps = n / b;
    for epoch in state.epoch + 1..=cfg.epochs {
        let t1 = std::time::Instant::now();
        let frac = (epoch - 1) as f64 / cfg.epochs.max(2) as f64;
        let lr = cfg.lr * (0.05 + 0.95 * 0.5 * (1.0 + (std::f64::consts::PI * frac).cos()));
        opt.set_lr(lr);
        progress.epoch_start(epoch, steps as usize);
        tch::manual_seed(pair_seed(cfg.seed, epoch as u64, 0) as i64);
        let perm = Tensor::randperm(n, (Kind::Int64, net.device()));
        let mut loss_sum = 0.0;
        for k in 0..steps {
            let idx = perm.narrow(0, k * b, b);
            let o = net.head_t(&bank.index_select(0, &idx), true);
            let l = loss(&o, &targets.index_select(0, &idx), cfg.loss);
            opt.backward_step_clip_norm(&l, cfg.clip_norm);
            let l = l.double_value(&[]);
            if !l.is_finite() {
                return Err(NnError::Diverged { epoch, batch: k as usize, loss: l });
            }
            loss_sum += l;
            progress.batch(k as usize, loss_sum / (k + 1) as f64);
        }
        let sc = score_features(net, &fv, val)?;
        let rec = RegressionEpoch {
            epoch,
            train_loss: loss_sum / steps as f64,
            lr,
            seconds: t1.elapsed().as_secs_f64() + if epoch == 1 { bank_seconds } else { 0.0 },
            val: RegressionMetrics::of(&sc, &net.roi),
            val_same_date: RegressionMetrics::of(&score_features(net, &fvs, val_same)?, &net.roi),
        };
        progress.regression_epoch_end(&rec);
        let mean = rec.val.mean_m;
        state.history.push(rec);
        state.epoch = epoch;
        if mean < state.best_mean_m {
            state.best_mean_m = mean;
            state.best_epoch = epoch;
            let cal = if cfg.loss == Loss::Nll {
                Some(fit_full_calibration(net, val, cfg.calibration)?)
            } else {
                None
            };
            net.save(out, cfg.loss, cal, serde_json::to_value(&state).expect("state serialises"))?;
        }
    }
    // The bank is not kept: a resumed frozen run renders it again (same seeds, same bank).
    net.save(ckpt, cfg.loss, None, serde_json::to_value(&state).expect("state serialises"))?;
    Ok(state)
}

/// The validation views a model was selected and calibrated on, rebuilt from its card (the
/// same region, camera, seeds and count as in training), or the same draws rendered with other
/// photometric `effects`.
pub fn validation_set(
    camera_map: &dyn MapSource,
    card: &RegressionCard,
    effects: Option<crate::nn::pairs::Effects>,
) -> Result<ViewSet, NnError> {
    validation_views(camera_map, card, effects, None)
}

/// [`validation_set`] with `n` views instead of the card's `val_views`: the same draws in
/// the same order, so the card's views are the first `val_views` of a larger set.
pub fn validation_views(
    camera_map: &dyn MapSource,
    card: &RegressionCard,
    effects: Option<crate::nn::pairs::Effects>,
    n: Option<usize>,
) -> Result<ViewSet, NnError> {
    let st: RegressionTrainState =
        serde_json::from_value(card.training.clone()).map_err(|e| NnError::BadConfig {
            field: "training",
            value: e.to_string(),
            reason: "the card holds no training record to rebuild the validation views from",
        })?;
    let c = &st.config;
    let regions = Regions::of(&card.roi, c.held_out, card.config.view_m);
    let camera = CameraSampling { effects: effects.unwrap_or(c.camera.effects), ..c.camera };
    ViewSet::sample_part(
        camera_map,
        &regions,
        Part::Validation,
        camera,
        &card.config,
        c.seed ^ VAL_SEED,
        n.unwrap_or(c.val_views),
    )
}

/// What the deployed stage ([`DeployedScale`]) is fitted for.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DeployedFit {
    /// The deployed camera's photometric effects (default clean: the simulated flights').
    pub effects: crate::nn::pairs::Effects,
    /// The fix source's σ limit, m (default 60, `fix::regression::RegressionFixConfig`'s).
    pub max_sigma_m: f64,
    /// The filter's position gate, σ (default 5, `pilotage_filters::Config`'s).
    pub gate_sigma: f64,
}

impl Default for DeployedFit {
    fn default() -> Self {
        Self { effects: crate::nn::pairs::Effects::Clean, max_sigma_m: 60.0, gate_sigma: 5.0 }
    }
}

/// Fits the deployed stage of a calibrated network on the validation places of its card,
/// rendered with the deployed camera's effects.
fn deployed_stage(
    net: &mut RegressionNet,
    card: &RegressionCard,
    camera_map: &dyn MapSource,
    d: DeployedFit,
) -> Result<DeployedScale, NnError> {
    let cal = card.calibration.ok_or(NnError::BadConfig {
        field: "calibration",
        value: "none".into(),
        reason: "the deployed stage scales the calibrated σ: calibrate first",
    })?;
    let val = validation_set(camera_map, card, Some(d.effects))?;
    net.set_logit_scale(cal.logit_scale, cal.soften_mean);
    let sc = score(net, &val);
    net.set_logit_scale(1.0, false);
    let sc = sc?;
    let major: Vec<f64> =
        sc.iter().map(|s| major_sigma(&s.prediction.covariance_ne(&net.roi, &cal))).collect();
    let d2: Vec<f64> = sc.iter().map(|s| s.d2_calibrated(&net.roi, &cal)).collect();
    fit_deployed_scale(&major, &d2, d.max_sigma_m, d.gate_sigma, d.effects)
        .ok_or(NnError::NothingToFit { views: major.len(), max_sigma_m: d.max_sigma_m })
}

/// Writes a card beside `path`'s weights, atomically.
fn write_card(path: &Path, card: &RegressionCard) -> Result<(), NnError> {
    let cp = path.with_extension("json");
    let tmp = path.with_extension("tmp.json");
    let text = serde_json::to_string_pretty(card).expect("a card serialises");
    std::fs::write(&tmp, text + "\n")
        .map_err(|e| NnError::File { path: tmp.clone(), reason: e.to_string() })?;
    std::fs::rename(&tmp, &cp).map_err(|e| NnError::File { path: cp, reason: e.to_string() })
}

/// Fits the deployed stage of the calibrated model at `path` and writes it into its card.
pub fn fit_deployed(
    path: &Path,
    camera_map: &dyn MapSource,
    d: DeployedFit,
) -> Result<DeployedScale, NnError> {
    let (mut net, mut card) = RegressionNet::load(path, Device::Cpu)?;
    let stage = deployed_stage(&mut net, &card, camera_map, d)?;
    card.deployed = Some(stage);
    write_card(path, &card)?;
    Ok(stage)
}

/// What [`recalibrate`] fitted, and the validation views' error under it (the point estimate
/// does not depend on the spread; it does on the mirror images' look).
#[derive(Debug, Clone, Copy)]
pub struct Recalibrated {
    pub calibration: Calibration,
    pub deployed: Option<DeployedScale>,
    pub validation_mean_m: f64,
    pub validation_median_m: f64,
}

/// How [`recalibrate`] changes the way a card reads camera frames before it refits (each
/// None: as the card says).
#[derive(Clone, Copy, Default)]
pub struct Reading<'a> {
    /// The side discs on or off ([`RegressionConfig::side_discs`]).
    pub side_discs: Option<bool>,
    /// The mirror images' weight, their prototypes fitted on this carried map.
    pub mirror: Option<(f64, &'a dyn MapSource)>,
    /// The quarter turns' weight, their prototypes fitted on this carried map.
    pub turns: Option<(f64, &'a dyn MapSource)>,
    /// The flat field on or off ([`RegressionConfig::flat_field`]).
    pub flat_field: Option<bool>,
    /// The sub-anchor refinement's scale on the logits ([`RegressionConfig::refine_scale`], 0 =
    /// none).
    pub refine_scale: Option<f64>,
    /// The refinement's radius, m ([`RegressionConfig::refine_radius_m`]).
    pub refine_radius_m: Option<f64>,
}

/// Refits the σ recalibration of the model at `path` on its validation views and writes it
/// into the card (the weights are not touched). With `deployed`, also fits the fix source's
/// second stage ([`DeployedScale`]) on the same validation places rendered with the deployed
/// camera's effects (else the card's stage is dropped: it was fitted over the old
/// calibration). `reading` first changes how the card reads frames: `side_discs` Some(b)
/// switches the card's side discs ([`RegressionConfig::side_discs`]) to b, `mirror` Some((w,
/// carried map)) fits the mirror prototypes at weight w, `flat_field` Some(b) switches the
/// card's flat field ([`RegressionConfig::flat_field`]), and `refine_scale` /
/// `refine_radius_m` set the sub-anchor refinement ([`RegressionConfig::refine_scale`], scale
/// 0 = none; each None keeps the card's). Returns the new calibration and the deployed stage.
pub fn recalibrate(
    path: &Path,
    camera_map: &dyn MapSource,
    mode: CalibrationMode,
    deployed: Option<DeployedFit>,
    reading: Reading<'_>,
) -> Result<Recalibrated, NnError> {
    let Reading { side_discs, mirror, turns, flat_field, refine_scale, refine_radius_m } = reading;
    let (mut net, mut card) = RegressionNet::load(path, Device::Cpu)?;
    if refine_scale.is_some() || refine_radius_m.is_some() {
        card.config.refine_scale = refine_scale.unwrap_or(card.config.refine_scale);
        card.config.refine_radius_m = refine_radius_m.unwrap_or(card.config.refine_radius_m);
        card.config.validate()?;
        net.config.refine_scale = card.config.refine_scale;
        net.config.refine_radius_m = card.config.refine_radius_m;
    }
    if let Some(b) = side_discs {
        card.config.side_discs = b;
        net.config.side_discs = b;
    }
    if let Some(b) = flat_field {
        card.config.flat_field = b;
        net.config.flat_field = b;
    }
    if let Some((w, map)) = mirror {
        net.fit_mirror_prototypes(map, w)?;
        card.config.mirror_weight = w;
    }
    if let Some((w, map)) = turns {
        net.fit_turn_prototypes(map, w)?;
        card.config.turn_weight = w;
    }
    if card.loss != Loss::Nll {
        return Err(NnError::File {
            path: path.with_extension("json"),
            reason: format!("trained with the {} loss: its σ outputs were never trained", card.loss.name()),
        });
    }
    let val = validation_set(camera_map, &card, None)?;
    // The validation views are described once, for the fit and for their errors.
    let input = head_input(&net, &val)?;
    let cal = fit_full_calibration_of(&mut net, &input, &val, mode)?;
    let mut errors: Vec<f64> = score_input(&net, &input, &val)?.iter().map(Scored::error).collect();
    errors.sort_by(f64::total_cmp);
    let validation_mean_m = errors.iter().sum::<f64>() / errors.len().max(1) as f64;
    let validation_median_m = errors.get(errors.len() / 2).copied().unwrap_or(f64::NAN);
    card.calibration = Some(cal);
    card.deployed = None;
    if let Some(d) = deployed {
        card.deployed = Some(deployed_stage(&mut net, &card, camera_map, d)?);
    }
    if mirror.is_some() || turns.is_some() {
        // The weights file gains (or renews) the looks' prototypes; the card follows it.
        net.save(path, card.loss, card.calibration, card.training.clone())?;
    }
    write_card(path, &card)?;
    Ok(Recalibrated { calibration: cal, deployed: card.deployed, validation_mean_m, validation_median_m })
}
