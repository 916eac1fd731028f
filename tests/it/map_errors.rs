//! Bad map input gives clear errors that name the file and the value; MBTiles agree with the
//! XYZ folder they were packed from.

use crate::common;

use pilotage::camera::{CameraError, Pose};
use pilotage::geo::{LatLon, WebMercator};
use pilotage::map::{MapError, MapSource, MbTiles, RenderRequest, TilePyramid, XyzTiles};
use std::path::{Path, PathBuf};

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pilotage-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Copies the z18 level of a pyramid (100 tiles) into a new folder.
fn copy_level(src: &Path, dst: &Path, z: u8) {
    for x in std::fs::read_dir(src.join(z.to_string())).unwrap().flatten() {
        let xd = dst.join(z.to_string()).join(x.file_name());
        std::fs::create_dir_all(&xd).unwrap();
        for y in std::fs::read_dir(x.path()).unwrap().flatten() {
            std::fs::copy(y.path(), xd.join(y.file_name())).unwrap();
        }
    }
}

#[test]
fn mbtiles_packed_by_sqlite3_render_the_same_pixels_as_the_folder() {
    let dir = temp("mbtiles");
    let db = dir.join("wv2.mbtiles");
    // Packed by Python's own sqlite3 following the MBTiles 1.3 spec (TMS rows), not by us.
    let script = r#"
import os, sqlite3, sys
src, db = sys.argv[1], sys.argv[2]
c = sqlite3.connect(db)
c.execute("CREATE TABLE metadata (name text, value text)")
c.execute("CREATE TABLE tiles (zoom_level integer, tile_column integer, tile_row integer, tile_data blob)")
c.executemany("INSERT INTO metadata VALUES (?, ?)", [("name", "wv2"), ("format", "png")])
for z in os.listdir(src):
    if not z.isdigit(): continue
    for x in os.listdir(os.path.join(src, z)):
        for f in os.listdir(os.path.join(src, z, x)):
            y = int(f.split(".")[0])
            data = open(os.path.join(src, z, x, f), "rb").read()
            c.execute("INSERT INTO tiles VALUES (?, ?, ?, ?)", (int(z), int(x), (1 << int(z)) - 1 - y, data))
c.commit()
"#;
    let st = std::process::Command::new(common::venv_bin("python"))
        .args(["-c", script])
        .arg(common::data().join("tiles/wv2"))
        .arg(&db)
        .status()
        .unwrap();
    assert!(st.success());
    let mb = MbTiles::open(&db).unwrap();
    let xyz = common::wv2();
    assert_eq!(mb.zoom_levels(), xyz.zoom_levels());
    assert!(mb.metadata().contains(&("format".into(), "png".into())));
    for z in mb.zoom_levels() {
        assert_eq!(mb.levels()[&z], xyz.range(z).unwrap(), "zoom {z}");
    }
    let c = xyz.bounds().centre();
    for (dn, de, rot) in [(0.0, 0.0, 0.0), (120.0, -80.0, 0.7), (-150.0, 100.0, -2.0)] {
        let lf = pilotage::geo::LocalFrame::new(pilotage::geo::Geodetic::new(c.lat, c.lon, 0.0));
        let p = lf.to_geodetic(pilotage::geo::Ned::new(dn, de, 0.0)).latlon();
        for mpp in [0.5, 1.7] {
            let req = RenderRequest::north_up(p, 200, 150, mpp).with_rotation(rot);
            assert_eq!(mb.render(&req).unwrap().data, xyz.render(&req).unwrap().data, "at {p} {mpp} m/px");
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_file_that_is_not_sqlite_is_refused_by_name() {
    let dir = temp("notsqlite");
    let f = dir.join("broken.mbtiles");
    std::fs::write(&f, b"this is a PNG, honest\x89PNG\r\n").unwrap();
    let e = MbTiles::open(&f).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, MapError::BadMbTiles { .. }), "{e:?}");
    assert!(msg.contains("broken.mbtiles"), "{msg}");
    let e = MbTiles::open(dir.join("absent.mbtiles")).unwrap_err();
    assert!(e.to_string().contains("absent.mbtiles"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_truncated_png_tile_is_a_corrupt_tile_error_naming_the_file() {
    let dir = temp("truncated");
    copy_level(&common::data().join("tiles/wv2"), &dir, 18);
    let map = XyzTiles::open(&dir).unwrap();
    let centre = common::wv2().bounds().centre();
    let (id, _, _) = WebMercator::tile_of(18, centre).unwrap();
    let path = map.tile_path(id);
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 3]).unwrap();
    let e = map.render(&RenderRequest::north_up(centre, 64, 64, 0.5)).unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, MapError::CorruptTile { tile, .. } if tile == id), "{e:?}");
    assert!(msg.contains(&path.display().to_string()), "{msg}");
    // A fill value does not hide corruption: it is for missing data, not broken data.
    assert!(map.render(&RenderRequest::north_up(centre, 64, 64, 0.5).with_fill(0)).is_err());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn missing_tiles_and_windows_outside_the_map_fail_unless_filled() {
    let dir = temp("missing");
    copy_level(&common::data().join("tiles/wv2"), &dir, 18);
    let map = XyzTiles::open(&dir).unwrap();
    let centre = common::wv2().bounds().centre();
    let (id, _, _) = WebMercator::tile_of(18, centre).unwrap();
    std::fs::remove_file(map.tile_path(id)).unwrap();
    let req = RenderRequest::north_up(centre, 64, 64, 0.5);
    match map.render(&req) {
        Err(MapError::MissingTile { tile, path }) => {
            assert_eq!(tile, id);
            assert!(path.ends_with(format!("18/{}/{}.png", id.x, id.y)));
        }
        other => panic!("{other:?}"),
    }
    let w = map.render(&req.with_fill(7)).unwrap();
    // The window straddles tiles: the part over the missing one takes the fill value.
    assert!(w.filled > 0 && w.filled < 64 * 64, "{}", w.filled);
    assert!(w.data.iter().filter(|&&v| v == 7).count() >= w.filled);
    // A window 5 km away.
    let far = LatLon::new(centre.lat + 5000.0 / 6.37e6, centre.lon);
    let e = map.render(&RenderRequest::north_up(far, 32, 32, 0.5)).unwrap_err();
    assert!(matches!(e, MapError::OutsideMap { missing: 1024, .. }), "{e:?}");
    assert!(e.to_string().contains("fill value"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn nan_and_nonsense_requests_name_the_field() {
    let map = common::wv2();
    let c = map.bounds().centre();
    let cases = [
        (RenderRequest::north_up(LatLon::new(f64::NAN, c.lon), 10, 10, 0.5), "centre"),
        (RenderRequest::north_up(c, 0, 10, 0.5), "width"),
        (RenderRequest::north_up(c, 10, 10, f64::NAN), "mpp"),
        (RenderRequest::north_up(c, 10, 10, -1.0), "mpp"),
        (RenderRequest::north_up(c, 10, 10, 0.5).with_rotation(f64::INFINITY), "rotation"),
    ];
    for (req, field) in cases {
        match map.render(&req) {
            Err(MapError::BadRequest { field: f, .. }) => assert_eq!(f, field),
            other => panic!("{field}: {other:?}"),
        }
    }
    // A NaN altitude in a camera pose.
    let pose = Pose { position: c, altitude_agl: f64::NAN, roll: 0.0, pitch: 0.0, yaw: 0.0 };
    match pose.validate() {
        Err(e @ CameraError::BadParameter { field: "altitude_agl", .. }) => {
            assert!(e.to_string().contains("NaN"))
        }
        other => panic!("{other:?}"),
    }
}
