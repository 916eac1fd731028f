//! The two real tile pyramids that scripts/setup builds from the Longmont GeoTIFFs.

use crate::common;

use pilotage::geo::{LatLon, TileId, Utm, WebMercator, utm::Hemisphere};
use pilotage::map::{MapSource, TilePyramid, XyzTiles};

/// Mean and standard deviation of a tile's valid pixels, and the valid fraction.
fn tile_stats(map: &XyzTiles, id: TileId) -> (f64, f64, f64) {
    let t = map.tile(id).expect("tile decodes").expect("tile inside the pyramid");
    assert_eq!(t.gray.len(), 256 * 256, "tile {id} is not 256×256");
    let vals: Vec<f64> =
        t.gray.iter().zip(&t.valid).filter(|(_, v)| **v != 0).map(|(g, _)| *g as f64).collect();
    let n = vals.len().max(1) as f64;
    let mean = vals.iter().sum::<f64>() / n;
    let std = (vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
    (mean, std, vals.len() as f64 / (256.0 * 256.0))
}

#[test]
fn pyramids_reach_native_resolution() {
    // gdal2tiles' native zoom is the first level at least as fine as the image: WorldView-3
    // pan is 0.30 m (z19 is 0.228 m/px at 40.1° N, z18 0.457), WorldView-2 pan is 0.50 m (z18).
    let (wv3, wv2) = (common::wv3(), common::wv2());
    assert_eq!(wv3.zoom_levels(), (14..=19).collect::<Vec<_>>());
    assert_eq!(wv2.zoom_levels(), (14..=18).collect::<Vec<_>>());
    let r3 = wv3.native_resolution();
    let r2 = wv2.native_resolution();
    assert!(r3 <= 0.30 && r3 > 0.15, "wv3 native {r3} m/px");
    assert!(r2 <= 0.50 && r2 > 0.30, "wv2 native {r2} m/px");
}

#[test]
fn tiles_are_real_imagery_at_every_level() {
    for map in [common::wv3(), common::wv2()] {
        let centre = map.bounds().centre();
        for z in map.zoom_levels() {
            let (id, _, _) = WebMercator::tile_of(z, centre).unwrap();
            let (mean, std, valid) = tile_stats(&map, id);
            // The 1–99 percentile stretch spreads real ground over 1..255: urban Longmont
            // tiles measure a std of 25–60 grey levels. A blank or constant tile has 0.
            assert!(std > 10.0, "{} tile {id}: std {std:.1} looks blank", map.name());
            assert!((20.0..235.0).contains(&mean), "{} tile {id}: mean {mean:.1}", map.name());
            // A tile shorter than half the ~1 km image (z16: 467 m) that holds the image centre
            // lies wholly inside it; a larger one only partly.
            let tile_m = 256.0 * WebMercator::metres_per_pixel(centre.lat, z);
            let need = if tile_m < 500.0 { 0.99 } else { 0.1 };
            assert!(valid > need, "{} tile {id}: only {valid:.2} of it holds data", map.name());
        }
    }
}

#[test]
fn both_pyramids_cover_the_same_ground() {
    let (wv3, wv2) = (common::wv3(), common::wv2());
    // The highest zoom level both hold.
    let z = wv3.max_zoom().min(wv2.max_zoom());
    let r3 = wv3.range(z).unwrap();
    let r2 = wv2.range(z).unwrap();
    // Every tile address of one pyramid at that level is in the other, give or take the
    // one-tile border that the two images' ~1 m different footprints can shift.
    let (x0, x1) = (r3.x_min.max(r2.x_min), r3.x_max.min(r2.x_max));
    let (y0, y1) = (r3.y_min.max(r2.y_min), r3.y_max.min(r2.y_max));
    let common = ((x1 - x0 + 1) * (y1 - y0 + 1)) as f64;
    let all3 = ((r3.x_max - r3.x_min + 1) * (r3.y_max - r3.y_min + 1)) as f64;
    assert!(common / all3 > 0.85, "only {common} of {all3} z{z} tiles shared");
    // The tile under the common centre exists in both, and both hold real data there.
    let id = TileId::new(z, (x0 + x1) / 2, (y0 + y1) / 2);
    assert!(wv3.tile_path(id).is_file() && wv2.tile_path(id).is_file(), "tile {id}");
    let (_, s3, _) = tile_stats(&wv3, id);
    let (_, s2, _) = tile_stats(&wv2, id);
    assert!(s3 > 10.0 && s2 > 10.0);
}

#[test]
fn utm_corners_of_the_geotiff_give_the_tile_range_that_gdal2tiles_wrote() {
    // gdalinfo of the WorldView-3 pan GeoTIFF: origin (487546.8, 4443553.2), 3340 px of
    // 0.30 m, UTM 13N. gdal2tiles warps the square to Web Mercator and writes every tile of
    // the warped extent's bounding box, so the tiles that our UTM and tile math put the four
    // corners in must span exactly the tile range on disk, at every zoom.
    let (e0, n0, side) = (487_546.8, 4_443_553.2, 3340.0 * 0.30);
    let corners: Vec<LatLon> = [(0.0, 0.0), (side, 0.0), (0.0, -side), (side, -side)]
        .iter()
        .map(|(de, dn)| {
            Utm { zone: 13, hemisphere: Hemisphere::North, easting: e0 + de, northing: n0 + dn }.to_latlon()
        })
        .collect();
    let wv3 = common::wv3();
    for z in wv3.zoom_levels() {
        let tiles: Vec<TileId> = corners.iter().map(|c| WebMercator::tile_of(z, *c).unwrap().0).collect();
        let r = wv3.range(z).unwrap();
        let got = (
            tiles.iter().map(|t| t.x).min().unwrap(),
            tiles.iter().map(|t| t.x).max().unwrap(),
            tiles.iter().map(|t| t.y).min().unwrap(),
            tiles.iter().map(|t| t.y).max().unwrap(),
        );
        assert_eq!(got, (r.x_min, r.x_max, r.y_min, r.y_max), "zoom {z}");
        for t in &tiles {
            assert!(wv3.tile_path(*t).is_file(), "{t}");
        }
    }
}
