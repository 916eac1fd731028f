use super::*;

/// Navigator settings.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NavConfig {
    /// Request a map fix every this many seconds (default 5).
    pub fix_every: f64,
    /// ... and whenever the position σ exceeds this, m (default 8).
    pub fix_when_std_above: f64,
    /// σ given to a map fix, m (default 2: DATA.md's cross-date p95 is 2.5 m), or, where
    /// that is larger, in pixels of the coarser of the frame's and the map's ground
    /// resolution the larger of `fix_sigma_px` and `fix_sigma_ratio_px` / (r − 1), r the
    /// match's best/second peak ratio (defaults 0.1 and 0.2). Calibrated on the 117 NCC fixes
    /// of the Chicago (10 m) and Georgia (12.2 m) loops with the heading search (docs/areas.md):
    /// all have r ≥ 2 and errors of at most 0.12 px (median 0.02–0.06 px), so every one lies
    /// within 1.1σ. The likelihood's best (0.02 px, k 0.05) is the same-date simulator's and
    /// leaves some 5σ out; these keep about 4× that for a real camera against an older map,
    /// and k covers the peaks barely above `min_peak_ratio` that those loops did not have.
    pub fix_sigma: f64,
    pub fix_sigma_px: f64,
    pub fix_sigma_ratio_px: f64,
    /// A map fix also searches the frame's rotation up to `fix_heading_search_deg` either side
    /// of the filter's heading, in steps of `fix_heading_step_deg` (defaults 5° and 1°; 0:
    /// off), matches again at the heading found and gives it to the filter as a heading fix of
    /// σ `fix_heading_sigma_gain` × the fix's σ in ground pixels (the larger of its pixel
    /// term and the 2 m `fix_sigma` over the ground pixel) over the frame's half width (rad),
    /// once the filter has taken the fix's position. The gain, 3.15, is the 68.3% quantile of
    /// |error| / (gain × the pixel term's σ) over the 115 headings of the Chicago and Georgia
    /// loops (errors 0.01–0.19°, all within 1.7σ); the metre floor only widens it. Where it
    /// could not be finer than the step (Longmont's 2 m over 0.45 m pixels: 5°), the search
    /// does not run.
    pub fix_heading_search_deg: f64,
    pub fix_heading_step_deg: f64,
    pub fix_heading_sigma_gain: f64,
    /// ... for a match whose best/second peak ratio is at least this (default 2: every one of
    /// those 115 headings; below it, on the Longmont loop's first turns at r 1.1–1.45, the
    /// search's headings were 1–5° off at σ 0.5–0.7°).
    pub fix_heading_min_peak_ratio: f64,
    /// The odometry's covariance is scaled by a factor that the mean NIS of each
    /// `vo_noise_adapt_fixes` position fixes (accepted or rejected by the gate) moves, between 1 and
    /// `vo_noise_factor_max` (defaults 6 and 100; 0: off): `Navigator::adapt_vo_noise`.
    pub vo_noise_adapt_fixes: u32,
    pub vo_noise_factor_max: f64,
    /// Least NCC peak score for a fix to be used (default 0.15; correct cross-date matches
    /// over the Longmont survey score 0.24–0.8).
    pub min_fix_score: f64,
    /// Least ratio of the best to the second-best peak (default 1.1).
    pub min_peak_ratio: f64,
    /// Above this position σ (m), a fix must be confirmed by the next frame's (default 6).
    pub confirm_above_std: f64,
    /// Two fixes agree when their difference matches the VO motion within this, m (default 3),
    /// scaled by the fix's σ over `fix_sigma` where the fix states a larger σ than that.
    pub confirm_tolerance: f64,
    /// VO failures in a row that count as lost track (default 5).
    pub lost_after_vo_failures: u32,
    /// After a VO failure, the next frames are measured from the last frame VO answered for,
    /// over the longer interval (the filter's clone is still at that frame), for up to this many
    /// failed frames in a row; then the reference moves on to the newest frame (default 5: half
    /// a second at 10 Hz, 14 px of motion at the survey's speed; 0: always the frame before).
    /// The motion of a short gap is measured, not coasted through: a turn keeps its rotation.
    pub vo_bridge_frames: u32,
    /// VO's baseline: each frame is measured against the keyframe (the last frame whose step
    /// was fused, or the one before it), and a step is fused only once the image has moved by
    /// `vo_min_baseline_px` (the translation · fx / altitude plus the rotation · the frame's
    /// half-diagonal) or spans `vo_max_baseline_s`; the frame then becomes the keyframe. A
    /// shorter step is neither fused nor a failure. At 8000 m and 60 m/s the ground moves
    /// 0.2 px per frame at 10 Hz, where a frame-to-frame step's sub-pixel error would be most
    /// of the motion. Defaults 2 px and 1 s (below the filter's 2 s delay horizon, which a
    /// step's start must stay inside); the Longmont flights move 2.3–2.8 px per frame and so
    /// fuse every frame; 0 px fuses every step.
    pub vo_min_baseline_px: f64,
    pub vo_max_baseline_s: f64,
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
    /// Frames wider than this (px, default 320) are map-matched at an integer fraction of their
    /// resolution (area-averaged), so that the matcher's windows (`ncc.search_width`,
    /// `lost_search_px`, set for a 320 px wide frame) cover the same ground at any frame size.
    pub fix_match_width: u32,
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
    /// by tens of degrees (measured: 110° over a featureless patch, tests/it/lost_track.rs). The σ
    /// is above the simulated 2° noise to leave room for a real compass's bias; at 1 Hz the
    /// filter does not average the noise down to a false precision.
    pub compass_every: f64,
    pub compass_sigma_deg: f64,
    /// σ of a GNSS reading, each horizontal axis, m, where the receiver states none (default
    /// 2.5: a single-frequency receiver in open sky, u-blox's NEO-M8 datasheet gives 2.5 m
    /// CEP; one that states its own, MAVLink's `h_acc`, is judged by that). GNSS readings are never fused:
    /// each is compared with the estimate ([`GnssCheck`](super::GnssCheck)), and one whose
    /// squared Mahalanobis distance under the estimate's and the reading's covariance exceeds
    /// `gnss_gate` (default 13.8: χ²₂ at 99.9%) disagrees: GNSS jammed, spoofed or the
    /// estimate off.
    pub gnss_sigma_m: f64,
    pub gnss_gate: f64,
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
    /// at 0.3 Hz (tests/it/nav.rs): unlevelled the flight diverges (270 m); levelled with a
    /// 0.005° AHRS, fused 2.67 m, no VO failure (level flight: 1.66 m); with 0.02°, 288 of 600
    /// steps fail the VO consistency gate (0.06 m of false motion per frame and axis) unless
    /// the telemetry states the AHRS's σ (`Telemetry::roll_sigma`, `pitch_sigma`): the
    /// levelled step then carries h²(σ₁² + σ₂²) more variance per axis and the gate allows for
    /// it (0 failures, tests/it/run.rs).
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
    /// The feature VO's detector and matcher (`[nav.orb]`; default 1000 features on frames
    /// stretched at 1%, docs/camera.md).
    pub orb: crate::vo::feature::OrbConfig,
    /// With `[nav.filter] fix_bias_std` > 0, how a fix whose answer says it shares an offset
    /// (the NCC matcher's and the regression's) splits its covariance between the offset and
    /// its own error (EQUATIONS.md §2c). ρ₀ in (0, 1): that fraction of each fix's smallest
    /// variance is shared, the offset loaded per fix (eq. 15b), so that fixes whose σ differ
    /// share the same part of their error; 0: σ_b² of each variance, at most 80% of the
    /// smallest. Default 0.35 with `fix_bias_std` 1.2 m and `fix_bias_length` 113 m, the NCC
    /// fixes' sharing that `pilotage eval ncc` fits on a walk of its own (1.41 m² shared,
    /// decaying over 113 m: 0.35 of the 2 m fix's 4 m²; docs/camera.md). Consecutive frames see
    /// the same ground and the two map dates are registered to each other to about a metre, so
    /// fixes a few frames apart have nearly the same error, and while lost a fix comes every
    /// frame. `pilotage eval regress --validation --effects clean` fits the regression card's
    /// (0.65, 4.7 m, 67 m; fixtures/configs/regression-fixes.toml). Sources share one offset
    /// state.
    pub fix_bias_share: f64,
    /// A `[nav.filter]` table in a file sets only the fields it names; the others keep the
    /// navigator's defaults below (not the filter crate's own, which differ).
    #[serde(deserialize_with = "filter_over_nav_defaults")]
    pub filter: crate::filters::Config,
}

pub(super) fn filter_over_nav_defaults<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> Result<crate::filters::Config, D::Error> {
    fields_over(&NavConfig::default().filter, d, "[nav.filter]")
}

/// Deserializes a TOML table as `base` with the fields the table names replaced: the others
/// keep `base`'s values (a `#[serde(deserialize_with)]` for a table whose defaults are not its
/// type's `Default`). Unknown fields are refused as `T` refuses them; `table` names the table
/// in the error when it is not one.
pub fn fields_over<'de, T, D>(base: &T, d: D, table: &str) -> Result<T, D::Error>
where
    T: serde::Serialize + serde::de::DeserializeOwned,
    D: serde::Deserializer<'de>,
{
    use serde::Deserialize;
    use serde::de::Error;
    let given = toml::Value::deserialize(d)?;
    let mut merged = toml::Value::try_from(base).map_err(D::Error::custom)?;
    match (&mut merged, given) {
        (toml::Value::Table(b), toml::Value::Table(g)) => {
            for (k, v) in g {
                b.insert(k, v);
            }
        }
        _ => return Err(D::Error::custom(format!("{table} must be a table"))),
    }
    merged.try_into().map_err(D::Error::custom)
}

impl Default for NavConfig {
    fn default() -> Self {
        Self {
            fix_every: 5.0,
            fix_when_std_above: 8.0,
            fix_sigma: 2.0,
            fix_sigma_px: 0.1,
            fix_sigma_ratio_px: 0.2,
            fix_heading_search_deg: 5.0,
            fix_heading_step_deg: 1.0,
            fix_heading_sigma_gain: 3.15,
            fix_heading_min_peak_ratio: 2.0,
            vo_noise_adapt_fixes: 6,
            vo_noise_factor_max: 100.0,
            min_fix_score: 0.15,
            min_peak_ratio: 1.1,
            confirm_above_std: 6.0,
            confirm_tolerance: 3.0,
            lost_after_vo_failures: 5,
            vo_bridge_frames: 5,
            vo_min_baseline_px: 2.0,
            vo_max_baseline_s: 1.0,
            lost_search_px: 800,
            lost_fix_every: 0.0,
            coarse_above_std: 30.0,
            coarse_factor: 4,
            fix_match_width: 320,
            max_turn_rate_deg_s: 60.0,
            max_speed: 40.0,
            max_accel: 8.0,
            vo_rate_slack: 0.3,
            max_yaw_accel_deg_s2: 300.0,
            vo_yaw_rate_slack_deg_s: 3.0,
            compass_every: 1.0,
            compass_sigma_deg: 3.0,
            gnss_sigma_m: 2.5,
            gnss_gate: 13.8,
            fix_latency: FixLatency::Measured,
            fix_latency_s: 0.25,
            level_with_attitude: false,
            retrieval_radius_sigmas: 4.0,
            retrieval_radius_min_m: 60.0,
            retrieval_lost_radius_m: 400.0,
            ncc: NccConfig::default(),
            orb: crate::vo::feature::OrbConfig::default(),
            fix_bias_share: 0.35,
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
                fix_bias_std: 1.2,
                fix_bias_length: 113.0,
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
    /// The map matcher's settings as the default fix source takes them.
    pub fn ncc_fix(&self) -> crate::fix::ncc::NccFixConfig {
        crate::fix::ncc::NccFixConfig {
            ncc: self.ncc,
            sigma_m: self.fix_sigma,
            sigma_px: self.fix_sigma_px,
            sigma_ratio_px: self.fix_sigma_ratio_px,
            min_score: self.min_fix_score,
            min_peak_ratio: self.min_peak_ratio,
            lost_search_px: self.lost_search_px,
            coarse_above_std: self.coarse_above_std,
            coarse_factor: self.coarse_factor,
            match_width: self.fix_match_width,
            heading_search_deg: self.fix_heading_search_deg,
            heading_step_deg: self.fix_heading_step_deg,
            heading_margin_px: 8,
            heading_sigma_gain: self.fix_heading_sigma_gain,
            heading_min_peak_ratio: self.fix_heading_min_peak_ratio,
        }
    }

    /// The radius a retrieval fix source searches around the estimate.
    #[cfg(feature = "nn")]
    pub fn retrieval_radius(&self) -> crate::fix::retrieval::SearchRadius {
        crate::fix::retrieval::SearchRadius {
            sigmas: self.retrieval_radius_sigmas,
            min_m: self.retrieval_radius_min_m,
            lost_m: self.retrieval_lost_radius_m,
        }
    }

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
        if let Err((field, value, reason)) = self.orb.validate() {
            return bad(field, value, reason);
        }
        if !(self.gnss_sigma_m.is_finite() && self.gnss_sigma_m > 0.0) {
            return bad("gnss_sigma_m", self.gnss_sigma_m, "must be finite and > 0");
        }
        if !(self.gnss_gate.is_finite() && self.gnss_gate > 0.0) {
            return bad("gnss_gate", self.gnss_gate, "must be finite and > 0");
        }
        if !finite_nonneg(self.vo_min_baseline_px) {
            return bad("vo_min_baseline_px", self.vo_min_baseline_px, "must be finite and ≥ 0");
        }
        if !(self.vo_max_baseline_s.is_finite()
            && self.vo_max_baseline_s > 0.0
            && self.vo_max_baseline_s < self.filter.delay_horizon)
        {
            return bad(
                "vo_max_baseline_s",
                self.vo_max_baseline_s,
                "must be > 0 and below filter.delay_horizon: a step must start inside the filter's history",
            );
        }
        if self.fix_match_width < 16 {
            return bad("fix_match_width", self.fix_match_width as f64, "must be at least 16 px");
        }
        if !(self.fix_every.is_finite() && self.fix_every > 0.0) {
            return bad("fix_every", self.fix_every, "must be finite and > 0");
        }
        if !finite_nonneg(self.lost_fix_every) {
            return bad("lost_fix_every", self.lost_fix_every, "must be finite and ≥ 0");
        }
        if !finite_nonneg(self.fix_sigma_px) {
            return bad("fix_sigma_px", self.fix_sigma_px, "must be finite and ≥ 0");
        }
        if !finite_nonneg(self.fix_sigma_ratio_px) {
            return bad("fix_sigma_ratio_px", self.fix_sigma_ratio_px, "must be finite and ≥ 0");
        }
        if !(finite_nonneg(self.fix_heading_search_deg) && self.fix_heading_search_deg <= 45.0) {
            return bad("fix_heading_search_deg", self.fix_heading_search_deg, "must be in [0, 45]");
        }
        if self.fix_heading_search_deg > 0.0
            && !(self.fix_heading_step_deg.is_finite()
                && self.fix_heading_step_deg > 0.0
                && self.fix_heading_step_deg <= self.fix_heading_search_deg)
        {
            return bad(
                "fix_heading_step_deg",
                self.fix_heading_step_deg,
                "must be > 0 and at most fix_heading_search_deg",
            );
        }
        if !(self.fix_heading_min_peak_ratio.is_finite() && self.fix_heading_min_peak_ratio >= 1.0) {
            return bad(
                "fix_heading_min_peak_ratio",
                self.fix_heading_min_peak_ratio,
                "must be finite and ≥ 1",
            );
        }
        if !(self.fix_heading_sigma_gain.is_finite() && self.fix_heading_sigma_gain > 0.0) {
            return bad("fix_heading_sigma_gain", self.fix_heading_sigma_gain, "must be finite and > 0");
        }
        if self.vo_noise_adapt_fixes == 1 {
            return bad("vo_noise_adapt_fixes", 1.0, "must be 0 (off) or at least 2");
        }
        if !(self.vo_noise_factor_max.is_finite() && self.vo_noise_factor_max >= 1.0) {
            return bad("vo_noise_factor_max", self.vo_noise_factor_max, "must be finite and ≥ 1");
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
