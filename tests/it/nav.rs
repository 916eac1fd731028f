//! The navigator's first increment: a cross-date flight (camera over WorldView-3, fixes on
//! WorldView-2) with feature VO and map-matching fixes through the EKF.
#![cfg(feature = "vision")]

use crate::common;

use pilotage::camera::{Camera, Intrinsics};
use pilotage::filters::FuseOutcome;
use pilotage::nav::NavConfig;
use pilotage::sim::{Photometric, Route, SensorConfig, TrajectoryConfig};

#[test]
fn a_cross_date_flight_stays_within_a_few_metres() {
    // The simulated camera's frames through the navigator, the truth joined to each estimate
    // outside it (`eval::fly`).
    let log = fly_loop(NavConfig::default(), 900);
    let steps = log.steps;
    for s in steps.iter().step_by(50) {
        eprintln!(
            "t {:5.1}: error {:6.2} m, σ {:5.2} m, heading error {:+.2}°, fix {:?}",
            s.t,
            s.error,
            s.position_std,
            s.heading_error.to_degrees(),
            s.fix.as_ref().map(|f| f.outcome.is_some_and(|o| o.changed_state()))
        );
    }
    let n = steps.len() as f64;
    let mean = steps.iter().map(|s| s.error).sum::<f64>() / n;
    let max = steps.iter().map(|s| s.error).fold(0.0, f64::max);
    let head = steps.iter().map(|s| s.heading_error.abs()).sum::<f64>() / n;
    // The navigator's own records: a fix held for confirmation is updated when it is fused.
    let records = &log.fixes;
    let fixes = records.len();
    let accepted = records.iter().filter(|f| f.outcome.is_some_and(|o| o.changed_state())).count();
    let vo_ok = steps.iter().filter(|s| matches!(s.odometry, Some(FuseOutcome::Accepted { .. }))).count();
    eprintln!(
        "{} frames ({:.0} s): error mean {mean:.2} m, max {max:.2} m, final {:.2} m; heading error mean {:.3}°; fixes {accepted}/{fixes} accepted; VO accepted {vo_ok}",
        steps.len(),
        steps.last().unwrap().t,
        steps.last().unwrap().error,
        head.to_degrees()
    );
    // Issue 8's default-flight bounds (mean ≤ 3 m, max ≤ 10 m, heading ≤ 1°), on this shorter loop.
    assert!(mean <= 3.0 && max <= 10.0, "mean {mean}, max {max}");
    assert!(head.to_degrees() <= 1.0, "{}", head.to_degrees());
    assert!(accepted as f64 >= 0.8 * fixes as f64, "{accepted}/{fixes}");
}

/// The loop's first `frames` frames with `nav` (seed 3, the default camera and sensors).
fn fly_loop(nav: NavConfig, frames: usize) -> pilotage::eval::fly::FlightLog {
    fly_loop_with(nav, pilotage::nav::Plugins::default(), frames)
}

/// As [`fly_loop`], with `plugins`.
fn fly_loop_with(
    nav: NavConfig,
    plugins: pilotage::nav::Plugins<'_>,
    frames: usize,
) -> pilotage::eval::fly::FlightLog {
    let (wv3, wv2) = (common::wv3(), common::wv2());
    let route =
        Route::load(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/routes/loop.toml"))
            .unwrap();
    let setup = pilotage::eval::fly::FlightSetup {
        route,
        camera: Camera::nadir(Intrinsics::from_hfov(320, 240, 60f64.to_radians()).unwrap()),
        trajectory: TrajectoryConfig::default(),
        sensors: SensorConfig::default(),
        photometric: Photometric::perfect(),
        nav,
        seed: 3,
        max_frames: Some(frames),
    };
    pilotage::eval::fly::fly_with(&setup, &wv3, &wv2, plugins, |_, _, _, _| {}).unwrap()
}

/// The loop with `fixes` as the fix source.
fn fly_loop_fixed_by(
    fixes: Box<dyn pilotage::fix::FixSource + '_>,
    frames: usize,
) -> pilotage::eval::fly::FlightLog {
    fly_loop_with(NavConfig::default(), pilotage::nav::Plugins { vo: None, fixes: Some(fixes) }, frames)
}

#[test]
fn a_late_fix_is_fused_at_its_own_frame_time() {
    use pilotage::nav::FixLatency;
    let immediate = NavConfig { fix_latency: FixLatency::Immediate, ..NavConfig::default() };
    // 0.5 s: five frames, 6 m of flight at 12 m/s. Fused at the time it arrives instead of the
    // time of its frame, every fix would pull the estimate 6 m back along the track.
    let late = NavConfig { fix_latency: FixLatency::Fixed, fix_latency_s: 0.5, ..NavConfig::default() };
    let (l0, l1) = (fly_loop(immediate, 600), fly_loop(late, 600));
    let ((s0, f0), (s1, f1)) = ((l0.steps, l0.fixes), (l1.steps, l1.fixes));
    let mean = |s: &[pilotage::eval::fly::Step]| s.iter().map(|s| s.error).sum::<f64>() / s.len() as f64;
    let accepted = |f: &[pilotage::eval::fly::ScoredFix]| {
        f.iter().filter(|f| matches!(f.outcome, Some(FuseOutcome::Accepted { .. }))).count()
    };
    let (m0, m1) = (mean(&s0), mean(&s1));
    eprintln!(
        "immediate: mean {m0:.2} m, {}/{} fixes accepted; 0.5 s late: mean {m1:.2} m, {}/{} accepted",
        accepted(&f0),
        f0.len(),
        accepted(&f1),
        f1.len()
    );
    // Every late answer reached the filter at the first frame at least 0.5 s after the request
    // that released it (its own, or for a fix held for confirmation the confirming one), and
    // each frame's step reported the records delivered in it.
    let mut delivered = 0;
    for f in f1.iter().filter(|f| f.outcome.is_some()) {
        let d = f.delivered_t.expect("a fused fix records when it arrived");
        assert!(f.latency_s == 0.5 && d >= f.t + 0.5 - 1e-9, "{f:?}");
        assert!(f1.iter().any(|g| g.t >= f.t && d >= g.t + 0.5 - 1e-9 && d < g.t + 0.6 - 1e-6), "{f:?}");
        delivered += 1;
    }
    assert_eq!(delivered, s1.iter().map(|s| s.delivered.len()).sum::<usize>());
    // Immediate: fused in the step of the request that released it.
    assert!(f0.iter().all(|f| f.latency_s == 0.0
        && f.outcome.is_none_or(|_| f0.iter().any(|g| g.t >= f.t && f.delivered_t == Some(g.t)))));
    // Fused at their own time, late fixes cost little: the estimate lags by nothing, only
    // the last half second before each fix is flown on odometry alone. Bound: within 25% (and
    // 0.3 m) of the immediate flight, and still issue 8's 3 m. Measured: 1.65 m immediate,
    // 1.76 m late; with the late fixes stamped at their arrival instead, 5.60 m.
    assert!(accepted(&f1) as f64 >= 0.8 * accepted(&f0) as f64);
    assert!(m1 <= 1.25 * m0 + 0.3 && m1 <= 3.0, "late {m1} m vs immediate {m0} m");
}

/// A camera fixed to a swaying body (roll and pitch oscillating 3° at 0.3 Hz; an AHRS whose
/// frame-to-frame error is 0.005°, as a gyro-integrated attitude: a MEMS gyro's angle random
/// walk of 0.3°/√h gives 0.0016° per 0.1 s): the sway moves the image by up to 6 m on the ground at 120 m,
/// 11 m/s of false motion at its fastest, which the VO consistency gate refuses and the filter
/// cannot explain. With `level_with_attitude` the odometry takes each frame's roll and pitch out
/// of the homography first (through the camera model), and the flight is as good as a level one.
#[test]
fn a_swaying_camera_flies_level_with_the_ahrs() {
    let (wv3, wv2) = (common::wv3(), common::wv2());
    let route =
        Route::load(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/routes/loop.toml"))
            .unwrap();
    let fly = |level: bool, sway_deg: f64| {
        let setup = pilotage::eval::fly::FlightSetup {
            route: route.clone(),
            camera: Camera::nadir(Intrinsics::from_hfov(320, 240, 60f64.to_radians()).unwrap()),
            trajectory: TrajectoryConfig { oscillation_deg: sway_deg, ..TrajectoryConfig::default() },
            sensors: SensorConfig { attitude_std_deg: 0.005, ..SensorConfig::default() },
            photometric: Photometric::perfect(),
            nav: NavConfig { level_with_attitude: level, ..NavConfig::default() },
            seed: 3,
            max_frames: Some(600),
        };
        pilotage::eval::fly::fly(&setup, &wv3, &wv2, |_, _, _, _| {}).unwrap()
    };
    let summary = |log: &pilotage::eval::fly::FlightLog| {
        let s = &log.steps;
        let n = s.len() as f64;
        let mean = s.iter().map(|s| s.error).sum::<f64>() / n;
        let vo_only = s.iter().map(|s| s.vo_only_error).sum::<f64>() / n;
        let failed = s.iter().filter(|s| s.vo_failed).count();
        (mean, vo_only, failed)
    };
    let (m0, v0, f0) = summary(&fly(false, 3.0));
    let (m1, v1, f1) = summary(&fly(true, 3.0));
    let (ml, vl, fl) = summary(&fly(false, 0.0));
    eprintln!(
        "swaying 3°: as if level: fused mean {m0:.2} m, VO-only mean {v0:.2} m, VO failures {f0}; \
         levelled: fused {m1:.2} m, VO-only {v1:.2} m, VO failures {f1}; a level flight: fused {ml:.2} m, VO-only {vl:.2} m, VO failures {fl}"
    );
    // Unlevelled, the sway breaks the flight; levelled, issue 8's fused bound holds, and VO
    // fails little more often than on a level flight over the same ground.
    assert!(m0 > 10.0, "unlevelled fused mean {m0} m");
    assert!(m1 <= 3.0, "levelled fused mean {m1} m");
    assert!(v1 < 0.2 * v0, "VO-only {v1} m levelled vs {v0} m");
    assert!(f1 as f64 <= 1.3 * fl as f64 + 20.0, "VO failures {f1} levelled vs {fl} level");
}

/// A source that refuses every frame, naming why.
struct Refusing;

impl pilotage::fix::FixSource for Refusing {
    fn fix(&self, _: &pilotage::fix::FixRequest) -> pilotage::fix::FixReport {
        pilotage::fix::FixReport::new("refusing").refusing(pilotage::fix::FixRefusal::Refused("never".into()))
    }
}

/// A source that answers each frame with a known place: the truth of its time (looked up by
/// the request's time in the trajectory the simulator flies) shifted `north_m` north, σ 1 m.
struct Shifted {
    truth: Vec<pilotage::sim::Sample>,
    north_m: f64,
}

impl pilotage::fix::FixSource for Shifted {
    fn fix(&self, req: &pilotage::fix::FixRequest) -> pilotage::fix::FixReport {
        let s = self.truth.iter().min_by(|a, b| (a.t - req.t).abs().total_cmp(&(b.t - req.t).abs())).unwrap();
        let mut rep = pilotage::fix::FixReport::new("shifted");
        let p = s.position;
        let here = pilotage::geo::LocalFrame::new(pilotage::geo::Geodetic::new(p.lat, p.lon, 0.0));
        rep.answer = Some(pilotage::fix::FixAnswer {
            position: here.to_geodetic(pilotage::geo::Ned::new(self.north_m, 0.0, 0.0)).latlon(),
            cov_ne: nalgebra::Matrix2::identity(),
            score: f64::NAN,
            peak_ratio: f64::NAN,
            needs_confirmation: false,
            shares_bias: false,
            heading: None,
        });
        rep
    }
}

/// The navigator asks whatever source it is given through `fix::FixSource`, and takes what it
/// answers: a source that refuses every frame leaves every record refused under the source's
/// name, nothing fused, and the fused estimate the VO + compass baseline's to the last bits
/// (the same odometry and headings through the same filter); a source that answers with the
/// truth shifted 10 m north (σ 1 m) pulls the estimate there: over the second half of 300
/// frames the mean error's north part within 10 ± 1.5 m and its east part within ±1.5 m
/// (measured 10.04 and −0.33 m; the bound is the fixes' σ and the VO drift between fixes,
/// 1–2 m over 5 s).
#[test]
fn the_navigator_takes_its_fixes_from_any_source() {
    let log = fly_loop_fixed_by(Box::new(Refusing), 300);
    assert!(!log.fixes.is_empty());
    for f in &log.fixes {
        assert_eq!(f.source, "refusing");
        assert_eq!(f.skipped, Some(pilotage::nav::FixSkip::Refused("never".into())), "{f:?}");
        assert!(f.outcome.is_none() && f.position.is_none() && f.error.is_nan());
    }
    for s in &log.steps {
        let d = (s.estimate_ne.0 - s.vo_compass_ne.0).hypot(s.estimate_ne.1 - s.vo_compass_ne.1);
        assert!(d <= 1e-9, "t {}: fused and VO + compass {d} m apart", s.t);
    }
    let route =
        Route::load(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/routes/loop.toml"))
            .unwrap();
    let truth = pilotage::sim::fly(&route, &TrajectoryConfig::default()).unwrap();
    let log = fly_loop_fixed_by(Box::new(Shifted { truth, north_m: 10.0 }), 300);
    let fused = log.fixes.iter().filter(|f| f.outcome.is_some_and(|o| o.changed_state())).count();
    // A request every 5 s over the 30 s (the filter's σ stays under fix_when_std_above): 6,
    // each fused (measured 6 of 6, NIS 0.05-1.1).
    assert!(fused >= 5 && fused == log.fixes.len(), "{fused} of {} fused", log.fixes.len());
    assert!(log.fixes.iter().all(|f| f.source == "shifted"));
    // The record's error is against the truth, so each fix is 10 m off, its d² 100 (σ 1 m).
    for f in log.fixes.iter().filter(|f| f.position.is_some()) {
        assert!((f.error - 10.0).abs() < 0.01 && (f.d2 - 100.0).abs() < 0.5, "{} {}", f.error, f.d2);
    }
    let late = &log.steps[150..];
    let n = late.len() as f64;
    let north = late.iter().map(|s| s.estimate_ne.0 - s.truth_ne.0).sum::<f64>() / n;
    let east = late.iter().map(|s| s.estimate_ne.1 - s.truth_ne.1).sum::<f64>() / n;
    eprintln!(
        "fused {fused} of {}; mean offset over the second half: {north:.2} m north, {east:.2} m east",
        log.fixes.len()
    );
    assert!((north - 10.0).abs() <= 1.5 && east.abs() <= 1.5, "{north} {east}");
}

/// A short VO gap inside a turn is bridged (`vo_bridge_frames`): three blank frames in the
/// survey's first turn (3°/frame), and the frame after them is measured from the last frame VO
/// answered for, so the VO-only heading keeps the turn's rotation: within 0.3° of the same
/// flight without the gap at the end of the turn. Taking the frame before each time instead
/// coasts through the gap and loses the gap's rotation (about 12°; bound 5°).
#[test]
fn a_vo_gap_in_a_turn_is_bridged() {
    let (wv3, wv2) = (common::wv3(), common::wv2());
    let (cam, frames) = common::survey_frames(&wv3, 540, 100);
    let turn: f64 = frames.windows(2).map(|w| pilotage::geo::wrap_pi(w[1].truth.yaw - w[0].truth.yaw)).sum();
    assert!(turn.abs().to_degrees() > 60.0, "the frames turn {:.1}°", turn.to_degrees());
    let fly = |gap: bool, bridge: u32| {
        let mut fr = frames.clone();
        if gap {
            for f in &mut fr[40..43] {
                f.image.data.fill(128);
            }
        }
        let nav = NavConfig { vo_bridge_frames: bridge, ..NavConfig::default() };
        let n = fr.len();
        let log = pilotage::eval::fly::fly_frames(fr.into_iter().map(Ok), n, cam, nav, &wv2, |_, _, _, _| {})
            .unwrap();
        let last = log.steps.last().unwrap();
        let failed = log.steps.iter().filter(|s| s.est.vo_failed).count();
        (last.est.vo_only_yaw, failed)
    };
    let (clean, f0) = fly(false, 5);
    let (bridged, f1) = fly(true, 5);
    let (coasted, f2) = fly(true, 0);
    let d = |a: f64| pilotage::geo::wrap_pi(a - clean).to_degrees();
    eprintln!(
        "VO-only heading after the turn: bridged {:+.2}°, coasted {:+.2}° off the gapless flight; failures {f0}, {f1}, {f2}",
        d(bridged),
        d(coasted)
    );
    // Bridged, the blank frames fail and nothing else; coasted, the frame after them fails too
    // (its reference is the last blank frame).
    assert_eq!((f1, f2), (f0 + 3, f0 + 4), "VO failures");
    assert!(d(bridged).abs() <= 0.3, "bridged {}°", d(bridged));
    assert!(d(coasted).abs() >= 5.0, "coasted {}°", d(coasted));
}
