//! Geodesy: WGS84, ECEF, the local NED frame, UTM, spherical distance and bearing, and
//! slippy-tile (Web Mercator XYZ) math.
//!
//! Angles are radians inside; a name ending in `_deg` says degrees. Positions carry their frame
//! in the type: [`LatLon`], [`Geodetic`], [`Ecef`], [`Ned`], [`Utm`].

pub mod sphere;
pub mod tiles;
pub mod utm;
pub mod wgs84;

pub use sphere::{destination, geodesic_inverse, haversine_distance, initial_bearing};
pub use tiles::{TileId, WebMercator};
pub use utm::{Hemisphere, Utm};
pub use wgs84::{Ecef, Geodetic, LocalFrame, Ned};

use thiserror::Error;

/// Errors of the geodesy module.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum GeoError {
    #[error("{field} = {value} is not a finite number")]
    NotFinite { field: &'static str, value: f64 },
    #[error("latitude {lat_deg}° is outside [-90°, 90°]")]
    LatitudeOutOfRange { lat_deg: f64 },
    #[error("latitude {lat_deg}° is outside the Web Mercator range (±85.0511°)")]
    OutsideWebMercator { lat_deg: f64 },
    #[error("UTM zone {zone} is outside 1..=60")]
    BadZone { zone: i32 },
}

/// A horizontal position on the WGS84 ellipsoid, in radians.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LatLon {
    /// Geodetic latitude, radians, north positive.
    pub lat: f64,
    /// Longitude, radians, east positive.
    pub lon: f64,
}

impl LatLon {
    /// From radians.
    pub const fn new(lat: f64, lon: f64) -> Self {
        Self { lat, lon }
    }

    /// From degrees (the edge of the program: files, CLI, config).
    pub fn from_deg(lat_deg: f64, lon_deg: f64) -> Self {
        Self::new(lat_deg.to_radians(), lon_deg.to_radians())
    }

    /// Checked constructor for user input: finite and within [-90°, 90°]. The longitude is
    /// wrapped to (-180°, 180°].
    pub fn try_from_deg(lat_deg: f64, lon_deg: f64) -> Result<Self, GeoError> {
        if !lat_deg.is_finite() {
            return Err(GeoError::NotFinite { field: "lat_deg", value: lat_deg });
        }
        if !lon_deg.is_finite() {
            return Err(GeoError::NotFinite { field: "lon_deg", value: lon_deg });
        }
        if !(-90.0..=90.0).contains(&lat_deg) {
            return Err(GeoError::LatitudeOutOfRange { lat_deg });
        }
        Ok(Self::from_deg(lat_deg, wrap_deg(lon_deg)))
    }

    pub fn lat_deg(&self) -> f64 {
        self.lat.to_degrees()
    }

    pub fn lon_deg(&self) -> f64 {
        self.lon.to_degrees()
    }
}

impl std::fmt::Display for LatLon {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:.7}°, {:.7}°", self.lat_deg(), self.lon_deg())
    }
}

/// Wrap an angle in degrees to (-180, 180].
pub fn wrap_deg(a: f64) -> f64 {
    let r = (a + 180.0).rem_euclid(360.0) - 180.0;
    if r == -180.0 { 180.0 } else { r }
}

/// Wrap an angle in radians to (-π, π].
pub fn wrap_pi(a: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    let r = (a + PI).rem_euclid(TAU) - PI;
    if r == -PI { PI } else { r }
}
