//! The navigator's first increment: a cross-date flight (camera over WorldView-3, fixes on
//! WorldView-2) with feature VO and map-matching fixes through the EKF.
#![cfg(feature = "vision")]

mod common;

use pilotage::camera::{Camera, Intrinsics};
use pilotage::filters::FuseOutcome;
use pilotage::nav::{NavConfig, Navigator};
use pilotage::sim::{Photometric, Route, SensorConfig, Simulator, TrajectoryConfig};

#[test]
fn a_cross_date_flight_stays_within_a_few_metres() {
    let (wv3, wv2) = (common::wv3(), common::wv2());
    let route =
        Route::load(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/routes/loop.toml"))
            .unwrap();
    let cam = Camera::nadir(Intrinsics::from_hfov(320, 240, 60f64.to_radians()).unwrap());
    let sim = Simulator::new(
        &wv3,
        cam,
        &route,
        &TrajectoryConfig::default(),
        SensorConfig::default(),
        Photometric::default(),
        3,
    )
    .unwrap();
    let mut nav: Option<Navigator> = None;
    let mut steps = Vec::new();
    for f in sim.take(900) {
        let f = f.unwrap();
        let n = nav.get_or_insert_with(|| {
            // Start where the vehicle is, heading from the compass (σ 2°).
            Navigator::new(
                NavConfig::default(),
                cam,
                &wv2,
                f.truth.position,
                f.sensors.compass_heading,
                f.truth.t,
            )
            .unwrap()
        });
        steps.push(n.step(f));
    }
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
    let records = nav.as_ref().unwrap().fixes();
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
