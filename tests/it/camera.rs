//! Camera geometry: rays, homographies and footprints agree with each other and with the map
//! renderer's window geometry.

use pilotage::camera::{Camera, Intrinsics, Pose};
use pilotage::geo::LatLon;
use pilotage::map::RenderRequest;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn pose(alt: f64, roll: f64, pitch: f64, yaw: f64) -> Pose {
    Pose { position: LatLon::from_deg(40.1377, -105.1403), altitude_agl: alt, roll, pitch, yaw }
}

#[test]
fn rays_and_homographies_agree_nadir_and_oblique() {
    let k = Intrinsics::from_hfov(640, 480, 60f64.to_radians()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut worst = 0.0f64;
    for tilt_deg in [0.0, 15.0, 30.0, 45.0] {
        let cam = Camera { intrinsics: k, tilt: f64::to_radians(tilt_deg) };
        for _ in 0..50 {
            let p = pose(
                rng.random_range(50.0..500.0),
                rng.random_range(-0.15..0.15),
                rng.random_range(-0.15..0.15),
                rng.random_range(-3.1..3.1),
            );
            let (u, v) = (rng.random_range(0.0..639.0), rng.random_range(0.0..479.0));
            let g = cam.pixel_to_ground(&p, u, v).unwrap();
            let (u2, v2) = cam.ground_to_pixel(&p, g).unwrap();
            worst = worst.max((u2 - u).hypot(v2 - v));
            // The inverse homography maps the pixel to the same ground point.
            let hi = cam.image_to_ground(&p).unwrap();
            let x = hi * nalgebra::Vector3::new(u, v, 1.0);
            let dg = (x.x / x.z - g.n).hypot(x.y / x.z - g.e);
            assert!(dg < 1e-6 * p.altitude_agl * 10.0, "homography vs ray: {dg} m");
        }
    }
    eprintln!("pixel → ground → pixel: worst {worst:.2e} px");
    assert!(worst < 1e-6);
}

#[test]
fn a_level_nadir_camera_sees_what_the_map_window_renders() {
    // A level nadir camera at altitude h with focal f sees the ground at h/f m/px, image up
    // along the heading. RenderRequest with mpp = h/f and rotation = yaw must put every pixel on
    // the same ground point, or rendered frames would not be what the camera model predicts.
    let k = Intrinsics::from_hfov(320, 240, 50f64.to_radians()).unwrap();
    let cam = Camera::nadir(k);
    let mut worst = 0.0f64;
    for yaw_deg in [0.0, 30.0, 90.0, -135.0] {
        let p = pose(120.0, 0.0, 0.0, f64::to_radians(yaw_deg));
        let req = RenderRequest::north_up(p.position, 320, 240, cam.nadir_gsd(120.0)).with_rotation(p.yaw);
        for (u, v) in [(0.0, 0.0), (319.0, 0.0), (159.5, 119.5), (10.0, 200.0), (300.0, 239.0)] {
            let g = cam.pixel_to_ground(&p, u, v).unwrap();
            let (n, e) = req.pixel_offset_ne(u, v);
            worst = worst.max((g.n - n).hypot(g.e - e));
        }
    }
    eprintln!("camera vs render window: worst {worst:.2e} m");
    assert!(worst < 1e-9);
}

#[test]
fn directions_and_footprint_of_a_nadir_camera() {
    let k = Intrinsics::from_hfov(640, 480, 90f64.to_radians()).unwrap();
    let cam = Camera::nadir(k);
    let p = pose(100.0, 0.0, 0.0, 0.0);
    // Image up is north, right is east, at 100 m with f = 319.5·... px.
    let up = cam.pixel_to_ground(&p, k.cx, k.cy - 100.0).unwrap();
    let right = cam.pixel_to_ground(&p, k.cx + 100.0, k.cy).unwrap();
    let gsd = cam.nadir_gsd(100.0);
    assert!((up.n - 100.0 * gsd).abs() < 1e-9 && up.e.abs() < 1e-9, "{up:?}");
    assert!((right.e - 100.0 * gsd).abs() < 1e-9 && right.n.abs() < 1e-9, "{right:?}");
    // A 90° horizontal field of view at 100 m covers 200 m of ground across.
    let fp = cam.footprint(&p).unwrap();
    // (Ellipsoidal distance: the haversine's mean sphere is 0.25% short here, 199.50 m.)
    let (width, _, _) = pilotage::geo::geodesic_inverse(fp[0], fp[1]);
    assert!((width - 200.0).abs() < 1e-3, "{width}");
    // Tilted 30° forward, the image centre looks 100·tan 30° = 57.7 m ahead.
    let oblique = Camera { intrinsics: k, tilt: 30f64.to_radians() };
    let c = oblique.pixel_to_ground(&p, k.cx, k.cy).unwrap();
    assert!((c.n - 100.0 * 30f64.to_radians().tan()).abs() < 1e-9 && c.e.abs() < 1e-9, "{c:?}");
    // A ray above the horizon is an error, not a wrong point.
    let level = Camera { intrinsics: k, tilt: 90f64.to_radians() };
    assert!(level.pixel_to_ground(&p, k.cx, 0.0).is_err());
}
