//! Spherical distance, initial bearing and destination point, with the frame-pair thesis's
//! formulas (haversine). Good to ~0.3% of the distance; use the ellipsoidal geodesic
//! ([`geodesic_inverse`]) where that matters.

use super::LatLon;

/// Mean Earth radius used by the haversine formulas, m (IUGG mean radius R1).
pub const EARTH_RADIUS_MEAN: f64 = 6_371_008.8;

/// Great-circle distance, m:
/// `a = sin²(Δφ/2) + cos φ1 cos φ2 sin²(Δλ/2)`, `d = 2R·atan2(√a, √(1−a))`.
pub fn haversine_distance(p1: LatLon, p2: LatLon) -> f64 {
    let dphi = p2.lat - p1.lat;
    let dlam = p2.lon - p1.lon;
    let a = (dphi / 2.0).sin().powi(2) + p1.lat.cos() * p2.lat.cos() * (dlam / 2.0).sin().powi(2);
    2.0 * EARTH_RADIUS_MEAN * a.sqrt().atan2((1.0 - a).max(0.0).sqrt())
}

/// Initial bearing from p1 to p2, radians clockwise from north in (-π, π]:
/// `θ = atan2(sin Δλ cos φ2, cos φ1 sin φ2 − sin φ1 cos φ2 cos Δλ)`.
pub fn initial_bearing(p1: LatLon, p2: LatLon) -> f64 {
    let dlam = p2.lon - p1.lon;
    (dlam.sin() * p2.lat.cos()).atan2(p1.lat.cos() * p2.lat.sin() - p1.lat.sin() * p2.lat.cos() * dlam.cos())
}

/// The point at `distance` metres from `p` along the great circle with initial `bearing`.
pub fn destination(p: LatLon, bearing: f64, distance: f64) -> LatLon {
    let d = distance / EARTH_RADIUS_MEAN;
    let lat2 = (p.lat.sin() * d.cos() + p.lat.cos() * d.sin() * bearing.cos()).asin();
    let lon2 = p.lon + (bearing.sin() * d.sin() * p.lat.cos()).atan2(d.cos() - p.lat.sin() * lat2.sin());
    LatLon::new(lat2, super::wrap_pi(lon2))
}

/// Ellipsoidal (WGS84) geodesic inverse problem through geo's Karney implementation:
/// (distance m, azimuth at p1 rad, azimuth at p2 rad).
pub fn geodesic_inverse(p1: LatLon, p2: LatLon) -> (f64, f64, f64) {
    use geo::{Distance, Geodesic, Point};
    let a = Point::new(p1.lon_deg(), p1.lat_deg());
    let b = Point::new(p2.lon_deg(), p2.lat_deg());
    let d = Geodesic.distance(a, b);
    let azi1 = geo::Bearing::bearing(&Geodesic, a, b);
    let azi2 = geo::Bearing::bearing(&Geodesic, b, a) + 180.0;
    (d, azi1.to_radians(), super::wrap_deg(azi2).to_radians())
}
