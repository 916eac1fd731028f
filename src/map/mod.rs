//! Reference maps: the [`MapSource`] trait and its implementations.
//!
//! A map source renders a north-referenced window of W×H pixels centred on a position, at a
//! chosen ground resolution and rotation, by bilinear sampling. Tiles come through an LRU cache
//! with a memory limit ([`TileCache`]).

mod cache;
pub mod geotiff;
mod grid;
mod mbtiles;
mod pyramid;
mod render;
mod xyz;

pub use cache::TileCache;
pub use geotiff::GeoTiff;
pub use grid::ReferenceGrid;
pub use mbtiles::MbTiles;
pub use pyramid::{TilePyramid, TileRange};
pub(crate) use render::bilinear;
pub use render::{RenderRequest, Window};
pub use xyz::XyzTiles;

use crate::geo::{GeoError, LatLon, TileId};
use std::path::PathBuf;
use thiserror::Error;

/// Errors of the map module. Each names the file, tile or value at fault.
#[derive(Debug, Error)]
pub enum MapError {
    #[error("GeoTIFF {path}: {reason}")]
    BadGeoTiff { path: PathBuf, reason: String },
    #[error("GeoTIFF {path}: CRS EPSG:{epsg} is not supported (UTM 326zz/327zz or 4326 are)")]
    UnknownCrs { path: PathBuf, epsg: u32 },
    #[error("MBTiles {path}: {reason}")]
    BadMbTiles { path: PathBuf, reason: String },
    #[error("map folder {path}: {reason}")]
    BadMapFolder { path: PathBuf, reason: String },
    #[error("tile {tile} is missing: {path} does not exist, but the map covers it")]
    MissingTile { tile: TileId, path: PathBuf },
    #[error("tile {tile} in {path} is corrupt: {reason}")]
    CorruptTile { tile: TileId, path: PathBuf, reason: String },
    #[error("cannot read {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error(
        "window of {width}×{height} px at {mpp} m/px centred on {centre} reaches outside the map \
         ({missing} of its pixels have no data); set a fill value to render it anyway"
    )]
    OutsideMap { centre: LatLon, width: u32, height: u32, mpp: f64, missing: usize },
    #[error("render request: {field} = {value} is invalid: {reason}")]
    BadRequest { field: &'static str, value: String, reason: &'static str },
    #[error(transparent)]
    Geo(#[from] GeoError),
}

/// A latitude/longitude box.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GeoBounds {
    pub south: f64,
    pub west: f64,
    pub north: f64,
    pub east: f64,
}

impl GeoBounds {
    pub fn contains(&self, p: LatLon) -> bool {
        p.lat >= self.south && p.lat <= self.north && p.lon >= self.west && p.lon <= self.east
    }
    pub fn centre(&self) -> LatLon {
        LatLon::new(0.5 * (self.south + self.north), 0.5 * (self.west + self.east))
    }
    /// The box both cover, or `None` when they do not overlap.
    pub fn intersection(&self, other: &GeoBounds) -> Option<GeoBounds> {
        let g = GeoBounds {
            south: self.south.max(other.south),
            west: self.west.max(other.west),
            north: self.north.min(other.north),
            east: self.east.min(other.east),
        };
        (g.south < g.north && g.west < g.east).then_some(g)
    }
}

/// A reference map that can render views of itself.
pub trait MapSource: Send + Sync {
    /// A short name for messages (the folder or file).
    fn name(&self) -> String;
    /// The area that holds data.
    fn bounds(&self) -> GeoBounds;
    /// Finest ground resolution the source holds, metres per pixel, at the centre of its bounds.
    fn native_resolution(&self) -> f64;
    /// Renders a window. Fails (or fills, when the request says so) where the window has no data.
    fn render(&self, req: &RenderRequest) -> Result<Window, MapError>;
    /// The file or folder the source reads its data from, for caches of what is rendered from
    /// it (`nn::cache` keys on its files' names, sizes and modification times); `None` for a
    /// source held in memory.
    fn files(&self) -> Option<std::path::PathBuf> {
        None
    }
    /// The resolutions the source stores, finest last: a pyramid's zoom levels, or the one
    /// level of a raster (`zoom` `None`).
    fn resolution_levels(&self) -> Vec<MapLevel> {
        vec![MapLevel { zoom: None, mpp: self.native_resolution(), parts: 1 }]
    }
    /// Reads every stored part (every tile of every level of a pyramid), bypassing the cache,
    /// and lists those that cannot be read; `progress(done, total)` after each. A raster was
    /// decoded whole when it was opened, so it has nothing left to check.
    fn check(&self, _progress: &mut dyn FnMut(usize, usize)) -> MapCheck {
        MapCheck { parts: 1, unreadable: Vec::new() }
    }
}

/// One stored resolution of a map ([`MapSource::resolution_levels`]).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MapLevel {
    /// The Web Mercator zoom of a pyramid's level; `None` for a raster.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub zoom: Option<u8>,
    /// Ground resolution at the centre of the map's bounds, m/px.
    pub mpp: f64,
    /// Tiles at this level (1 for a raster).
    pub parts: usize,
}

/// What [`MapSource::check`] found.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MapCheck {
    /// Parts read (tiles, or 1 for a raster).
    pub parts: usize,
    pub unreadable: Vec<UnreadablePart>,
}

/// A stored part of a map that cannot be read.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct UnreadablePart {
    /// The tile, `z/x/y`.
    pub tile: String,
    /// The error, naming the file (or the MBTiles row).
    pub reason: String,
}

/// Opens a map by its path: a folder of XYZ tiles, an `.mbtiles` file, or a GeoTIFF
/// (`.tif`/`.tiff`).
pub fn open(path: &std::path::Path) -> Result<Box<dyn MapSource>, MapError> {
    if path.is_dir() {
        return Ok(Box::new(XyzTiles::open(path)?));
    }
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    match ext.as_str() {
        "mbtiles" => Ok(Box::new(MbTiles::open(path)?)),
        "tif" | "tiff" => Ok(Box::new(GeoTiff::open(path)?)),
        _ => Err(MapError::BadMapFolder {
            path: path.to_path_buf(),
            reason: "not a tile folder, .mbtiles or GeoTIFF".into(),
        }),
    }
}
