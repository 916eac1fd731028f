//! `pilotage eval ncc`: the navigator's NCC map-matching fixes on a flight of their own, to
//! calibrate what the filter assumes of them. A seeded random walk over the camera's map
//! ([`Route::random_walk`], not a route that `fly` measures) is flown through the simulator's
//! camera; every `every`-th frame asks the fix source ([`NccFixSource`], the navigator's own
//! thresholds) for a fix around a prior off the truth by up to `max_prior_error_m`, with a
//! heading off by up to `max_yaw_error_deg`. The report gives the accepted fixes' error, their
//! coverage under the fix's σ, the error by peak ratio, and how the errors are shared between
//! fixes by their separation ([`error_correlation`]): consecutive frames see the same ground and
//! two map dates are registered to each other only to a metre or so, so the errors of nearby
//! fixes are not independent. The fit gives the fix offset's settings (EQUATIONS.md §2c).

use super::ErrorStats;
use super::correlation::{ErrorCorrelation, error_correlation};
use crate::camera::Camera;
use crate::fix::ncc::{NccFixConfig, NccFixSource};
use crate::fix::{FixRefusal, FixRequest, FixSource};
use crate::geo::{Geodetic, LocalFrame, Ned};
use crate::map::MapSource;
use crate::sim::{Photometric, Route, RouteError, SensorConfig, Simulator, TrajectoryConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The evaluation flight and how its fixes are asked for.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct NccEvalConfig {
    /// The random walk: legs of `leg_m` metres (default 40 of 100 m: 4 km) at `alt_m` above
    /// the ground (default 120) and `speed_mps` (default 12), the survey's height and speed.
    pub legs: usize,
    pub leg_m: f64,
    pub alt_m: f64,
    pub speed_mps: f64,
    /// How far inside the camera map's bounds the walk stays, m (default 150).
    pub margin_m: f64,
    /// A fix is asked for on every `every`-th frame (default 2).
    pub every: usize,
    /// The prior's error: uniform in direction, uniform in [0, this] m (default 15).
    pub max_prior_error_m: f64,
    /// The heading's error, uniform in ± this, degrees (default 1).
    pub max_yaw_error_deg: f64,
    /// Seeds the walk, the camera and the priors (default 7; the survey flies seed 1).
    pub seed: u64,
}

impl Default for NccEvalConfig {
    fn default() -> Self {
        Self {
            legs: 40,
            leg_m: 100.0,
            alt_m: 120.0,
            speed_mps: 12.0,
            margin_m: 150.0,
            every: 2,
            max_prior_error_m: 15.0,
            max_yaw_error_deg: 1.0,
            seed: 7,
        }
    }
}

/// Why an evaluation could not run.
#[derive(Debug, thiserror::Error)]
pub enum NccEvalError {
    #[error("{0}")]
    Route(#[from] RouteError),
    #[error("frame {index}: {why}")]
    Frame { index: usize, why: String },
    #[error("{field} = {value}: {reason}")]
    BadConfig { field: &'static str, value: String, reason: &'static str },
}

/// One fix of the evaluation.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct NccEvalFix {
    pub t: f64,
    /// Where the frame was taken, (north, east) m in the walk's local frame.
    pub at_ne: (f64, f64),
    /// The answer minus the truth, (north, east) m; NaN without an answer.
    pub error_ne: (f64, f64),
    pub score: f64,
    pub peak_ratio: f64,
    /// Whether the source would have it fused (an answer, not refused).
    pub accepted: bool,
}

/// The accepted fixes whose peak ratio is in `[from, to)`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RatioBin {
    pub from: f64,
    pub to: f64,
    pub fixes: usize,
    /// Their horizontal error's median and 95th percentile, m (NaN without fixes).
    pub median_m: f64,
    pub p95_m: f64,
    /// The 68.3% quantile of the per-axis |error|, m: the σ that would cover them.
    pub axis_q68_m: f64,
}

/// The edges of [`NccEvalReport::by_ratio`].
pub const RATIO_EDGES: [f64; 7] = [1.0, 1.1, 1.2, 1.3, 1.5, 2.0, f64::INFINITY];

#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct NccEvalReport {
    pub config: NccEvalConfig,
    /// The camera's model ([`Photometric::describe`]).
    pub camera: String,
    pub route_m: f64,
    pub requests: usize,
    /// Fixes the source answered and would have fused.
    pub accepted: usize,
    /// Answers refused as weak (score) or ambiguous (peak ratio), and requests with no answer.
    pub weak: usize,
    pub ambiguous: usize,
    pub no_match: usize,
    /// The accepted fixes' horizontal error, m.
    pub error: Option<ErrorStats>,
    /// Their mean error, (north, east) m: the offset between the two maps' registrations.
    pub mean_error_ne: (f64, f64),
    /// The fix's σ as the navigator fuses it, m per axis.
    pub sigma_m: f64,
    /// The 68.3% quantile of the accepted fixes' per-axis |error| over that σ (1 for a
    /// calibrated σ, below 1 for a conservative one).
    pub z68: f64,
    /// Shares of the accepted fixes whose error lies inside the σ's 1σ/2σ/3σ ellipse (χ²₂:
    /// 39.3 / 86.5 / 98.9% for a calibrated σ).
    pub coverage: [f64; 3],
    pub by_ratio: Vec<RatioBin>,
    /// How the accepted fixes' errors are shared by separation, and its fit.
    pub correlation: ErrorCorrelation,
    /// The fit's shared variance over the fix's variance σ²: `[nav] fix_bias_share` for fixes
    /// of this σ, with `[nav.filter] fix_bias_std` and `fix_bias_length` the fit's own.
    pub share_of_sigma: Option<f64>,
    pub fixes: Vec<NccEvalFix>,
}

/// Flies the evaluation walk over `camera_map` through `camera` and `photometric`, asking the
/// NCC source on `reference_map` for fixes as [`NccEvalConfig`] says.
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    camera_map: &dyn MapSource,
    reference_map: &dyn MapSource,
    camera: Camera,
    photometric: Photometric,
    trajectory: &TrajectoryConfig,
    fix: NccFixConfig,
    cfg: &NccEvalConfig,
) -> Result<NccEvalReport, NccEvalError> {
    if cfg.every == 0 {
        return Err(NccEvalError::BadConfig { field: "every", value: "0".into(), reason: "must be ≥ 1" });
    }
    for (field, v) in
        [("max_prior_error_m", cfg.max_prior_error_m), ("max_yaw_error_deg", cfg.max_yaw_error_deg)]
    {
        if !(v.is_finite() && v >= 0.0) {
            return Err(NccEvalError::BadConfig {
                field,
                value: v.to_string(),
                reason: "must be finite and ≥ 0",
            });
        }
    }
    let route = Route::random_walk(
        &camera_map.bounds(),
        cfg.margin_m,
        cfg.legs,
        cfg.leg_m,
        cfg.alt_m,
        cfg.speed_mps,
        cfg.seed,
    )?;
    let sim = Simulator::new(
        camera_map,
        camera,
        &route,
        trajectory,
        SensorConfig::default(),
        photometric,
        cfg.seed,
    )?;
    let source = NccFixSource { reference: reference_map, cfg: fix };
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x0FF5E7);
    let origin = route.waypoints[0].latlon();
    let lf = LocalFrame::new(Geodetic::new(origin.lat, origin.lon, 0.0));
    let mut fixes = Vec::new();
    let (mut weak, mut ambiguous, mut no_match) = (0, 0, 0);
    for (index, frame) in sim.enumerate() {
        let f = frame.map_err(|e| NccEvalError::Frame { index, why: e.to_string() })?;
        if f.index % cfg.every != 0 {
            continue;
        }
        let truth = f.truth;
        let d = rng.random_range(0.0..=cfg.max_prior_error_m);
        let b = rng.random_range(0.0..std::f64::consts::TAU);
        let at = lf.latlon_to_ned(truth.position);
        let prior = lf.to_geodetic(Ned::new(at.n + d * b.cos(), at.e + d * b.sin(), 0.0)).latlon();
        let dyaw = rng.random_range(-1.0..=1.0) * cfg.max_yaw_error_deg.to_radians();
        let req = FixRequest {
            t: truth.t,
            pixels: &f.image.data,
            width: f.image.width,
            height: f.image.height,
            mpp: truth.alt_agl / camera.intrinsics.fx,
            yaw: truth.yaw + dyaw,
            prior,
            prior_std_m: cfg.max_prior_error_m,
            lost: false,
        };
        let rep = source.fix(&req);
        let (error_ne, score, peak_ratio) = match &rep.answer {
            Some(a) => {
                let p = lf.latlon_to_ned(a.position);
                ((p.n - at.n, p.e - at.e), a.score, a.peak_ratio)
            }
            None => ((f64::NAN, f64::NAN), f64::NAN, f64::NAN),
        };
        match (&rep.answer, &rep.refused) {
            (None, _) => no_match += 1,
            (Some(_), Some(FixRefusal::WeakPeak)) => weak += 1,
            (Some(_), Some(FixRefusal::Ambiguous)) => ambiguous += 1,
            (Some(_), Some(_)) => no_match += 1,
            (Some(_), None) => {}
        }
        let accepted = rep.answer.is_some() && rep.refused.is_none();
        fixes.push(NccEvalFix { t: truth.t, at_ne: (at.n, at.e), error_ne, score, peak_ratio, accepted });
    }
    let acc: Vec<&NccEvalFix> = fixes.iter().filter(|f| f.accepted).collect();
    let err_m: Vec<f64> = acc.iter().map(|f| f.error_ne.0.hypot(f.error_ne.1)).collect();
    let n = acc.len().max(1) as f64;
    let mean_error_ne = (
        acc.iter().map(|f| f.error_ne.0).sum::<f64>() / n,
        acc.iter().map(|f| f.error_ne.1).sum::<f64>() / n,
    );
    let sigma = fix.sigma_m;
    let axis = |v: &[&NccEvalFix]| -> Vec<f64> {
        v.iter().flat_map(|f| [f.error_ne.0.abs(), f.error_ne.1.abs()]).collect()
    };
    let q = |mut v: Vec<f64>, p: f64| -> f64 {
        if v.is_empty() {
            return f64::NAN;
        }
        v.sort_by(|a, b| a.total_cmp(b));
        crate::stats::quantile_sorted(&v, p)
    };
    let z68 = q(axis(&acc), 0.683) / sigma;
    let coverage = [2.2958, 6.1801, 11.8292].map(|k| {
        let inside = err_m.iter().filter(|e| (*e / sigma).powi(2) <= k).count();
        inside as f64 / err_m.len().max(1) as f64
    });
    let by_ratio = RATIO_EDGES
        .windows(2)
        .map(|w| {
            let b: Vec<&NccEvalFix> =
                acc.iter().copied().filter(|f| f.peak_ratio >= w[0] && f.peak_ratio < w[1]).collect();
            let e: Vec<f64> = b.iter().map(|f| f.error_ne.0.hypot(f.error_ne.1)).collect();
            RatioBin {
                from: w[0],
                to: w[1],
                fixes: b.len(),
                median_m: q(e.clone(), 0.5),
                p95_m: q(e, 0.95),
                axis_q68_m: q(axis(&b), 0.683),
            }
        })
        .collect();
    // The correlation of the fixes a filter would fuse: those inside its gate at this σ.
    let gate2 = pilotage_filters::Config::default().position_gate.powi(2);
    let fused: Vec<&&NccEvalFix> =
        acc.iter().filter(|f| (f.error_ne.0.hypot(f.error_ne.1) / sigma).powi(2) <= gate2).collect();
    let correlation = error_correlation(
        &fused.iter().map(|f| (f.at_ne.1, f.at_ne.0)).collect::<Vec<_>>(),
        &fused.iter().map(|f| (f.error_ne.1, f.error_ne.0)).collect::<Vec<_>>(),
    )
    .map_err(|e| NccEvalError::BadConfig { field: "fixes", value: e.got, reason: e.want })?;
    let share_of_sigma = correlation.fit.map(|f| (f.shared_m2 / (sigma * sigma)).min(0.95));
    Ok(NccEvalReport {
        config: *cfg,
        camera: photometric.describe(),
        route_m: route.length(),
        requests: fixes.len(),
        accepted: acc.len(),
        weak,
        ambiguous,
        no_match,
        error: ErrorStats::of(&err_m),
        mean_error_ne,
        sigma_m: sigma,
        z68,
        coverage,
        by_ratio,
        correlation,
        share_of_sigma,
        fixes,
    })
}
