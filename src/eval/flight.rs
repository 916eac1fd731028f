//! The summary and the files of a flight (`pilotage fly`): error statistics of the fused
//! estimate and of the two baselines, fix counts, speed per stage, and the trajectory as CSV and
//! TUM (for evo). ATE and RPE come from [`super::traj`], which matches evo.

use super::traj::{self, Align, Pose, PoseRelation, Trajectory};
use crate::eval::fly::FlightLog;
use crate::eval::fly::Step;
use crate::filters::FuseOutcome;
use std::path::Path;

/// Error statistics of one estimate against the truth, m.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Errors {
    pub mean: f64,
    pub median: f64,
    pub p95: f64,
    pub max: f64,
    pub final_m: f64,
    /// ATE RMSE (evo's APE, translation, no alignment: the flight starts where the truth does).
    pub ate_rmse: f64,
}

fn errors(e: &[f64], ate_rmse: f64) -> Option<Errors> {
    let s = super::ErrorStats::of(e)?;
    Some(Errors { mean: s.mean, median: s.median, p95: s.p95, max: s.max, final_m: *e.last()?, ate_rmse })
}

/// Fix counts.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct FixCounts {
    pub requested: usize,
    /// Fused by the filter (accepted or reset).
    pub accepted: usize,
    /// Rejected by the filter's innovation gate.
    pub rejected: usize,
    /// Refused before the filter: weak or ambiguous peak, no match, or not confirmed.
    pub refused: usize,
    /// Of those, refused because a map tile the match needed could not be read.
    pub refused_unreadable_map: usize,
    /// Median error of the fixes that the filter fused, m.
    pub fused_error_median: f64,
    pub fused_error_max: f64,
    /// NIS of the fixes the filter's gate saw (accepted and rejected), their mean and count
    /// (χ²₂: mean 2 when the fixes' covariances and the filter's are honest).
    pub nis_mean: f64,
    pub nis_count: usize,
    /// Mean NIS of the accepted ones only (the gate's rejections left out: with a heavy-tailed
    /// fix source the two differ by the few far-off fixes the gate catches).
    pub nis_mean_accepted: f64,
    /// Share of those NIS inside the 95% χ²₂ bound (5.991).
    pub nis_within_95: f64,
    /// Mean squared Mahalanobis distance of the truth under the fused fixes' own covariances
    /// (χ²₂: 2 when the fix source is honest). The NIS also carries the filter's error, and
    /// its correlation with the fix's: fixes with correlated errors give a NIS below this.
    pub fused_d2_mean: f64,
}

/// Mean time per frame in each stage, ms.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Speed {
    pub frames: usize,
    pub wall_s: f64,
    /// Flight duration / wall time.
    pub real_time_factor: f64,
    pub render_ms: f64,
    pub vo_ms: f64,
    pub filter_ms: f64,
    pub fix_ms: f64,
    /// Mean time of one fix request, ms.
    pub fix_request_ms: f64,
}

/// χ²'s 99.73% point at 2 degrees of freedom (the 3σ of one dimension): −2 ln(1 − 0.9973).
pub const CHI2_2_3SIGMA: f64 = 11.829;

/// The squared Mahalanobis distance of a step's horizontal error under its position
/// covariance (NaN when the covariance is singular or not finite).
pub fn position_d2(s: &Step) -> f64 {
    let m = nalgebra::Matrix2::from_fn(|i, j| s.position_cov[i][j]);
    let e = nalgebra::Vector2::new(s.estimate_ne.0 - s.truth_ne.0, s.estimate_ne.1 - s.truth_ne.1);
    match m.try_inverse() {
        Some(inv) if m.determinant() > 0.0 => (e.transpose() * inv * e)[0],
        _ => f64::NAN,
    }
}

/// What `pilotage fly` prints and writes to report.json.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Summary {
    pub distance_m: f64,
    pub duration_s: f64,
    pub fused: Errors,
    pub heading_error_mean_deg: f64,
    pub heading_error_max_deg: f64,
    /// Share of frames whose horizontal error lies outside the estimate's own 3σ ellipse: its
    /// squared Mahalanobis distance under the reported position covariance above χ²₂'s
    /// 99.73% point, 11.83 (0.27% for an honest covariance; a frame with a singular or
    /// non-finite covariance counts as outside).
    pub beyond_3sigma: f64,
    /// RPE over 1 s (10 frames at 10 Hz), translation, m.
    pub rpe_1s_rmse: f64,
    pub vo_only: Errors,
    /// VO + compass dead reckoning (no map fixes).
    pub vo_compass: Errors,
    /// VO-only drift, KITTI style: the RPE translation RMSE over consecutive 100 m stretches
    /// of the true path, as % of 100 m. A heading offset at the start does not count here (it
    /// is the same rotation at both ends of a stretch).
    pub vo_drift_percent: f64,
    /// VO-only final error as a share of the distance flown, %: this one includes the
    /// initial heading error (the compass's, σ 2° by default).
    pub vo_final_percent: f64,
    /// Fixes-only (held between fixes), from the first usable fix on.
    pub fixes_only: Option<Errors>,
    pub fixes: FixCounts,
    /// The map tiles a fix needed that could not be read (corrupt, truncated), sorted.
    pub unreadable_map_tiles: Vec<std::path::PathBuf>,
    pub resets: u32,
    pub vo_failures: usize,
    /// Frames flagged as lost track.
    pub lost_frames: usize,
    /// The largest factor the odometry's covariance was fused with (`[nav]
    /// vo_noise_adapt_fixes`), and the share of the frames it was above 1.
    pub vo_noise_factor_max: f64,
    pub vo_noise_inflated: f64,
    pub speed: Speed,
}

fn ne_trajectory(steps: &[Step], ne: impl Fn(&Step) -> (f64, f64), yaw: impl Fn(&Step) -> f64) -> Trajectory {
    // TUM convention here: x east, y north, z up; the yaw as a rotation about z (ENU heading).
    Trajectory {
        stamps: steps.iter().map(|s| s.t).collect(),
        poses: steps
            .iter()
            .map(|s| {
                let (n, e) = ne(s);
                Pose::planar(n, e, yaw(s))
            })
            .collect(),
    }
}

/// The truth, fused, and VO-only trajectories, as evo reads them.
pub fn trajectories(log: &FlightLog) -> (Trajectory, Trajectory, Trajectory) {
    let s = &log.steps;
    (
        ne_trajectory(s, |s| s.truth_ne, |s| s.truth_yaw),
        ne_trajectory(s, |s| s.estimate_ne, |s| s.yaw),
        ne_trajectory(s, |s| s.vo_only_ne, |s| s.vo_only_yaw),
    )
}

impl Summary {
    pub fn of(log: &FlightLog) -> Option<Self> {
        let s = &log.steps;
        let first = s.first()?;
        let last = s.last()?;
        let distance_m: f64 = s
            .windows(2)
            .map(|w| (w[1].truth_ne.0 - w[0].truth_ne.0).hypot(w[1].truth_ne.1 - w[0].truth_ne.1))
            .sum();
        let duration_s = last.t - first.t;
        let (truth, fused, vo) = trajectories(log);
        let ate = |est: &Trajectory| {
            traj::ape(&truth, est, PoseRelation::Translation, Align::None)
                .map(|r| r.stats.rmse)
                .unwrap_or(f64::NAN)
        };
        let e: Vec<f64> = s.iter().map(|s| s.error).collect();
        let ve: Vec<f64> = s.iter().map(|s| s.vo_only_error).collect();
        let vce: Vec<f64> = s.iter().map(|s| s.vo_compass_error).collect();
        let vc = ne_trajectory(s, |s| s.vo_compass_ne, |s| s.vo_compass_yaw);
        let fe: Vec<f64> = s.iter().filter_map(|s| s.fix_only_error).collect();
        let h: Vec<f64> = s.iter().map(|s| s.heading_error.abs().to_degrees()).collect();
        let outside = s.iter().map(position_d2).filter(|d2| d2.is_nan() || *d2 > CHI2_2_3SIGMA).count();
        let rate = (s.len() as f64 - 1.0) / duration_s.max(1e-9);
        let delta = (rate.round() as usize).max(1);
        let rpe = traj::rpe(
            &truth,
            &fused,
            PoseRelation::Translation,
            traj::Delta::Frames(delta),
            false,
            Align::None,
        )
        .map(|r| r.stats.rmse)
        .unwrap_or(f64::NAN);
        let mut fixes = FixCounts { requested: log.fixes.len(), ..FixCounts::default() };
        let mut unreadable = std::collections::BTreeSet::new();
        let mut fused_err = Vec::new();
        let mut fused_d2 = Vec::new();
        let mut nis = Vec::new();
        let mut nis_acc = Vec::new();
        for f in &log.fixes {
            match f.outcome {
                Some(FuseOutcome::Accepted { nis: v, .. }) => {
                    nis.push(v);
                    nis_acc.push(v);
                }
                Some(FuseOutcome::Rejected { test_ratio }) => {
                    nis.push(test_ratio * log.position_gate.powi(2))
                }
                _ => {}
            }
            match (f.outcome, &f.skipped) {
                (Some(o), _) if o.changed_state() => {
                    fixes.accepted += 1;
                    fused_err.push(f.error);
                    fused_d2.push(f.d2);
                }
                (Some(FuseOutcome::Rejected { .. }), _) => fixes.rejected += 1,
                (Some(_), _) => fixes.refused += 1,
                (None, skipped) => {
                    fixes.refused += 1;
                    if let Some(crate::nav::FixSkip::MapUnreadable { path, .. }) = skipped {
                        fixes.refused_unreadable_map += 1;
                        unreadable.insert(path.clone());
                    }
                }
            }
        }
        if let Some(st) = super::ErrorStats::of(&fused_err) {
            fixes.fused_error_median = st.median;
            fixes.fused_error_max = st.max;
        }
        fixes.nis_count = nis.len();
        fixes.fused_d2_mean =
            if fused_d2.is_empty() { f64::NAN } else { fused_d2.iter().sum::<f64>() / fused_d2.len() as f64 };
        fixes.nis_mean_accepted =
            if nis_acc.is_empty() { f64::NAN } else { nis_acc.iter().sum::<f64>() / nis_acc.len() as f64 };
        fixes.nis_mean = if nis.is_empty() { f64::NAN } else { nis.iter().sum::<f64>() / nis.len() as f64 };
        fixes.nis_within_95 = if nis.is_empty() {
            f64::NAN
        } else {
            nis.iter().filter(|&&v| v <= 5.991).count() as f64 / nis.len() as f64
        };
        let n = s.len() as f64;
        let fix_ms: f64 = s.iter().map(|s| s.times.fix).sum::<f64>() * 1e3;
        let speed = Speed {
            frames: s.len(),
            wall_s: log.wall_s,
            real_time_factor: duration_s / log.wall_s.max(1e-9),
            render_ms: log.render_s * 1e3 / n,
            vo_ms: s.iter().map(|s| s.times.vo).sum::<f64>() * 1e3 / n,
            filter_ms: s.iter().map(|s| s.times.filter).sum::<f64>() * 1e3 / n,
            fix_ms: fix_ms / n,
            fix_request_ms: fix_ms / (log.fixes.len().max(1) as f64),
        };
        Some(Self {
            distance_m,
            duration_s,
            fused: errors(&e, ate(&fused))?,
            heading_error_mean_deg: h.iter().sum::<f64>() / n,
            heading_error_max_deg: h.iter().copied().fold(0.0, f64::max),
            beyond_3sigma: outside as f64 / n,
            rpe_1s_rmse: rpe,
            vo_only: errors(&ve, ate(&vo))?,
            vo_compass: errors(&vce, ate(&vc))?,
            vo_drift_percent: traj::rpe(
                &truth,
                &vo,
                PoseRelation::Translation,
                traj::Delta::Meters(100.0),
                true,
                Align::None,
            )
            .map(|r| r.stats.rmse)
            .unwrap_or(f64::NAN),
            vo_final_percent: 100.0 * last.vo_only_error / distance_m.max(1e-9),
            fixes_only: errors(&fe, f64::NAN).map(|mut x| {
                x.ate_rmse = (fe.iter().map(|v| v * v).sum::<f64>() / fe.len() as f64).sqrt();
                x
            }),
            fixes,
            unreadable_map_tiles: unreadable.into_iter().collect(),
            resets: log.resets,
            vo_failures: s.iter().filter(|s| s.vo_failed).count(),
            lost_frames: s.iter().filter(|s| s.lost).count(),
            vo_noise_factor_max: s.iter().map(|s| s.vo_noise_factor).fold(1.0, f64::max),
            vo_noise_inflated: s.iter().filter(|s| s.vo_noise_factor > 1.0).count() as f64 / n,
            speed,
        })
    }

    /// The printed table.
    pub fn table(&self) -> String {
        use std::fmt::Write;
        let mut o = String::new();
        let _ = writeln!(
            o,
            "distance {:.0} m, duration {:.1} s, {} frames; real-time factor {:.1}× ({:.1} s wall)",
            self.distance_m,
            self.duration_s,
            self.speed.frames,
            self.speed.real_time_factor,
            self.speed.wall_s
        );
        let _ = writeln!(
            o,
            "{:<22} {:>8} {:>8} {:>8} {:>8} {:>8} {:>9}",
            "horizontal error, m", "ATE rmse", "mean", "median", "max", "final", "drift %"
        );
        let row = |o: &mut String, name: &str, e: &Errors, drift: Option<f64>| {
            let _ = writeln!(
                o,
                "{name:<22} {:>8.2} {:>8.2} {:>8.2} {:>8.2} {:>8.2} {:>9}",
                e.ate_rmse,
                e.mean,
                e.median,
                e.max,
                e.final_m,
                drift.map_or("".into(), |d| format!("{d:.2}"))
            );
        };
        row(&mut o, "fused (VO + fixes)", &self.fused, None);
        row(&mut o, "VO only", &self.vo_only, Some(self.vo_drift_percent));
        let _ = writeln!(
            o,
            "  (VO drift: RPE per 100 m of path; final error / distance {:.2}%, which includes the start heading error)",
            self.vo_final_percent
        );
        row(&mut o, "VO + compass", &self.vo_compass, None);
        if let Some(f) = &self.fixes_only {
            row(&mut o, "fixes only (held)", f, None);
        }
        let _ = writeln!(
            o,
            "heading error mean {:.2}°, max {:.2}°; RPE (1 s) rmse {:.3} m",
            self.heading_error_mean_deg, self.heading_error_max_deg, self.rpe_1s_rmse
        );
        if !self.unreadable_map_tiles.is_empty() {
            let names: Vec<String> =
                self.unreadable_map_tiles.iter().map(|p| p.display().to_string()).collect();
            let _ = writeln!(
                o,
                "map: {} unreadable tiles refused {} fixes: {}",
                names.len(),
                self.fixes.refused_unreadable_map,
                names.join(", ")
            );
        }
        if self.vo_noise_factor_max > 1.0 {
            let _ = writeln!(
                o,
                "VO noise: the fixes disagreed with VO beyond its covariance; taken up to {:.1}× its own, on {:.0}% of the frames",
                self.vo_noise_factor_max,
                100.0 * self.vo_noise_inflated
            );
        }
        let _ = writeln!(
            o,
            "consistency: {:.2}% of the frames outside the estimate's own 3σ ellipse (0.27% for an honest covariance)",
            100.0 * self.beyond_3sigma
        );
        let f = &self.fixes;
        let _ = writeln!(
            o,
            "fixes: {} requested, {} accepted, {} rejected by the filter, {} refused (weak/ambiguous/unconfirmed); fused fixes' error median {:.2} m, max {:.2} m; resets {}",
            f.requested,
            f.accepted,
            f.rejected,
            f.refused,
            f.fused_error_median,
            f.fused_error_max,
            self.resets
        );
        let _ = writeln!(
            o,
            "fix NIS: mean {:.2} over {} gated fixes (χ²₂: 2; {:.2} over the accepted), {:.1}% inside the 95% bound; the fused fixes' own d² (truth under their covariance) mean {:.2}",
            f.nis_mean,
            f.nis_count,
            f.nis_mean_accepted,
            100.0 * f.nis_within_95,
            f.fused_d2_mean
        );
        let _ = writeln!(o, "VO failures {}, lost-track frames {}", self.vo_failures, self.lost_frames);
        let p = &self.speed;
        let _ = write!(
            o,
            "per frame: render {:.2} ms, VO {:.2} ms, filter {:.3} ms, fixes {:.2} ms ({:.1} ms per request)",
            p.render_ms, p.vo_ms, p.filter_ms, p.fix_ms, p.fix_request_ms
        );
        o
    }
}

/// Writes trajectory.csv, truth.tum, estimate.tum, vo_only.tum and fixes.csv into `dir`.
pub fn write_trajectories(log: &FlightLog, dir: &Path) -> std::io::Result<()> {
    use std::fmt::Write;
    let (truth, fused, vo) = trajectories(log);
    truth.write_tum(dir.join("truth.tum"))?;
    fused.write_tum(dir.join("estimate.tum"))?;
    vo.write_tum(dir.join("vo_only.tum"))?;
    let mut c = String::from(
        "t,truth_lat_deg,truth_lon_deg,est_lat_deg,est_lon_deg,truth_n,truth_e,est_n,est_e,error_m,sigma_m,cov_nn,cov_ne,cov_ee,yaw_deg,truth_yaw_deg,vo_only_n,vo_only_e,vo_only_error_m,fix_only_error_m,vo_failed,health,vo_scale,fix_bias_n,fix_bias_e,vo_noise_factor\n",
    );
    use crate::filters::state::{B_E, B_N, SCALE};
    for s in &log.steps {
        let _ = writeln!(
            c,
            "{:.3},{:.9},{:.9},{:.9},{:.9},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.4},{:.4},{:.4},{:.3},{:.3},{:.3},{:.3},{:.3},{},{},{:?},{:.5},{:.3},{:.3},{:.3}",
            s.t,
            s.truth.lat.to_degrees(),
            s.truth.lon.to_degrees(),
            s.estimate.lat.to_degrees(),
            s.estimate.lon.to_degrees(),
            s.truth_ne.0,
            s.truth_ne.1,
            s.estimate_ne.0,
            s.estimate_ne.1,
            s.error,
            s.position_std,
            s.position_cov[0][0],
            s.position_cov[0][1],
            s.position_cov[1][1],
            s.yaw.to_degrees(),
            s.truth_yaw.to_degrees(),
            s.vo_only_ne.0,
            s.vo_only_ne.1,
            s.vo_only_error,
            s.fix_only_error.map_or(String::new(), |e| format!("{e:.3}")),
            s.vo_failed as u8,
            s.health,
            s.state.get(SCALE).copied().unwrap_or(f64::NAN),
            s.state.get(B_N).copied().unwrap_or(f64::NAN),
            s.state.get(B_E).copied().unwrap_or(f64::NAN),
            s.vo_noise_factor,
        );
    }
    std::fs::write(dir.join("trajectory.csv"), c)?;
    let mut f = String::from(
        "t,source,lat_deg,lon_deg,error_m,sigma_m,score,peak_ratio,search_px,search_m,candidates,latency_s,fused_at,d2,outcome,heading_deg,heading_sigma_deg,heading_error_deg,heading_outcome\n",
    );
    for r in &log.fixes {
        let (la, lo) = r.position.map_or((f64::NAN, f64::NAN), |p| (p.lat.to_degrees(), p.lon.to_degrees()));
        let what = match (&r.outcome, &r.skipped) {
            (Some(o), _) => format!("{o:?}"),
            (None, Some(s)) => format!("{s:?}"),
            (None, None) => String::new(),
        };
        let (hd, hs) = r.heading.map_or((f64::NAN, f64::NAN), |(h, s)| (h.to_degrees(), s.to_degrees()));
        let ho = r.heading_outcome.map_or(String::new(), |o| format!("{o:?}"));
        let _ = writeln!(
            f,
            "{:.3},{},{la:.9},{lo:.9},{:.3},{:.3},{:.4},{:.4},{},{:.1},{},{:.4},{},{:.4},\"{}\",{hd:.3},{hs:.3},{:.3},\"{}\"",
            r.t,
            r.source,
            r.error,
            r.sigma_m,
            r.score,
            r.peak_ratio,
            r.search_px,
            r.search_m,
            r.candidates.len(),
            r.latency_s,
            r.delivered_t.map_or(String::new(), |t| format!("{t:.3}")),
            r.d2,
            what.replace('"', "'"),
            r.heading_error.to_degrees(),
            ho.replace('"', "'")
        );
    }
    std::fs::write(dir.join("fixes.csv"), f)
}

/// One stage's time per call over a flight, ms.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct StageTime {
    pub stage: &'static str,
    /// Frames (or fix requests) the stage ran on.
    pub calls: usize,
    pub mean_ms: f64,
    pub median_ms: f64,
    pub p95_ms: f64,
    pub max_ms: f64,
}

/// `pilotage bench`: a flight's time, stage by stage.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Breakdown {
    pub frames: usize,
    pub duration_s: f64,
    pub wall_s: f64,
    /// Flight duration / wall time, frames rendered by the simulator included.
    pub real_time_factor: f64,
    /// The same without the simulator's rendering: what a vehicle, whose camera gives the
    /// frames, would see.
    pub navigator_real_time_factor: f64,
    /// Mean time per frame spent rendering the simulated camera, ms.
    pub render_ms: f64,
    /// VO, filter (odometry, prediction, compass), fix (per request), and the navigator's whole
    /// step (VO + filter + fix) per frame.
    pub stages: Vec<StageTime>,
    /// Frames whose navigator step took longer than the frame interval.
    pub over_frame_interval: usize,
    pub frame_interval_ms: f64,
}

fn stage(name: &'static str, ms: Vec<f64>) -> StageTime {
    let st = super::ErrorStats::of(&ms);
    StageTime {
        stage: name,
        calls: ms.len(),
        mean_ms: st.map_or(f64::NAN, |s| s.mean),
        median_ms: st.map_or(f64::NAN, |s| s.median),
        p95_ms: st.map_or(f64::NAN, |s| s.p95),
        max_ms: st.map_or(f64::NAN, |s| s.max),
    }
}

impl Breakdown {
    pub fn of(log: &FlightLog) -> Option<Self> {
        let s = &log.steps;
        let (first, last) = (s.first()?, s.last()?);
        let duration_s = last.t - first.t;
        let interval = if s.len() > 1 { duration_s / (s.len() - 1) as f64 } else { f64::NAN };
        let step_ms: Vec<f64> = s.iter().map(|s| 1e3 * (s.times.vo + s.times.filter + s.times.fix)).collect();
        let nav_s: f64 = step_ms.iter().sum::<f64>() / 1e3;
        Some(Self {
            frames: s.len(),
            duration_s,
            wall_s: log.wall_s,
            real_time_factor: duration_s / log.wall_s.max(1e-9),
            navigator_real_time_factor: duration_s / nav_s.max(1e-9),
            render_ms: 1e3 * log.render_s / s.len() as f64,
            over_frame_interval: step_ms.iter().filter(|&&m| m > 1e3 * interval).count(),
            frame_interval_ms: 1e3 * interval,
            stages: vec![
                stage("VO", s.iter().skip(1).map(|s| 1e3 * s.times.vo).collect()),
                stage("filter", s.iter().map(|s| 1e3 * s.times.filter).collect()),
                stage(
                    "fix request",
                    s.iter().filter(|s| s.fix.is_some()).map(|s| 1e3 * s.times.fix).collect(),
                ),
                stage("navigator step", step_ms),
            ],
        })
    }

    pub fn table(&self) -> String {
        use std::fmt::Write;
        let mut o = String::new();
        let _ = writeln!(
            o,
            "{} frames, {:.1} s of flight in {:.1} s: real-time factor {:.1}× with the simulator's rendering ({:.2} ms a frame), {:.1}× for the navigator alone",
            self.frames,
            self.duration_s,
            self.wall_s,
            self.real_time_factor,
            self.render_ms,
            self.navigator_real_time_factor
        );
        let _ = writeln!(o, "stage                calls     mean   median      p95      max   (ms)");
        for st in &self.stages {
            let _ = writeln!(
                o,
                "{:<18} {:>7} {:>8.2} {:>8.2} {:>8.2} {:>8.2}",
                st.stage, st.calls, st.mean_ms, st.median_ms, st.p95_ms, st.max_ms
            );
        }
        let _ = write!(
            o,
            "navigator steps longer than the {:.0} ms frame interval: {}",
            self.frame_interval_ms, self.over_frame_interval
        );
        o
    }
}
