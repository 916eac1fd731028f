//! What every tile pyramid shares: the zoom levels it holds, tile access through the cache, and
//! the renderer (bilinear sampling of rotated windows on the Web Mercator pixel grid).

use super::cache::{SourceId, Tile, TileCache};
use super::render::bilinear;
use super::{GeoBounds, MapError, MapSource, RenderRequest, Window};
use crate::geo::tiles::TILE_SIZE;
use crate::geo::{TileId, WebMercator};
use std::collections::BTreeMap;
use std::sync::Arc;

/// The rectangle of tiles that exists at one zoom level.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TileRange {
    pub x_min: u32,
    pub x_max: u32,
    pub y_min: u32,
    pub y_max: u32,
}

impl TileRange {
    pub fn contains(&self, x: u32, y: u32) -> bool {
        (self.x_min..=self.x_max).contains(&x) && (self.y_min..=self.y_max).contains(&y)
    }
}

/// A pyramid of 256×256 XYZ tiles (rows from the north), whatever its storage. Every pyramid
/// is a [`MapSource`] through the blanket implementation below.
pub trait TilePyramid: Send + Sync {
    /// A short name for messages (the folder or file); `MapSource::name` of the pyramid.
    fn pyramid_name(&self) -> String;
    /// Zoom levels and the tile range present at each (at least one level).
    fn levels(&self) -> &BTreeMap<u8, TileRange>;
    /// The cache the pyramid's tiles go through, and this pyramid's key in it.
    fn tile_cache(&self) -> (&TileCache, SourceId);
    /// Reads and decodes one tile from storage, bypassing the cache.
    fn load(&self, id: TileId) -> Result<Tile, MapError>;
    /// The folder or file the tiles are stored in ([`MapSource::files`]).
    fn storage(&self) -> Option<std::path::PathBuf> {
        None
    }

    /// One tile through the cache; `Ok(None)` outside the pyramid's ranges.
    fn tile(&self, id: TileId) -> Result<Option<Arc<Tile>>, MapError> {
        match self.levels().get(&id.z) {
            Some(r) if r.contains(id.x, id.y) => {}
            _ => return Ok(None),
        }
        let (cache, source) = self.tile_cache();
        cache.get_or_load(source, id, || self.load(id)).map(Some)
    }

    fn max_zoom(&self) -> u8 {
        *self.levels().keys().next_back().expect("a pyramid has a level")
    }
    fn min_zoom(&self) -> u8 {
        *self.levels().keys().next().expect("a pyramid has a level")
    }
}

/// Bounds of the top zoom level's tile rectangle.
pub(crate) fn pyramid_bounds(p: &dyn TilePyramid) -> GeoBounds {
    let z = p.max_zoom();
    let r = p.levels()[&z];
    let nw = TileId::new(z, r.x_min, r.y_min).nw_corner();
    let se = TileId::new(z, r.x_max, r.y_max).se_corner();
    GeoBounds { south: se.lat, west: nw.lon, north: nw.lat, east: se.lon }
}

/// Ground resolution of the top zoom level at the centre of the bounds, m/px.
pub(crate) fn pyramid_resolution(p: &dyn TilePyramid) -> f64 {
    let (ppm_e, _) = WebMercator::pixels_per_metre(pyramid_bounds(p).centre().lat, p.max_zoom());
    1.0 / ppm_e
}

pub(crate) fn render_pyramid(p: &dyn TilePyramid, req: &RenderRequest) -> Result<Window, MapError> {
    req.validate()?;
    let lat = req.centre.lat;
    let z = WebMercator::zoom_for_resolution(lat, req.mpp, p.max_zoom()).max(p.min_zoom());
    let (gx0, gy0) = WebMercator::latlon_to_global_pixel(z, req.centre)?;
    let (ppm_e, ppm_n) = WebMercator::pixels_per_metre(lat, z);
    // Global pixel of output pixel (u, v) is affine: g = g00 + du·u + dv·v.
    let map = |u: f64, v: f64| {
        let (dn, de) = req.pixel_offset_ne(u, v);
        (gx0 + de * ppm_e, gy0 - dn * ppm_n)
    };
    let (ox, oy) = map(0.0, 0.0);
    let (ux, uy) = map(1.0, 0.0);
    let (vx, vy) = map(0.0, 1.0);
    let (dux, duy, dvx, dvy) = (ux - ox, uy - oy, vx - ox, vy - oy);

    // The tiles that the window's footprint touches.
    let (w, h) = (req.width as f64 - 1.0, req.height as f64 - 1.0);
    let corners = [map(0.0, 0.0), map(w, 0.0), map(0.0, h), map(w, h)];
    let ts = TILE_SIZE as f64;
    let max_index = (1i64 << z) - 1;
    let fl = |a: f64| ((a - 1.0) / ts).floor() as i64;
    let ce = |a: f64| ((a + 1.0) / ts).floor() as i64;
    let tx0 = corners.iter().map(|c| fl(c.0)).min().unwrap_or(0).clamp(0, max_index);
    let tx1 = corners.iter().map(|c| ce(c.0)).max().unwrap_or(0).clamp(0, max_index);
    let ty0 = corners.iter().map(|c| fl(c.1)).min().unwrap_or(0).clamp(0, max_index);
    let ty1 = corners.iter().map(|c| ce(c.1)).max().unwrap_or(0).clamp(0, max_index);
    let ntx = (tx1 - tx0 + 1) as usize;
    let nty = (ty1 - ty0 + 1) as usize;
    if ntx * nty > 4096 {
        return Err(MapError::BadRequest {
            field: "mpp",
            value: req.mpp.to_string(),
            reason: "window spans more than 4096 tiles at the chosen zoom",
        });
    }
    let mut grid: Vec<Option<Arc<Tile>>> = Vec::with_capacity(ntx * nty);
    for ty in ty0..=ty1 {
        for tx in tx0..=tx1 {
            let id = TileId::new(z, tx as u32, ty as u32);
            match p.tile(id) {
                Ok(t) => grid.push(t),
                Err(MapError::MissingTile { .. }) if req.fill.is_some() => grid.push(None),
                Err(e) => return Err(e),
            }
        }
    }

    let sample = |ix: i64, iy: i64| -> Option<u8> {
        let tx = ix.div_euclid(TILE_SIZE as i64) - tx0;
        let ty = iy.div_euclid(TILE_SIZE as i64) - ty0;
        if tx < 0 || ty < 0 || tx >= ntx as i64 || ty >= nty as i64 {
            return None;
        }
        let t = grid[ty as usize * ntx + tx as usize].as_deref()?;
        let k =
            (iy.rem_euclid(TILE_SIZE as i64) * TILE_SIZE as i64 + ix.rem_euclid(TILE_SIZE as i64)) as usize;
        (t.valid[k] != 0).then_some(t.gray[k])
    };

    let mut data = vec![0u8; (req.width * req.height) as usize];
    let mut missing = 0usize;
    let fill = req.fill.unwrap_or(0);
    for v in 0..req.height {
        let (mut gx, mut gy) = (ox + dvx * v as f64, oy + dvy * v as f64);
        let row = &mut data[(v * req.width) as usize..((v + 1) * req.width) as usize];
        for px in row.iter_mut() {
            // Pixel centres of the source sit at integer + 0.5 in global pixel coordinates.
            let fx = gx - 0.5;
            let fy = gy - 0.5;
            let ix = fx.floor();
            let iy = fy.floor();
            let (ax, ay) = (fx - ix, fy - iy);
            let (ix, iy) = (ix as i64, iy as i64);
            // Fast path: all four neighbours in one fully valid tile (255 of 256 columns/rows).
            let (lx, ly) = (ix & 255, iy & 255);
            if ix >= 0 && iy >= 0 && lx < 255 && ly < 255 {
                let (tx, ty) = ((ix >> 8) - tx0, (iy >> 8) - ty0);
                if tx >= 0
                    && ty >= 0
                    && (tx as usize) < ntx
                    && (ty as usize) < nty
                    && let Some(t) = grid[ty as usize * ntx + tx as usize].as_deref()
                    && t.all_valid
                {
                    let k = (ly * 256 + lx) as usize;
                    let g = &t.gray[k..k + 258];
                    let (p00, p10, p01, p11) = (g[0] as f64, g[1] as f64, g[256] as f64, g[257] as f64);
                    *px = bilinear(p00, p10, p01, p11, ax, ay);
                    gx += dux;
                    gy += duy;
                    continue;
                }
            }
            match (sample(ix, iy), sample(ix + 1, iy), sample(ix, iy + 1), sample(ix + 1, iy + 1)) {
                (Some(p00), Some(p10), Some(p01), Some(p11)) => {
                    *px = bilinear(p00 as f64, p10 as f64, p01 as f64, p11 as f64, ax, ay);
                }
                _ => {
                    missing += 1;
                    *px = fill;
                }
            }
            gx += dux;
            gy += duy;
        }
    }
    Window::finish(req, data, missing)
}

impl<T: TilePyramid> MapSource for T {
    fn name(&self) -> String {
        self.pyramid_name()
    }
    fn bounds(&self) -> GeoBounds {
        pyramid_bounds(self)
    }
    fn native_resolution(&self) -> f64 {
        pyramid_resolution(self)
    }
    fn render(&self, req: &RenderRequest) -> Result<Window, MapError> {
        render_pyramid(self, req)
    }
    fn files(&self) -> Option<std::path::PathBuf> {
        self.storage()
    }
    fn resolution_levels(&self) -> Vec<super::MapLevel> {
        let lat = pyramid_bounds(self).centre().lat;
        TilePyramid::levels(self)
            .iter()
            .map(|(&z, r)| super::MapLevel {
                zoom: Some(z),
                mpp: 1.0 / WebMercator::pixels_per_metre(lat, z).0,
                parts: ((r.x_max - r.x_min + 1) as usize) * ((r.y_max - r.y_min + 1) as usize),
            })
            .collect()
    }
    fn check(&self, progress: &mut dyn FnMut(usize, usize)) -> super::MapCheck {
        let ranges: Vec<(u8, TileRange)> = TilePyramid::levels(self).iter().map(|(&z, &r)| (z, r)).collect();
        let total: usize = ranges
            .iter()
            .map(|(_, r)| ((r.x_max - r.x_min + 1) as usize) * ((r.y_max - r.y_min + 1) as usize))
            .sum();
        let mut done = 0;
        let mut unreadable = Vec::new();
        for (z, r) in ranges {
            for x in r.x_min..=r.x_max {
                for y in r.y_min..=r.y_max {
                    let id = TileId::new(z, x, y);
                    if let Err(e) = self.load(id) {
                        unreadable
                            .push(super::UnreadablePart { tile: id.to_string(), reason: e.to_string() });
                    }
                    done += 1;
                    progress(done, total);
                }
            }
        }
        super::MapCheck { parts: total, unreadable }
    }
}
