//! Slippy-map tile math: Web Mercator (EPSG:3857) XYZ tiles of 256×256 pixels.
//!
//! "Global pixel" coordinates at zoom z run from 0 to 256·2^z, x east and y south, with the
//! origin at (85.0511° N, 180° W). Tile (x, y) covers global pixels [256x, 256x+256) ×
//! [256y, 256y+256). MBTiles and TMS count rows from the south: `y_xyz = 2^z − 1 − y_tms`.

use super::{GeoError, LatLon, wgs84};
use std::f64::consts::PI;

/// Tile edge in pixels.
pub const TILE_SIZE: u32 = 256;
/// Largest latitude of the Web Mercator square, degrees.
pub const MAX_LAT_DEG: f64 = 85.051_128_779_806_59;

/// A tile address, XYZ convention (row 0 at the north).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
pub struct TileId {
    pub z: u8,
    pub x: u32,
    pub y: u32,
}

impl TileId {
    pub const fn new(z: u8, x: u32, y: u32) -> Self {
        Self { z, x, y }
    }

    /// The TMS row of this tile (MBTiles' `tile_row`).
    pub fn tms_row(&self) -> u32 {
        flip_row(self.z, self.y)
    }

    /// From a TMS / MBTiles address.
    pub fn from_tms(z: u8, x: u32, y_tms: u32) -> Self {
        Self::new(z, x, flip_row(z, y_tms))
    }

    /// North-west corner.
    pub fn nw_corner(&self) -> LatLon {
        WebMercator::global_pixel_to_latlon(self.z, (self.x * TILE_SIZE) as f64, (self.y * TILE_SIZE) as f64)
    }

    /// South-east corner.
    pub fn se_corner(&self) -> LatLon {
        WebMercator::global_pixel_to_latlon(
            self.z,
            ((self.x + 1) * TILE_SIZE) as f64,
            ((self.y + 1) * TILE_SIZE) as f64,
        )
    }
}

impl std::fmt::Display for TileId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}/{}", self.z, self.x, self.y)
    }
}

/// XYZ ↔ TMS row flip; its own inverse.
pub fn flip_row(z: u8, y: u32) -> u32 {
    (1u32 << z) - 1 - y
}

/// Web Mercator math (spherical formulas on WGS84 latitude and longitude, as EPSG:3857 defines).
pub struct WebMercator;

impl WebMercator {
    /// Global pixel coordinates (x east, y south) of a position at zoom z.
    pub fn latlon_to_global_pixel(z: u8, ll: LatLon) -> Result<(f64, f64), GeoError> {
        if !ll.lat.is_finite() || !ll.lon.is_finite() {
            return Err(GeoError::NotFinite { field: "lat/lon", value: ll.lat + ll.lon });
        }
        if ll.lat_deg().abs() > MAX_LAT_DEG {
            return Err(GeoError::OutsideWebMercator { lat_deg: ll.lat_deg() });
        }
        let n = (TILE_SIZE as f64) * 2f64.powi(z as i32);
        let x = (ll.lon + PI) / (2.0 * PI) * n;
        let y = (1.0 - (ll.lat.tan() + 1.0 / ll.lat.cos()).ln() / PI) / 2.0 * n;
        Ok((x, y))
    }

    /// Inverse of [`Self::latlon_to_global_pixel`].
    pub fn global_pixel_to_latlon(z: u8, x: f64, y: f64) -> LatLon {
        let n = (TILE_SIZE as f64) * 2f64.powi(z as i32);
        let lon = x / n * 2.0 * PI - PI;
        let lat = (PI * (1.0 - 2.0 * y / n)).sinh().atan();
        LatLon::new(lat, lon)
    }

    /// The tile that contains a position, and the pixel within it.
    pub fn tile_of(z: u8, ll: LatLon) -> Result<(TileId, f64, f64), GeoError> {
        let (gx, gy) = Self::latlon_to_global_pixel(z, ll)?;
        let ts = TILE_SIZE as f64;
        let max = (1u32 << z) - 1;
        let tx = ((gx / ts).floor() as u32).min(max);
        let ty = ((gy / ts).floor() as u32).min(max);
        Ok((TileId::new(z, tx, ty), gx - tx as f64 * ts, gy - ty as f64 * ts))
    }

    /// The conventional "metres per pixel" of a zoom level at a latitude:
    /// `2π·6378137·cos φ / (256·2^z)`. This is the spherical figure that tile servers quote.
    pub fn metres_per_pixel(lat: f64, z: u8) -> f64 {
        2.0 * PI * wgs84::A * lat.cos() / (TILE_SIZE as f64 * 2f64.powi(z as i32))
    }

    /// Global pixels per ground metre at a latitude, east and north, on the WGS84 ellipsoid.
    ///
    /// EPSG:3857 applies spherical formulas to ellipsoidal coordinates, so it is not conformal
    /// on the ellipsoid: east-west it stretches ground by `a/(N cos φ)`, north-south by
    /// `a/(M cos φ)`, with N and M the radii of curvature. At 40° N the two differ by 0.39%,
    /// 1.2 px across a 320 px frame, so renderers must use both.
    pub fn pixels_per_metre(lat: f64, z: u8) -> (f64, f64) {
        let n_pix = TILE_SIZE as f64 * 2f64.powi(z as i32);
        let c = lat.cos();
        let east = n_pix / (2.0 * PI * wgs84::prime_vertical_radius(lat) * c);
        let north = n_pix / (2.0 * PI * wgs84::meridional_radius(lat) * c);
        (east, north)
    }

    /// The smallest zoom whose ground resolution east-west is at least as fine as `mpp`.
    pub fn zoom_for_resolution(lat: f64, mpp: f64, max_zoom: u8) -> u8 {
        for z in 0..=max_zoom {
            let (ppm_e, _) = Self::pixels_per_metre(lat, z);
            if 1.0 / ppm_e <= mpp * (1.0 + 1e-9) {
                return z;
            }
        }
        max_zoom
    }
}
