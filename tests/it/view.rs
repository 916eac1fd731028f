//! Geometry is exact: the transform measured between two rendered frames matches the one the
//! camera model predicts.
#![cfg(feature = "vision")]

use crate::common;

use nalgebra::{Matrix3, Vector3};
use pilotage::camera::{Camera, Intrinsics, Pose};
use pilotage::geo::{Geodetic, LocalFrame, Ned};
use pilotage::map::MapSource;
use pilotage::sim::render_view;
use pilotage::vo::feature::{OrbConfig, RefineConfig, estimate_homography, refine_homography};

/// Predicted homography image 1 → image 2 for a flat ground, when pose 2 is pose 1 moved by
/// (dn, de) metres: x₂ ~ G₂ T(−d) G₁⁻¹ x₁.
fn predicted(cam: &Camera, p1: &Pose, p2: &Pose, dn: f64, de: f64) -> Matrix3<f64> {
    let t = Matrix3::new(1.0, 0.0, -dn, 0.0, 1.0, -de, 0.0, 0.0, 1.0);
    let h = cam.ground_to_image(p2) * t * cam.image_to_ground(p1).unwrap();
    h / h[(2, 2)]
}

/// Mean distance between two homographies' images of a grid over the central 60% of the frame.
fn grid_error(a: &Matrix3<f64>, b: &Matrix3<f64>, w: f64, h: f64) -> f64 {
    let mut sum = 0.0;
    let mut n = 0;
    for i in 0..=8 {
        for j in 0..=8 {
            let x = Vector3::new(w * (0.2 + 0.075 * i as f64), h * (0.2 + 0.075 * j as f64), 1.0);
            let (pa, pb) = (a * x, b * x);
            sum += (pa.x / pa.z - pb.x / pb.z).hypot(pa.y / pa.z - pb.y / pb.z);
            n += 1;
        }
    }
    sum / n as f64
}

#[test]
fn measured_frame_to_frame_homographies_match_the_camera_model() {
    let map = common::wv3();
    let c = map.bounds().centre();
    let lf = LocalFrame::new(Geodetic::new(c.lat, c.lon, 0.0));
    let k = Intrinsics::from_hfov(640, 480, 50f64.to_radians()).unwrap();
    let mut worst = 0.0f64;
    // (altitude m, tilt °, move north m, move east m, turn °)
    let cases = [
        (150.0, 0.0, 12.0, -7.0, 4.0),
        (250.0, 0.0, -20.0, 15.0, -8.0),
        (400.0, 0.0, 30.0, 10.0, 10.0),
        (200.0, 20.0, 10.0, 5.0, 3.0),
        (300.0, 35.0, -8.0, 12.0, -5.0),
    ];
    for (i, &(alt, tilt, dn, de, turn)) in cases.iter().enumerate() {
        let cam = Camera { intrinsics: k, tilt: f64::to_radians(tilt) };
        let at = lf.to_geodetic(Ned::new(40.0 * i as f64 - 80.0, 30.0 - 15.0 * i as f64, 0.0)).latlon();
        let p1 = Pose { position: at, altitude_agl: alt, roll: 0.0, pitch: 0.0, yaw: 0.3 * i as f64 };
        let moved =
            LocalFrame::new(Geodetic::new(at.lat, at.lon, 0.0)).to_geodetic(Ned::new(dn, de, 0.0)).latlon();
        let p2 = Pose { position: moved, yaw: p1.yaw + f64::to_radians(turn), ..p1 };
        let f1 = render_view(&map, &cam, &p1, None).unwrap();
        let f2 = render_view(&map, &cam, &p2, None).unwrap();
        let orb = estimate_homography(&f1.data, &f2.data, 640, 480, &OrbConfig::default()).unwrap();
        let est = refine_homography(&f1.data, &f2.data, 640, 480, &orb.h, &RefineConfig::default()).unwrap();
        let pred = predicted(&cam, &p1, &p2, dn, de);
        let err_orb = grid_error(&orb.h, &pred, 640.0, 480.0);
        let err = grid_error(&est.h, &pred, 640.0, 480.0);
        eprintln!(
            "alt {alt} m, tilt {tilt}°, move ({dn}, {de}) m, turn {turn}°: ORB {} inliers, {err_orb:.3} px; \
             refined on {} patches, mean grid error {err:.3} px",
            orb.inliers, est.inliers
        );
        worst = worst.max(err);
    }
    // Issue 3: within 0.25 px at several altitudes and tilts.
    assert!(worst < 0.25, "{worst} px");
}
