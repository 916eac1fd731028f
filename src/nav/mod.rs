//! The navigator: camera frames → VO → the EKF, with absolute fixes on a schedule and whenever
//! the position uncertainty grows past a threshold. The fixes come from one of: cross-date map
//! matching around the estimate (NCC, the default), descriptor retrieval verified against the
//! map (within the filter's uncertainty, widened when lost), direct regression, or retrieval
//! with the regression answering what retrieval refuses ([`Plugins`]).
//!
//! Latency: a fix's answer reaches the filter after the time it took ([`FixLatency`]: measured,
//! fixed or none) and is fused at the time of the frame it came from, the filter replaying the
//! odometry since then (its delay horizon). One request is in flight at a time.
//!
//! Beside the fused estimate it keeps the two baselines that issue 8 compares against: VO-only
//! dead reckoning (a second filter fed the same odometry and nothing else) and fixes-only (the
//! last map fix that passed the quality checks, held until the next one, no filter).
//!
//! Fix policy, and why:
//! - a match is used only when its NCC peak is strong and distinct (`min_fix_score`,
//!   `min_peak_ratio`): over repetitive or saturated ground (the large flat roofs in the
//!   Longmont scene) the best peak can be a wrong one with a score close to the second;
//! - when the filter is uncertain (σ above `confirm_above_std`), its innovation gate is wide
//!   enough to let a wrong fix through, so a fix must be confirmed: the next frame's match must
//!   agree with it after the VO motion between the two (`confirm_tolerance`);
//! - lost track (VO failing `lost_after_vo_failures` times in a row, or the filter in
//!   `DeadReckoning`) widens the search window to `lost_search_px` and asks for a fix every frame
//!   (or every `lost_fix_every` seconds).

pub mod flight;

use crate::camera::Camera;
use crate::filters::{Ekf, FuseOutcome, HeadingFix, Health, InitialState, PositionFix};
use crate::fix::ncc::{NccConfig, NccMatch, match_frame};
use crate::geo::{Geodetic, LatLon, LocalFrame, Ned};
use crate::map::MapSource;
use crate::sim::Frame;
use crate::vo::feature::FeatureOdometry;
use nalgebra::Matrix2;
use std::time::Instant;

/// Navigator settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NavConfig {
    /// Request a map fix every this many seconds (default 5).
    pub fix_every: f64,
    /// ... and whenever the position σ exceeds this, m (default 8).
    pub fix_when_std_above: f64,
    /// σ given to a map fix, m (default 2: DATA.md's cross-date p95 is 2.5 m).
    pub fix_sigma: f64,
    /// Least NCC peak score for a fix to be used (default 0.15; correct cross-date matches
    /// over the Longmont survey score 0.24–0.8).
    pub min_fix_score: f64,
    /// Least ratio of the best to the second-best peak (default 1.1).
    pub min_peak_ratio: f64,
    /// Above this position σ (m), a fix must be confirmed by the next frame's (default 6).
    pub confirm_above_std: f64,
    /// Two fixes agree when their difference matches the VO motion within this, m (default 3).
    pub confirm_tolerance: f64,
    /// VO failures in a row that count as lost track (default 5).
    pub lost_after_vo_failures: u32,
    /// Search window side when lost, px (default 800; normal: `ncc.search_width`). Where the
    /// window would reach outside the map it shrinks towards the normal size.
    pub lost_search_px: u32,
    /// Least time between fix requests while lost, s (default 0: every frame, which suits the
    /// NCC matcher, whose lost search differs from its normal one). A regression fix does not
    /// search, so asking again a frame later reads nearly the same view: its error repeats, and
    /// the filter would take each repeat as new evidence. Measured on the 145 m survey with the
    /// regression head: 97 lost frames drew 93 extra requests, one frame 135 m off (σ 31–58 m)
    /// was fused 11 times, and the fixes' NIS went from 1.7 to 2.5–4.7.
    pub lost_fix_every: f64,
    /// When lost and the position σ exceeds `coarse_above_std` (m, default 30), first search
    /// at `coarse_factor` times coarser resolution (default 4: a 400 px window then spans
    /// ±310 m at 120 m AGL), then refine at full resolution around the coarse peak.
    pub coarse_above_std: f64,
    pub coarse_factor: u32,
    /// Vehicle limits that VO must respect: an odometry step implying a faster turn (°/s) or a
    /// higher speed (m/s) is dropped as a VO failure (defaults 60 °/s and 40 m/s).
    pub max_turn_rate_deg_s: f64,
    pub max_speed: f64,
    /// Motion consistency: the velocity and turn rate that one VO step implies may differ from
    /// the previous step's by at most `max_accel`·Δt + `vo_rate_slack` (m/s) and
    /// `max_yaw_accel_deg_s2`·Δt + `vo_yaw_rate_slack_deg_s` (°/s), Δt being the time between
    /// the two steps. Defaults 8 m/s², 0.3 m/s, 300 °/s², 3 °/s. Over saturated roofs ORB finds
    /// 15–25 matches and the occasional wrong homography (1.2 m → 0.17 m in one frame at 12 m/s,
    /// measured on the default survey at t = 38.9 s) fails this test by a wide margin. A
    /// rejected step still becomes the reference, so one outlier costs two frames, not the track.
    pub max_accel: f64,
    pub vo_rate_slack: f64,
    pub max_yaw_accel_deg_s2: f64,
    pub vo_yaw_rate_slack_deg_s: f64,
    /// Fuse the compass (magnetometer) heading every this many seconds, with σ
    /// `compass_sigma_deg` (defaults 1 s and 3°; `compass_every` ≤ 0 turns it off). Drones and
    /// boats carry one, GNSS or not. It bounds the heading σ, which otherwise grows without
    /// limit when VO fails (no absolute heading), and lets a position fix swing the heading
    /// by tens of degrees (measured: 110° over a featureless patch, tests/lost_track.rs). The σ
    /// is above the simulated 2° noise to leave room for a real compass's bias; at 1 Hz the
    /// filter does not average the noise down to a false precision.
    pub compass_every: f64,
    pub compass_sigma_deg: f64,
    /// When a fix's answer reaches the filter (default `measured`): see [`FixLatency`]. Either
    /// way it is fused at the time of the frame it came from, through the filter's delay
    /// horizon (`filter.delay_horizon`, 2 s), with the odometry since then replayed over it.
    pub fix_latency: FixLatency,
    /// The latency of `fix_latency = "fixed"`, s (default 0.25).
    pub fix_latency_s: f64,
    /// Give the odometry each frame's roll and pitch (the AHRS) so that it takes the camera's
    /// tilt out of the motion (default false). For a camera fixed to the body, no gimbal: a
    /// 3° sway at 120 m moves the image by 6 m. Only where the AHRS's frame-to-frame error is
    /// small: the simulator's default AHRS has independent 0.2° errors per sample, which would
    /// add ~0.6 m of false motion to every frame. Measured on 600 frames of the loop swaying 3°
    /// at 0.3 Hz (tests/nav.rs): unlevelled the flight diverges (270 m); levelled with a
    /// 0.005° AHRS, fused 2.67 m, no VO failure (level flight: 1.66 m); with 0.02°, 288 of 600
    /// steps fail the VO consistency gate (0.06 m of false motion per frame and axis).
    pub level_with_attitude: bool,
    /// Retrieval fixes search the index within max(`retrieval_radius_min_m`,
    /// `retrieval_radius_sigmas` · σ) of the estimate (defaults 60 m and 4): a far place that
    /// looks alike cannot win when the filter knows roughly where it is. Lost track widens the
    /// search to at least `retrieval_lost_radius_m` (default 400 m; `inf`: the whole map), as
    /// σ alone may not yet say that the track is lost. Measured on the 145 m survey with the
    /// whole map searched when lost: two fixes 302 m off (the filter's gate caught them) and
    /// 86 of 196 requests refused as ambiguous between places ~480 m apart.
    pub retrieval_radius_sigmas: f64,
    pub retrieval_radius_min_m: f64,
    pub retrieval_lost_radius_m: f64,
    pub ncc: NccConfig,
    /// With `[nav.filter] fix_bias_std` > 0, how a regression fix splits its covariance between
    /// the offset its fixes share and its own error (EQUATIONS.md §2c). 0 (default): σ_b² of
    /// each variance is shared, at most 80% of the smallest. ρ₀ in (0, 1): that fraction of
    /// each fix's smallest variance is shared, the offset loaded per fix (eq. 15b), so that
    /// fixes whose σ run from 4 to 20 m share the same part of their error. `pilotage eval
    /// regress --validation --effects clean` fits ρ₀, σ_b and L on a card's validation views
    /// (the shipped card's: 0.65, 4.7 m, 67 m; docs/regression.md).
    pub fix_bias_share: f64,
    /// A `[nav.filter]` table in a file sets only the fields it names; the others keep the
    /// navigator's defaults below (not the filter crate's own, which differ).
    #[serde(deserialize_with = "filter_over_nav_defaults")]
    pub filter: crate::filters::Config,
}

fn filter_over_nav_defaults<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> Result<crate::filters::Config, D::Error> {
    use serde::Deserialize;
    use serde::de::Error;
    let given = toml::Value::deserialize(d)?;
    let mut base = toml::Value::try_from(NavConfig::default().filter).map_err(D::Error::custom)?;
    match (&mut base, given) {
        (toml::Value::Table(b), toml::Value::Table(g)) => {
            for (k, v) in g {
                b.insert(k, v);
            }
        }
        _ => return Err(D::Error::custom("[nav.filter] must be a table")),
    }
    base.try_into().map_err(D::Error::custom)
}

impl Default for NavConfig {
    fn default() -> Self {
        Self {
            fix_every: 5.0,
            fix_when_std_above: 8.0,
            fix_sigma: 2.0,
            min_fix_score: 0.15,
            min_peak_ratio: 1.1,
            confirm_above_std: 6.0,
            confirm_tolerance: 3.0,
            lost_after_vo_failures: 5,
            lost_search_px: 800,
            lost_fix_every: 0.0,
            coarse_above_std: 30.0,
            coarse_factor: 4,
            max_turn_rate_deg_s: 60.0,
            max_speed: 40.0,
            max_accel: 8.0,
            vo_rate_slack: 0.3,
            max_yaw_accel_deg_s2: 300.0,
            vo_yaw_rate_slack_deg_s: 3.0,
            compass_every: 1.0,
            compass_sigma_deg: 3.0,
            fix_latency: FixLatency::Measured,
            fix_latency_s: 0.25,
            level_with_attitude: false,
            retrieval_radius_sigmas: 4.0,
            retrieval_radius_min_m: 60.0,
            retrieval_lost_radius_m: 400.0,
            ncc: NccConfig::default(),
            fix_bias_share: 0.0,
            // The velocity lives in the body frame (pilotage-filters EQUATIONS.md §2b), so the
            // predicted motion turns with the heading that VO's dθ drives. Noise tuned on the
            // default survey (docs/results.md, six settings tried): accel 0.7 m/s²/√Hz and
            // heading 0.1 rad/s/√Hz gave VO-only drift 0.93% per 100 m and fused max 3.9 m;
            // with the local-frame velocity the best was 1.73% (accel 10, heading 0.1), and
            // the previous default (accel 3, heading 0.5, local frame) 15%.
            filter: crate::filters::Config {
                yaw_noise: 0.1,
                accel_noise: 0.7,
                body_frame_velocity: true,
                ..crate::filters::Config::default()
            },
        }
    }
}

/// When the answer of a fix request reaches the filter.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FixLatency {
    /// In the same step (the fix took no time).
    Immediate,
    /// After the time the fix took to compute, measured on this machine (a fix worker running
    /// beside the odometry: the answer is fused at the first frame at or after request time +
    /// compute time, stamped with the request's frame time). No new fix is requested while
    /// one is in flight.
    Measured,
    /// After `fix_latency_s` seconds (reproducible anywhere; for a slower flight computer).
    Fixed,
}

impl NavConfig {
    /// Checks the fields the filter's own validation does not cover.
    pub fn validate(&self) -> Result<(), NavConfigError> {
        let bad = |field: &'static str, value: f64, reason: &'static str| {
            Err(NavConfigError { field, value: value.to_string(), reason })
        };
        let finite_nonneg = |v: f64| v.is_finite() && v >= 0.0;
        if !finite_nonneg(self.fix_latency_s) {
            return bad("fix_latency_s", self.fix_latency_s, "must be finite and ≥ 0");
        }
        if self.fix_latency == FixLatency::Fixed && self.fix_latency_s > self.filter.delay_horizon {
            return bad(
                "fix_latency_s",
                self.fix_latency_s,
                "exceeds filter.delay_horizon: every fix would arrive too late to be fused",
            );
        }
        if !(self.retrieval_radius_sigmas.is_finite() && self.retrieval_radius_sigmas > 0.0) {
            return bad("retrieval_radius_sigmas", self.retrieval_radius_sigmas, "must be finite and > 0");
        }
        if !finite_nonneg(self.retrieval_radius_min_m) {
            return bad("retrieval_radius_min_m", self.retrieval_radius_min_m, "must be finite and ≥ 0");
        }
        if self.retrieval_lost_radius_m.is_nan() || self.retrieval_lost_radius_m < 0.0 {
            return bad(
                "retrieval_lost_radius_m",
                self.retrieval_lost_radius_m,
                "must be ≥ 0 (inf: whole map)",
            );
        }
        if !(self.fix_every.is_finite() && self.fix_every > 0.0) {
            return bad("fix_every", self.fix_every, "must be finite and > 0");
        }
        if !finite_nonneg(self.lost_fix_every) {
            return bad("lost_fix_every", self.lost_fix_every, "must be finite and ≥ 0");
        }
        if self.fix_sigma.is_nan() || self.fix_sigma <= 0.0 {
            return bad("fix_sigma", self.fix_sigma, "must be > 0");
        }
        if !(self.fix_bias_share.is_finite() && (0.0..1.0).contains(&self.fix_bias_share)) {
            return bad(
                "fix_bias_share",
                self.fix_bias_share,
                "must be in [0, 1): the share of a fix's variance its source's fixes have in common",
            );
        }
        if self.fix_bias_share > 0.0 && self.filter.fix_bias_std <= 0.0 {
            return bad(
                "fix_bias_share",
                self.fix_bias_share,
                "needs [nav.filter] fix_bias_std > 0: without the offset state there is nothing to share",
            );
        }
        Ok(())
    }
}

/// Why a navigator could not start.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NavError {
    #[error(transparent)]
    Config(#[from] NavConfigError),
    #[error("nav.filter: {0:?}")]
    Filter(crate::filters::ConfigError),
}

impl From<crate::filters::ConfigError> for NavError {
    fn from(e: crate::filters::ConfigError) -> Self {
        NavError::Filter(e)
    }
}

/// A navigator setting out of range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("nav.{field} = {value}: {reason}")]
pub struct NavConfigError {
    pub field: &'static str,
    pub value: String,
    pub reason: &'static str,
}

/// What a navigator flies on besides its defaults.
#[derive(Default)]
pub struct Plugins<'a> {
    /// Frame-to-frame odometry (default: ORB features).
    pub vo: Option<Box<dyn crate::vo::OdometrySource + 'a>>,
    /// Take every absolute fix from direct regression (issue 7) instead of the NCC matcher:
    /// no reference map is read for fixes, each fix carries its own calibrated covariance.
    #[cfg(feature = "nn")]
    pub regression: Option<&'a crate::fix::regression::Regression>,
    /// Take every absolute fix from retrieval (issue 6): the descriptor index searched around
    /// the estimate (the whole map when lost), the candidates verified against the reference
    /// map. With `regression` set too, a frame that retrieval refuses asks the regression.
    #[cfg(feature = "nn")]
    pub retrieval: Option<&'a crate::fix::retrieval::Retrieval<'a>>,
}

/// Which fix source answered a request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum FixSource {
    /// The frame correlated with the reference map around the estimate (`fix::ncc`).
    Ncc,
    /// Descriptor retrieval, then verification against the map (`fix::retrieval`).
    Retrieval,
    /// Direct regression of the position (`fix::regression`).
    Regression,
}

/// A retrieval candidate, for the record and the rerun view.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FixCandidate {
    pub position: LatLon,
    /// Descriptor similarity (inner product of unit vectors).
    pub similarity: f32,
    /// The verification's NCC score, when it ran.
    pub score: Option<f64>,
}

/// Why a requested fix was not fused.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub enum FixSkip {
    /// The matcher gave no answer (the search window left the map, for example).
    NoMatch(String),
    /// Peak score below `min_fix_score`.
    WeakPeak,
    /// Best/second peak ratio below `min_peak_ratio`.
    Ambiguous,
    /// Held until the next frame's match confirms it.
    Pending,
    /// The next frame's match disagreed with the held one.
    Disagreed,
    /// The regression or retrieval fix source refused the frame (too uncertain, outside its
    /// area; weak, indistinct or ambiguous).
    Refused(String),
}

/// One requested fix and what became of it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FixRecord {
    /// The time of the frame the fix came from (and at which it is fused).
    pub t: f64,
    pub source: FixSource,
    /// The match's position (when the matcher answered).
    pub position: Option<LatLon>,
    pub score: f64,
    pub peak_ratio: f64,
    /// Distance of the match from the truth, m (evaluation only).
    pub error: f64,
    /// Search window side, px (0 for a regression or retrieval fix).
    pub search_px: u32,
    /// Retrieval: the radius searched around the estimate, m (infinite: the whole map).
    pub search_m: f64,
    /// Retrieval: the candidates and their verification.
    pub candidates: Vec<FixCandidate>,
    /// Seconds from the request to the answer reaching the filter (see [`FixLatency`]).
    pub latency_s: f64,
    /// When the answer reached the filter (the step's time; `None` when nothing was fused).
    pub delivered_t: Option<f64>,
    /// The fix's 1σ (major semi-axis), m: `fix_sigma` for a map match, the calibrated σ for
    /// a regression fix.
    pub sigma_m: f64,
    /// The truth's squared Mahalanobis distance under the fix's own covariance (evaluation
    /// only; NaN before an answer): the fix source's consistency apart from the filter's, χ²₂
    /// mean 2 when its covariance is honest.
    pub d2: f64,
    /// The filter's outcome, when it was fused.
    pub outcome: Option<FuseOutcome>,
    pub skipped: Option<FixSkip>,
}

impl FixRecord {
    /// A fix requested at `t`, before the matcher has answered.
    fn requested(t: f64, source: FixSource, search_px: u32, sigma_m: f64) -> Self {
        Self {
            t,
            source,
            position: None,
            score: f64::NAN,
            peak_ratio: f64::NAN,
            error: f64::NAN,
            search_px,
            search_m: f64::NAN,
            candidates: Vec::new(),
            latency_s: 0.0,
            delivered_t: None,
            sigma_m,
            d2: f64::NAN,
            outcome: None,
            skipped: None,
        }
    }
}

/// Time spent in each stage for one step, s.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct StageTimes {
    pub vo: f64,
    pub filter: f64,
    pub fix: f64,
}

/// One navigator step, with the truth beside it for evaluation.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Step {
    pub t: f64,
    pub estimate: LatLon,
    pub truth: LatLon,
    /// Estimate and truth in the local frame of the start, m.
    pub estimate_ne: (f64, f64),
    pub truth_ne: (f64, f64),
    /// Horizontal error, m.
    pub error: f64,
    pub position_std: f64,
    /// Position covariance (north, east), m².
    pub position_cov: [[f64; 2]; 2],
    pub yaw: f64,
    pub truth_yaw: f64,
    pub heading_error: f64,
    /// The odometry's fuse outcome; `None` on the first frame and when VO failed.
    pub odometry: Option<FuseOutcome>,
    /// Feature VO found no usable homography between this frame and the previous one.
    pub vo_failed: bool,
    /// VO-only dead reckoning (baseline), local frame, and its error, m.
    pub vo_only_ne: (f64, f64),
    pub vo_only_yaw: f64,
    pub vo_only_error: f64,
    /// VO + compass dead reckoning (baseline), local frame, and its error, m.
    pub vo_compass_ne: (f64, f64),
    pub vo_compass_yaw: f64,
    pub vo_compass_error: f64,
    /// Fixes-only baseline: the last usable fix, held; `None` before the first.
    pub fix_only_ne: Option<(f64, f64)>,
    pub fix_only_error: Option<f64>,
    /// The fix requested at this frame, if any, as it stood when requested (its filter
    /// outcome is set here only when it was fused in the same step).
    pub fix: Option<FixRecord>,
    /// Fix records whose answer reached the filter in this step (outcomes set).
    pub delivered: Vec<FixRecord>,
    /// The odometry's inlier correspondences (previous frame x, y → this frame x, y, px), when
    /// the source reports them; `fly` keeps them only until the step is observed.
    pub vo_matches: Vec<[f32; 4]>,
    pub health: Health,
    pub lost: bool,
    pub times: StageTimes,
}

/// What a fix request's answer does once it reaches the filter.
#[derive(Default)]
struct Plan {
    /// What to fuse, by fix-record index.
    fusions: Vec<(usize, PositionFix)>,
    /// The fixes-only baseline's new position.
    fix_only: Option<Ned>,
}

/// A fix answer on its way to the filter, available at `due` (request time + latency).
struct InFlight {
    due: f64,
    plan: Plan,
}

/// What one request decided: its record and its plan.
struct Decision {
    rec: FixRecord,
    plan: Plan,
}

impl Decision {
    fn none(rec: FixRecord) -> Self {
        Self { rec, plan: Plan::default() }
    }
}

struct Pending {
    t: f64,
    fix_ne: Ned,
    est_ne: Ned,
    record_index: usize,
}

/// A navigator flying one camera over frames, fixing against a reference map.
pub struct Navigator<'a> {
    cfg: NavConfig,
    vo: Box<dyn crate::vo::OdometrySource + 'a>,
    reference: &'a dyn MapSource,
    origin: LocalFrame,
    ekf: Ekf,
    dead_reckoning: Ekf,
    vo_compass: Ekf,
    last: Option<Frame>,
    last_compass_t: f64,
    last_fix_t: f64,
    vo_failures_in_a_row: u32,
    /// The last VO step that passed the per-step limits: (t1, v_x, v_y, ω) in the body frame.
    last_vo_rate: Option<(f64, f64, f64, f64)>,
    fix_only: Option<Ned>,
    pending: Option<Pending>,
    /// Every fix record so far (a pending one is updated when it is confirmed).
    fixes: Vec<FixRecord>,
    in_flight: Option<InFlight>,
    #[cfg(feature = "nn")]
    regression: Option<&'a crate::fix::regression::Regression>,
    #[cfg(feature = "nn")]
    retrieval: Option<&'a crate::fix::retrieval::Retrieval<'a>>,
}

impl<'a> Navigator<'a> {
    /// Starts at `start` (north/east 0 of the local frame) with heading `yaw` (rad), both
    /// uncertain by the initial state's σ.
    pub fn new(
        cfg: NavConfig,
        camera: Camera,
        reference: &'a dyn MapSource,
        start: LatLon,
        yaw: f64,
        t0: f64,
    ) -> Result<Self, NavError> {
        cfg.validate()?;
        let origin = LocalFrame::new(Geodetic::new(start.lat, start.lon, 0.0));
        // The speed is unknown at the start: a wide velocity σ lets the first odometry set it.
        let init = InitialState {
            t: t0,
            yaw,
            std_yaw: 3f64.to_radians(),
            std_velocity: 20.0,
            ..InitialState::default()
        };
        Ok(Self {
            cfg,
            vo: Box::new(FeatureOdometry::new(camera)),
            reference,
            origin,
            ekf: Ekf::new(cfg.filter, init)?,
            dead_reckoning: Ekf::new(cfg.filter, init)?,
            vo_compass: Ekf::new(cfg.filter, init)?,
            last: None,
            last_compass_t: f64::NEG_INFINITY,
            last_fix_t: t0,
            vo_failures_in_a_row: 0,
            last_vo_rate: None,
            fix_only: None,
            pending: None,
            fixes: Vec::new(),
            in_flight: None,
            #[cfg(feature = "nn")]
            regression: None,
            #[cfg(feature = "nn")]
            retrieval: None,
        })
    }

    /// Flies on another odometry source from now on (default: ORB features). Its camera must
    /// be the navigator's: the fix matcher uses that camera's intrinsics. (A `&mut` setter, not
    /// a by-value builder: a navigator holds three filters and is large to move.)
    pub fn set_odometry(&mut self, vo: Box<dyn crate::vo::OdometrySource + 'a>) {
        self.vo = vo;
    }

    /// Takes every absolute fix from direct regression from now on.
    #[cfg(feature = "nn")]
    pub fn set_regression(&mut self, r: &'a crate::fix::regression::Regression) {
        self.regression = Some(r);
    }

    /// Takes every absolute fix from retrieval from now on (with a regression set too, it
    /// answers the frames that retrieval refuses).
    #[cfg(feature = "nn")]
    pub fn set_retrieval(&mut self, r: &'a crate::fix::retrieval::Retrieval<'a>) {
        self.retrieval = Some(r);
    }

    /// Installs the plugins that are set.
    pub fn install(&mut self, p: Plugins<'a>) {
        if let Some(v) = p.vo {
            self.vo = v;
        }
        #[cfg(feature = "nn")]
        if let Some(r) = p.regression {
            self.regression = Some(r);
        }
        #[cfg(feature = "nn")]
        if let Some(r) = p.retrieval {
            self.retrieval = Some(r);
        }
    }

    /// The odometry source's name.
    pub fn odometry_name(&self) -> &'static str {
        self.vo.name()
    }

    pub fn filter(&self) -> &Ekf {
        &self.ekf
    }

    pub fn config(&self) -> &NavConfig {
        &self.cfg
    }

    /// The local frame (north/east metres) the filter works in.
    pub fn origin(&self) -> &LocalFrame {
        &self.origin
    }

    /// The frame of the last step.
    pub fn last_frame(&self) -> Option<&Frame> {
        self.last.as_ref()
    }

    /// Every fix requested so far.
    pub fn fixes(&self) -> &[FixRecord] {
        &self.fixes
    }

    fn estimate_ne(&self) -> Ned {
        let s = self.ekf.state();
        Ned::new(s.p_n, s.p_e, 0.0)
    }

    fn lost(&self) -> bool {
        self.vo_failures_in_a_row >= self.cfg.lost_after_vo_failures
            || matches!(self.ekf.health(), Health::DeadReckoning)
    }

    /// A map fix at `t`, `ne`, with the configured σ.
    fn map_fix(&self, t: f64, ne: Ned) -> PositionFix {
        let cov = Matrix2::identity() * self.cfg.fix_sigma.powi(2);
        PositionFix { t, north: ne.n, east: ne.e, cov, shares_bias: false, bias_loading: 1.0 }
    }

    /// One direct regression fix for `frame`, to be fused with its own covariance (the
    /// filter's gate is the only check: the covariance already says how far to trust it).
    /// `idx` is the index its record will have.
    #[cfg(feature = "nn")]
    fn regression_fix(&self, r: &crate::fix::regression::Regression, frame: &Frame, idx: usize) -> Decision {
        let t = frame.truth.t;
        let k = self.vo.camera().intrinsics;
        let mpp = frame.sensors.baro_alt / k.fx;
        let truth_ne = self.origin.latlon_to_ned(frame.truth.position);
        let mut rec = FixRecord::requested(t, FixSource::Regression, 0, f64::NAN);
        let yaw = self.ekf.state().yaw;
        let o = match r.locate(&frame.image.data, k.width, k.height, mpp, yaw) {
            Ok(o) => o,
            Err(e) => {
                rec.skipped = Some(FixSkip::NoMatch(e.to_string()));
                return Decision::none(rec);
            }
        };
        let fix = match o.result {
            Ok(f) => f,
            Err(why) => {
                rec.skipped = Some(FixSkip::Refused(why.to_string()));
                return Decision::none(rec);
            }
        };
        self.answer(rec, fix.position, fix.covariance(), truth_ne, idx)
    }

    /// A fix source's answer at `position` with covariance `cov` (north, east, m²), to be fused
    /// at its frame's time; `truth_ne` for the record's error only. When the filter models an
    /// offset shared by fixes (`[nav.filter] fix_bias_std` > 0, EQUATIONS.md §2c), a regression
    /// fix carries it: its covariance, the whole error's, is split into the shared part σ_b² I
    /// (at most 80% of its smallest variance) and the rest, which is fused as the fix's own.
    fn answer(
        &self,
        mut rec: FixRecord,
        position: LatLon,
        cov: Matrix2<f64>,
        truth_ne: Ned,
        idx: usize,
    ) -> Decision {
        let ne = self.origin.latlon_to_ned(position);
        rec.position = Some(position);
        rec.sigma_m = cov.symmetric_eigenvalues().max().max(0.0).sqrt();
        rec.error = (ne.n - truth_ne.n).hypot(ne.e - truth_ne.e);
        let d = nalgebra::Vector2::new(ne.n - truth_ne.n, ne.e - truth_ne.e);
        rec.d2 = cov.cholesky().map_or(f64::NAN, |c| d.dot(&c.solve(&d)));
        let sb = self.ekf.config().fix_bias_std;
        let pf = match own_part(&cov, sb, self.cfg.fix_bias_share) {
            Some((own, a)) if rec.source == FixSource::Regression => PositionFix {
                t: rec.t,
                north: ne.n,
                east: ne.e,
                cov: own,
                shares_bias: true,
                bias_loading: a,
            },
            _ => {
                PositionFix { t: rec.t, north: ne.n, east: ne.e, cov, shares_bias: false, bias_loading: 1.0 }
            }
        };
        Decision { rec, plan: Plan { fusions: vec![(idx, pf)], fix_only: Some(ne) } }
    }

    /// One retrieval fix for `frame`: the index searched within the radius that the filter's
    /// σ allows (the whole map when `lost`), fused with the verification's covariance.
    #[cfg(feature = "nn")]
    fn retrieval_fix(
        &self,
        r: &crate::fix::retrieval::Retrieval,
        frame: &Frame,
        lost: bool,
        idx: usize,
    ) -> Decision {
        let t = frame.truth.t;
        let k = self.vo.camera().intrinsics;
        let mpp = frame.sensors.baro_alt / k.fx;
        let truth_ne = self.origin.latlon_to_ned(frame.truth.position);
        let mut rec = FixRecord::requested(t, FixSource::Retrieval, 0, f64::NAN);
        let floor = if lost { self.cfg.retrieval_lost_radius_m } else { self.cfg.retrieval_radius_min_m };
        let radius = (self.cfg.retrieval_radius_sigmas * self.ekf.position_std()).max(floor);
        rec.search_m = radius;
        let near = self.origin.to_geodetic(self.estimate_ne()).latlon();
        let area = radius.is_finite().then_some((near, radius));
        let yaw = self.ekf.state().yaw;
        let o = match r.locate_within(&frame.image.data, k.width, k.height, mpp, yaw, area) {
            Ok(o) => o,
            Err(e) => {
                rec.skipped = Some(FixSkip::NoMatch(e.to_string()));
                return Decision::none(rec);
            }
        };
        rec.candidates = o
            .candidates
            .iter()
            .map(|c| FixCandidate {
                position: c.place,
                similarity: c.hit.similarity,
                score: c.verified.as_ref().map(|m| m.score),
            })
            .collect();
        let fix = match o.result {
            Ok(f) => f,
            Err(why) => {
                rec.skipped = Some(FixSkip::Refused(why.to_string()));
                return Decision::none(rec);
            }
        };
        rec.score = fix.score;
        rec.peak_ratio = fix.refined.peak_ratio();
        let c = fix.covariance;
        self.answer(rec, fix.position, Matrix2::new(c[0][0], c[0][1], c[1][0], c[1][1]), truth_ne, idx)
    }

    /// Requests and checks one map fix for `frame` (`idx`: the index its record will have).
    fn fix(&mut self, frame: &Frame, lost: bool, idx: usize) -> Decision {
        let t = frame.truth.t;
        let k = self.vo.camera().intrinsics;
        let mpp = frame.sensors.baro_alt / k.fx;
        let mut ncc = self.cfg.ncc;
        if lost {
            ncc.search_width = ncc.search_width.max(self.cfg.lost_search_px);
            ncc.search_height = ncc.search_height.max(self.cfg.lost_search_px);
        }
        let mut prior = self.origin.to_geodetic(self.estimate_ne()).latlon();
        if lost && self.ekf.position_std() > self.cfg.coarse_above_std && self.cfg.coarse_factor > 1 {
            // Coarse to fine: the frame and the reference at `coarse_factor`× the pixel size.
            if let Some(Ok((small, sw, sh))) =
                crate::cv::downsample(&frame.image.data, k.width, k.height, self.cfg.coarse_factor)
            {
                let cmpp = mpp * self.cfg.coarse_factor as f64;
                let mut c = self.cfg.ncc;
                c.search_width = c.search_width.max(sw + 16);
                c.search_height = c.search_height.max(sh + 16);
                c.peak_exclusion = (c.peak_exclusion / self.cfg.coarse_factor as i32).max(2);
                let yaw = self.ekf.state().yaw;
                if let Ok(m) = match_frame(&small, sw, sh, cmpp, yaw, prior, self.reference, &c)
                    && m.score >= self.cfg.min_fix_score
                    && m.peak_ratio() >= self.cfg.min_peak_ratio
                {
                    prior = m.position;
                }
            }
        }
        let truth_ne = self.origin.latlon_to_ned(frame.truth.position);
        let mut rec = FixRecord::requested(t, FixSource::Ncc, ncc.search_width, self.cfg.fix_sigma);
        let yaw = self.ekf.state().yaw;
        let mut result =
            match_frame(&frame.image.data, k.width, k.height, mpp, yaw, prior, self.reference, &ncc);
        // A wide window near the edge of the map: shrink it until it fits.
        while matches!(result, Err(crate::fix::FixError::Map(_)))
            && ncc.search_width > self.cfg.ncc.search_width
        {
            ncc.search_width = (ncc.search_width - 100).max(self.cfg.ncc.search_width);
            ncc.search_height = (ncc.search_height - 100).max(self.cfg.ncc.search_height);
            rec.search_px = ncc.search_width;
            result = match_frame(&frame.image.data, k.width, k.height, mpp, yaw, prior, self.reference, &ncc);
        }
        let m: NccMatch = match result {
            Ok(m) => m,
            Err(e) => {
                rec.skipped = Some(FixSkip::NoMatch(e.to_string()));
                return Decision::none(rec);
            }
        };
        let ne = self.origin.latlon_to_ned(m.position);
        rec.position = Some(m.position);
        rec.score = m.score;
        rec.peak_ratio = m.peak_ratio();
        rec.error = (ne.n - truth_ne.n).hypot(ne.e - truth_ne.e);
        rec.d2 = (rec.error / self.cfg.fix_sigma).powi(2);
        if m.score < self.cfg.min_fix_score {
            rec.skipped = Some(FixSkip::WeakPeak);
            return Decision::none(rec);
        }
        if m.peak_ratio() < self.cfg.min_peak_ratio {
            rec.skipped = Some(FixSkip::Ambiguous);
            return Decision::none(rec);
        }
        let mut fusions = Vec::new();
        let est = self.estimate_ne();
        if self.ekf.position_std() > self.cfg.confirm_above_std {
            match self.pending.take() {
                Some(p) => {
                    // The two fixes' difference against the filter's (VO-driven) motion.
                    let d = ((ne.n - p.fix_ne.n) - (est.n - p.est_ne.n))
                        .hypot((ne.e - p.fix_ne.e) - (est.e - p.est_ne.e));
                    if d <= self.cfg.confirm_tolerance && t - p.t < 2.0 {
                        fusions.push((p.record_index, self.map_fix(p.t, p.fix_ne)));
                        self.fixes[p.record_index].skipped = None;
                        fusions.push((idx, self.map_fix(t, ne)));
                    } else {
                        self.fixes[p.record_index].skipped = Some(FixSkip::Disagreed);
                        self.pending = Some(Pending { t, fix_ne: ne, est_ne: est, record_index: idx });
                        rec.skipped = Some(FixSkip::Pending);
                    }
                }
                None => {
                    self.pending = Some(Pending { t, fix_ne: ne, est_ne: est, record_index: idx });
                    rec.skipped = Some(FixSkip::Pending);
                }
            }
        } else {
            self.pending = None;
            fusions.push((idx, self.map_fix(t, ne)));
        }
        Decision { rec, plan: Plan { fusions, fix_only: Some(ne) } }
    }

    /// Fuses an answer that has reached the filter at `now`; the records it touched are
    /// appended to `delivered`.
    fn deliver(&mut self, f: Plan, now: f64, delivered: &mut Vec<FixRecord>) {
        for (i, pf) in f.fusions {
            let o = self.ekf.fuse_position(&pf);
            let r = &mut self.fixes[i];
            r.outcome = Some(o);
            r.delivered_t = Some(now);
            delivered.push(r.clone());
        }
        if f.fix_only.is_some() {
            self.fix_only = f.fix_only;
        }
    }

    /// Asks the configured fix source: retrieval (then regression for what it refuses),
    /// regression, or the NCC map matcher.
    fn request_fix(&mut self, frame: &Frame, lost: bool, idx: usize) -> Decision {
        #[cfg(feature = "nn")]
        {
            if let Some(r) = self.retrieval {
                let d = self.retrieval_fix(r, frame, lost, idx);
                return match (d.plan.fusions.is_empty(), self.regression) {
                    (true, Some(g)) => {
                        let mut e = self.regression_fix(g, frame, idx);
                        // Keep what retrieval saw: its candidates and the radius it searched.
                        e.rec.candidates = d.rec.candidates;
                        e.rec.search_m = d.rec.search_m;
                        e
                    }
                    _ => d,
                };
            }
            if let Some(g) = self.regression {
                return self.regression_fix(g, frame, idx);
            }
        }
        self.fix(frame, lost, idx)
    }

    /// Processes one frame: odometry from the previous frame, then a fix when due.
    pub fn step(&mut self, frame: Frame) -> Step {
        let mut times = StageTimes::default();
        let alt = frame.sensors.baro_alt;
        let t = frame.truth.t;
        let mut odometry = None;
        let mut vo_failed = false;
        let mut vo_matches = Vec::new();
        if let Some(prev) = &self.last {
            let c = Instant::now();
            let att = |f: &Frame| crate::vo::Attitude { roll: f.sensors.roll, pitch: f.sensors.pitch };
            let attitude = self.cfg.level_with_attitude.then(|| [att(prev), att(&frame)]);
            let (m, matches) = self.vo.odometry_detailed(
                &prev.image.data,
                prev.truth.t,
                &frame.image.data,
                t,
                alt,
                attitude,
            );
            vo_matches = matches;
            times.vo = c.elapsed().as_secs_f64();
            let c = Instant::now();
            let m = m.and_then(|m| {
                let dt = (m.t1 - m.t0).max(1e-3);
                if m.dtheta.abs().to_degrees() > self.cfg.max_turn_rate_deg_s * dt {
                    Err(format!("turn {:.1}° in {dt:.2} s", m.dtheta.to_degrees()))
                } else if m.dx.hypot(m.dy) > self.cfg.max_speed * dt {
                    Err(format!("{:.1} m in {dt:.2} s", m.dx.hypot(m.dy)))
                } else {
                    let rate = (m.t1, m.dx / dt, m.dy / dt, m.dtheta / dt);
                    let verdict = match self.last_vo_rate {
                        Some((t, vx, vy, w)) => {
                            let gap = (m.t1 - t).max(dt);
                            let dv = (rate.1 - vx).hypot(rate.2 - vy);
                            let dw = (rate.3 - w).abs().to_degrees();
                            let (lv, lw) = (
                                self.cfg.max_accel * gap + self.cfg.vo_rate_slack,
                                self.cfg.max_yaw_accel_deg_s2 * gap + self.cfg.vo_yaw_rate_slack_deg_s,
                            );
                            if dv > lv {
                                Err(format!("velocity jumps by {dv:.2} m/s (limit {lv:.2})"))
                            } else if dw > lw {
                                Err(format!("turn rate jumps by {dw:.1}°/s (limit {lw:.1})"))
                            } else {
                                Ok(m)
                            }
                        }
                        None => Ok(m),
                    };
                    self.last_vo_rate = Some(rate);
                    verdict
                }
            });
            match m {
                Ok(m) => {
                    odometry = Some(self.ekf.fuse_odometry(&m));
                    self.dead_reckoning.fuse_odometry(&m);
                    self.vo_compass.fuse_odometry(&m);
                    self.vo_failures_in_a_row = 0;
                }
                Err(_) => {
                    vo_failed = true;
                    self.vo_failures_in_a_row += 1;
                }
            }
            times.filter = c.elapsed().as_secs_f64();
        }
        let c = Instant::now();
        self.ekf.predict(t);
        self.dead_reckoning.predict(t);
        self.vo_compass.predict(t);
        if self.cfg.compass_every > 0.0 && t - self.last_compass_t >= self.cfg.compass_every - 1e-9 {
            self.last_compass_t = t;
            let h = HeadingFix {
                t,
                heading: frame.sensors.compass_heading,
                var: self.cfg.compass_sigma_deg.to_radians().powi(2),
            };
            self.ekf.fuse_heading(&h);
            self.vo_compass.fuse_heading(&h);
        }
        // A fix answer that has arrived by now is fused at its own frame's time.
        let mut delivered = Vec::new();
        if let Some(f) = self.in_flight.take_if(|f| f.due <= t + 1e-9) {
            self.deliver(f.plan, t, &mut delivered);
        }
        times.filter += c.elapsed().as_secs_f64();

        let lost = self.lost();
        // One fix worker: no request while an answer is on its way.
        let due = self.in_flight.is_none()
            && (t - self.last_fix_t >= self.cfg.fix_every
                || self.ekf.position_std() > self.cfg.fix_when_std_above
                || self.pending.is_some()
                || (lost && t - self.last_fix_t >= self.cfg.lost_fix_every - 1e-9));
        let mut fix = None;
        if due {
            let c = Instant::now();
            let idx = self.fixes.len();
            let d = self.request_fix(&frame, lost, idx);
            let took = c.elapsed().as_secs_f64();
            times.fix = took;
            let latency = match self.cfg.fix_latency {
                FixLatency::Immediate => 0.0,
                FixLatency::Measured => took,
                FixLatency::Fixed => self.cfg.fix_latency_s,
            };
            let mut rec = d.rec;
            rec.latency_s = latency;
            self.fixes.push(rec);
            if latency <= 0.0 {
                let c = Instant::now();
                self.deliver(d.plan, t, &mut delivered);
                times.filter += c.elapsed().as_secs_f64();
            } else {
                self.in_flight = Some(InFlight { due: t + latency, plan: d.plan });
            }
            fix = Some(self.fixes[idx].clone());
            self.last_fix_t = t;
        }

        let est = self.estimate_ne();
        let estimate = self.origin.to_geodetic(est).latlon();
        let truth = frame.truth.position;
        let g = self.origin.latlon_to_ned(truth);
        let dr = self.dead_reckoning.state();
        let dc = self.vo_compass.state();
        let pc = self.ekf.position_covariance();
        let step = Step {
            t,
            estimate,
            truth,
            estimate_ne: (est.n, est.e),
            truth_ne: (g.n, g.e),
            error: (est.n - g.n).hypot(est.e - g.e),
            position_std: self.ekf.position_std(),
            position_cov: [[pc[(0, 0)], pc[(0, 1)]], [pc[(1, 0)], pc[(1, 1)]]],
            yaw: self.ekf.state().yaw,
            truth_yaw: frame.truth.yaw,
            heading_error: crate::geo::wrap_pi(self.ekf.state().yaw - frame.truth.yaw),
            odometry,
            vo_failed,
            vo_only_ne: (dr.p_n, dr.p_e),
            vo_only_yaw: dr.yaw,
            vo_compass_ne: (dc.p_n, dc.p_e),
            vo_compass_yaw: dc.yaw,
            vo_compass_error: (dc.p_n - g.n).hypot(dc.p_e - g.e),
            vo_only_error: (dr.p_n - g.n).hypot(dr.p_e - g.e),
            fix_only_ne: self.fix_only.map(|f| (f.n, f.e)),
            fix_only_error: self.fix_only.map(|f| (f.n - g.n).hypot(f.e - g.e)),
            fix,
            delivered,
            vo_matches,
            health: self.ekf.health(),
            lost,
            times,
        };
        self.last = Some(frame);
        step
    }
}

/// The part of a fix's covariance `cov` (its whole error's) that is its own when the filter
/// models an offset of σ `sb` shared by the fixes (EQUATIONS.md §2c): cov − s I with s = σ_b²,
/// at most 80% of cov's smallest variance so that the rest stays positive definite. None when
/// no offset is modelled (`sb` 0) or `cov` is not a covariance.
fn own_part(cov: &Matrix2<f64>, sb: f64, share: f64) -> Option<(Matrix2<f64>, f64)> {
    let min = cov.symmetric_eigenvalues().min();
    if !(sb > 0.0 && sb.is_finite() && min.is_finite() && min > 0.0) {
        return None;
    }
    // The variance the fix shares: the fraction `share` of its smallest variance, or σ_b² at
    // most 80% of it. The offset is loaded by a with a² σ_b² that variance (EQUATIONS.md §2c,
    // eq. 15b), so that the filter's model of the fix's whole error is its covariance: a fix
    // sharper than the offset carries only the part of it that it can hold.
    let shared = if share > 0.0 { share * min } else { (sb * sb).min(0.8 * min) };
    Some((cov - Matrix2::identity() * shared, shared.sqrt() / sb))
}

#[cfg(test)]
mod shared_offset_tests {
    use super::*;

    #[test]
    fn the_own_part_leaves_the_shared_variance_out() {
        let c = Matrix2::new(25.0, 5.0, 5.0, 36.0);
        // σ_b 4 m: 16 m² out of each variance, the cross term kept, the whole offset carried.
        let (own, a) = own_part(&c, 4.0, 0.0).unwrap();
        assert!((own - Matrix2::new(9.0, 5.0, 5.0, 20.0)).abs().max() < 1e-12, "{own}");
        assert!((a - 1.0).abs() < 1e-12, "{a}");
        // A fix sharper than the offset keeps a fifth of its smallest variance and carries the
        // offset scaled to the rest: a² σ_b² = 0.8 × 4 m².
        let small = Matrix2::identity() * 4.0;
        let (own, a) = own_part(&small, 4.0, 0.0).unwrap();
        assert!((own - Matrix2::identity() * 0.8).abs().max() < 1e-12, "{own}");
        assert!((a * a * 16.0 - 3.2).abs() < 1e-12, "{a}");
        assert!(own.cholesky().is_some());
        assert!(own_part(&c, 0.0, 0.0).is_none());
        assert!(own_part(&c, f64::NAN, 0.0).is_none());
        assert!(own_part(&Matrix2::new(1.0, 2.0, 2.0, 1.0), 1.0, 0.0).is_none());
    }

    #[test]
    fn a_share_splits_every_fix_in_the_same_proportion() {
        // ρ₀ 0.6: 60% of the smallest variance shared, whatever the fix's size; the filter's
        // model of the whole error, own + a² σ_b² I, is the fix's covariance.
        for (c, sb) in [
            (Matrix2::new(25.0, 5.0, 5.0, 36.0), 4.5),
            (Matrix2::new(400.0, 0.0, 0.0, 100.0), 4.5),
            (Matrix2::identity() * 2.0, 1.0),
        ] {
            let min = c.symmetric_eigenvalues().min();
            let (own, a) = own_part(&c, sb, 0.6).unwrap();
            let whole = own + Matrix2::identity() * (a * sb).powi(2);
            assert!((whole - c).abs().max() < 1e-9, "{whole} against {c}");
            assert!(((a * sb).powi(2) - 0.6 * min).abs() < 1e-9);
            assert!(own.cholesky().is_some(), "{own}");
        }
    }

    #[test]
    fn a_share_outside_zero_to_one_is_refused_by_name() {
        for v in [-0.1, 1.0, 1.5, f64::NAN, f64::INFINITY] {
            let cfg = NavConfig { fix_bias_share: v, ..NavConfig::default() };
            let e = cfg.validate().unwrap_err();
            assert_eq!(e.field, "fix_bias_share", "{v}");
        }
        // A share without the offset state would be ignored: refused instead.
        let e = NavConfig { fix_bias_share: 0.59, ..NavConfig::default() }.validate().unwrap_err();
        assert!(e.field == "fix_bias_share" && e.reason.contains("fix_bias_std"), "{e}");
        let mut ok = NavConfig { fix_bias_share: 0.59, ..NavConfig::default() };
        ok.filter.fix_bias_std = 4.5;
        assert!(ok.validate().is_ok());
    }
}
