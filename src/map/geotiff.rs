//! A north-up GeoTIFF read directly (no GDAL): UTM (EPSG:326zz / 327zz) or WGS84 geographic
//! (EPSG:4326), one band of 8 or 16 bits. 16-bit data is stretched to 8 bits as
//! scripts/stretch8.py does (1st–99th percentile of the non-zero values onto 1..255).

use super::render::bilinear;
use super::{GeoBounds, MapError, MapSource, RenderRequest, Window};
use crate::geo::utm::{Hemisphere, Utm};
use crate::geo::{Geodetic, LatLon, LocalFrame, Ned};
use std::path::{Path, PathBuf};
use tiff::decoder::{Decoder, DecodingResult};
use tiff::tags::Tag;

/// The coordinate reference system of a GeoTIFF.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Crs {
    Utm {
        zone: u8,
        hemisphere: Hemisphere,
    },
    /// WGS84 longitude/latitude in degrees.
    Geographic,
}

impl Crs {
    /// From an EPSG code: 4326, 32601–32660, 32701–32760.
    pub fn from_epsg(code: u32) -> Option<Self> {
        match code {
            4326 => Some(Crs::Geographic),
            32601..=32660 => Some(Crs::Utm { zone: (code - 32600) as u8, hemisphere: Hemisphere::North }),
            32701..=32760 => Some(Crs::Utm { zone: (code - 32700) as u8, hemisphere: Hemisphere::South }),
            _ => None,
        }
    }

    /// Map coordinates (x, y) of a position: (E, N) metres or (lon, lat) degrees.
    pub fn project(&self, ll: LatLon) -> (f64, f64) {
        match *self {
            Crs::Utm { zone, hemisphere } => {
                let u =
                    Utm::from_latlon_in_zone(ll, zone as i32, hemisphere).expect("zone from EPSG is 1..=60");
                (u.easting, u.northing)
            }
            Crs::Geographic => (ll.lon_deg(), ll.lat_deg()),
        }
    }

    pub fn unproject(&self, x: f64, y: f64) -> LatLon {
        match *self {
            Crs::Utm { zone, hemisphere } => Utm { zone, hemisphere, easting: x, northing: y }.to_latlon(),
            Crs::Geographic => LatLon::from_deg(y, x),
        }
    }
}

/// A GeoTIFF held in memory.
pub struct GeoTiff {
    path: PathBuf,
    width: usize,
    height: usize,
    data: Vec<u8>,
    nodata: Option<u8>,
    crs: Crs,
    /// Map coordinates of the outer corner of pixel (0, 0), and the pixel size (x, −y).
    origin: (f64, f64),
    pixel: (f64, f64),
}

impl std::fmt::Debug for GeoTiff {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GeoTiff")
            .field("path", &self.path)
            .field("size", &(self.width, self.height))
            .field("crs", &self.crs)
            .field("origin", &self.origin)
            .field("pixel", &self.pixel)
            .finish()
    }
}

fn bad(path: &Path, reason: String) -> MapError {
    MapError::BadGeoTiff { path: path.to_path_buf(), reason }
}

impl GeoTiff {
    pub fn open(path: impl AsRef<Path>) -> Result<Self, MapError> {
        let path = path.as_ref();
        let file =
            std::fs::File::open(path).map_err(|e| MapError::Io { path: path.to_path_buf(), source: e })?;
        let mut dec =
            Decoder::new(std::io::BufReader::new(file)).map_err(|e| bad(path, format!("not a TIFF: {e}")))?;
        let (w, h) = dec.dimensions().map_err(|e| bad(path, e.to_string()))?;
        let scale = dec
            .get_tag_f64_vec(Tag::ModelPixelScaleTag)
            .map_err(|_| bad(path, "no ModelPixelScale tag: not georeferenced".into()))?;
        let tie = dec
            .get_tag_f64_vec(Tag::ModelTiepointTag)
            .map_err(|_| bad(path, "no ModelTiepoint tag: not georeferenced".into()))?;
        if scale.len() < 2 || tie.len() < 6 || !(scale[0] > 0.0 && scale[1] > 0.0) {
            return Err(bad(path, format!("pixel scale {scale:?} / tie point {tie:?} unusable")));
        }
        let keys = dec
            .get_tag_u16_vec(Tag::GeoKeyDirectoryTag)
            .map_err(|_| bad(path, "no GeoKeyDirectory tag: CRS unknown".into()))?;
        let crs = crs_from_keys(path, &keys)?;
        // Tie point (i, j, k) ↔ (x, y, z): the map coordinates of pixel corner (i, j).
        let origin = (tie[3] - tie[0] * scale[0], tie[4] + tie[1] * scale[1]);
        let nodata = dec
            .get_tag_ascii_string(Tag::GdalNodata)
            .ok()
            .and_then(|s| s.trim_matches(char::from(0)).trim().parse::<f64>().ok())
            .filter(|v| (0.0..=255.0).contains(v))
            .map(|v| v as u8);
        let img = dec.read_image().map_err(|e| bad(path, format!("cannot decode the image: {e}")))?;
        let n = (w as usize) * (h as usize);
        let data = match img {
            DecodingResult::U8(v) if v.len() == n => v,
            DecodingResult::U16(v) if v.len() == n => stretch16(&v),
            other => {
                return Err(bad(
                    path,
                    format!(
                        "one band of 8 or 16 bits expected, got {} values of {}",
                        decoded_len(&other),
                        decoded_kind(&other)
                    ),
                ));
            }
        };
        Ok(Self {
            path: path.to_path_buf(),
            width: w as usize,
            height: h as usize,
            data,
            nodata,
            crs,
            origin,
            pixel: (scale[0], scale[1]),
        })
    }

    pub fn crs(&self) -> Crs {
        self.crs
    }

    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Pixel value at integer pixel (col, row), `None` outside or on no-data.
    fn at(&self, col: i64, row: i64) -> Option<u8> {
        if col < 0 || row < 0 || col >= self.width as i64 || row >= self.height as i64 {
            return None;
        }
        let v = self.data[row as usize * self.width + col as usize];
        (Some(v) != self.nodata).then_some(v)
    }
}

fn decoded_len(d: &DecodingResult) -> usize {
    match d {
        DecodingResult::U8(v) => v.len(),
        DecodingResult::U16(v) => v.len(),
        DecodingResult::U32(v) => v.len(),
        DecodingResult::F32(v) => v.len(),
        DecodingResult::F64(v) => v.len(),
        _ => 0,
    }
}

fn decoded_kind(d: &DecodingResult) -> &'static str {
    match d {
        DecodingResult::U8(_) => "u8",
        DecodingResult::U16(_) => "u16",
        DecodingResult::U32(_) => "u32",
        DecodingResult::F32(_) => "f32",
        DecodingResult::F64(_) => "f64",
        _ => "another sample type",
    }
}

/// The 8-bit stretch of scripts/stretch8.py for 16-bit data.
fn stretch16(v: &[u16]) -> Vec<u8> {
    let mut valid: Vec<u16> = v.iter().copied().filter(|&x| x > 0).collect();
    if valid.is_empty() {
        return vec![0; v.len()];
    }
    valid.sort_unstable();
    let q = |p: f64| {
        let pos = p * (valid.len() - 1) as f64;
        let i = pos.floor() as usize;
        let f = pos - i as f64;
        let a = valid[i] as f64;
        let b = valid[(i + 1).min(valid.len() - 1)] as f64;
        a + (b - a) * f
    };
    let (p1, p99) = (q(0.01), q(0.99));
    let span = (p99 - p1).max(1.0);
    v.iter()
        .map(
            |&x| {
                if x == 0 {
                    0
                } else {
                    (1.0 + (x as f64 - p1) * 254.0 / span).clamp(1.0, 255.0).round() as u8
                }
            },
        )
        .collect()
}

/// The CRS from a GeoKeyDirectory: ProjectedCSTypeGeoKey (3072) or GeographicTypeGeoKey (2048).
fn crs_from_keys(path: &Path, keys: &[u16]) -> Result<Crs, MapError> {
    if keys.len() < 4 {
        return Err(bad(path, "GeoKeyDirectory shorter than its header".into()));
    }
    let n = keys[3] as usize;
    let mut projected = None;
    let mut geographic = None;
    for k in 0..n {
        let e = 4 + 4 * k;
        let Some(entry) = keys.get(e..e + 4) else { break };
        // Location 0: the value is in the entry itself.
        if entry[1] == 0 {
            match entry[0] {
                3072 => projected = Some(entry[3] as u32),
                2048 => geographic = Some(entry[3] as u32),
                _ => {}
            }
        }
    }
    let code =
        projected.or(geographic).ok_or_else(|| bad(path, "GeoKeyDirectory names no EPSG CRS".into()))?;
    Crs::from_epsg(code).ok_or(MapError::UnknownCrs { path: path.to_path_buf(), epsg: code })
}

impl MapSource for GeoTiff {
    fn name(&self) -> String {
        self.path.display().to_string()
    }
    fn files(&self) -> Option<std::path::PathBuf> {
        Some(self.path.clone())
    }

    fn bounds(&self) -> GeoBounds {
        let (x0, y0) = self.origin;
        let (x1, y1) = (x0 + self.width as f64 * self.pixel.0, y0 - self.height as f64 * self.pixel.1);
        let c = [
            self.crs.unproject(x0, y0),
            self.crs.unproject(x1, y0),
            self.crs.unproject(x0, y1),
            self.crs.unproject(x1, y1),
        ];
        GeoBounds {
            south: c.iter().map(|p| p.lat).fold(f64::INFINITY, f64::min),
            north: c.iter().map(|p| p.lat).fold(f64::NEG_INFINITY, f64::max),
            west: c.iter().map(|p| p.lon).fold(f64::INFINITY, f64::min),
            east: c.iter().map(|p| p.lon).fold(f64::NEG_INFINITY, f64::max),
        }
    }

    fn native_resolution(&self) -> f64 {
        match self.crs {
            Crs::Utm { .. } => self.pixel.0,
            Crs::Geographic => {
                let lat = self.bounds().centre().lat;
                self.pixel.1.to_radians() * crate::geo::wgs84::meridional_radius(lat)
            }
        }
    }

    fn render(&self, req: &RenderRequest) -> Result<Window, MapError> {
        req.validate()?;
        // Map coordinates are affine in local metres over a window (the second-order terms are
        // ~(window/Earth radius)² — a millimetre over a kilometre): fit it at the centre.
        let lf = LocalFrame::new(Geodetic::new(req.centre.lat, req.centre.lon, 0.0));
        let at = |n: f64, e: f64| self.crs.project(lf.to_geodetic(Ned::new(n, e, 0.0)).latlon());
        let step = 10.0;
        let (x0, y0) = at(0.0, 0.0);
        let (xn, yn) = at(step, 0.0);
        let (xe, ye) = at(0.0, step);
        let (xs, ys) = at(-step, 0.0);
        let (xw, yw) = at(0.0, -step);
        let (dxdn, dydn) = ((xn - xs) / (2.0 * step), (yn - ys) / (2.0 * step));
        let (dxde, dyde) = ((xe - xw) / (2.0 * step), (ye - yw) / (2.0 * step));
        // Continuous pixel coordinates with pixel centres at integers.
        let to_px = |x: f64, y: f64| {
            ((x - self.origin.0) / self.pixel.0 - 0.5, (self.origin.1 - y) / self.pixel.1 - 0.5)
        };
        let mut data = vec![0u8; (req.width * req.height) as usize];
        let mut missing = 0;
        let fill = req.fill.unwrap_or(0);
        for v in 0..req.height {
            for u in 0..req.width {
                let (dn, de) = req.pixel_offset_ne(u as f64, v as f64);
                let (fx, fy) = to_px(x0 + dxdn * dn + dxde * de, y0 + dydn * dn + dyde * de);
                let (ix, iy) = (fx.floor(), fy.floor());
                let (ax, ay) = (fx - ix, fy - iy);
                let (ix, iy) = (ix as i64, iy as i64);
                let px = &mut data[(v * req.width + u) as usize];
                match (self.at(ix, iy), self.at(ix + 1, iy), self.at(ix, iy + 1), self.at(ix + 1, iy + 1)) {
                    (Some(a), Some(b), Some(c), Some(d)) => {
                        *px = bilinear(a as f64, b as f64, c as f64, d as f64, ax, ay);
                    }
                    _ => {
                        missing += 1;
                        *px = fill;
                    }
                }
            }
        }
        Window::finish(req, data, missing)
    }
}
