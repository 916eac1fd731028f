//! The GeoTIFF reader against the tiles gdal2tiles made from the same file.
#![cfg(feature = "vision")]

use crate::common;

use pilotage::fix::ncc;
use pilotage::geo::LatLon;
use pilotage::geo::utm::Hemisphere;
use pilotage::geo::{Geodetic, LocalFrame, Ned};
use pilotage::map::geotiff::Crs;
use pilotage::map::{GeoTiff, MapError, MapSource, RenderRequest};

#[test]
fn geotiff_windows_register_with_the_tile_windows_within_half_a_native_pixel() {
    let tif = GeoTiff::open(common::data().join("longmont/wv3_pan_8bit.tif")).unwrap();
    assert_eq!(tif.crs(), Crs::Utm { zone: 13, hemisphere: Hemisphere::North });
    assert_eq!(tif.size(), (3340, 3340));
    assert!((tif.native_resolution() - 0.30).abs() < 1e-9);
    let tiles = common::wv3();
    let c = tiles.bounds().centre();
    let lf = LocalFrame::new(Geodetic::new(c.lat, c.lon, 0.0));
    let mut worst = 0.0f64;
    for (dn, de) in [(0.0, 0.0), (150.0, -120.0), (-200.0, 180.0), (220.0, 210.0), (-180.0, -230.0)] {
        let p: LatLon = lf.to_geodetic(Ned::new(dn, de, 0.0)).latlon();
        // The same 256×256 window at the native 0.30 m/px, from the GeoTIFF and from the tiles.
        let req = RenderRequest::north_up(p, 256, 256, 0.3);
        let a = tif.render(&req).unwrap();
        let b = tiles.render(&req).unwrap();
        let (dx, dy, resp) = ncc::phase_shift(&a.data, &b.data, 256, 256).unwrap();
        let off_px = dx.hypot(dy);
        eprintln!("at ({dn}, {de}) m: tiles vs GeoTIFF shift ({dx:+.3}, {dy:+.3}) px, response {resp:.2}");
        worst = worst.max(off_px);
        assert!(resp > 0.2, "phase correlation found no clear peak: {resp}");
    }
    // Issue 3: image-registration offset of 0.5 native pixels or less. (Tiles cut by
    // gdal2tiles' own nearest-neighbour warp measured up to 0.74 px here; scripts/setup warps
    // bilinearly first, which measures ≤ 0.06 px.)
    assert!(worst <= 0.5, "{worst} px");
}

#[test]
fn the_raw_16_bit_file_reads_too() {
    let dir = common::data().join("dgsamples/wv2_longmont_1k/053792616010_01_P001_PAN");
    let f = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|e| e == "TIF"))
        .unwrap();
    let tif = GeoTiff::open(&f).unwrap();
    assert_eq!(tif.size(), (2000, 2004));
    assert!((tif.native_resolution() - 0.5).abs() < 1e-9);
    let w = tif.render(&RenderRequest::north_up(tif.bounds().centre(), 100, 100, 0.5)).unwrap();
    let (mean, std) = w.mean_std();
    assert!(std > 10.0 && (20.0..235.0).contains(&mean), "{mean} {std}");
}

#[test]
fn a_geotiff_in_an_unsupported_crs_is_a_clear_error() {
    // A real GeoTIFF re-labelled EPSG:3857 (Web Mercator) by Debian's gdal_translate.
    let src = common::data().join("longmont/wv2_pan_8bit.tif");
    let dst = std::env::temp_dir().join(format!("pilotage-3857-{}.tif", std::process::id()));
    let st = std::process::Command::new("gdal_translate")
        .args(["-q", "-srcwin", "0", "0", "64", "64", "-a_srs", "EPSG:3857"])
        .arg(&src)
        .arg(&dst)
        .status()
        .unwrap();
    assert!(st.success());
    match GeoTiff::open(&dst) {
        Err(e @ MapError::UnknownCrs { epsg: 3857, .. }) => {
            let msg = e.to_string();
            assert!(msg.contains("3857") && msg.contains(&dst.display().to_string()), "{msg}");
        }
        other => panic!("{other:?}"),
    }
    std::fs::remove_file(&dst).ok();
    // Not a TIFF at all.
    let junk = std::env::temp_dir().join(format!("pilotage-junk-{}.tif", std::process::id()));
    std::fs::write(&junk, b"definitely not a tiff").unwrap();
    let e = GeoTiff::open(&junk).unwrap_err();
    assert!(matches!(e, MapError::BadGeoTiff { .. }) && e.to_string().contains("pilotage-junk"), "{e}");
    std::fs::remove_file(&junk).ok();
}
