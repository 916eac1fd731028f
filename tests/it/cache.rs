//! The tile cache keeps its memory limit and serves repeated tiles without decoding again.

use crate::common;

use pilotage::map::{MapSource, RenderRequest, TileCache, TilePyramid, XyzTiles};
use std::sync::Arc;

#[test]
fn the_cache_stays_under_its_limit_and_hits_on_reuse() {
    // Room for 8 decoded tiles (256² grey + 256² validity ≈ 131 kB each).
    let limit = 8 * 131_200;
    let cache = Arc::new(TileCache::new(limit));
    let map = XyzTiles::open_with_cache(common::data().join("tiles/wv3"), Arc::clone(&cache)).unwrap();
    let r = map.range(19).unwrap();
    for x in r.x_min..=r.x_max {
        for y in r.y_min..r.y_min + 3 {
            map.tile(pilotage::geo::TileId::new(19, x, y)).unwrap();
            let (_, _, held, bytes) = cache.stats();
            assert!(bytes <= limit && held <= 8, "{held} tiles, {bytes} bytes");
        }
    }
    let (_, misses, _, _) = cache.stats();
    assert_eq!(misses as u32, (r.x_max - r.x_min + 1) * 3);
    // A window rendered twice decodes its tiles once.
    let c = map.bounds().centre();
    let req = RenderRequest::north_up(c, 128, 128, 0.25);
    map.render(&req).unwrap();
    let (h0, m0, _, _) = cache.stats();
    map.render(&req).unwrap();
    let (h1, m1, _, _) = cache.stats();
    assert_eq!(m1, m0, "second render decoded again");
    assert!(h1 > h0);
}
