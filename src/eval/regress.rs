//! `pilotage eval regress`: direct regression fixes of test camera views (the camera date, the
//! held-out east, see below), error
//! statistics in metres and as fractions of the footprint and of the area, the 1σ/2σ/3σ
//! coverage before and after calibration, a reliability curve, the fix source's rejections
//! and latency, and the same figures for other models (the loss comparison).
//!
//! Protocol: the network is trained on views of the carried map (one date) over the whole
//! area; its σ recalibration is fitted on camera-date views of one colour of a 100 m
//! checkerboard over the held-out east (where the frozen descriptor backbone never saw the
//! camera date either); the test views are camera-date views of the other colour, from their
//! own seed space.

pub use super::correlation::{ErrorCorrelation, error_correlation};
use crate::fix::regression::{Regression, RegressionFixConfig, RegressionRejection};
use crate::map::{GeoBounds, MapSource};
use crate::nn::NnError;
use crate::nn::regression::{
    Calibration, DeployedScale, NOMINAL_COVERAGE, Part, Regions, RegressionCard, RegressionNet, Scored,
    ViewSet, coverage, head_input, score_input,
};
use crate::nn::retrieval::CameraSampling;

/// The seed space of the test views.
pub const TEST_SEED: u64 = 0x7E57_0F1C;

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RegressEvalConfig {
    pub views: usize,
    pub seed: u64,
    /// The test camera (default: the model's validation camera, from its card), and other
    /// photometric effects for it (default: its own; `Clean` stands for a camera like the
    /// simulated flights').
    pub camera: Option<CameraSampling>,
    pub effects: Option<crate::nn::pairs::Effects>,
    pub fix: RegressionFixConfig,
}

impl Default for RegressEvalConfig {
    fn default() -> Self {
        Self { views: 500, seed: 11, camera: None, effects: None, fix: RegressionFixConfig::default() }
    }
}

/// How many test views [`evaluate_model`] runs through the fix source end to end
/// ([`Regression::locate`]: its latency, and its agreement with the evaluation's predictions);
/// the others are judged from those predictions by the source's own rule.
pub const FIX_TIMED_VIEWS: usize = 50;

/// Errors in metres and as fractions.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RegressErrors {
    pub mean_m: f64,
    pub median_m: f64,
    pub p95_m: f64,
    /// Mean error over the camera footprint's width (each view's own).
    pub mean_of_footprint: f64,
    /// Mean error over the view disc's diameter.
    pub mean_of_view: f64,
    /// Mean error over the area's larger side (the paper's normalised error).
    pub mean_of_roi: f64,
}

/// One model's row.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ModelReport {
    pub model: String,
    pub loss: String,
    pub head: String,
    /// Training: epochs, views per epoch and seconds, from the card.
    pub epochs: usize,
    pub train_seconds: f64,
    /// Errors of the network as trained (logit scale 1), and of the calibrated predictions
    /// (what the fix source returns; the logit scale moves the mean).
    pub errors: RegressErrors,
    pub errors_calibrated: Option<RegressErrors>,
    /// Coverage of the 1σ/2σ/3σ ellipses, raw and with the card's temperature.
    pub coverage_raw: [f64; 3],
    pub coverage_calibrated: Option<[f64; 3]>,
    /// The card's σ recalibration (temperature, exponent).
    pub calibration: Option<Calibration>,
    /// Mean NLL per view (m, with ln 2π), raw and calibrated.
    pub nll_raw: f64,
    pub nll_calibrated: Option<f64>,
    /// The card's deployed-camera stage, and the factor on σ the fix source used.
    pub deployed: Option<DeployedScale>,
    pub fix_sigma_scale: f64,
    /// The fix source: share returned as fixes, their errors, rejections by kind.
    pub accepted: f64,
    pub accepted_errors: Option<RegressErrors>,
    pub accepted_coverage: Option<[f64; 3]>,
    /// Mean squared Mahalanobis distance of the returned fixes under the covariance the source
    /// gives them: those inside the filter's default position gate (what its NIS test would
    /// average), how many fall outside it, and the mean over all of them.
    pub accepted_mean_d2_gated: Option<f64>,
    pub accepted_outside_gate: usize,
    pub accepted_mean_d2: Option<f64>,
    pub rejected_too_uncertain: usize,
    pub rejected_outside: usize,
    /// Whole fix (north-up view + network, one thread), mean over the first
    /// [`FIX_TIMED_VIEWS`] test views, ms.
    pub latency_ms: f64,
    /// On those views, the largest difference between the fix source's own prediction (the
    /// frame read by [`Regression::locate`]) and the evaluation's (the set's discs), in the
    /// mean (normalised ROI units) or in a σ (relative): the returned share and errors above
    /// judge the evaluation's predictions by the source's own rule ([`Regression::judge`]).
    pub fix_agreement: f64,
    /// Reliability: (nominal p, observed share) raw and calibrated, p = 0.05 … 0.99.
    pub reliability_raw: Vec<(f64, f64)>,
    pub reliability_calibrated: Option<Vec<(f64, f64)>>,
    /// How the errors of the fixes a filter would fuse (returned, inside its gate) are shared
    /// between views by their separation, and the fix offset's settings that model it
    /// ([`error_correlation`]; NLL heads).
    pub error_correlation: Option<ErrorCorrelation>,
    /// Of a pair ([`crate::nn::regression_pair`]): how many views each member was picked
    /// for, and each member's own calibrated mean error on them, m.
    pub picked: Option<[usize; 2]>,
    pub member_mean_m: Option<[f64; 2]>,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RegressReport {
    pub camera_map: String,
    /// Which views were scored: `test` (the protocol's) or `validation` (the model's own
    /// selection and calibration views, for fitting what goes into a configuration).
    pub part: String,
    pub views: usize,
    /// The test views' seed (with `part` validation, the views are the card's own seeds').
    pub seed: u64,
    pub test_region: GeoBounds,
    pub roi_width_m: f64,
    pub roi_height_m: f64,
    pub view_m: f64,
    pub mean_footprint_m: f64,
    pub models: Vec<ModelReport>,
}

/// Nominal probabilities of the reliability curve.
pub fn reliability_levels() -> Vec<f64> {
    let mut v: Vec<f64> = (1..=19).map(|i| i as f64 * 0.05).collect();
    v.push(0.99);
    v
}

/// (p, share of d²/T² ≤ −2 ln(1 − p)) for the χ²₂ quantile of each level.
pub fn reliability(d2: &[f64], temperature: f64) -> Vec<(f64, f64)> {
    let n = d2.len().max(1) as f64;
    let t2 = temperature * temperature;
    reliability_levels()
        .into_iter()
        .map(|p| {
            let q = -2.0 * (1.0 - p).ln();
            (p, d2.iter().filter(|&&d| d / t2 <= q).count() as f64 / n)
        })
        .collect()
}

fn errors_of(scored: &[&Scored], footprints: &[f64], view_m: f64, extent_m: f64) -> RegressErrors {
    let e: Vec<f64> = scored.iter().map(|s| s.error()).collect();
    let n = e.len().max(1) as f64;
    let mean = e.iter().sum::<f64>() / n;
    RegressErrors {
        mean_m: mean,
        median_m: crate::stats::nearest_rank(&e, 0.5),
        p95_m: crate::stats::nearest_rank(&e, 0.95),
        mean_of_footprint: e.iter().zip(footprints).map(|(e, f)| e / f).sum::<f64>() / n,
        mean_of_view: mean / view_m,
        mean_of_roi: mean / extent_m,
    }
}

fn nll_of(scored: &[Scored], roi: &crate::nn::regression::Roi, cal: &Calibration) -> f64 {
    let n = scored.len().max(1) as f64;
    scored
        .iter()
        .map(|s| {
            let c = s.prediction.covariance_ne(roi, cal);
            (2.0 * std::f64::consts::PI).ln()
                + 0.5 * c.determinant().max(1e-300).ln()
                + 0.5 * s.d2_calibrated(roi, cal)
        })
        .sum::<f64>()
        / n
}

/// The test views for a model (its ROI, held-out split and view).
pub fn test_set(
    camera_map: &dyn MapSource,
    card: &RegressionCard,
    cfg: &RegressEvalConfig,
) -> Result<ViewSet, NnError> {
    let train = card.training_state()?;
    let held_out = train.config.held_out;
    let mut camera = cfg.camera.unwrap_or(train.config.camera);
    if let Some(e) = cfg.effects {
        camera.effects = e;
    }
    let regions = Regions::of(&card.roi, held_out, card.config.view_m);
    ViewSet::sample_part(
        camera_map,
        &regions,
        Part::Test,
        camera,
        &card.config,
        cfg.seed ^ TEST_SEED,
        cfg.views,
    )
}

/// Scores one model on a test set.
pub fn evaluate_model(
    name: &str,
    net: RegressionNet,
    card: RegressionCard,
    set: &ViewSet,
    cfg: &RegressEvalConfig,
) -> Result<ModelReport, crate::fix::FixError> {
    let mut net = net;
    // The views are described once: the raw and the calibrated readings differ in the logit
    // scale only, which the head applies after what it reads.
    let input = head_input(&net, set)?;
    let scored = score_input(&net, &input, set)?;
    let roi = net.roi;
    let view_m = net.config.view_m;
    let footprints: Vec<f64> = set.views.iter().map(|v| v.mpp * v.width as f64).collect();
    let cal: Option<Calibration> = card.calibration;
    // The calibrated predictions: the logit scale changes the posterior, hence the mean too.
    let scored_cal: Option<Vec<Scored>> = match cal {
        Some(c) => {
            net.set_logit_scale(c.logit_scale);
            let sc = score_input(&net, &input, set)?;
            net.set_logit_scale(1.0);
            Some(sc)
        }
        None => None,
    };
    let errors_calibrated = scored_cal
        .as_ref()
        .map(|sc| errors_of(&sc.iter().collect::<Vec<_>>(), &footprints, view_m, roi.extent_m()));
    let (epochs, train_seconds) = trained(&card)?;
    let meta = Meta {
        loss: card.loss.name().to_string(),
        head: "anchors".into(),
        epochs,
        train_seconds,
        has_sigma: card.loss == crate::nn::regression::Loss::Nll,
        calibration: cal,
        deployed: card.deployed,
        roi,
        view_m,
    };
    // The fix source on the same views (calibrated when the card has it), timed per view.
    let fixcfg = RegressionFixConfig { calibrated: cal.is_some(), ..cfg.fix };
    let source = Regression::new(net, card, fixcfg)?;
    let mut r = report(name, meta, &source, set, &scored, scored_cal.as_deref())?;
    r.errors_calibrated = errors_calibrated;
    Ok(r)
}

/// Epochs and training seconds from a card's record.
fn trained(card: &RegressionCard) -> Result<(usize, f64), NnError> {
    let s = card.training_state()?;
    Ok((s.epoch, s.history.iter().map(|h| h.seconds).sum()))
}

/// What a report says of a model besides its predictions.
struct Meta {
    loss: String,
    head: String,
    epochs: usize,
    train_seconds: f64,
    has_sigma: bool,
    calibration: Option<Calibration>,
    deployed: Option<DeployedScale>,
    roi: crate::nn::regression::Roi,
    view_m: f64,
}

/// Scores a pair ([`crate::nn::regression_pair`]) on a test set sampled for its first member:
/// raw, the picked members' predictions as trained; calibrated, each member's calibration and
/// then the pair's.
pub fn evaluate_pair(
    name: &str,
    mut pair: crate::nn::regression_pair::RegressionPair,
    set: &ViewSet,
    cfg: &RegressEvalConfig,
) -> Result<ModelReport, crate::fix::FixError> {
    use crate::nn::regression_pair::scored as scored_of;
    let reading = pair.read_set(set)?;
    let roi = pair.roi;
    let view_m = pair.config().view_m;
    let scored = scored_of(&roi, &reading.picked_raw(), set);
    let scored_cal = scored_of(&roi, &reading.picked_calibrated(), set);
    let footprints: Vec<f64> = set.views.iter().map(|v| v.mpp * v.width as f64).collect();
    let member_mean_m = [0, 1].map(|k| {
        let sc = scored_of(&roi, &reading.calibrated[k], set);
        sc.iter().map(Scored::error).sum::<f64>() / sc.len().max(1) as f64
    });
    let (e0, t0) = trained(&pair.members[0].card)?;
    let (_, t1) = trained(&pair.members[1].card)?;
    let cal = pair.card.calibration;
    let meta = Meta {
        loss: "nll".into(),
        head: "pair of anchors heads".into(),
        epochs: e0,
        train_seconds: t0 + t1,
        has_sigma: true,
        calibration: cal,
        deployed: pair.card.deployed,
        roi,
        view_m,
    };
    let fixcfg = RegressionFixConfig { calibrated: cal.is_some(), ..cfg.fix };
    let source = Regression::from_pair(pair, fixcfg)?;
    let mut r = report(name, meta, &source, set, &scored, cal.is_some().then_some(&scored_cal[..]))?;
    r.errors_calibrated =
        Some(errors_of(&scored_cal.iter().collect::<Vec<_>>(), &footprints, view_m, roi.extent_m()));
    r.picked = Some(reading.counts());
    r.member_mean_m = Some(member_mean_m);
    Ok(r)
}

/// The report of a model's raw and calibrated scores and of its fix source on the views.
fn report(
    name: &str,
    meta: Meta,
    source: &Regression,
    set: &ViewSet,
    scored: &[Scored],
    scored_cal: Option<&[Scored]>,
) -> Result<ModelReport, crate::fix::FixError> {
    let Meta { loss, head, epochs, train_seconds, has_sigma, calibration: cal, deployed, roi, view_m } = meta;
    let footprints: Vec<f64> = set.views.iter().map(|v| v.mpp * v.width as f64).collect();
    let all: Vec<&Scored> = scored.iter().collect();
    let d2: Vec<f64> = scored.iter().map(|s| s.d2).collect();
    let d2c: Option<Vec<f64>> = cal
        .zip(scored_cal)
        .map(|(c, sc)| sc.iter().map(|s| c.radial_d2(s.d2_calibrated(&roi, &c))).collect());
    let (mut acc, mut too, mut outside) = (Vec::new(), 0, 0);
    let (mut acc_fp, mut acc_d2) = (Vec::new(), Vec::new());
    let fix_scored = scored_cal.unwrap_or(scored);
    // The fix source end to end on the first views: its time, and that it predicts what the
    // evaluation did (the same discs, described again one frame at a time).
    let timed = set.views.len().min(FIX_TIMED_VIEWS);
    let mut fix_agreement = 0f64;
    let t0 = std::time::Instant::now();
    for (v, s) in set.views.iter().zip(fix_scored).take(timed) {
        let o = source.locate(&v.frame, v.width, v.height, v.mpp_measured, v.heading_measured)?;
        let (p, q) = (&o.prediction, &s.prediction);
        let rel = |a: f64, b: f64| (a - b).abs() / b.abs().max(1e-12);
        for d in [(p.x - q.x).abs(), (p.y - q.y).abs(), rel(p.sigma_x, q.sigma_x), rel(p.sigma_y, q.sigma_y)]
        {
            fix_agreement = fix_agreement.max(if d.is_nan() { f64::INFINITY } else { d });
        }
    }
    let latency_ms = 1e3 * t0.elapsed().as_secs_f64() / timed.max(1) as f64;
    let (mut acc_at, mut acc_err) = (Vec::new(), Vec::new());
    for ((s, fp), v) in fix_scored.iter().zip(&footprints).zip(&set.views) {
        match source.judge(&s.prediction) {
            Ok(_) => {
                acc.push(s);
                acc_fp.push(*fp);
                acc_d2.push(s.d2_calibrated(&roi, source.calibration()) / source.sigma_scale().powi(2));
                let (x, y) = roi.normalise(v.position);
                acc_at.push((x * roi.width_m, y * roi.height_m));
                acc_err.push((s.error_e, s.error_n));
            }
            Err(RegressionRejection::TooUncertain { .. }) => too += 1,
            Err(RegressionRejection::OutsideArea { .. }) => outside += 1,
        }
    }
    let gate2 = pilotage_filters::Config::default().position_gate.powi(2);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    // The fixes a filter would fuse: returned, and inside its gate.
    let fused: Vec<usize> = (0..acc_d2.len()).filter(|&i| acc_d2[i] <= gate2).collect();
    let error_correlation = if has_sigma && fused.len() >= 2 {
        Some(
            error_correlation(
                &fused.iter().map(|&i| acc_at[i]).collect::<Vec<_>>(),
                &fused.iter().map(|&i| acc_err[i]).collect::<Vec<_>>(),
            )
            .map_err(|e| NnError::BadInput {
                what: "error correlation",
                got: e.got,
                want: e.want.into(),
            })?,
        )
    } else {
        None
    };
    let inside: Option<Vec<f64>> =
        (has_sigma && !fused.is_empty()).then(|| fused.iter().map(|&i| acc_d2[i]).collect());
    Ok(ModelReport {
        model: name.to_string(),
        loss,
        head,
        epochs,
        train_seconds,
        errors: errors_of(&all, &footprints, view_m, roi.extent_m()),
        coverage_raw: coverage(&d2, 1.0),
        coverage_calibrated: d2c.as_ref().map(|d| coverage(d, 1.0)),
        calibration: cal,
        nll_raw: nll_of(scored, &roi, &Calibration::IDENTITY),
        nll_calibrated: cal.zip(scored_cal).map(|(c, sc)| nll_of(sc, &roi, &c)),
        errors_calibrated: None,
        deployed,
        fix_sigma_scale: source.sigma_scale(),
        accepted: acc.len() as f64 / scored.len().max(1) as f64,
        accepted_errors: (!acc.is_empty() && has_sigma)
            .then(|| errors_of(&acc, &acc_fp, view_m, roi.extent_m())),
        accepted_coverage: (!acc.is_empty() && has_sigma).then(|| coverage(&acc_d2, 1.0)),
        accepted_mean_d2_gated: inside.as_ref().map(|v| mean(v)),
        accepted_outside_gate: acc_d2.len() - inside.as_ref().map_or(0, |v| v.len()),
        accepted_mean_d2: (!acc_d2.is_empty() && has_sigma).then(|| mean(&acc_d2)),
        rejected_too_uncertain: too,
        rejected_outside: outside,
        latency_ms,
        fix_agreement,
        reliability_raw: reliability(&d2, 1.0),
        reliability_calibrated: d2c.as_ref().map(|d| reliability(d, 1.0)),
        error_correlation,
        picked: None,
        member_mean_m: None,
    })
}

/// One line per test view, for a closer look: error east/north (m), raw σx/σy (m), ρ,
/// familiarity, raw d².
pub fn dump_lines(scored: &[Scored], roi: &crate::nn::regression::Roi) -> String {
    let mut out = String::new();
    for s in scored {
        let p = &s.prediction;
        out += &format!(
            "{{\"error_e\":{:.3},\"error_n\":{:.3},\"sigma_x_m\":{:.3},\"sigma_y_m\":{:.3},\"rho\":{:.4},\"familiarity\":{:.5},\"d2\":{:.4}}}\n",
            s.error_e,
            s.error_n,
            p.sigma_x * roi.width_m,
            p.sigma_y * roi.height_m,
            p.rho,
            p.familiarity,
            s.d2
        );
    }
    out
}

/// The test set's mean footprint width, m.
pub fn mean_footprint(set: &ViewSet) -> f64 {
    set.views.iter().map(|v| v.mpp * v.width as f64).sum::<f64>() / set.views.len().max(1) as f64
}

/// Nominal 1σ/2σ/3σ coverage, for the report.
pub fn nominal() -> [f64; 3] {
    NOMINAL_COVERAGE
}
