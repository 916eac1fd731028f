//! Geodesy against authorities nobody here wrote: geographiclib's GeodTest cases (PyPI
//! geographiclib, in the venv) and Debian geographiclib-tools' GeoConvert.

use crate::common;

use pilotage::geo::utm::Hemisphere;
use pilotage::geo::{Ecef, Geodetic, LatLon, LocalFrame, Ned, Utm, geodesic_inverse, wrap_deg};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::io::Write;
use std::process::{Command, Stdio};

/// The `testcases` table of geographiclib's own test_geodesic.py (GeodTest.dat extracts).
fn geodtest_cases() -> Vec<[f64; 12]> {
    let py = common::venv_bin("python");
    let site = Command::new(py)
        .args(["-c", "import geographiclib, os; print(os.path.dirname(geographiclib.__file__))"])
        .output()
        .unwrap();
    let dir = String::from_utf8(site.stdout).unwrap();
    let path = std::path::Path::new(dir.trim()).join("test/test_geodesic.py");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let start = text.find("testcases = [").expect("testcases table") + "testcases = [".len();
    let end = start + text[start..].find("]]").expect("end of table") + 1;
    let nums: Vec<f64> = text[start..end]
        .split(|c: char| c == ',' || c == '[' || c == ']' || c.is_whitespace())
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().unwrap())
        .collect();
    assert_eq!(nums.len() % 12, 0);
    nums.chunks(12).map(|c| c.try_into().unwrap()).collect()
}

#[test]
fn geodesic_inverse_matches_the_20_geodtest_cases() {
    let cases = geodtest_cases();
    assert_eq!(cases.len(), 20);
    let (mut worst_s, mut worst_a) = (0.0f64, 0.0f64);
    for c in &cases {
        let (d, azi1, azi2) = geodesic_inverse(LatLon::from_deg(c[0], c[1]), LatLon::from_deg(c[3], c[4]));
        worst_s = worst_s.max((d - c[6]).abs());
        worst_a = worst_a.max(wrap_deg(azi1.to_degrees() - c[2]).abs());
        worst_a = worst_a.max(wrap_deg(azi2.to_degrees() - c[5]).abs());
    }
    eprintln!("GeodTest: worst distance error {worst_s:.2e} m, worst azimuth error {worst_a:.2e}°");
    // Issue 3: distance within 1e-6 m, azimuths within 1e-9°.
    assert!(worst_s < 1e-6, "{worst_s}");
    assert!(worst_a < 1e-9, "{worst_a}");
}

/// Runs GeoConvert on lines of input, returns its output lines.
fn geoconvert(args: &[&str], input: &str) -> Vec<String> {
    let mut child = Command::new("GeoConvert")
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("GeoConvert (Debian geographiclib-tools; scripts/setup installs it)");
    child.stdin.take().unwrap().write_all(input.as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    String::from_utf8(out.stdout).unwrap().lines().map(str::to_owned).collect()
}

#[test]
fn utm_matches_geoconvert_for_1000_points_in_both_hemispheres() {
    let mut rng = ChaCha8Rng::seed_from_u64(2026);
    // UTM's range: 80° S to 84° N (beyond it GeoConvert switches to UPS).
    let pts: Vec<LatLon> = (0..1000)
        .map(|_| LatLon::from_deg(rng.random_range(-79.9..83.9), rng.random_range(-180.0..180.0)))
        .collect();
    let input: String = pts.iter().map(|p| format!("{:.12} {:.12}\n", p.lat_deg(), p.lon_deg())).collect();
    let lines = geoconvert(&["-u", "-p", "6"], &input);
    assert_eq!(lines.len(), pts.len());
    let (mut worst_mm, mut worst_back_deg) = (0.0f64, 0.0f64);
    let mut zones = std::collections::BTreeSet::new();
    let mut south = 0;
    for (p, line) in pts.iter().zip(&lines) {
        let f: Vec<&str> = line.split_whitespace().collect();
        let zs = f[0];
        let hemi = if zs.ends_with('s') { Hemisphere::South } else { Hemisphere::North };
        let zone: u8 = zs[..zs.len() - 1].parse().unwrap();
        let (e, n): (f64, f64) = (f[1].parse().unwrap(), f[2].parse().unwrap());
        let ours = Utm::from_latlon(*p);
        assert_eq!((ours.zone, ours.hemisphere), (zone, hemi), "zone of {p} ({line})");
        let err = (ours.easting - e).hypot(ours.northing - n) * 1e3;
        worst_mm = worst_mm.max(err);
        // Inverse of GeoConvert's coordinates back to the input.
        let back = Utm { zone, hemisphere: hemi, easting: e, northing: n }.to_latlon();
        let d = (back.lat_deg() - p.lat_deg()).abs().max(wrap_deg(back.lon_deg() - p.lon_deg()).abs());
        worst_back_deg = worst_back_deg.max(d);
        zones.insert(zone);
        south += (hemi == Hemisphere::South) as usize;
    }
    eprintln!(
        "UTM vs GeoConvert: worst {worst_mm:.4} mm forward, {worst_back_deg:.2e}° inverse; {} zones, {south} southern",
        zones.len()
    );
    assert!(zones.len() > 50 && south > 300);
    // Issue 3: within 1 mm. GeoConvert prints 1 µm, so the inverse of its rounded output can be
    // off by ~1e-11° (1 µm ≈ 9e-12° of latitude).
    assert!(worst_mm < 1.0, "{worst_mm} mm");
    assert!(worst_back_deg < 1e-9, "{worst_back_deg}");
}

#[test]
fn round_trips_are_exact_to_1e_9_degrees() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut worst = 0.0f64;
    let mut worst_h = 0.0f64;
    for _ in 0..2000 {
        let g = Geodetic::from_deg(
            rng.random_range(-89.9..89.9),
            rng.random_range(-180.0..180.0),
            rng.random_range(-500.0..9000.0),
        );
        let back = Geodetic::from(Ecef::from(g));
        worst = worst
            .max((back.lat - g.lat).to_degrees().abs())
            .max(wrap_deg((back.lon - g.lon).to_degrees()).abs());
        worst_h = worst_h.max((back.h - g.h).abs());
        let ll = g.latlon();
        if ll.lat_deg().abs() < 80.0 {
            let u = Utm::from_latlon(ll).to_latlon();
            worst = worst
                .max((u.lat - ll.lat).to_degrees().abs())
                .max(wrap_deg((u.lon - ll.lon).to_degrees()).abs());
        }
        let lf = LocalFrame::new(g);
        let p = Ned::new(
            rng.random_range(-5e3..5e3),
            rng.random_range(-5e3..5e3),
            rng.random_range(-100.0..100.0),
        );
        let q = lf.to_ned(lf.to_geodetic(p));
        worst_h = worst_h.max((q.n - p.n).abs()).max((q.e - p.e).abs()).max((q.d - p.d).abs());
    }
    eprintln!("round trips: worst {worst:.2e}°, {worst_h:.2e} m");
    assert!(worst < 1e-9, "{worst}°");
    assert!(worst_h < 1e-6, "{worst_h} m");
}

#[test]
fn haversine_bearing_and_destination_agree_with_each_other_and_the_ellipsoid() {
    // Spherical formulas against the ellipsoidal geodesic on the GeodTest pairs: the mean-radius
    // sphere is within 0.5% of the WGS84 distance (the flattening is 0.34%).
    for c in geodtest_cases() {
        let (p1, p2) = (LatLon::from_deg(c[0], c[1]), LatLon::from_deg(c[3], c[4]));
        let d = pilotage::geo::haversine_distance(p1, p2);
        assert!((d / c[6] - 1.0).abs() < 0.005, "{d} vs {}", c[6]);
        // Destination along the initial bearing by the haversine distance returns to p2.
        let b = pilotage::geo::initial_bearing(p1, p2);
        let q = pilotage::geo::destination(p1, b, d);
        assert!(pilotage::geo::haversine_distance(q, p2) < 1e-6, "{q} vs {p2}");
    }
    // Quarter meridian on the sphere: πR/2 due north.
    let d = pilotage::geo::haversine_distance(LatLon::from_deg(0.0, 10.0), LatLon::from_deg(90.0, 10.0));
    assert!((d - std::f64::consts::FRAC_PI_2 * pilotage::geo::sphere::EARTH_RADIUS_MEAN).abs() < 1e-6);
    let b = pilotage::geo::initial_bearing(LatLon::from_deg(0.0, 0.0), LatLon::from_deg(0.0, 1.0));
    assert!((b.to_degrees() - 90.0).abs() < 1e-9);
}

#[test]
fn slippy_tile_math_round_trips_and_matches_known_values() {
    use pilotage::geo::{TileId, WebMercator};
    // 156543.034 m/px at zoom 0 on the equator: the figure every tile server quotes.
    assert!((WebMercator::metres_per_pixel(0.0, 0) - 156_543.033_928).abs() < 1e-3);
    // Zoom 1 splits the world into four tiles around (0, 0).
    let (t, px, py) = WebMercator::tile_of(1, LatLon::from_deg(10.0, 10.0)).unwrap();
    assert_eq!((t.x, t.y), (1, 0));
    assert!(px > 0.0 && py > 200.0);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..1000 {
        let ll = LatLon::from_deg(rng.random_range(-85.0..85.0), rng.random_range(-180.0..180.0));
        let z = rng.random_range(0..=22u8);
        let (gx, gy) = WebMercator::latlon_to_global_pixel(z, ll).unwrap();
        let back = WebMercator::global_pixel_to_latlon(z, gx, gy);
        assert!(
            (back.lat_deg() - ll.lat_deg()).abs() < 1e-9
                && wrap_deg(back.lon_deg() - ll.lon_deg()).abs() < 1e-9
        );
        let (t, _, _) = WebMercator::tile_of(z, ll).unwrap();
        // TMS ↔ XYZ is an involution.
        assert_eq!(TileId::from_tms(z, t.x, t.tms_row()), t);
        let (nw, se) = (t.nw_corner(), t.se_corner());
        assert!(
            ll.lat <= nw.lat + 1e-12
                && ll.lat >= se.lat - 1e-12
                && ll.lon >= nw.lon - 1e-12
                && ll.lon <= se.lon + 1e-12
        );
    }
    assert!(WebMercator::latlon_to_global_pixel(5, LatLon::from_deg(86.0, 0.0)).is_err());
}
