//! A folder of XYZ tiles, `{root}/{z}/{x}/{y}.png` (or `.jpg`), as gdal2tiles `--xyz` writes.

use super::MapError;
use super::cache::{SourceId, Tile, TileCache};
use super::pyramid::{TilePyramid, TileRange};
use crate::geo::TileId;
use crate::geo::tiles::TILE_SIZE;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// An XYZ tile pyramid on disk.
pub struct XyzTiles {
    root: PathBuf,
    ext: String,
    levels: BTreeMap<u8, TileRange>,
    cache: Arc<TileCache>,
    source: SourceId,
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
        Ok(Self { root, ext, levels, cache, source: SourceId::next() })
    }

    /// Zoom levels present, lowest first.
    pub fn zoom_levels(&self) -> Vec<u8> {
        self.levels.keys().copied().collect()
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
}

impl TilePyramid for XyzTiles {
    fn pyramid_name(&self) -> String {
        self.root.display().to_string()
    }
    fn storage(&self) -> Option<std::path::PathBuf> {
        Some(self.root.clone())
    }
    fn levels(&self) -> &BTreeMap<u8, TileRange> {
        &self.levels
    }
    fn tile_cache(&self) -> (&TileCache, SourceId) {
        (&self.cache, self.source)
    }
    fn load(&self, id: TileId) -> Result<Tile, MapError> {
        decode_tile(id, &self.tile_path(id))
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
    decode_tile_bytes(id, &bytes, path)
}

/// Decodes an encoded tile (PNG or JPEG, grey, grey+alpha, RGB or RGBA) into grey + validity;
/// `origin` names the file (or the MBTiles row) in errors.
pub fn decode_tile_bytes(id: TileId, bytes: &[u8], origin: &Path) -> Result<Tile, MapError> {
    let corrupt = |reason: String| MapError::CorruptTile { tile: id, path: origin.to_path_buf(), reason };
    let img = image::load_from_memory(bytes).map_err(|e| corrupt(e.to_string()))?;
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
    Ok(Tile::new(gray, valid))
}

impl std::fmt::Debug for XyzTiles {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("XyzTiles").field("root", &self.root).field("levels", &self.levels).finish()
    }
}
