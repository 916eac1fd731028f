//! MBTiles (SQLite, spec 1.3): tiles in a `tiles(zoom_level, tile_column, tile_row, tile_data)`
//! table with TMS rows (row 0 at the south): `y_xyz = 2^z − 1 − tile_row`.

use super::MapError;
use super::cache::{SourceId, Tile, TileCache};
use super::pyramid::{TilePyramid, TileRange};
use super::xyz::{DEFAULT_CACHE_BYTES, decode_tile_bytes};
use crate::geo::TileId;
use crate::geo::tiles::flip_row;
use rusqlite::{Connection, OpenFlags, OptionalExtension};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// An MBTiles file opened read-only.
pub struct MbTiles {
    path: PathBuf,
    conn: Mutex<Connection>,
    levels: BTreeMap<u8, TileRange>,
    cache: Arc<TileCache>,
    source: SourceId,
}

impl std::fmt::Debug for MbTiles {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MbTiles").field("path", &self.path).field("levels", &self.levels).finish()
    }
}

impl MbTiles {
    pub fn open(path: impl AsRef<Path>) -> Result<Self, MapError> {
        Self::open_with_cache(path, Arc::new(TileCache::new(DEFAULT_CACHE_BYTES)))
    }

    pub fn open_with_cache(path: impl AsRef<Path>, cache: Arc<TileCache>) -> Result<Self, MapError> {
        let path = path.as_ref().to_path_buf();
        let bad = |reason: String| MapError::BadMbTiles { path: path.clone(), reason };
        if !path.is_file() {
            return Err(bad("no such file".into()));
        }
        let conn = Connection::open_with_flags(
            &path,
            OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
        )
        .map_err(|e| bad(format!("cannot open as SQLite: {e}")))?;
        let mut levels = BTreeMap::new();
        {
            let mut st = conn
                .prepare(
                    "SELECT zoom_level, MIN(tile_column), MAX(tile_column), MIN(tile_row), MAX(tile_row) \
                     FROM tiles GROUP BY zoom_level",
                )
                .map_err(|e| bad(format!("not an MBTiles database (no usable tiles table): {e}")))?;
            let rows = st
                .query_map([], |r| {
                    Ok((
                        r.get::<_, i64>(0)?,
                        r.get::<_, i64>(1)?,
                        r.get::<_, i64>(2)?,
                        r.get::<_, i64>(3)?,
                        r.get::<_, i64>(4)?,
                    ))
                })
                .map_err(|e| bad(format!("cannot read the tiles table: {e}")))?;
            for row in rows {
                let (z, x0, x1, r0, r1) =
                    row.map_err(|e| bad(format!("cannot read the tiles table: {e}")))?;
                if !(0..=30).contains(&z) || x0 < 0 || r0 < 0 || x1 >= 1i64 << z || r1 >= 1i64 << z {
                    return Err(bad(format!(
                        "zoom {z}: tile range x {x0}..{x1}, rows {r0}..{r1} is impossible"
                    )));
                }
                let z8 = z as u8;
                // TMS rows: the largest TMS row is the northernmost, the smallest XYZ row.
                levels.insert(
                    z8,
                    TileRange {
                        x_min: x0 as u32,
                        x_max: x1 as u32,
                        y_min: flip_row(z8, r1 as u32),
                        y_max: flip_row(z8, r0 as u32),
                    },
                );
            }
        }
        if levels.is_empty() {
            return Err(bad("holds no tiles".into()));
        }
        Ok(Self { path, conn: Mutex::new(conn), levels, cache, source: SourceId::next() })
    }

    pub fn zoom_levels(&self) -> Vec<u8> {
        self.levels.keys().copied().collect()
    }

    /// `name`/`value` pairs of the metadata table (empty when it has none).
    pub fn metadata(&self) -> Vec<(String, String)> {
        let conn = self.conn.lock().unwrap_or_else(|p| p.into_inner());
        let Ok(mut st) = conn.prepare("SELECT name, value FROM metadata") else { return Vec::new() };
        st.query_map([], |r| Ok((r.get::<_, String>(0)?, r.get::<_, String>(1)?)))
            .map(|rows| rows.flatten().collect())
            .unwrap_or_default()
    }

    fn load_tile(&self, id: TileId) -> Result<Tile, MapError> {
        let blob: Option<Vec<u8>> = {
            let conn = self.conn.lock().unwrap_or_else(|p| p.into_inner());
            conn.query_row(
                "SELECT tile_data FROM tiles WHERE zoom_level = ?1 AND tile_column = ?2 AND tile_row = ?3",
                (id.z as i64, id.x as i64, id.tms_row() as i64),
                |r| r.get(0),
            )
            .optional()
            .map_err(|e| MapError::BadMbTiles {
                path: self.path.clone(),
                reason: format!("reading tile {id}: {e}"),
            })?
        };
        let origin = self.path.join(format!("{}/{}/{} (TMS row {})", id.z, id.x, id.y, id.tms_row()));
        match blob {
            Some(b) => decode_tile_bytes(id, &b, &origin),
            None => Err(MapError::MissingTile { tile: id, path: origin }),
        }
    }
}

impl TilePyramid for MbTiles {
    fn pyramid_name(&self) -> String {
        self.path.display().to_string()
    }
    fn storage(&self) -> Option<std::path::PathBuf> {
        Some(self.path.clone())
    }
    fn levels(&self) -> &BTreeMap<u8, TileRange> {
        &self.levels
    }
    fn tile_cache(&self) -> (&TileCache, SourceId) {
        (&self.cache, self.source)
    }
    fn load(&self, id: TileId) -> Result<Tile, MapError> {
        self.load_tile(id)
    }
}
