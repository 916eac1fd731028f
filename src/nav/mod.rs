//! The navigator: camera frames → VO → the EKF, with absolute fixes on a schedule and whenever
//! the position uncertainty grows past a threshold. The fixes come from one
//! [`crate::fix::FixSource`]: cross-date map matching around the estimate by default
//! ([`NavConfig::ncc_fix`]), or any other ([`Plugins::fixes`]); the navigator names none of
//! them.
//!
//! Latency: a fix's answer reaches the filter after the time it took ([`FixLatency`]: measured,
//! fixed or none) and is fused at the time of the frame it came from, the filter replaying the
//! odometry since then (its delay horizon). One request is in flight at a time.
//!
//! Beside the fused estimate it keeps the two baselines that issue 8 compares against: VO-only
//! dead reckoning (a second filter fed the same odometry and nothing else, with its VO scale
//! held at one) and fixes-only (the last map fix that passed the quality checks, held until the
//! next one, no filter).
//!
//! Fix policy, and why:
//! - the map matcher answers only when its NCC peak is strong and distinct (`min_fix_score`,
//!   `min_peak_ratio`): over repetitive or saturated ground (the large flat roofs in the
//!   Longmont scene) the best peak can be a wrong one with a score close to the second;
//! - when the filter is uncertain (σ above `confirm_above_std`), its innovation gate is wide
//!   enough to let a wrong fix through, so an answer that asks for it
//!   ([`crate::fix::FixAnswer::needs_confirmation`]) must be confirmed: the next frame's must
//!   agree with it after the VO motion between the two (`confirm_tolerance`);
//! - lost track (VO failing `lost_after_vo_failures` times in a row, or the filter in
//!   `DeadReckoning`) widens the search window to `lost_search_px` and asks for a fix every frame
//!   (or every `lost_fix_every` seconds).

use crate::camera::Camera;
use crate::filters::{Ekf, FuseOutcome, HeadingFix, Health, InitialState, PositionFix};
pub use crate::fix::FixCandidate;
use crate::fix::ncc::NccConfig;
use crate::fix::{FixAnswer, FixRequest, FixSource};
use crate::geo::{Geodetic, LatLon, LocalFrame, Ned};
use crate::vo::feature::FeatureOdometry;
use nalgebra::Matrix2;
use std::time::Instant;

mod config;
mod records;

pub use crate::sensor::{CameraFrame, GnssReading, Telemetry};
pub use config::*;
pub use records::*;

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
    cov: Matrix2<f64>,
    shares_bias: bool,
    est_ne: Ned,
    record_index: usize,
}

/// A navigator flying one camera over frames, fixing against a reference map.
pub struct Navigator<'a> {
    cfg: NavConfig,
    vo: Box<dyn crate::vo::OdometrySource + 'a>,
    fix_source: Box<dyn FixSource + 'a>,
    origin: LocalFrame,
    ekf: Ekf,
    dead_reckoning: Ekf,
    vo_compass: Ekf,
    last: Option<CameraFrame>,
    /// While VO bridges a gap ([`NavConfig::vo_bridge_frames`]): the last frame it answered for.
    vo_ref: Option<CameraFrame>,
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
    /// The factor on the odometry's covariance ([`NavConfig::vo_noise_adapt_fixes`]).
    vo_noise: VoNoise,
}

impl<'a> Navigator<'a> {
    /// Starts at `start` (north/east 0 of the local frame) with heading `yaw` (rad), both
    /// uncertain by the initial state's σ, taking its fixes from `fix_source` (the product's
    /// default: the map matcher over the reference map, [`NavConfig::ncc_fix`]).
    pub fn new(
        cfg: NavConfig,
        camera: Camera,
        fix_source: Box<dyn FixSource + 'a>,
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
        // VO-only dead reckoning has no absolute reference, so the VO scale is unobservable to
        // it: estimated, it wanders with the linearisation (the odometry's Jacobian in the scale
        // is the displacement, which the same odometry sets) and turns into drift. It holds the
        // scale at the nominal 1 (σ 1e-5, the variance floor's, and no scale noise). VO +
        // compass stays the fused filter without its fixes.
        let baseline = (
            crate::filters::Config { scale_noise: 0.0, ..cfg.filter },
            InitialState { std_scale: 1e-5, ..init },
        );
        Ok(Self {
            cfg,
            vo: Box::new(FeatureOdometry { orb: cfg.orb, ..FeatureOdometry::new(camera) }),
            fix_source,
            origin,
            ekf: Ekf::new(cfg.filter, init)?,
            dead_reckoning: Ekf::new(baseline.0, baseline.1)?,
            vo_compass: Ekf::new(cfg.filter, init)?,
            last: None,
            vo_ref: None,
            last_compass_t: f64::NEG_INFINITY,
            last_fix_t: t0,
            vo_failures_in_a_row: 0,
            last_vo_rate: None,
            vo_noise: VoNoise::new(cfg.vo_noise_adapt_fixes, cfg.vo_noise_factor_max),
            fix_only: None,
            pending: None,
            fixes: Vec::new(),
            in_flight: None,
        })
    }

    /// Flies on another odometry source from now on (default: ORB features). Its camera must
    /// be the navigator's: the fix matcher uses that camera's intrinsics. (A `&mut` setter, not
    /// a by-value builder: a navigator holds three filters and is large to move.)
    pub fn set_odometry(&mut self, vo: Box<dyn crate::vo::OdometrySource + 'a>) {
        self.vo = vo;
    }

    /// Takes every absolute fix from `source` from now on.
    pub fn set_fix_source(&mut self, source: Box<dyn FixSource + 'a>) {
        self.fix_source = source;
    }

    /// Installs the plugins that are set.
    pub fn install(&mut self, p: Plugins<'a>) {
        if let Some(v) = p.vo {
            self.vo = v;
        }
        if let Some(f) = p.fixes {
            self.fix_source = f;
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
    pub fn last_frame(&self) -> Option<&CameraFrame> {
        self.last.as_ref()
    }

    /// Puts the estimate at `position`, σ `sigma_m` on each axis, at the filter's time (the
    /// last frame's): an operator's position fix, such as MAVLink's
    /// MAV_CMD_EXTERNAL_POSITION_ESTIMATE. The filter's position is reset (its reset counter
    /// goes up by one; nothing older is replayed across it), a fix held for confirmation is
    /// dropped, and the fixes-only baseline moves there too; the VO baselines are left alone.
    /// A position or σ that is not finite, or σ ≤ 0, changes nothing (`NotFinite`).
    pub fn reset_position(&mut self, position: LatLon, sigma_m: f64) -> FuseOutcome {
        if !(sigma_m.is_finite() && sigma_m > 0.0 && position.lat.is_finite() && position.lon.is_finite()) {
            return FuseOutcome::NotFinite;
        }
        let ne = self.origin.latlon_to_ned(position);
        let t = self.ekf.state().t;
        let o = self.ekf.reset_to(t, ne.n, ne.e, Matrix2::identity() * sigma_m * sigma_m);
        if matches!(o, FuseOutcome::Reset { .. }) {
            self.pending = None;
            self.fix_only = Some(Ned::new(ne.n, ne.e, 0.0));
        }
        o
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

    /// An answer to fuse at `t`, `ne`, with its own covariance `cov`, no offset shared.
    fn own_fix(t: f64, ne: Ned, cov: Matrix2<f64>) -> PositionFix {
        PositionFix { t, north: ne.n, east: ne.e, cov, shares_bias: false, bias_loading: 1.0 }
    }

    /// A source's answer, fused at its frame's time. When the filter models an offset shared
    /// by fixes (`[nav.filter] fix_bias_std` > 0, EQUATIONS.md §2c) and the answer says its
    /// error is in part such an offset, its covariance, the whole error's, is split into the
    /// shared part σ_b² I (at most 80% of its smallest variance) and the rest, which is fused
    /// as the fix's own.
    fn answer(&self, mut rec: FixRecord, a: &FixAnswer, idx: usize) -> Decision {
        let ne = self.origin.latlon_to_ned(a.position);
        rec.sigma_m = a.cov_ne.symmetric_eigenvalues().max().max(0.0).sqrt();
        let pf = self.fusion(rec.t, ne, a.cov_ne, a.shares_bias);
        Decision { rec, plan: Plan { fusions: vec![(idx, pf)], fix_only: Some(ne) } }
    }

    /// The fix to fuse for an answer at `t`, `ne` with covariance `cov`: its own covariance
    /// alone, or, where it `shares_bias` and the filter models the offset, split as
    /// [`Self::answer`] says.
    fn fusion(&self, t: f64, ne: Ned, cov: Matrix2<f64>, shares_bias: bool) -> PositionFix {
        let sb = self.ekf.config().fix_bias_std;
        match own_part(&cov, sb, self.cfg.fix_bias_share) {
            Some((own, k)) if shares_bias => {
                PositionFix { t, north: ne.n, east: ne.e, cov: own, shares_bias: true, bias_loading: k }
            }
            _ => Self::own_fix(t, ne, cov),
        }
    }

    /// Asks the fix source about `frame` and decides what its answer does (`idx`: the index
    /// its record will have): refused, held for the next frame's to confirm, or fused.
    fn request_fix(&mut self, frame: &CameraFrame, lost: bool, idx: usize) -> Decision {
        let k = self.vo.camera().intrinsics;
        let t = frame.t;
        let req = FixRequest {
            t,
            pixels: &frame.pixels,
            width: k.width,
            height: k.height,
            mpp: frame.telemetry.height_m / k.fx,
            yaw: self.ekf.state().yaw,
            prior: self.origin.to_geodetic(self.estimate_ne()).latlon(),
            prior_std_m: self.ekf.position_std(),
            lost,
        };
        let report = self.fix_source.fix(&req);
        let mut rec = FixRecord::requested(t, report.source, report.search_px, report.sigma_m);
        rec.search_m = report.search_m;
        rec.candidates = report.candidates;
        let Some(a) = report.answer else {
            rec.skipped = Some(report.refused.map_or(FixSkip::NoMatch("no answer".into()), FixSkip::from));
            return Decision::none(rec);
        };
        let c = a.cov_ne;
        rec.position = Some(a.position);
        rec.heading = a.heading;
        rec.score = a.score;
        rec.peak_ratio = a.peak_ratio;
        rec.cov_ne = Some([[c[(0, 0)], c[(0, 1)]], [c[(1, 0)], c[(1, 1)]]]);
        if let Some(why) = report.refused {
            rec.skipped = Some(why.into());
            return Decision::none(rec);
        }
        if !a.needs_confirmation {
            return self.answer(rec, &a, idx);
        }
        let ne = self.origin.latlon_to_ned(a.position);
        let mut fusions = Vec::new();
        let est = self.estimate_ne();
        if self.ekf.position_std() > self.cfg.confirm_above_std {
            let held =
                Pending { t, fix_ne: ne, cov: c, shares_bias: a.shares_bias, est_ne: est, record_index: idx };
            match self.pending.take() {
                Some(p) => {
                    // The two fixes' difference against the filter's (VO-driven) motion.
                    let d = ((ne.n - p.fix_ne.n) - (est.n - p.est_ne.n))
                        .hypot((ne.e - p.fix_ne.e) - (est.e - p.est_ne.e));
                    let scale = (c[(0, 0)].max(c[(1, 1)]).sqrt() / self.cfg.fix_sigma).max(1.0);
                    if d <= self.cfg.confirm_tolerance * scale && t - p.t < 2.0 {
                        fusions.push((p.record_index, self.fusion(p.t, p.fix_ne, p.cov, p.shares_bias)));
                        self.fixes[p.record_index].skipped = None;
                        fusions.push((idx, self.fusion(t, ne, c, a.shares_bias)));
                    } else {
                        self.fixes[p.record_index].skipped = Some(FixSkip::Disagreed);
                        self.pending = Some(held);
                        rec.skipped = Some(FixSkip::Pending);
                    }
                }
                None => {
                    self.pending = Some(held);
                    rec.skipped = Some(FixSkip::Pending);
                }
            }
        } else {
            self.pending = None;
            fusions.push((idx, self.fusion(t, ne, c, a.shares_bias)));
        }
        Decision { rec, plan: Plan { fusions, fix_only: Some(ne) } }
    }

    /// Fuses an answer that has reached the filter at `now`; the records it touched are
    /// appended to `delivered`.
    fn deliver(&mut self, f: Plan, now: f64, delivered: &mut Vec<FixRecord>) {
        for (i, pf) in f.fusions {
            let o = self.ekf.fuse_position(&pf);
            // While lost, the fixes measure the dead reckoning's drift, not VO's noise.
            let gate2 = self.ekf.config().position_gate.powi(2);
            match o {
                _ if self.lost() => {}
                FuseOutcome::Accepted { nis, .. } => self.vo_noise.observe(nis, gate2),
                FuseOutcome::Rejected { test_ratio } => self.vo_noise.observe(test_ratio * gate2, gate2),
                _ => {}
            }
            // The heading the match was found at, where the filter took its place: a match
            // in the wrong place has no heading to give either.
            if let Some((heading, sigma)) = self.fixes[i].heading
                && o.changed_state()
            {
                let h = HeadingFix { t: pf.t, heading, var: sigma * sigma };
                self.fixes[i].heading_outcome = Some(self.ekf.fuse_heading(&h));
            }
            let r = &mut self.fixes[i];
            r.outcome = Some(o);
            r.delivered_t = Some(now);
            delivered.push(r.clone());
        }
        if f.fix_only.is_some() {
            self.fix_only = f.fix_only;
        }
    }

    /// The factor on the odometry's covariance now ([`NavConfig::vo_noise_adapt_fixes`]; 1: as
    /// VO says).
    pub fn vo_noise_factor(&self) -> f64 {
        self.vo_noise.factor
    }

    /// Processes one frame: odometry from the previous frame, then a fix when due.
    pub fn step(&mut self, frame: CameraFrame) -> Estimate {
        let mut times = StageTimes::default();
        let alt = frame.telemetry.height_m;
        let t = frame.t;
        let mut odometry = None;
        let mut vo_failed = false;
        let mut deferred = false;
        let mut vo_matches = Vec::new();
        if let Some(prev) = self.vo_ref.as_ref().or(self.last.as_ref()) {
            let c = Instant::now();
            let att =
                |f: &CameraFrame| crate::vo::Attitude { roll: f.telemetry.roll, pitch: f.telemetry.pitch };
            let attitude = self.cfg.level_with_attitude.then(|| [att(prev), att(&frame)]);
            let (m, matches) =
                self.vo.odometry_detailed(&prev.pixels, prev.t, &frame.pixels, t, alt, attitude);
            vo_matches = matches;
            times.vo = c.elapsed().as_secs_f64();
            let c = Instant::now();
            // The AHRS's own error, where it levelled the frames and says how large: a tilt
            // error δ moves a levelled view by h·δ on the ground (small angles), so the step
            // carries h²(σ₁² + σ₂²) more per axis (pitch along x, roll along y), and the change
            // of its implied velocity from the last step's (δ₀ − 2δ₁ + δ₂, over Δt) up to
            // 3·h·√6·σ/Δt more.
            let sigmas = |f: &CameraFrame| {
                (f.telemetry.roll_sigma.unwrap_or(0.0), f.telemetry.pitch_sigma.unwrap_or(0.0))
            };
            let ((r1, p1), (r2, p2)) = (sigmas(prev), sigmas(&frame));
            let levelled = attitude.is_some();
            let m = m.map(|mut m| {
                if levelled {
                    m.cov[(0, 0)] += alt * alt * (p1 * p1 + p2 * p2);
                    m.cov[(1, 1)] += alt * alt * (r1 * r1 + r2 * r2);
                }
                m
            });
            let tilt_sigma = if levelled { r1.max(p1).max(r2).max(p2) } else { 0.0 };
            // The baseline: a step shorter than `vo_min_baseline_px` on the image (and younger
            // than `vo_max_baseline_s`) is not fused; its reference stays the keyframe. The
            // first step is fused whatever its length: it gives the filter its velocity.
            let fx = self.vo.camera().intrinsics.fx;
            let half_diag = 0.5 * (frame.width as f64).hypot(frame.height as f64);
            if let Ok(o) = &m
                && self.last_vo_rate.is_some()
                && alt > 0.0
                && o.t1 - o.t0 < self.cfg.vo_max_baseline_s
                && o.dx.hypot(o.dy) * fx / alt + o.dtheta.abs() * half_diag < self.cfg.vo_min_baseline_px
            {
                deferred = true;
            }
            let m = if deferred {
                m
            } else {
                m.and_then(|m| {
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
                                    self.cfg.max_accel * gap
                                        + self.cfg.vo_rate_slack
                                        + 3.0 * alt * 6f64.sqrt() * tilt_sigma / dt,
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
                })
            };
            match m {
                Ok(_) if deferred => self.vo_failures_in_a_row = 0,
                Ok(m) => {
                    // The filter takes VO as noisy as the fixes show; the VO baselines as it says.
                    let inflated = crate::filters::Odometry { cov: m.cov * self.vo_noise.factor, ..m };
                    odometry = Some(self.ekf.fuse_odometry(&inflated));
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
        let tel = &frame.telemetry;
        if self.cfg.compass_every > 0.0
            && tel.heading_fresh
            && t - self.last_compass_t >= self.cfg.compass_every - 1e-9
        {
            self.last_compass_t = t;
            let sigma = tel.heading_sigma.unwrap_or(self.cfg.compass_sigma_deg.to_radians());
            let h = HeadingFix { t, heading: tel.heading, var: sigma.powi(2) };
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
        let state = self.ekf.state();
        let p = self.ekf.covariance();
        let m2 = |i: usize| [[p[(i, i)], p[(i, i + 1)]], [p[(i + 1, i)], p[(i + 1, i + 1)]]];
        let c = self.ekf.velocity_covariance_ne();
        let velocity_cov = [[c[(0, 0)], c[(0, 1)]], [c[(1, 0)], c[(1, 1)]]];
        let dr = self.dead_reckoning.state();
        let dc = self.vo_compass.state();
        let gnss = frame.telemetry.gnss.map(|g| {
            let r = self.origin.latlon_to_ned(g.position);
            let (dn, de) = (r.n - est.n, r.e - est.e);
            let moved = state.v_n.hypot(state.v_e) * g.age_s;
            let sigma_m = g.sigma_m.filter(|s| s.is_finite() && *s > 0.0).unwrap_or(self.cfg.gnss_sigma_m);
            let var = sigma_m * sigma_m + moved * moved;
            let pc = m2(crate::filters::state::P_N);
            let s = Matrix2::new(pc[0][0] + var, pc[0][1], pc[1][0], pc[1][1] + var);
            let d2 = s.try_inverse().map_or(f64::INFINITY, |si| {
                let v = nalgebra::Vector2::new(dn, de);
                (v.transpose() * si * v)[(0, 0)]
            });
            GnssCheck {
                reading: g.position,
                age_s: g.age_s,
                offset_ne: (dn, de),
                distance_m: dn.hypot(de),
                sigma_m,
                d2,
                agrees: d2 <= self.cfg.gnss_gate,
            }
        });
        let step = Estimate {
            t,
            estimate: self.origin.to_geodetic(est).latlon(),
            estimate_ne: (est.n, est.e),
            position_std: self.ekf.position_std(),
            position_cov: m2(crate::filters::state::P_N),
            velocity_ne: (state.v_n, state.v_e),
            velocity_cov,
            yaw: state.yaw,
            yaw_std: p[(crate::filters::state::YAW, crate::filters::state::YAW)].max(0.0).sqrt(),
            covariance: p.transpose().iter().copied().collect(),
            state: self.ekf.state_vector().iter().copied().collect(),
            odometry,
            vo_failed,
            vo_only_ne: (dr.p_n, dr.p_e),
            vo_only_yaw: dr.yaw,
            vo_compass_ne: (dc.p_n, dc.p_e),
            vo_compass_yaw: dc.yaw,
            fix_only_ne: self.fix_only.map(|f| (f.n, f.e)),
            fix,
            delivered,
            vo_matches,
            health: self.ekf.health(),
            resets: self.ekf.reset_counter(),
            vo_noise_factor: self.vo_noise.factor,
            lost,
            gnss,
            times,
        };
        let bridging = deferred
            || (vo_failed && self.vo_failures_in_a_row <= self.cfg.vo_bridge_frames && self.last.is_some());
        if !bridging {
            self.vo_ref = None;
        } else if self.vo_ref.is_none() {
            self.vo_ref = self.last.take();
        }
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
        let mut off = NavConfig { fix_bias_share: 0.59, ..NavConfig::default() };
        off.filter.fix_bias_std = 0.0;
        let e = off.validate().unwrap_err();
        assert!(e.field == "fix_bias_share" && e.reason.contains("fix_bias_std"), "{e}");
        let mut ok = NavConfig { fix_bias_share: 0.59, ..NavConfig::default() };
        ok.filter.fix_bias_std = 4.5;
        assert!(ok.validate().is_ok());
    }
}

/// Covariance matching on the position fixes that reached the gate while the navigator is not
/// lost (Mehra 1972): their NIS is χ² with 2 degrees of freedom while the filter's covariance
/// is honest, so the mean of `n` of them exceeds χ²₂ₙ(99%) / n (4.37 for n = 6) one time in a
/// hundred. Above that the odometry, the only input between fixes, is noisier than it says (VO
/// over cloud shadows that move with the wind, blur, a lens or rolling shutter its model lacks):
/// the factor on its covariance is multiplied by the mean / 2, up to `max`. With a factor above
/// 1, a mean below 2 (the filter now less sure than its fixes show) brings it back by the same
/// rule, never under 1: the factor settles where the fixes' NIS averages 2. Each NIS counts at
/// most the gate's square, so that one wrong fix among `n` moves it by a bounded step (×2.9 at
/// most for n = 6), and a filter too sure of itself to accept fixes widens too.
#[derive(Debug, Clone)]
pub(crate) struct VoNoise {
    n: usize,
    max: f64,
    nis: Vec<f64>,
    pub(crate) factor: f64,
}

impl VoNoise {
    /// `n` fixes per decision (0: off) and the largest factor.
    pub(crate) fn new(n: u32, max: f64) -> Self {
        Self { n: n as usize, max, nis: Vec::new(), factor: 1.0 }
    }

    /// One fix's NIS, counted up to `cap` (the gate's square).
    pub(crate) fn observe(&mut self, nis: f64, cap: f64) {
        if self.n == 0 || !nis.is_finite() {
            return;
        }
        self.nis.push(nis.clamp(0.0, if cap.is_finite() { cap } else { f64::MAX }));
        if self.nis.len() < self.n {
            return;
        }
        let mean = self.nis.iter().sum::<f64>() / self.n as f64;
        self.nis.clear();
        if mean > chi2_mean_upper(self.n) || (self.factor > 1.0 && mean < 2.0) {
            self.factor = (self.factor * mean / 2.0).clamp(1.0, self.max);
        }
    }
}

/// The 99% quantile of the mean of `n` independent χ²₂ values (χ²₂ₙ / n), by the
/// Wilson–Hilferty approximation of χ²ₖ / k with k = 2n (within 2% of the table from n = 3 on).
fn chi2_mean_upper(n: usize) -> f64 {
    let a = 2.0 / (9.0 * 2.0 * n as f64);
    2.0 * (1.0 - a + 2.326_348 * a.sqrt()).powi(3)
}

#[cfg(test)]
mod vo_noise_tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// χ²₂ values (exponential, mean 2) times `scale`.
    fn chi2(rng: &mut rand_chacha::ChaCha8Rng, scale: f64) -> f64 {
        -2.0 * (1.0 - rng.random::<f64>()).ln() * scale
    }

    #[test]
    fn the_trigger_is_the_chi2_tables() {
        // χ²₁₂ 99%: 26.217, over 6; χ²₂₀: 37.566, over 10.
        for (n, hi) in [(6, 26.217 / 6.0), (10, 37.566 / 10.0)] {
            let h = chi2_mean_upper(n);
            assert!((h / hi - 1.0).abs() < 0.02, "{n}: {h}");
        }
    }

    #[test]
    fn the_new_settings_are_refused_by_name_out_of_range() {
        let d = NavConfig::default();
        let bad = [
            ("vo_noise_adapt_fixes", NavConfig { vo_noise_adapt_fixes: 1, ..d }),
            ("vo_noise_factor_max", NavConfig { vo_noise_factor_max: 0.5, ..d }),
            ("vo_noise_factor_max", NavConfig { vo_noise_factor_max: f64::NAN, ..d }),
            ("fix_heading_search_deg", NavConfig { fix_heading_search_deg: 50.0, ..d }),
            ("fix_heading_search_deg", NavConfig { fix_heading_search_deg: f64::NAN, ..d }),
            ("fix_heading_step_deg", NavConfig { fix_heading_step_deg: 0.0, ..d }),
            ("fix_heading_step_deg", NavConfig { fix_heading_step_deg: 6.0, ..d }),
            ("fix_heading_sigma_gain", NavConfig { fix_heading_sigma_gain: 0.0, ..d }),
            ("fix_heading_min_peak_ratio", NavConfig { fix_heading_min_peak_ratio: 0.5, ..d }),
        ];
        for (field, c) in bad {
            assert_eq!(c.validate().unwrap_err().field, field);
        }
        // The search off leaves its step unused.
        assert!(NavConfig { fix_heading_search_deg: 0.0, fix_heading_step_deg: 0.0, ..d }.validate().is_ok());
        assert!(NavConfig { vo_noise_adapt_fixes: 0, ..d }.validate().is_ok());
    }

    /// Honest fixes leave the factor at 1 at nine decisions in ten or more; fixes ten times the
    /// NIS it expects raise it above the warning's 4 at the first decision, up to the cap; honest ones
    /// again bring it back to 1; one wrong fix among six moves it by at most the bound its
    /// cap gives, (25 + 5 × 2) / 6 / 2 ≈ 2.9; NaN and an adaptation that is off change
    /// nothing.
    #[test]
    fn the_vo_noise_factor_follows_the_fixes_nis() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut v = VoNoise::new(6, 100.0);
        let (mut at_one, mut top) = (0, 1f64);
        for i in 0..3000 {
            v.observe(chi2(&mut rng, 1.0), 25.0);
            at_one += usize::from(i % 6 == 5 && v.factor == 1.0);
            top = top.max(v.factor);
        }
        eprintln!("honest: {at_one} of 500 decisions at 1, factor up to {top:.2}");
        // Without the filter's feedback (a larger factor lowers the NIS that follows) a false
        // alarm lasts until a window's mean falls under 2: measured 483 of 500 at 1.
        assert!(at_one >= 450, "{at_one} of 500 decisions at 1, factor up to {top}");
        let mut v = VoNoise::new(6, 100.0);
        for _ in 0..6 {
            v.observe(chi2(&mut rng, 10.0), 25.0);
        }
        assert!(v.factor >= 4.0, "{}", v.factor);
        for _ in 0..60 {
            v.observe(chi2(&mut rng, 10.0), 25.0);
        }
        assert_eq!(v.factor, 100.0);
        let mut back = None;
        for i in 0..3000 {
            v.observe(chi2(&mut rng, 1.0), 25.0);
            if v.factor == 1.0 {
                back = Some(i);
                break;
            }
        }
        assert!(back.is_some(), "still {} after 3000 honest fixes", v.factor);
        let mut v = VoNoise::new(6, 100.0);
        v.observe(1e6, 25.0);
        for _ in 0..5 {
            v.observe(2.0, 25.0);
        }
        assert!(v.factor > 1.0 && v.factor <= 35.0 / 12.0 + 1e-12, "{}", v.factor);
        let mut off = VoNoise::new(0, 100.0);
        for _ in 0..60 {
            off.observe(50.0, 25.0);
            v.observe(f64::NAN, 25.0);
        }
        assert_eq!(off.factor, 1.0);
        assert!(v.nis.is_empty());
    }
}
