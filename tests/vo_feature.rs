//! Feature VO on frames the simulator renders along a real route over the real tiles.
#![cfg(feature = "vision")]

mod common;

use pilotage::camera::{Camera, Intrinsics};
use pilotage::sim::{Photometric, Route, SensorConfig, Simulator, TrajectoryConfig};
use pilotage::vo::feature::FeatureOdometry;

#[test]
fn feature_odometry_matches_the_true_motion_frame_to_frame() {
    let map = common::wv3();
    let route =
        Route::load(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/routes/survey.toml"))
            .unwrap();
    let cam = Camera::nadir(Intrinsics::from_hfov(320, 240, 60f64.to_radians()).unwrap());
    let vo = FeatureOdometry::new(cam);
    // Frames from the end of the first line through the first turn (both straight and turning).
    let frames: Vec<_> = Simulator::new(
        &map,
        cam,
        &route,
        &TrajectoryConfig::default(),
        SensorConfig::default(),
        Photometric::default(),
        1,
    )
    .unwrap()
    .skip(540)
    .take(60)
    .map(|f| f.unwrap())
    .collect();
    let (mut worst_d, mut worst_th, mut sum_d) = (0.0f64, 0.0f64, 0.0);
    let mut max_turn = 0.0f64;
    for w in frames.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        let o = vo.measure(&a.image.data, a.truth.t, &b.image.data, b.truth.t, a.truth.alt_agl).unwrap();
        // True displacement in the body frame of the first frame, and the heading change.
        let (dn, de) = (b.truth.ned.n - a.truth.ned.n, b.truth.ned.e - a.truth.ned.e);
        let (s, c) = a.truth.yaw.sin_cos();
        let (fx, fy) = (c * dn + s * de, -s * dn + c * de);
        let dth = pilotage::geo::wrap_pi(b.truth.yaw - a.truth.yaw);
        let ed = (o.dx - fx).hypot(o.dy - fy);
        worst_d = worst_d.max(ed);
        sum_d += ed;
        worst_th = worst_th.max(pilotage::geo::wrap_pi(o.dtheta - dth).abs());
        max_turn = max_turn.max(dth.abs());
    }
    let n = (frames.len() - 1) as f64;
    let gsd = frames[0].truth.alt_agl / cam.intrinsics.fx;
    eprintln!(
        "{n} pairs, turns up to {:.2}°/frame: displacement error mean {:.2} cm, max {:.2} cm (gsd {:.2} m); heading error max {:.4}°",
        max_turn.to_degrees(),
        100.0 * sum_d / n,
        100.0 * worst_d,
        gsd,
        worst_th.to_degrees()
    );
    assert!(max_turn.to_degrees() > 1.0, "the window should include the turn");
    // Bound: 0.15 px of the refined homography at this GSD (tests/view.rs measures 0.02–0.06 px)
    // in each of the two frames, 3σ.
    assert!(worst_d < 3.0 * 0.15 * gsd * std::f64::consts::SQRT_2, "{worst_d} m");
    assert!(worst_th < 3.0 * (vo.sigma_px * std::f64::consts::SQRT_2 / 60.0), "{worst_th} rad");
}
