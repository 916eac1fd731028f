//! Evaluation of retrieval fixes: camera views of one date (held-out region, never trained
//! on) located on the other date's map with no prior.
//!
//! Reported: R@1 / R@5 of the raw retrieval at rel ≥ 0 (rel = 1 − Δψ/12° − Δpos/20 m, Δψ the
//! compass error of the north-up query, Δpos the distance of the retrieved reference view),
//! the refined error of accepted fixes, rejections by kind, wrong fixes (> 20 m) that were
//! accepted, the mean NIS of the accepted fixes' covariance, the heading refinement, and the
//! latency of each stage.

use crate::fix::FixError;
use crate::fix::retrieval::{CovarianceModel, Rejection, Retrieval, RetrievalOutcome};
use crate::geo::{Geodetic, LocalFrame, wrap_pi};
use crate::map::MapSource;
use crate::nn::retrieval::{CameraSampling, CameraView, ViewSampler, common_bounds, relevance, split};
use crate::nn::train::pair_seed;

/// Which queries.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FixEvalConfig {
    pub queries: usize,
    pub seed: u64,
    /// The held-out eastern fraction of the map the queries come from (the training's, 0.35).
    pub held_out: f64,
    /// Draw from the training region instead (for calibration, never for the figures).
    pub training_region: bool,
    pub camera: CameraSampling,
}

impl Default for FixEvalConfig {
    fn default() -> Self {
        Self {
            queries: 200,
            seed: 7,
            held_out: 0.35,
            training_region: false,
            camera: CameraSampling::default(),
        }
    }
}

/// One query's record.
#[derive(Debug, Clone, serde::Serialize)]
pub struct QueryRecord {
    /// Where the camera truly was (latitude, longitude, degrees).
    pub truth: [f64; 2],
    /// rel of the retrieved places, best first.
    pub rel: Vec<f64>,
    /// rel of the verified candidates' matched places, best NCC score first (the list
    /// re-ranked by verification).
    pub verified_rel: Vec<f64>,
    /// The same candidates' NCC scores and their ranks in the index's answer.
    pub verified_score: Vec<f64>,
    pub verified_rank: Vec<usize>,
    /// Accepted fix: error north/east, m, and its covariance; None when rejected.
    pub error_ne: Option<[f64; 2]>,
    pub covariance: Option<[[f64; 2]; 2]>,
    pub score: Option<f64>,
    /// The best verification whatever the decision: its score, its error (m), and the best
    /// score at least 20 m away from it (for tuning the rejection).
    pub best_score: Option<f64>,
    pub best_error_m: Option<f64>,
    pub rival_score: Option<f64>,
    /// The best verification's second peak inside its own window (outside the exclusion zone).
    pub best_second: Option<f64>,
    /// The winner's full-resolution verification: score and second peak.
    pub full_score: Option<f64>,
    pub full_second: Option<f64>,
    pub mpp: f64,
    pub rejection: Option<String>,
    /// Compass error and refined heading error, rad.
    pub compass_error: f64,
    pub heading_error: Option<f64>,
    pub network_s: f64,
    pub search_s: f64,
    pub verify_s: f64,
}

impl QueryRecord {
    pub fn error_m(&self) -> Option<f64> {
        self.error_ne.map(|e| e[0].hypot(e[1]))
    }
    pub fn nis(&self) -> Option<f64> {
        let (e, p) = (self.error_ne?, self.covariance?);
        let det = p[0][0] * p[1][1] - p[0][1] * p[1][0];
        Some((p[1][1] * e[0] * e[0] - 2.0 * p[0][1] * e[0] * e[1] + p[0][0] * e[1] * e[1]) / det)
    }
}

/// Summary of an evaluation.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct FixReport {
    pub queries: usize,
    /// Raw retrieval (descriptor similarity order).
    pub r_at_1: f64,
    pub r_at_5: f64,
    /// After re-ranking the candidates by their verification score.
    pub r_at_1_verified: f64,
    pub r_at_5_verified: f64,
    /// Accepted fixes: share of queries, error percentiles (m), share within 5 m.
    pub accepted: f64,
    pub median_m: f64,
    pub p90_m: f64,
    pub p95_m: f64,
    pub max_m: f64,
    /// Rejected, by kind (shares of all queries).
    pub rejected: f64,
    pub rejected_ambiguous: f64,
    pub rejected_weak: f64,
    pub rejected_indistinct: f64,
    pub rejected_no_candidate: f64,
    /// Accepted fixes more than 20 m off (share of all queries).
    pub wrong_accepted: f64,
    /// Queries whose raw top-1 was wrong (rel < 0) but whose verified fix is right (≤ 20 m).
    pub rescued_by_verification: f64,
    /// Mean 2-D NIS of accepted fixes within 20 m (2 if the covariance is honest), and over
    /// all accepted fixes.
    pub mean_nis: f64,
    pub mean_nis_all: f64,
    /// Median |heading error| of the compass and of the refined heading, degrees.
    pub median_compass_deg: f64,
    pub median_heading_deg: f64,
    /// Index size and latency per stage (mean and p95, ms).
    pub index_entries: usize,
    pub index_mb: f64,
    pub network_ms: f64,
    pub search_ms: f64,
    pub verify_ms: f64,
    pub total_ms: f64,
    pub total_p95_ms: f64,
}

/// The query views of an evaluation (a pure function of the maps and the config).
pub fn queries(
    camera_map: &dyn MapSource,
    reference_map: &dyn MapSource,
    cfg: &FixEvalConfig,
) -> Result<Vec<CameraView>, FixError> {
    let bounds = common_bounds(camera_map, reference_map)?;
    let (train, held) = split(bounds, cfg.held_out);
    let area = if cfg.training_region { train } else { held };
    let sampler = ViewSampler::new(camera_map, cfg.camera, area)?;
    (0..cfg.queries as u64)
        .map(|i| sampler.sample(pair_seed(cfg.seed, 0xF1C5, i), None).map_err(Into::into))
        .collect()
}

/// Runs one query and records it against its truth.
pub fn run_query(r: &Retrieval, v: &CameraView) -> Result<(QueryRecord, RetrievalOutcome), FixError> {
    let out = r.locate(&v.frame, v.width, v.height, v.mpp_measured, v.heading_measured)?;
    let lf = LocalFrame::new(Geodetic::new(v.position.lat, v.position.lon, 0.0));
    let compass_error = wrap_pi(v.heading_measured - v.heading);
    let rel = out
        .candidates
        .iter()
        .map(|c| relevance(compass_error, lf.latlon_to_ned(c.place).horizontal_norm()))
        .collect();
    let mut scored: Vec<(f64, f64, usize)> = out
        .candidates
        .iter()
        .filter_map(|c| c.verified.as_ref().map(|m| (m, c.rank)))
        .map(|(m, k)| (m.score, relevance(compass_error, lf.latlon_to_ned(m.position).horizontal_norm()), k))
        .collect();
    scored.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut rec = QueryRecord {
        truth: [v.position.lat.to_degrees(), v.position.lon.to_degrees()],
        rel,
        verified_rel: scored.iter().map(|s| s.1).collect(),
        verified_score: scored.iter().map(|s| s.0).collect(),
        verified_rank: scored.iter().map(|s| s.2).collect(),
        error_ne: None,
        covariance: None,
        score: None,
        best_score: None,
        best_error_m: None,
        rival_score: None,
        best_second: None,
        full_score: out.full.map(|m| m.score),
        full_second: out.full.map(|m| m.second_score),
        mpp: v.mpp_measured,
        rejection: None,
        compass_error,
        heading_error: None,
        network_s: out.timings.network,
        search_s: out.timings.search,
        verify_s: out.timings.verify,
    };
    let verified: Vec<&crate::fix::ncc::NccMatch> =
        out.candidates.iter().filter_map(|c| c.verified.as_ref()).collect();
    if let Some(b) = verified.iter().max_by(|a, b| a.score.total_cmp(&b.score)) {
        rec.best_score = Some(b.score);
        rec.best_second = Some(b.second_score);
        rec.best_error_m = Some(lf.latlon_to_ned(b.position).horizontal_norm());
        let bf = LocalFrame::new(Geodetic::new(b.position.lat, b.position.lon, 0.0));
        rec.rival_score = verified
            .iter()
            .filter(|m| bf.latlon_to_ned(m.position).horizontal_norm() >= 20.0)
            .map(|m| m.score)
            .max_by(f64::total_cmp);
    }
    match &out.result {
        Ok(fix) => {
            let e = lf.latlon_to_ned(fix.position);
            rec.error_ne = Some([e.n, e.e]);
            rec.covariance = Some(fix.covariance);
            rec.score = Some(fix.score);
            rec.heading_error = Some(wrap_pi(fix.heading - v.heading));
        }
        Err(rej) => rec.rejection = Some(rejection_kind(rej).into()),
    }
    Ok((rec, out))
}

fn rejection_kind(r: &Rejection) -> &'static str {
    match r {
        Rejection::NoCandidate => "no-candidate",
        Rejection::Weak { .. } => "weak",
        Rejection::Ambiguous { .. } => "ambiguous",
        Rejection::Indistinct { .. } => "indistinct",
    }
}

/// Summarises query records.
pub fn report(records: &[QueryRecord], index_entries: usize, index_bytes: usize) -> FixReport {
    let n = records.len().max(1) as f64;
    let share = |f: &dyn Fn(&QueryRecord) -> bool| records.iter().filter(|r| f(r)).count() as f64 / n;
    let at = |k: usize| share(&|r: &QueryRecord| r.rel.iter().take(k).any(|&v| v >= 0.0));
    let mut err: Vec<f64> = records.iter().filter_map(|r| r.error_m()).collect();
    err.sort_by(f64::total_cmp);
    let good_nis: Vec<f64> =
        records.iter().filter(|r| r.error_m().is_some_and(|e| e <= 20.0)).filter_map(|r| r.nis()).collect();
    let all_nis: Vec<f64> = records.iter().filter_map(|r| r.nis()).collect();
    let mean = |v: &[f64]| if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 };
    let compass: Vec<f64> = records.iter().map(|r| r.compass_error.abs().to_degrees()).collect();
    let heading: Vec<f64> =
        records.iter().filter_map(|r| r.heading_error.map(|h| h.abs().to_degrees())).collect();
    let ms = |f: &dyn Fn(&QueryRecord) -> f64| mean(&records.iter().map(|r| 1e3 * f(r)).collect::<Vec<_>>());
    let total: Vec<f64> = records.iter().map(|r| 1e3 * (r.network_s + r.search_s + r.verify_s)).collect();
    FixReport {
        queries: records.len(),
        r_at_1: at(1),
        r_at_5: at(5),
        r_at_1_verified: share(&|r: &QueryRecord| r.verified_rel.first().is_some_and(|&v| v >= 0.0)),
        r_at_5_verified: share(&|r: &QueryRecord| r.verified_rel.iter().take(5).any(|&v| v >= 0.0)),
        accepted: err.len() as f64 / n,
        median_m: crate::stats::nearest_rank_sorted(&err, 0.5),
        p90_m: crate::stats::nearest_rank_sorted(&err, 0.9),
        p95_m: crate::stats::nearest_rank_sorted(&err, 0.95),
        max_m: err.last().copied().unwrap_or(f64::NAN),
        rejected: share(&|r| r.rejection.is_some()),
        rejected_ambiguous: share(&|r| r.rejection.as_deref() == Some("ambiguous")),
        rejected_weak: share(&|r| r.rejection.as_deref() == Some("weak")),
        rejected_indistinct: share(&|r| r.rejection.as_deref() == Some("indistinct")),
        rejected_no_candidate: share(&|r| r.rejection.as_deref() == Some("no-candidate")),
        wrong_accepted: share(&|r| r.error_m().is_some_and(|e| e > 20.0)),
        rescued_by_verification: share(&|r| {
            r.rel.first().is_some_and(|&v| v < 0.0) && r.error_m().is_some_and(|e| e <= 20.0)
        }),
        mean_nis: mean(&good_nis),
        mean_nis_all: mean(&all_nis),
        median_compass_deg: crate::stats::nearest_rank(&compass, 0.5),
        median_heading_deg: crate::stats::nearest_rank(&heading, 0.5),
        index_entries,
        index_mb: index_bytes as f64 / 1e6,
        network_ms: ms(&|r| r.network_s),
        search_ms: ms(&|r| r.search_s),
        verify_ms: ms(&|r| r.verify_s),
        total_ms: mean(&total),
        total_p95_ms: crate::stats::nearest_rank(&total, 0.95),
    }
}

/// Fits the covariance model (σ_N, σ_E, a) by maximum likelihood of the 2-D errors of
/// accepted fixes within 20 m (a grid search; wrong fixes are the rejection's business, not
/// the covariance's). Returns the model and the mean 2-D NIS it gives on those fixes.
pub fn calibrate_covariance(records: &[QueryRecord]) -> Option<(CovarianceModel, f64)> {
    let samples: Vec<([f64; 2], f64)> = records
        .iter()
        .filter(|r| r.error_m().is_some_and(|e| e <= 20.0))
        .filter_map(|r| Some((r.error_ne?, r.full_score? / r.full_second?)))
        .collect();
    if samples.len() < 10 {
        return None;
    }
    let nis = |m: &CovarianceModel, e: [f64; 2], ratio: f64| {
        let p = m.covariance(ratio);
        (e[0] * e[0] / p[0][0] + e[1] * e[1] / p[1][1], p[0][0] * p[1][1])
    };
    let nll = |m: &CovarianceModel| {
        samples
            .iter()
            .map(|&(e, r)| {
                let (q, det) = nis(m, e, r);
                q + det.ln()
            })
            .sum::<f64>()
    };
    let mut best = (f64::INFINITY, CovarianceModel::default());
    for i in 0..=50 {
        for j in 0..=50 {
            for kk in 0..=30 {
                let m = CovarianceModel {
                    floor_north_m: 0.2 * 1.05f64.powi(i),
                    floor_east_m: 0.2 * 1.05f64.powi(j),
                    distinct: if kk == 0 { 0.0 } else { 0.005 * 1.2f64.powi(kk) },
                };
                let l = nll(&m);
                if l < best.0 {
                    best = (l, m);
                }
            }
        }
    }
    let m = best.1;
    let mean = samples.iter().map(|&(e, r)| nis(&m, e, r).0).sum::<f64>() / samples.len() as f64;
    Some((m, mean))
}
