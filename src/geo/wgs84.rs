//! The WGS84 ellipsoid: geodetic ↔ ECEF ↔ local NED about an origin.

use super::LatLon;
use nalgebra::{Matrix3, Vector3};

/// Semi-major axis, m.
pub const A: f64 = 6_378_137.0;
/// Flattening.
pub const F: f64 = 1.0 / 298.257_223_563;
/// First eccentricity squared.
pub const E2: f64 = F * (2.0 - F);
/// Semi-minor axis, m.
pub const B: f64 = A * (1.0 - F);

/// Latitude, longitude (radians) and height above the ellipsoid (m).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Geodetic {
    pub lat: f64,
    pub lon: f64,
    pub h: f64,
}

impl Geodetic {
    pub const fn new(lat: f64, lon: f64, h: f64) -> Self {
        Self { lat, lon, h }
    }
    pub fn from_deg(lat_deg: f64, lon_deg: f64, h: f64) -> Self {
        Self::new(lat_deg.to_radians(), lon_deg.to_radians(), h)
    }
    pub fn latlon(&self) -> LatLon {
        LatLon::new(self.lat, self.lon)
    }
}

/// Earth-centred, Earth-fixed Cartesian coordinates, m.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Ecef(pub Vector3<f64>);

/// Local north-east-down coordinates about a [`LocalFrame`] origin, m.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Ned {
    pub n: f64,
    pub e: f64,
    pub d: f64,
}

impl Ned {
    pub const fn new(n: f64, e: f64, d: f64) -> Self {
        Self { n, e, d }
    }
    pub fn horizontal_norm(&self) -> f64 {
        self.n.hypot(self.e)
    }
}

/// Prime-vertical radius of curvature N(φ), m.
pub fn prime_vertical_radius(lat: f64) -> f64 {
    A / (1.0 - E2 * lat.sin().powi(2)).sqrt()
}

/// Meridional radius of curvature M(φ), m.
pub fn meridional_radius(lat: f64) -> f64 {
    A * (1.0 - E2) / (1.0 - E2 * lat.sin().powi(2)).powf(1.5)
}

impl From<Geodetic> for Ecef {
    fn from(g: Geodetic) -> Self {
        let n = prime_vertical_radius(g.lat);
        let (sl, cl) = g.lat.sin_cos();
        let (so, co) = g.lon.sin_cos();
        Ecef(Vector3::new((n + g.h) * cl * co, (n + g.h) * cl * so, (n * (1.0 - E2) + g.h) * sl))
    }
}

impl From<Ecef> for Geodetic {
    /// Closed form by Vermeille (2004, J. Geodesy 78), exact to well below a micrometre for
    /// points near the Earth's surface.
    fn from(e: Ecef) -> Self {
        let (x, y, z) = (e.0.x, e.0.y, e.0.z);
        let e4 = E2 * E2;
        let p = (x * x + y * y) / (A * A);
        let q = (1.0 - E2) * z * z / (A * A);
        let r = (p + q - e4) / 6.0;
        let s = e4 * p * q / (4.0 * r.powi(3));
        let t = (1.0 + s + (s * (2.0 + s)).sqrt()).cbrt();
        let u = r * (1.0 + t + 1.0 / t);
        let v = (u * u + e4 * q).sqrt();
        let w = E2 * (u + v - q) / (2.0 * v);
        let k = (u + v + w * w).sqrt() - w;
        let dd = k * (x * x + y * y).sqrt() / (k + E2);
        let hyp = (dd * dd + z * z).sqrt();
        let lat = 2.0 * z.atan2(dd + hyp);
        let lon = y.atan2(x);
        let h = (k + E2 - 1.0) / k * hyp;
        Geodetic::new(lat, lon, h)
    }
}

/// A local tangent frame (NED) about a geodetic origin.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LocalFrame {
    origin: Geodetic,
    origin_ecef: Vector3<f64>,
    /// Rotation from ECEF to NED.
    r_ned_ecef: Matrix3<f64>,
}

impl LocalFrame {
    pub fn new(origin: Geodetic) -> Self {
        let (sl, cl) = origin.lat.sin_cos();
        let (so, co) = origin.lon.sin_cos();
        let r = Matrix3::new(
            -sl * co,
            -sl * so,
            cl, //
            -so,
            co,
            0.0, //
            -cl * co,
            -cl * so,
            -sl,
        );
        Self { origin, origin_ecef: Ecef::from(origin).0, r_ned_ecef: r }
    }

    pub fn origin(&self) -> Geodetic {
        self.origin
    }

    pub fn to_ned(&self, g: Geodetic) -> Ned {
        let v = self.r_ned_ecef * (Ecef::from(g).0 - self.origin_ecef);
        Ned::new(v.x, v.y, v.z)
    }

    pub fn to_geodetic(&self, p: Ned) -> Geodetic {
        let ecef = self.origin_ecef + self.r_ned_ecef.transpose() * Vector3::new(p.n, p.e, p.d);
        Geodetic::from(Ecef(ecef))
    }

    /// A lat/lon at the origin's height, in this frame.
    pub fn latlon_to_ned(&self, ll: LatLon) -> Ned {
        self.to_ned(Geodetic::new(ll.lat, ll.lon, self.origin.h))
    }
}

/// The filter crate's seam for latitude/longitude fixes: the local frame is its projection.
impl pilotage_filters::LocalProjection for LocalFrame {
    fn to_north_east(&self, lat: f64, lon: f64) -> nalgebra::Vector2<f64> {
        let p = self.latlon_to_ned(LatLon::new(lat, lon));
        nalgebra::Vector2::new(p.n, p.e)
    }
}
