//! A folder of XYZ tiles, `{root}/{z}/{x}/{y}.png` (or `.jpg`), as gdal2tiles `--xyz` writes.

use super::cache::{Tile, TileCache};
use super::{GeoBounds, MapError, MapSource, RenderRequest, Window};
use crate::geo::tiles::TILE_SIZE;
use crate::geo::{TileId, WebMercator};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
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

/// An XYZ tile pyramid on disk.
pub struct XyzTiles {
    root: PathBuf,
    ext: String,
    levels: BTreeMap<u8, TileRange>,
    cache: Arc<TileCache>,
}

/// Default cache limit: 256 MiB of decoded tiles (about 2000 tiles).
pub const DEFAULT_CACHE_BYTES: usize = 256 << 20;

fn numeric_entries(dir: &Path) -> Result<Vec<(u32, PathBuf)>, MapError> {
    let rd = std::fs::read_dir(dir).map_err(|e| MapError::Io { path: dir.to_path_buf(), source: e })?;
    let mut out = Vec::new();
    for entry in rd.flatten() {
        let p = entry.path();
        let stem = p.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        if let Ok(n) = stem.parse::<u32>() {
            out.push((n, p));
        }
    }
    out.sort();
    Ok(out)
}

impl XyzTiles {
    /// Opens a pyramid and indexes the zoom levels and tile ranges it holds.
    pub fn open(root: impl AsRef<Path>) -> Result<Self, MapError> {
        Self::open_with_cache(root, Arc::new(TileCache::new(DEFAULT_CACHE_BYTES)))
    }

    /// Opens a pyramid sharing a given cache.
    pub fn open_with_cache(root: impl AsRef<Path>, cache: Arc<TileCache>) -> Result<Self, MapError> {
        let root = root.as_ref().to_path_buf();
        let bad = |reason: String| MapError::BadMapFolder { path: root.clone(), reason };
        if !root.is_dir() {
            return Err(bad("not a folder".into()));
        }
        let mut levels = BTreeMap::new();
        let mut ext: Option<String> = None;
        for (z, zdir) in numeric_entries(&root)? {
            if z > 30 || !zdir.is_dir() {
                continue;
            }
            let xs = numeric_entries(&zdir)?;
            let (Some(first), Some(last)) = (xs.first(), xs.last()) else { continue };
            let ys = numeric_entries(&first.1)?;
            let (Some(y0), Some(y1)) = (ys.first(), ys.last()) else { continue };
            if ext.is_none() {
                ext = y0.1.extension().and_then(|e| e.to_str()).map(str::to_owned);
            }
            levels.insert(z as u8, TileRange { x_min: first.0, x_max: last.0, y_min: y0.0, y_max: y1.0 });
        }
        let Some(ext) = ext else {
            return Err(bad("holds no {z}/{x}/{y} tiles".into()));
        };
        if !matches!(ext.as_str(), "png" | "jpg" | "jpeg") {
            return Err(bad(format!("tile extension .{ext} is not png or jpg")));
        }
        Ok(Self { root, ext, levels, cache })
    }

    /// Zoom levels present, lowest first.
    pub fn zoom_levels(&self) -> Vec<u8> {
        self.levels.keys().copied().collect()
    }

    pub fn max_zoom(&self) -> u8 {
        *self.levels.keys().next_back().expect("open() guarantees a level")
    }

    pub fn min_zoom(&self) -> u8 {
        *self.levels.keys().next().expect("open() guarantees a level")
    }

    pub fn range(&self, z: u8) -> Option<TileRange> {
        self.levels.get(&z).copied()
    }

    pub fn tile_path(&self, id: TileId) -> PathBuf {
        self.root.join(format!("{}/{}/{}.{}", id.z, id.x, id.y, self.ext))
    }

    pub fn cache(&self) -> &Arc<TileCache> {
        &self.cache
    }

    /// Loads (through the cache) one tile. `Ok(None)` when the tile lies outside the pyramid.
    pub fn tile(&self, id: TileId) -> Result<Option<Arc<Tile>>, MapError> {
        match self.levels.get(&id.z) {
            Some(r) if r.contains(id.x, id.y) => {}
            _ => return Ok(None),
        }
        let path = self.tile_path(id);
        self.cache.get_or_load(id, || decode_tile(id, &path)).map(Some)
    }
}

/// Reads and decodes one tile file into grey + validity.
pub fn decode_tile(id: TileId, path: &Path) -> Result<Tile, MapError> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(MapError::MissingTile { tile: id, path: path.to_path_buf() });
        }
        Err(e) => return Err(MapError::Io { path: path.to_path_buf(), source: e }),
    };
    let corrupt = |reason: String| MapError::CorruptTile { tile: id, path: path.to_path_buf(), reason };
    let img = image::load_from_memory(&bytes).map_err(|e| corrupt(e.to_string()))?;
    if img.width() != TILE_SIZE || img.height() != TILE_SIZE {
        return Err(corrupt(format!(
            "size {}×{}, expected {TILE_SIZE}×{TILE_SIZE}",
            img.width(),
            img.height()
        )));
    }
    let n = (TILE_SIZE * TILE_SIZE) as usize;
    let (gray, valid) = if img.color().has_alpha() {
        let la = img.to_luma_alpha8();
        let mut g = Vec::with_capacity(n);
        let mut v = Vec::with_capacity(n);
        for p in la.pixels() {
            g.push(p.0[0]);
            v.push(u8::from(p.0[1] > 0));
        }
        (g, v)
    } else {
        (img.to_luma8().into_raw(), vec![1u8; n])
    };
    Ok(Tile { gray, valid })
}

impl MapSource for XyzTiles {
    fn name(&self) -> String {
        self.root.display().to_string()
    }

    fn bounds(&self) -> GeoBounds {
        let z = self.max_zoom();
        let r = self.levels[&z];
        let nw = TileId::new(z, r.x_min, r.y_min).nw_corner();
        let se = TileId::new(z, r.x_max, r.y_max).se_corner();
        GeoBounds { south: se.lat, west: nw.lon, north: nw.lat, east: se.lon }
    }

    fn native_resolution(&self) -> f64 {
        let (ppm_e, _) = WebMercator::pixels_per_metre(self.bounds().centre().lat, self.max_zoom());
        1.0 / ppm_e
    }

    fn render(&self, req: &RenderRequest) -> Result<Window, MapError> {
        req.validate()?;
        let lat = req.centre.lat;
        let z = WebMercator::zoom_for_resolution(lat, req.mpp, self.max_zoom()).max(self.min_zoom());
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
                match self.tile(id) {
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
            let k = (iy.rem_euclid(TILE_SIZE as i64) * TILE_SIZE as i64 + ix.rem_euclid(TILE_SIZE as i64))
                as usize;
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
                match (sample(ix, iy), sample(ix + 1, iy), sample(ix, iy + 1), sample(ix + 1, iy + 1)) {
                    (Some(p00), Some(p10), Some(p01), Some(p11)) => {
                        let top = p00 as f64 + (p10 as f64 - p00 as f64) * ax;
                        let bot = p01 as f64 + (p11 as f64 - p01 as f64) * ax;
                        *px = (top + (bot - top) * ay + 0.5) as u8;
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
}

impl std::fmt::Debug for XyzTiles {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("XyzTiles").field("root", &self.root).field("levels", &self.levels).finish()
    }
}
