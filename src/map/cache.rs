//! An LRU cache of decoded tiles with a memory limit.

use crate::geo::TileId;
use lru::LruCache;
use std::sync::{Arc, Mutex};

/// A decoded 256×256 tile: grey values and a validity mask (the PNG's alpha > 0).
#[derive(Debug, Clone, PartialEq)]
pub struct Tile {
    pub gray: Vec<u8>,
    /// 1 where the pixel holds map data, 0 where it is transparent.
    pub valid: Vec<u8>,
    /// Every pixel holds data (lets the renderer skip the per-pixel check).
    pub all_valid: bool,
}

impl Tile {
    /// A tile from grey values and validity.
    pub fn new(gray: Vec<u8>, valid: Vec<u8>) -> Self {
        let all_valid = valid.iter().all(|&v| v != 0);
        Self { gray, valid, all_valid }
    }

    pub fn bytes(&self) -> usize {
        self.gray.len() + self.valid.len() + std::mem::size_of::<Self>()
    }
}

/// Identifies one tile source inside a shared cache.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SourceId(u32);

impl SourceId {
    /// A fresh id, unique within the process.
    pub fn next() -> Self {
        static NEXT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        SourceId(NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed))
    }
}

/// Least-recently-used tile cache that keeps its decoded size under a byte limit.
/// Shared between threads and between sources (tiles are keyed by source and address).
pub struct TileCache {
    inner: Mutex<Inner>,
}

struct Inner {
    lru: LruCache<(SourceId, TileId), Arc<Tile>>,
    bytes: usize,
    limit: usize,
    hits: u64,
    misses: u64,
}

impl TileCache {
    /// A cache that holds at most `limit_bytes` of decoded tiles (at least one tile).
    pub fn new(limit_bytes: usize) -> Self {
        Self {
            inner: Mutex::new(Inner {
                lru: LruCache::unbounded(),
                bytes: 0,
                limit: limit_bytes,
                hits: 0,
                misses: 0,
            }),
        }
    }

    /// Returns the cached tile, or loads it with `load` and inserts it.
    pub fn get_or_load<E>(
        &self,
        source: SourceId,
        id: TileId,
        load: impl FnOnce() -> Result<Tile, E>,
    ) -> Result<Arc<Tile>, E> {
        {
            let mut g = self.inner.lock().unwrap_or_else(|p| p.into_inner());
            if let Some(t) = g.lru.get(&(source, id)) {
                let t = Arc::clone(t);
                g.hits += 1;
                return Ok(t);
            }
            g.misses += 1;
        }
        // Decode outside the lock so that other threads keep rendering.
        let tile = Arc::new(load()?);
        let mut g = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        let size = tile.bytes();
        if let Some(old) = g.lru.put((source, id), Arc::clone(&tile)) {
            g.bytes -= old.bytes();
        }
        g.bytes += size;
        while g.bytes > g.limit && g.lru.len() > 1 {
            if let Some((_, t)) = g.lru.pop_lru() {
                g.bytes -= t.bytes();
            }
        }
        Ok(tile)
    }

    /// (hits, misses, tiles held, bytes held)
    pub fn stats(&self) -> (u64, u64, usize, usize) {
        let g = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        (g.hits, g.misses, g.lru.len(), g.bytes)
    }
}
