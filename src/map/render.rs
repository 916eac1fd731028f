//! Render requests and rendered windows.

use super::MapError;
use crate::geo::LatLon;

/// What to render: a W×H window centred on `centre`, with square pixels of `mpp` ground metres,
/// its "up" direction turned `rotation` radians clockwise from north (a camera yawed by
/// `rotation` sees the ground this way).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderRequest {
    pub centre: LatLon,
    pub width: u32,
    pub height: u32,
    /// Ground metres per output pixel.
    pub mpp: f64,
    /// Radians, clockwise from north, of the window's up direction.
    pub rotation: f64,
    /// Value for pixels without map data; `None` makes such a window an error.
    pub fill: Option<u8>,
}

impl RenderRequest {
    /// A north-up window without fill.
    pub fn north_up(centre: LatLon, width: u32, height: u32, mpp: f64) -> Self {
        Self { centre, width, height, mpp, rotation: 0.0, fill: None }
    }

    pub fn with_rotation(mut self, rotation: f64) -> Self {
        self.rotation = rotation;
        self
    }

    pub fn with_fill(mut self, fill: u8) -> Self {
        self.fill = Some(fill);
        self
    }

    /// Checks every field; the error names the field and value.
    pub fn validate(&self) -> Result<(), MapError> {
        let bad = |field, value: String, reason| Err(MapError::BadRequest { field, value, reason });
        if !self.centre.lat.is_finite() || !self.centre.lon.is_finite() {
            return bad("centre", format!("{:?}", self.centre), "not finite");
        }
        if self.width == 0 || self.width > 16384 {
            return bad("width", self.width.to_string(), "must be 1..=16384");
        }
        if self.height == 0 || self.height > 16384 {
            return bad("height", self.height.to_string(), "must be 1..=16384");
        }
        if !(self.mpp.is_finite() && self.mpp > 0.0) {
            return bad("mpp", self.mpp.to_string(), "must be finite and > 0");
        }
        if !self.rotation.is_finite() {
            return bad("rotation", self.rotation.to_string(), "not finite");
        }
        Ok(())
    }

    /// Offset of output pixel (u, v) from the window centre, in ground metres (north, east).
    /// Pixel centres sit at integer coordinates; the window centre at ((W−1)/2, (H−1)/2).
    #[inline]
    pub fn pixel_offset_ne(&self, u: f64, v: f64) -> (f64, f64) {
        let right = (u - 0.5 * (self.width as f64 - 1.0)) * self.mpp;
        let down = (v - 0.5 * (self.height as f64 - 1.0)) * self.mpp;
        let (s, c) = self.rotation.sin_cos();
        // up = (cos ψ, sin ψ) in (N, E); right = (−sin ψ, cos ψ).
        (-down * c - right * s, -down * s + right * c)
    }
}

/// Bilinear interpolation of four neighbours at fractional offsets (ax, ay), rounded.
#[inline]
pub(crate) fn bilinear(p00: f64, p10: f64, p01: f64, p11: f64, ax: f64, ay: f64) -> u8 {
    let top = p00 + (p10 - p00) * ax;
    let bot = p01 + (p11 - p01) * ax;
    (top + (bot - top) * ay + 0.5) as u8
}

/// A rendered 8-bit grey window, row-major, with the request that made it.
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    pub request: RenderRequest,
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
    /// Number of pixels that had no map data and took the fill value.
    pub filled: usize,
}

impl Window {
    /// The window a render produced, or `OutsideMap` when `missing` pixels had no data and the
    /// request has no fill value.
    pub(crate) fn finish(req: &RenderRequest, data: Vec<u8>, missing: usize) -> Result<Self, MapError> {
        if missing > 0 && req.fill.is_none() {
            return Err(MapError::OutsideMap {
                centre: req.centre,
                width: req.width,
                height: req.height,
                mpp: req.mpp,
                missing,
            });
        }
        Ok(Window { request: *req, width: req.width, height: req.height, data, filled: missing })
    }

    pub fn get(&self, u: u32, v: u32) -> u8 {
        self.data[(v * self.width + u) as usize]
    }

    /// Mean and standard deviation of the pixel values.
    pub fn mean_std(&self) -> (f64, f64) {
        let n = self.data.len().max(1) as f64;
        let mean = self.data.iter().map(|&p| p as f64).sum::<f64>() / n;
        let var = self.data.iter().map(|&p| (p as f64 - mean).powi(2)).sum::<f64>() / n;
        (mean, var.sqrt())
    }

    /// Writes the window as an 8-bit grey PNG.
    pub fn save_png(&self, path: &std::path::Path) -> Result<(), MapError> {
        let img = image::GrayImage::from_raw(self.width, self.height, self.data.clone())
            .expect("window buffer matches its size");
        img.save(path).map_err(|e| MapError::Io {
            path: path.to_path_buf(),
            source: std::io::Error::other(e.to_string()),
        })
    }
}
