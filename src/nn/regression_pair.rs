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
    Calibration, DeployedFit, DeployedScale, FrameTone, Head, Loss, Prediction, RadialMap, RegressionCard,
    RegressionConfig, RegressionNet, Roi, Scored, ViewSet, coverage, fit_calibration_nll_at,
    fit_deployed_scale, frame_input, head_input, major_sigma, regression_discs, score_input,
    validation_views,
};
use crate::map::MapSource;
use std::path::{Path, PathBuf};

/// The `kind` of a pair's card.
pub const PAIR_KIND: &str = "pilotage.regression-pair";

/// Which covariance goes with the picked mean.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PairCovariance {
    /// The picked member's own (calibrated) covariance.
    #[default]
    Picked,
    /// The average of both members' calibrated covariances ([`mean_covariance`]): the
    /// sharper member picks the mean, but not alone how sure the fix is.
    Mean,
}

impl std::str::FromStr for PairCovariance {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "picked" => Ok(Self::Picked),
            "mean" => Ok(Self::Mean),
            _ => Err(format!("{s:?}: not one of picked, mean")),
        }
    }
}

/// How a pair reads its members' predictions as one: the card's settings that
/// [`fit_pair`] takes.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PairOptions {
    /// Validation draws the calibration is fitted on (`None`: the first member's
    /// `val_views`).
    pub views: Option<usize>,
    /// [`PairCard::disagreement`].
    pub disagreement: f64,
    /// [`PairCard::covariance`].
    pub covariance: PairCovariance,
    /// [`PairCard::fuse_within_m`].
    pub fuse_within_m: f64,
    /// The pair's calibration with its familiarity gain held at this value (`None`: fitted
    /// on the grid, 0–32). Fused means agree on some gross views; a gain fitted on them can
    /// shrink σ where the members agree, wrongly too (docs/regression.md, 2026-12-21).
    pub familiarity_gain: Option<f64>,
    /// [`PairCard::tone`] (the default: both members read the frame as it is).
    pub tone: [FrameTone; 2],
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
    pub members: Vec<MemberRef>,
    /// The pair's calibration of the picked predictions' σ (each member's own calibration
    /// already applied); logit scale 1.
    pub calibration: Option<Calibration>,
    /// The fix source's deployed-camera stage over that calibration.
    #[serde(default)]
    pub deployed: Option<DeployedScale>,
    /// How much of the members' disagreement joins the picked covariance: Σ + c·ΔΔᵀ, Δ the
    /// difference of the two means ([`with_disagreement`]; 0, the default, none).
    #[serde(default)]
    pub disagreement: f64,
    /// The covariance that goes with the picked mean (`picked`, the default, or `mean`).
    #[serde(default)]
    pub covariance: PairCovariance,
    /// Where both members' means lie within this distance (m) of each other, the pair's mean
    /// is their precision-weighted mean ([`fused_mean`]) instead of the picked one; the
    /// covariance stays the one `covariance` and `disagreement` give. 0, the default: the
    /// picked mean always.
    #[serde(default)]
    pub fuse_within_m: f64,
    /// The tone curve each member reads the camera frames through, after the flat field
    /// ([`FrameTone`]; [`RegressionConfig::tone`], which the pair sets on each member when it
    /// loads them, in place of their own): a software exposure that lifts the shadows the
    /// camera date's exposure crushes. The identity, the default and what a card written
    /// before the option holds: the frames as they are. The pair's calibration and deployed
    /// stage are fitted on frames so read (docs/regression.md, "Reading the frame's
    /// exposure").
    #[serde(default)]
    pub tone: [FrameTone; 2],
    #[serde(default)]
    pub fit: Option<PairFitRecord>,
    /// How the pair was made (the command).
    #[serde(default)]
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
    /// The card's [`PairCard::covariance`].
    pub covariance: PairCovariance,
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
    /// card's covariance, the members' disagreement added; then [`fused_mean`] within the
    /// card's distance): what the pair's calibration reads.
    pub fn picked_calibrated(&self) -> Vec<Prediction> {
        self.picked
            .iter()
            .enumerate()
            .map(|(i, &m)| {
                let (a, b) = (&self.calibrated[m][i], &self.calibrated[1 - m][i]);
                fused_mean(
                    &combined(a, b, self.covariance, self.disagreement),
                    a,
                    b,
                    self.fuse_within_m,
                    &self.roi,
                )
            })
            .collect()
    }
    /// How many views each member was picked for.
    pub fn counts(&self) -> [usize; 2] {
        let one = self.picked.iter().filter(|&&m| m == 1).count();
        [self.picked.len() - one, one]
    }
}

/// A prediction with `cal`'s σ map folded into its σ (in ROI units): its covariance under
/// [`Calibration::IDENTITY`] is the calibrated covariance of `p`.
pub fn calibrated_prediction(p: &Prediction, roi: &Roi, cal: &Calibration) -> Prediction {
    Prediction {
        sigma_x: cal.sigma(p.sigma_x * roi.width_m, p.familiarity) / roi.width_m,
        sigma_y: cal.sigma(p.sigma_y * roi.height_m, p.familiarity) / roi.height_m,
        ..*p
    }
}

/// `picked` with `c` times the outer product of its mean's difference from `other`'s added to
/// its covariance (ROI units): where the members agree the picked ellipse stays, where they
/// disagree it grows along the line between them, so a view one member places confidently
/// and wrongly is not fused as sure. `c` = 0 leaves `picked` as it is.
pub fn with_disagreement(picked: &Prediction, other: &Prediction, c: f64) -> Prediction {
    let (dx, dy) = (picked.x - other.x, picked.y - other.y);
    if c == 0.0 || !(dx.is_finite() && dy.is_finite()) {
        return *picked;
    }
    let [vx, xy, vy] = roi_covariance(picked);
    with_roi_covariance(picked, [vx + c * dx * dx, xy + c * dx * dy, vy + c * dy * dy])
}

/// A prediction's covariance in ROI units: [σx², ρσxσy, σy²].
fn roi_covariance(q: &Prediction) -> [f64; 3] {
    [q.sigma_x * q.sigma_x, q.rho * q.sigma_x * q.sigma_y, q.sigma_y * q.sigma_y]
}

/// `q` with the covariance [σx², cov, σy²] (ROI units), its mean and familiarity kept. The
/// correlation is below 1 in magnitude by Cauchy–Schwarz for a positive-definite covariance;
/// it is held off ±1 so that a degenerate input stays invertible.
fn with_roi_covariance(q: &Prediction, [vx, xy, vy]: [f64; 3]) -> Prediction {
    let (nx, ny) = (vx.sqrt(), vy.sqrt());
    let rho = (xy / (nx * ny)).clamp(-0.999, 0.999);
    Prediction { sigma_x: nx, sigma_y: ny, rho, ..*q }
}

/// `picked` with the average of its covariance and `other`'s (ROI units), its mean and
/// familiarity kept. An `other` without a finite covariance leaves `picked` as it is.
pub fn mean_covariance(picked: &Prediction, other: &Prediction) -> Prediction {
    let (p, o) = (roi_covariance(picked), roi_covariance(other));
    if !o.iter().all(|v| v.is_finite()) {
        return *picked;
    }
    with_roi_covariance(picked, [0, 1, 2].map(|k| 0.5 * (p[k] + o[k])))
}

/// The pair's prediction from the picked member's and the other's calibrated predictions:
/// the picked mean, the covariance `covariance` names, `c` times the members'
/// disagreement added ([`with_disagreement`]).
pub fn combined(picked: &Prediction, other: &Prediction, covariance: PairCovariance, c: f64) -> Prediction {
    let base = match covariance {
        PairCovariance::Picked => *picked,
        PairCovariance::Mean => mean_covariance(picked, other),
    };
    with_disagreement(&base, other, c)
}

/// `q` with its mean replaced by the precision-weighted mean of `a`'s and `b`'s (each
/// member's calibrated prediction; their covariances' inverses weigh them) where the two
/// means lie within `within_m` metres of each other over `roi`: where the members agree on
/// the place, each refines the other's estimate of where in it. Elsewhere, or where either
/// covariance is not positive definite and finite, or `within_m` is 0, `q` as it is. The
/// weighted mean is the same in ROI units as in metres (it is equivariant under a scaling
/// of the axes).
pub fn fused_mean(q: &Prediction, a: &Prediction, b: &Prediction, within_m: f64, roi: &Roi) -> Prediction {
    let apart = ((a.x - b.x) * roi.width_m).hypot((a.y - b.y) * roi.height_m);
    if !(within_m > 0.0 && apart < within_m) {
        return *q;
    }
    // Each covariance's inverse, [vy, −xy; −xy, vx] over its determinant, as [xx, xy, yy].
    let inverse = |p: &Prediction| {
        let [vx, xy, vy] = roi_covariance(p);
        let det = vx * vy - xy * xy;
        (det > 0.0 && det.is_finite()).then(|| [vy / det, -xy / det, vx / det])
    };
    let (Some(ia), Some(ib)) = (inverse(a), inverse(b)) else { return *q };
    let [px, pxy, py] = [0, 1, 2].map(|k| ia[k] + ib[k]);
    let rx = ia[0] * a.x + ia[1] * a.y + ib[0] * b.x + ib[1] * b.y;
    let ry = ia[1] * a.x + ia[2] * a.y + ib[1] * b.x + ib[2] * b.y;
    let det = px * py - pxy * pxy;
    let (x, y) = ((py * rx - pxy * ry) / det, (px * ry - pxy * rx) / det);
    if !(x.is_finite() && y.is_finite()) {
        return *q;
    }
    Prediction { x, y, ..*q }
}

/// The area of a prediction's 1σ ellipse over π, in ROI units² (its covariance determinant's
/// square root): the pick's criterion.
pub fn ellipse_size(p: &Prediction) -> f64 {
    p.sigma_x * p.sigma_y * (1.0 - p.rho * p.rho).max(0.0).sqrt()
}

/// The member of the smaller ellipse (the first on a tie; a NaN size loses).
pub fn pick(a: &Prediction, b: &Prediction) -> usize {
    let (sa, sb) = (ellipse_size(a), ellipse_size(b));
    match (sa.is_nan(), sb.is_nan()) {
        (true, false) => 1,
        (false, false) if sb < sa => 1,
        _ => 0,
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
    net.set_logit_scale(calibration.logit_scale, calibration.soften_mean);
    Ok(Member { net, card, calibration, path: path.into() })
}

/// The view settings both members must share, so that one set of views (and one frame's
/// discs) serves both.
fn same_views(a: &RegressionConfig, b: &RegressionConfig) -> Result<(), String> {
    let checks = [
        ("view geometry (input, base_channels, view_m)", a.view() == b.view()),
        ("side_discs", a.side_discs == b.side_discs),
        ("flat_field", a.flat_field == b.flat_field),
        ("head", a.head == b.head),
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
        let kind = value.get("kind").and_then(|k| k.as_str()).unwrap_or("(none)");
        if kind != PAIR_KIND {
            return Err(file_err(&cp, format!("kind is {kind:?}, not a regression pair ({PAIR_KIND:?})")));
        }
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
            && (c.logit_scale != 1.0 || c.soften_mean)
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
        if a.card.config.head != Head::Anchors {
            return Err(format!("the members' head is {:?}: a pair reads anchors heads", a.card.config.head));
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
            m.net.set_logit_scale(1.0, false);
            let r = score_input(&m.net, &input, set);
            m.net.set_logit_scale(c.logit_scale, c.soften_mean);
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
            covariance: self.card.covariance,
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
        let (cov, c) = (self.card.covariance, self.card.disagreement);
        let (p, o) = if k == 0 { (&a, &b) } else { (&b, &a) };
        Ok((fused_mean(&combined(p, o, cov, c), p, o, self.card.fuse_within_m, &self.roi), k))
    }
}

/// Scored picked predictions of `set`'s views.
pub fn scored(roi: &Roi, preds: &[Prediction], set: &ViewSet) -> Vec<Scored> {
    preds.iter().zip(&set.views).map(|(p, v)| Scored::at(roi, *p, v.position)).collect()
}

fn mean_median(e: &mut [f64]) -> (f64, f64) {
    e.sort_by(f64::total_cmp);
    (e.iter().sum::<f64>() / e.len().max(1) as f64, e.get(e.len() / 2).copied().unwrap_or(f64::NAN))
}

/// Makes the pair of the models at `first` and `second` and writes its card at `out`
/// (`NAME.json`, beside or above the members): the pair's calibration fitted on the first
/// member's validation views (both members' own, checked), least NLL σ map then a quantile
/// map ([`RadialMap`]), then with `deployed` the fix source's stage on the same places
/// rendered like the deployed camera. `options` give the card's disagreement and
/// covariance, and with `views` the number of validation draws the fit reads instead of the
/// card's `val_views` (the same draws extended: the views stay out of both members'
/// training and test areas). `command` is recorded.
pub fn fit_pair(
    first: &Path,
    second: &Path,
    out: &Path,
    camera_map: &dyn MapSource,
    deployed: Option<DeployedFit>,
    options: PairOptions,
    command: &str,
) -> Result<PairCard, NnError> {
    let PairOptions { views, disagreement, covariance, fuse_within_m, familiarity_gain, tone } = options;
    for t in &tone {
        t.check().map_err(|(field, v, reason)| NnError::BadConfig { field, value: v.to_string(), reason })?;
    }
    if let Some(g) = familiarity_gain.filter(|g| !(g.is_finite() && (0.0..=32.0).contains(g))) {
        return Err(NnError::BadConfig {
            field: "familiarity_gain",
            value: g.to_string(),
            reason: "the calibration's familiarity gain lies in [0, 32]",
        });
    }
    if check_disagreement(disagreement).is_err() {
        return Err(NnError::BadConfig {
            field: "disagreement",
            value: disagreement.to_string(),
            reason: "the share of the members' disagreement added to the picked covariance lies in [0, 100]",
        });
    }
    if check_fuse_within(fuse_within_m).is_err() {
        return Err(NnError::BadConfig {
            field: "fuse_within_m",
            value: fuse_within_m.to_string(),
            reason: "the distance within which the members' means are fused lies in [0, 1000] m",
        });
    }
    if out.extension().and_then(|e| e.to_str()) != Some("json") {
        return Err(file_err(out, "a pair's card ends in .json".into()));
    }
    if let Some(n) = views.filter(|&n| !(20..=20_000).contains(&n)) {
        return Err(NnError::BadConfig {
            field: "views",
            value: n.to_string(),
            reason: "a pair's calibration is fitted on 20 to 20000 validation views",
        });
    }
    let mut a = load_member(first, out, 0)?;
    let mut b = load_member(second, out, 1)?;
    RegressionPair::check(&a, &b).map_err(|e| file_err(out, e))?;
    a.set_tone(tone[0]);
    b.set_tone(tone[1]);
    let refs = [first, second].map(|p| -> Result<MemberRef, NnError> {
        Ok(MemberRef { file: relative_to(p, out), fingerprint: super::descriptor::file_fingerprint(p)? })
    });
    let [ra, rb] = refs;
    let roi = a.net.roi;
    let val = validation_views(camera_map, &a.card, None, views)?;
    let mut pair = RegressionPair {
        members: [a, b],
        card: PairCard {
            kind: PAIR_KIND.into(),
            members: vec![ra?, rb?],
            calibration: None,
            deployed: None,
            disagreement,
            covariance,
            fuse_within_m,
            tone,
            fit: None,
            command: command.into(),
        },
        roi,
        fingerprint: 0,
    };
    let reading = pair.read_set(&val)?;
    let sc = scored(&roi, &reading.picked_calibrated(), &val);
    let member_mean_m = [0, 1].map(|k| {
        let mut e: Vec<f64> = scored(&roi, &reading.calibrated[k], &val).iter().map(Scored::error).collect();
        mean_median(&mut e).0
    });
    let mut e: Vec<f64> = sc.iter().map(Scored::error).collect();
    let (mean_m, median_m) = mean_median(&mut e);
    let mut cal = fit_calibration_nll_at(&sc, &roi, familiarity_gain);
    let d2: Vec<f64> = sc.iter().map(|s| s.d2_calibrated(&roi, &cal)).collect();
    let map = RadialMap::fit(&d2).ok_or_else(|| NnError::BadConfig {
        field: "val_views",
        value: d2.len().to_string(),
        reason: "a quantile recalibration needs at least 20 validation views with a finite distance",
    })?;
    cal.radial = Some(map);
    let after: Vec<f64> = d2.iter().map(|&d| cal.radial_d2(d)).collect();
    cal.coverage_after = coverage(&after, 1.0);
    pair.card.calibration = Some(cal);
    pair.card.fit =
        Some(PairFitRecord { views: sc.len(), picked: reading.counts(), mean_m, median_m, member_mean_m });
    if let Some(d) = deployed {
        let dv = validation_views(camera_map, &pair.members[0].card, Some(d.effects), views)?;
        let r = pair.read_set(&dv)?;
        let sc = scored(&roi, &r.picked_calibrated(), &dv);
        let major: Vec<f64> =
            sc.iter().map(|s| major_sigma(&s.prediction.covariance_ne(&roi, &cal))).collect();
        let d2: Vec<f64> = sc.iter().map(|s| s.d2_calibrated(&roi, &cal)).collect();
        pair.card.deployed = Some(
            fit_deployed_scale(&major, &d2, d.max_sigma_m, d.gate_sigma, d.effects)
                .ok_or(NnError::NothingToFit { views: major.len(), max_sigma_m: d.max_sigma_m })?,
        );
    }
    let tmp = out.with_extension("tmp.json");
    let text = serde_json::to_string_pretty(&pair.card).expect("a card serialises");
    std::fs::write(&tmp, text + "\n").map_err(|e| file_err(&tmp, e.to_string()))?;
    std::fs::rename(&tmp, out).map_err(|e| file_err(out, e.to_string()))?;
    Ok(pair.card)
}

/// `target` relative to the folder of `card` when it lies under it, else as given (absolute
/// when it can be made so).
fn relative_to(target: &Path, card: &Path) -> String {
    let t = std::fs::canonicalize(target).ok();
    let dir = card.parent().map(|d| if d.as_os_str().is_empty() { Path::new(".") } else { d });
    let d = dir.and_then(|d| std::fs::canonicalize(d).ok());
    match (t, d) {
        (Some(t), Some(d)) => match t.strip_prefix(&d) {
            Ok(rel) => rel.display().to_string(),
            Err(_) => t.display().to_string(),
        },
        _ => target.display().to_string(),
    }
}
