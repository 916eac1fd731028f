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

/// Copies level `z` of a pyramid (Longmont's z18: 100 tiles) into a new folder.
pub(crate) fn copy_level(src: &Path, dst: &Path, z: u8) {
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

/// Twenty tiles of the reference map's z18 level under the start of a recorded flight broken
/// (ten overwritten with random bytes, ten truncated to 50 bytes), and `pilotage run` flown over
/// it: the run goes on, every fix that needed a broken tile is refused for that reason (not as
/// weak or ambiguous), the report lists each unreadable tile (only broken ones) and counts those
/// fixes, and stderr names each tile once, as a warning.
#[test]
fn a_run_over_broken_tiles_names_them_and_refuses_their_fixes() {
    let root = temp("broken-tiles");
    let map = root.join("map");
    copy_level(&common::data().join("tiles/wv2"), &map, 18);
    let rec = root.join("rec");
    crate::run::record(&rec, 150);
    let first = std::fs::read_to_string(rec.join("telemetry.csv")).unwrap();
    let row: Vec<f64> = first.lines().nth(1).unwrap().split(',').map(|v| v.parse().unwrap()).collect();
    let (start, _, _) = WebMercator::tile_of(18, LatLon::from_deg(row[5], row[6])).unwrap();
    let tiles = XyzTiles::open(&map).unwrap();
    let mut broken = Vec::new();
    let mut seed = 0x2545_f491_4f6c_dd1du64;
    for dx in -2i64..=2 {
        for dy in -2i64..=1 {
            let id =
                pilotage::geo::TileId::new(18, (start.x as i64 + dx) as u32, (start.y as i64 + dy) as u32);
            let path = tiles.tile_path(id);
            assert!(path.exists(), "{} is not in the copied level", path.display());
            if broken.len() % 2 == 0 {
                let noise: Vec<u8> = (0..600)
                    .map(|_| {
                        seed ^= seed << 13;
                        seed ^= seed >> 7;
                        seed ^= seed << 17;
                        (seed >> 24) as u8
                    })
                    .collect();
                std::fs::write(&path, noise).unwrap();
            } else {
                let bytes = std::fs::read(&path).unwrap();
                std::fs::write(&path, &bytes[..50]).unwrap();
            }
            broken.push(path);
        }
    }
    assert_eq!(broken.len(), 20);
    let (config, report) = (root.join("fixed.toml"), root.join("report.json"));
    std::fs::write(&config, "[nav]\nfix_latency = \"fixed\"\nfix_latency_s = 0.05\n").unwrap();
    let o = crate::run::pilotage()
        .args(["run", "--format", "jsonl", "--input"])
        .arg(&rec)
        .arg("--map")
        .arg(&map)
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(root.join("est.jsonl"))
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(r["estimates"].as_u64(), Some(150), "{r}");
    let listed: Vec<PathBuf> = r["unreadable_map_tiles"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| PathBuf::from(p.as_str().unwrap()))
        .collect();
    assert!(!listed.is_empty() && listed.iter().all(|p| broken.contains(p)), "{listed:?}");
    let refused = r["fixes_refused_unreadable_map"].as_u64().unwrap();
    assert!(refused >= 10, "{refused} fixes refused over broken tiles: {r}");
    for p in &listed {
        let warned = stderr
            .lines()
            .filter(|l| l.contains("warning: map tile") && l.contains(&p.display().to_string()));
        assert_eq!(warned.count(), 1, "{} warned once: {stderr}", p.display());
    }
    // The estimates' fix records say why, naming the file.
    let est = std::fs::read_to_string(root.join("est.jsonl")).unwrap();
    let named = est
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|e| e["fix"]["skipped"]["MapUnreadable"]["path"].is_string())
        .count();
    assert_eq!(named as u64, refused, "every such refusal carries its tile");
    eprintln!("{} tiles named, {refused} of {} fixes refused over them", listed.len(), r["fixes_requested"]);
    std::fs::remove_dir_all(&root).ok();
}
