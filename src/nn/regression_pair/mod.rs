//! Two position regressors read as one (issue 7): each camera view is read by both heads, and
//! the fix is the prediction of the head whose calibrated covariance is the smaller (its
//! determinant: the ellipse of smaller area).
//!
//! Why two: the heads see different frames well. The shipped head reads the place descriptor
//! trained on the carried map's own brightness; the second reads a copy of that descriptor
//! fine-tuned with 40% of its camera views crushed towards black (`train retrieval
//! --dark-share 0.4`), the frames that the camera date's photometric mix sends to black and
//! that made most of the shipped head's gross errors (docs/regression.md). Neither head is
//! better on its own (test mean 14.5 m each), but each knows, by its σ, when it has recognised
//! the place: picking the sharper ellipse per view took the validation mean from 12.4 to
//! 10.7 m.
//!
//! A pick by the smaller σ is biased towards the member that is too sure of itself, so the
//! picked predictions are calibrated again, as a whole: each member's σ first goes through its
//! own card's calibration (its logit scale and σ map), and the pair's own [`Calibration`]
//! (temperature, exponent and quantile map, fitted on the picked validation predictions, logit
//! scale 1) maps those. The fix source's deployed stage ([`DeployedScale`]) is fitted on the
//! same places rendered like the deployed camera, as for one head.
//!
//! The pair is a JSON card (kind [`PAIR_KIND`]) naming its two members, each a complete
//! regression model (weights + card, each with its calibration), by file and fingerprint.

use super::NnError;
use super::regression::{
    Calibration, DeployedFit, DeployedScale, FrameTone, Loss, Prediction, RadialMap, RegressionCard,
    RegressionConfig, RegressionNet, Roi, Scored, ViewSet, coverage, fit_calibration_nll_at,
    fit_deployed_scale, frame_input, head_input, major_sigma, regression_discs, score_input,
    validation_views,
};
use crate::map::MapSource;
use std::path::{Path, PathBuf};

mod combine;
mod fit;

pub use combine::*;
pub use fit::*;

/// The `kind` of a pair's card.
pub const PAIR_KIND: &str = "pilotage.regression-pair";

/// How a pair reads its members' predictions as one: the card's settings that
/// [`fit_pair`] takes. The default is the shipped card's (`fixtures/models/regression-pair.json`,
/// docs/regression.md): 1200 validation draws, the members' disagreement added whole, both
/// members' average covariance, means fused within 40 m, the familiarity gain held at 0, and
/// the first member reading the frames through `lift:80`, the second as they are.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairOptions {
    /// Validation draws the calibration is fitted on (`None`: the first member's
    /// `val_views`).
    pub views: Option<usize>,
    /// [`PairCard::disagreement`].
    pub disagreement: f64,
    /// [`PairCard::fuse_within_m`].
    pub fuse_within_m: f64,
    /// The pair's calibration with its familiarity gain held at this value (`None`: fitted
    /// on the grid, 0–32). Fused means agree on some gross views; a gain fitted on them can
    /// shrink σ where the members agree, wrongly too (docs/log/regression.md).
    pub familiarity_gain: Option<f64>,
    /// [`PairCard::tone`].
    pub tone: [FrameTone; 2],
}

impl PairOptions {
    /// The shipped card's settings.
    pub const SHIPPED: Self = Self {
        views: Some(1200),
        disagreement: 1.0,
        fuse_within_m: 40.0,
        familiarity_gain: Some(0.0),
        tone: [FrameTone { lift_to: 80.0 }, FrameTone::IDENTITY],
    };
}

impl Default for PairOptions {
    fn default() -> Self {
        Self::SHIPPED
    }
}

/// The refusal of a fusion distance outside [0, 1000] m (NaN included), shared by the card's
/// load and [`fit_pair`].
fn check_fuse_within(m: f64) -> Result<(), String> {
    if m.is_finite() && (0.0..=1000.0).contains(&m) {
        Ok(())
    } else {
        Err(format!("fuse_within_m = {m}: must lie in [0, 1000] m"))
    }
}

/// The refusal of a disagreement share outside [0, 100] (NaN included), shared by the card's
/// load and [`fit_pair`].
fn check_disagreement(c: f64) -> Result<(), String> {
    if c.is_finite() && (0.0..=100.0).contains(&c) {
        Ok(())
    } else {
        Err(format!("disagreement = {c}: must lie in [0, 100]"))
    }
}

/// One member of a pair: a regression model's weights file, relative to the pair's card (or
/// absolute), and its FNV-1a 64 fingerprint, checked on load.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MemberRef {
    pub file: String,
    pub fingerprint: u64,
}

/// How often each member was picked, and the picked predictions' errors, on the views the
/// pair's calibration was fitted on.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PairFitRecord {
    pub views: usize,
    pub picked: [usize; 2],
    pub mean_m: f64,
    pub median_m: f64,
    /// Each member's own mean error on the same views, m.
    pub member_mean_m: [f64; 2],
}

/// The card of a pair.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PairCard {
    pub kind: String,
    /// [`super::CARD_FORMAT`], checked on load.
    pub format: u32,
    pub members: Vec<MemberRef>,
    /// The pair's calibration of the picked predictions' σ (each member's own calibration
    /// already applied); logit scale 1.
    pub calibration: Option<Calibration>,
    /// The fix source's deployed-camera stage over that calibration (null: none fitted).
    pub deployed: Option<DeployedScale>,
    /// How much of the members' disagreement joins their average covariance: Σ + c·ΔΔᵀ, Δ
    /// the difference of the two means ([`combined`]; 0: none).
    pub disagreement: f64,
    /// Where both members' means lie within this distance (m) of each other, the pair's mean
    /// is their precision-weighted mean ([`fused_mean`]) instead of the picked one; the
    /// covariance stays the one [`combined`] gives. 0: the picked mean always.
    pub fuse_within_m: f64,
    /// The tone curve each member reads the camera frames through, after the flat field
    /// ([`FrameTone`]; [`RegressionConfig::tone`], which the pair sets on each member when it
    /// loads them, in place of their own): a software exposure that lifts the shadows the
    /// camera date's exposure crushes. The pair's calibration and deployed stage are fitted
    /// on frames so read (docs/regression.md).
    pub tone: [FrameTone; 2],
    pub fit: Option<PairFitRecord>,
    /// How the pair was made (the command).
    pub command: String,
}

/// A member loaded: the network held at its calibration's logit scale (as a fix source
/// reads it), its card and that calibration.
pub struct Member {
    pub net: RegressionNet,
    pub card: RegressionCard,
    pub calibration: Calibration,
    pub path: PathBuf,
}

impl Member {
    /// Reads camera frames through `tone` ([`RegressionConfig::tone`]): the net's and the
    /// card's config both, so that the views sampled for the pair and its frames are read
    /// alike.
    fn set_tone(&mut self, tone: FrameTone) {
        self.net.config.tone = tone;
        self.card.config.tone = tone;
    }
}

/// The two members' readings of a set of views, and the pick.
#[derive(Debug, Clone)]
pub struct PairReading {
    /// Each member's raw predictions (logit scale 1, σ uncalibrated).
    pub raw: [Vec<Prediction>; 2],
    /// Each member's calibrated predictions: at its calibration's logit scale, its σ map
    /// folded into σ ([`calibrated_prediction`]).
    pub calibrated: [Vec<Prediction>; 2],
    /// The member picked for each view (0 or 1).
    pub picked: Vec<usize>,
    /// The card's [`PairCard::disagreement`].
    pub disagreement: f64,
    /// The card's [`PairCard::fuse_within_m`].
    pub fuse_within_m: f64,
    /// The area the predictions are normalised over.
    pub roi: Roi,
}

impl PairReading {
    /// The picked members' raw predictions.
    pub fn picked_raw(&self) -> Vec<Prediction> {
        self.picked.iter().enumerate().map(|(i, &m)| self.raw[m][i]).collect()
    }
    /// The picked members' calibrated predictions as the pair reads them ([`combined`]: the
    /// members' average covariance, their disagreement added; then [`fused_mean`] within the
    /// card's distance): what the pair's calibration reads.
    pub fn picked_calibrated(&self) -> Vec<Prediction> {
        self.picked
            .iter()
            .enumerate()
            .map(|(i, &m)| {
                let (a, b) = (&self.calibrated[m][i], &self.calibrated[1 - m][i]);
                fused_mean(&combined(a, b, self.disagreement), a, b, self.fuse_within_m, &self.roi)
            })
            .collect()
    }
    /// How many views each member was picked for.
    pub fn counts(&self) -> [usize; 2] {
        let one = self.picked.iter().filter(|&&m| m == 1).count();
        [self.picked.len() - one, one]
    }
}

/// The two regressors read as one.
pub struct RegressionPair {
    pub members: [Member; 2],
    pub card: PairCard,
    pub roi: Roi,
    /// FNV-1a 64 of the pair's card.
    pub fingerprint: u64,
}

fn file_err(path: &Path, reason: String) -> NnError {
    NnError::File { path: path.into(), reason }
}

/// Whether a model file's card (`path` with extension json) is a pair's.
pub fn is_pair(path: &Path) -> bool {
    let cp = path.with_extension("json");
    std::fs::read_to_string(cp)
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v.get("kind").and_then(|k| k.as_str()).map(|k| k == PAIR_KIND))
        .unwrap_or(false)
}

/// Loads one member for a pair, checking that it can be one: a calibrated NLL anchors head.
fn load_member(path: &Path, card_path: &Path, k: usize) -> Result<Member, NnError> {
    let (mut net, card) = RegressionNet::load(path, tch::Device::Cpu)
        .map_err(|e| file_err(card_path, format!("members[{k}]: {e}")))?;
    if card.loss != Loss::Nll {
        return Err(file_err(
            card_path,
            format!(
                "members[{k}] {}: trained with the {} loss, it has no σ to pick by",
                path.display(),
                card.loss.name()
            ),
        ));
    }
    let Some(calibration) = card.calibration else {
        return Err(file_err(
            card_path,
            format!("members[{k}] {}: its card holds no calibration: recalibrate it first", path.display()),
        ));
    };
    net.set_logit_scale(calibration.logit_scale);
    Ok(Member { net, card, calibration, path: path.into() })
}

/// The view settings both members must share, so that one set of views (and one frame's
/// discs) serves both.
fn same_views(a: &RegressionConfig, b: &RegressionConfig) -> Result<(), String> {
    let checks = [
        ("view geometry (input, base_channels, view_m)", a.view() == b.view()),
        ("side_discs", a.side_discs == b.side_discs),
        ("flat_field", a.flat_field == b.flat_field),
    ];
    match checks.iter().find(|c| !c.1) {
        Some((what, _)) => Err(format!("the members differ in {what}: one set of views cannot serve both")),
        None => Ok(()),
    }
}

/// The training fields that decide a card's validation and test views.
fn view_seeds(card: &RegressionCard) -> serde_json::Value {
    let c = card.training.get("config").cloned().unwrap_or_default();
    // The camera read as settings, so that a field added since (at its default) is no difference.
    let camera = c
        .get("camera")
        .and_then(|v| serde_json::from_value::<crate::nn::retrieval::CameraSampling>(v.clone()).ok())
        .and_then(|v| serde_json::to_value(v).ok());
    serde_json::json!([c.get("seed"), c.get("val_views"), c.get("held_out"), camera])
}

impl RegressionPair {
    /// Loads the pair whose card is `path` (`NAME.json`; any extension is read as the card
    /// beside it), checking its kind, its members' fingerprints and that they read the same
    /// views of the same area.
    pub fn load(path: &Path) -> Result<Self, NnError> {
        let cp = path.with_extension("json");
        let text = std::fs::read_to_string(&cp)
            .map_err(|e| file_err(&cp, format!("cannot read the pair's card ({e})")))?;
        let value: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| file_err(&cp, e.to_string()))?;
        super::check_card_header(&value, PAIR_KIND, "regression pair").map_err(|e| file_err(&cp, e))?;
        let card: PairCard = serde_json::from_value(value).map_err(|e| file_err(&cp, e.to_string()))?;
        check_disagreement(card.disagreement).map_err(|e| file_err(&cp, e))?;
        check_fuse_within(card.fuse_within_m).map_err(|e| file_err(&cp, e))?;
        for (k, t) in card.tone.iter().enumerate() {
            t.check().map_err(|(f, v, why)| file_err(&cp, format!("{f}[{k}] = {v}: {why}")))?;
        }
        if card.members.len() != 2 {
            return Err(file_err(&cp, format!("members: {} given, a pair has 2", card.members.len())));
        }
        if let Some(m) = card.calibration.and_then(|c| c.radial) {
            m.validate().map_err(|e| file_err(&cp, format!("calibration.radial: {e}")))?;
        }
        if let Some(c) = &card.calibration
            && c.logit_scale != 1.0
        {
            return Err(file_err(
                &cp,
                format!(
                    "calibration.logit_scale = {}: a pair's calibration reads its members' predictions as they are (1)",
                    c.logit_scale
                ),
            ));
        }
        let dir = cp.parent().unwrap_or(Path::new("."));
        let mut members = Vec::with_capacity(2);
        for (k, m) in card.members.iter().enumerate() {
            let mp = dir.join(&m.file);
            let fp = super::descriptor::file_fingerprint(&mp)
                .map_err(|e| file_err(&cp, format!("members[{k}]: {e}")))?;
            if fp != m.fingerprint {
                return Err(file_err(
                    &cp,
                    format!(
                        "members[{k}] {} has changed (fingerprint {fp:016x}, the pair was fitted on {:016x}): fit the pair again",
                        mp.display(),
                        m.fingerprint
                    ),
                ));
            }
            members.push(load_member(&mp, &cp, k)?);
        }
        let [mut a, mut b]: [Member; 2] =
            members.try_into().map_err(|_| file_err(&cp, "two members".into()))?;
        Self::check(&a, &b).map_err(|e| file_err(&cp, e))?;
        a.set_tone(card.tone[0]);
        b.set_tone(card.tone[1]);
        let roi = a.net.roi;
        let fingerprint = super::descriptor::fnv1a(text.as_bytes());
        Ok(Self { members: [a, b], card, roi, fingerprint })
    }

    fn check(a: &Member, b: &Member) -> Result<(), String> {
        if a.card.roi != b.card.roi {
            return Err("the members cover different areas (roi)".into());
        }
        same_views(&a.card.config, &b.card.config)?;
        if view_seeds(&a.card) != view_seeds(&b.card) {
            return Err("the members were trained with other seeds, validation views or cameras: their validation views differ".into());
        }
        Ok(())
    }

    /// The members' view settings (both share them): what a set of views for the pair is
    /// sampled with.
    pub fn config(&self) -> &RegressionConfig {
        &self.members[0].net.config
    }

    /// The first member's card: its training record names the validation and test views both
    /// members share.
    pub fn first_card(&self) -> &RegressionCard {
        &self.members[0].card
    }

    /// Both members' readings of a set of views (sampled with [`config`](Self::config), the
    /// first member's) and the pick. Each member describes the views once; its raw and
    /// calibrated readings differ in the logit scale only, which the head applies after what
    /// it reads. A second member whose tone differs from the first's reads the frames again
    /// through its own.
    pub fn read_set(&mut self, set: &ViewSet) -> Result<PairReading, NnError> {
        let roi = self.roi;
        let mut raw: [Vec<Prediction>; 2] = [Vec::new(), Vec::new()];
        let mut cal: [Vec<Prediction>; 2] = [Vec::new(), Vec::new()];
        let first_tone = self.members[0].net.config.tone;
        for (k, m) in self.members.iter_mut().enumerate() {
            let own =
                (k > 0 && m.net.config.tone != first_tone).then(|| set.read_as(&m.net.config)).transpose()?;
            let set = own.as_ref().unwrap_or(set);
            let input = head_input(&m.net, set)?;
            let c = m.calibration;
            m.net.set_logit_scale(1.0);
            let r = score_input(&m.net, &input, set);
            m.net.set_logit_scale(c.logit_scale);
            raw[k] = r?.into_iter().map(|s| s.prediction).collect();
            cal[k] = score_input(&m.net, &input, set)?
                .into_iter()
                .map(|s| calibrated_prediction(&s.prediction, &roi, &c))
                .collect();
        }
        let picked = cal[0].iter().zip(&cal[1]).map(|(a, b)| pick(a, b)).collect();
        Ok(PairReading {
            raw,
            calibrated: cal,
            picked,
            disagreement: self.card.disagreement,
            fuse_within_m: self.card.fuse_within_m,
            roi,
        })
    }

    /// One grey frame of `mpp` m/px whose image up points `heading` rad from north, read by
    /// both members: the pair's prediction ([`combined`] of the members' calibrated
    /// predictions, [`calibrated_prediction`]) and which member was picked.
    pub fn read_frame(
        &self,
        frame: &[u8],
        width: u32,
        height: u32,
        mpp: f64,
        heading: f64,
    ) -> Result<(Prediction, usize), NnError> {
        let mut out = [None, None];
        // Each member reads the frame through its own tone (once where both share it).
        let shared = self.members[0].net.config.tone == self.members[1].net.config.tone;
        if self.members[0].net.uses_side_discs() {
            let mut discs = None;
            for (k, m) in self.members.iter().enumerate() {
                if discs.is_none() || !shared {
                    discs = Some(regression_discs(&m.net.config, frame, width, height, mpp, heading)?);
                }
                let d = discs.as_ref().expect("read above");
                out[k] = Some(m.net.predict_discs(std::slice::from_ref(d))?[0]);
            }
        } else {
            let mut input = None;
            for (k, m) in self.members.iter().enumerate() {
                if input.is_none() || !shared {
                    input = Some(frame_input(&m.net.config, frame, width, height, mpp, heading)?);
                }
                let x = input.as_ref().expect("read above");
                out[k] = Some(m.net.predict(std::slice::from_ref(x))?[0]);
            }
        }
        let [a, b] = [0, 1].map(|k| {
            calibrated_prediction(
                &out[k].expect("both members read"),
                &self.roi,
                &self.members[k].calibration,
            )
        });
        let k = pick(&a, &b);
        let (p, o) = if k == 0 { (&a, &b) } else { (&b, &a) };
        let q = combined(p, o, self.card.disagreement);
        Ok((fused_mean(&q, p, o, self.card.fuse_within_m, &self.roi), k))
    }
}
