//! Area folders (`pilotage area prepare`, `fly --area`, `config --area`) on real maps that are
//! not Longmont (data/rasters, docs/areas.md).

use crate::common;
use crate::run::pilotage;
use std::path::{Path, PathBuf};

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pilotage-area-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn prepare(map: &Path, out: &Path) -> String {
    let o = pilotage().args(["area", "prepare", "--map"]).arg(map).arg("--out").arg(out).output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(o.status.success(), "area prepare failed:\n{stdout}\n{}", String::from_utf8_lossy(&o.stderr));
    stdout
}

/// Copies Longmont's WorldView-2 z16 level (1.83 m/px) into `map`; its tiles, sorted.
fn copy_z16(map: &Path) -> Vec<PathBuf> {
    crate::map_errors::copy_level(&common::data().join("tiles/wv2"), map, 16);
    let mut tiles: Vec<PathBuf> = std::fs::read_dir(map.join("16"))
        .unwrap()
        .flatten()
        .flat_map(|x| std::fs::read_dir(x.path()).unwrap().flatten().map(|y| y.path()))
        .collect();
    tiles.sort();
    tiles
}

fn card(area: &Path) -> toml::Table {
    toml::from_str(&std::fs::read_to_string(area.join("area.toml")).unwrap()).unwrap()
}

fn num(t: &toml::Table, path: &[&str]) -> f64 {
    let mut v = &t[path[0]];
    for k in &path[1..] {
        v = &v[*k];
    }
    v.as_float().or_else(|| v.as_integer().map(|i| i as f64)).unwrap_or_else(|| panic!("{path:?}: {v}"))
}

/// The Chicago raster (SPOT-like panchromatic, 10 m/px, the city grid and Lake Michigan's
/// shore) prepared as an area and flown end to end at 2800 m: the card states the map and the
/// bands that follow from its resolution, and the flight over it with the default NCC fixes,
/// the camera on the same map through the realistic photometric effects and a vehicle limit of
/// 90 m/s (the route flies at 40), stays within issue 45's goals: mean error ≤ 0.5% and max
/// ≤ 3% of the altitude, the error inside the estimate's 3σ on ≥ 99% of the frames.
#[test]
fn an_area_from_a_raster_that_is_not_longmont_flies_end_to_end() {
    let root = temp("chicago");
    let area = root.join("chicago");
    let printed = prepare(&common::data().join("rasters/chicago_10m.tif"), &area);
    assert!(printed.contains("ncc"), "{printed}");
    let c = card(&area);
    assert_eq!(c["format"].as_integer(), Some(1));
    assert!(area.join(c["map"]["file"].as_str().unwrap()).is_file());
    // The warp in scripts/setup writes exactly 10 m pixels.
    assert!((num(&c, &["map", "native_mpp"]) - 10.0).abs() < 1e-9);
    // 713 × 939 pixels of 10 m (gdalinfo), the lat/lon box around them a little wider.
    let (w, h) = (num(&c, &["map", "width_m"]), num(&c, &["map", "height_m"]));
    assert!((7130.0..7300.0).contains(&w) && (9390.0..9500.0).contains(&h), "{w} × {h} m");
    // The band's lower end is issue 45's "map coarser than 4× the camera's GSD": 10 m / 4 =
    // 2.5 m camera pixels, h = 2.5 · fx with fx = 160 / tan 30° = 277.13 px: 692.8 m. The upper
    // end: the 400 px search window, 400/fx = 1.443 × h wide, inside the 7.18 km short side.
    let (lo, hi) = (num(&c, &["ncc", "band", "min_m"]), num(&c, &["ncc", "band", "max_m"]));
    assert!((lo - 692.82).abs() < 0.1, "ncc band from {lo} m");
    assert!((hi - w * 277.128 / 400.0).abs() < 1.0, "ncc band to {hi} m");
    // The descriptor's views are 1.17 m/px: a 10 m map cannot feed them.
    assert_eq!(c["retrieval"]["supported"].as_bool(), Some(false));
    assert!(c["retrieval"]["reason"].as_str().unwrap().contains("coarser than the model's views"));
    assert_eq!(c["regression"]["supported"].as_bool(), Some(false));

    let o = pilotage()
        .args(["fly", "--json", "--config", "fixtures/configs/fixed-wing.toml", "--area"])
        .arg(&area)
        .arg("--route")
        .arg("fixtures/routes/chicago_2800m.toml")
        .arg("--out")
        .arg(root.join("fly"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let mean = common::num(&r, &["summary", "fused", "mean"]);
    let max = common::num(&r, &["summary", "fused", "max"]);
    let frames = common::num(&r, &["summary", "duration_s"]);
    eprintln!("chicago 2800 m: fused mean {mean:.2} m, max {max:.2} m over {frames:.1} s");
    assert!(frames > 50.0, "the 2 km route at 40 m/s lasts 50.8 s");
    let outside = common::num(&r, &["summary", "beyond_3sigma"]);
    // Measured (seeds 1/2/3): mean 5.16/4.15/5.12 m, max 11.2/12.3/9.9 m, no frame outside its
    // 3σ ellipse; issue 45's goals at 2800 m are 14 m, 84 m and ≥ 99% of the frames inside.
    assert!(mean <= 0.005 * 2800.0, "fused mean {mean:.2} m");
    assert!(max <= 0.03 * 2800.0, "fused max {max:.2} m");
    assert!(outside <= 0.01, "{:.1}% of the frames outside their 3σ ellipse", 100.0 * outside);
    let _ = std::fs::remove_dir_all(&root);
}

/// An area refuses what it was not made for, by name: a flight below the band its map's
/// resolution allows (and `pilotage config` says so for that height), retrieval on a map
/// too coarse for the descriptor, a card written by another descriptor model, and a card of
/// another format.
#[test]
fn an_area_refuses_altitudes_models_and_formats_it_was_not_made_for() {
    let root = temp("refusals");
    let area = root.join("chicago");
    prepare(&common::data().join("rasters/chicago_10m.tif"), &area);
    let route = std::fs::read_to_string("fixtures/routes/chicago_2800m.toml").unwrap();
    let low = root.join("low.toml");
    std::fs::write(&low, route.replace("alt_m = 2800.0", "alt_m = 500.0")).unwrap();
    let fly = |area: &Path, route: &Path, extra: &[&str]| {
        let o = pilotage()
            .args(["fly", "--max-frames", "3", "--area"])
            .arg(area)
            .arg("--route")
            .arg(route)
            .args(extra)
            .arg("--out")
            .arg(root.join("fly"))
            .output()
            .unwrap();
        (o.status.success(), String::from_utf8_lossy(&o.stderr).into_owned())
    };
    let (ok, err) = fly(&area, Path::new("fixtures/routes/chicago_2800m.toml"), &[]);
    assert!(!ok && err.contains("flies at 40 m/s, at or above [nav] max_speed = 40"), "{err}");
    let fw = ["--config", "fixtures/configs/fixed-wing.toml"];
    let (ok, err) = fly(&area, &low, &fw);
    assert!(!ok, "a flight at 500 m over a 10 m map was not refused");
    assert!(
        err.contains("altitude 500 m") && err.contains("below 693 m") && err.contains("ncc"),
        "the refusal does not give the altitude, the band and the source: {err}"
    );
    let config = |h: &str| {
        let o = pilotage().args(["config", "--area"]).arg(&area).args(["--altitude", h]).output().unwrap();
        assert!(o.status.success());
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    assert!(config("500").contains("# ncc: NOT SUPPORTED at 500 m: below 693 m"));
    assert!(config("2800").contains("# ncc: supported at 2800 m"));
    let (ok, err) = fly(
        &area,
        Path::new("fixtures/routes/chicago_2800m.toml"),
        &[&fw[..], &["--fixes", "retrieval"]].concat(),
    );
    assert!(!ok && err.contains("retrieval") && err.contains("coarser than the model's views"), "{err}");

    // The same card as if another descriptor model had built an index for it.
    let text = std::fs::read_to_string(area.join("area.toml")).unwrap();
    let other = root.join("other-model");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::copy(area.join("map.tif"), other.join("map.tif")).unwrap();
    let mut t: toml::Table = toml::from_str(&text).unwrap();
    let r = t["retrieval"].as_table_mut().unwrap();
    r.insert("supported".into(), true.into());
    r.insert("built".into(), "index".into());
    r.insert("model_fingerprint".into(), "00000000deadbeef".into());
    std::fs::write(other.join("area.toml"), toml::to_string(&t).unwrap()).unwrap();
    let (ok, err) = fly(
        &other,
        Path::new("fixtures/routes/chicago_2800m.toml"),
        &[&fw[..], &["--fixes", "retrieval"]].concat(),
    );
    assert!(!ok, "a card of another model was used");
    assert!(
        err.contains("retrieval.model_fingerprint = 00000000deadbeef")
            && err.contains("retrieval.safetensors"),
        "the refusal does not name the field, its value and the model: {err}"
    );

    std::fs::write(area.join("area.toml"), text.replace("format = 1", "format = 2")).unwrap();
    let (ok, err) = fly(&area, Path::new("fixtures/routes/chicago_2800m.toml"), &fw);
    assert!(!ok && err.contains("area.toml: format = 2"), "{err}");
    let _ = std::fs::remove_dir_all(&root);
}

/// `area prepare` reads every tile of a pyramid and lists the unreadable ones in the card
/// (issue 45 item 6): a copy of Longmont's z16 level (1.8 m/px, too coarse for the descriptor,
/// so no index is built) with one tile overwritten and one truncated.
#[test]
fn area_prepare_lists_every_unreadable_tile() {
    let root = temp("tiles");
    let map = root.join("map");
    let tiles = copy_z16(&map);
    assert!(tiles.len() >= 4, "{} tiles at z16", tiles.len());
    std::fs::write(&tiles[0], b"not a png at all").unwrap();
    let bytes = std::fs::read(&tiles[2]).unwrap();
    std::fs::write(&tiles[2], &bytes[..50]).unwrap();
    let area = root.join("area");
    let printed = prepare(&map, &area);
    assert!(printed.contains(&format!("{} read, 2 unreadable", tiles.len())), "{printed}");
    let c = card(&area);
    let bad = c["map"]["check"]["unreadable"].as_array().unwrap();
    assert_eq!(bad.len(), 2, "{bad:?}");
    for (entry, path) in bad.iter().zip([&tiles[0], &tiles[2]]) {
        let rel = path.strip_prefix(&map).unwrap().with_extension("");
        assert_eq!(entry["tile"].as_str(), Some(rel.to_str().unwrap()));
        assert!(entry["reason"].as_str().unwrap().contains("corrupt"), "{entry}");
    }
    assert_eq!(c["retrieval"]["supported"].as_bool(), Some(false));
    let _ = std::fs::remove_dir_all(&root);
}

/// `run --area` says at run time when the telemetry's height leaves the band of a fix source
/// it uses: the loop recorded at 100 m over an area of Longmont's z16 level alone (1.83 m/px,
/// whose ncc band starts at 1.83/4 · 277.13 = 127 m) is navigated, every frame is counted
/// outside the band in the report, and stderr warns once with the height, the source and the
/// band's reason.
#[test]
fn run_over_an_area_says_when_the_height_leaves_its_band() {
    let root = temp("run-band");
    let map = root.join("map");
    copy_z16(&map);
    let area = root.join("area");
    prepare(&map, &area);
    let lo = num(&card(&area), &["ncc", "band", "min_m"]);
    assert!((lo - 126.7).abs() < 1.0, "ncc band from {lo} m");
    let rec = root.join("rec");
    crate::run::record(&rec, 30);
    let report = root.join("report.json");
    let o = pilotage()
        .args(["run", "--input"])
        .arg(&rec)
        .arg("--area")
        .arg(&area)
        .arg("--out")
        .arg(root.join("est.csv"))
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{stderr}");
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(r["frames_outside_area_band"].as_u64(), r["estimates"].as_u64(), "{r}");
    assert_eq!(r["estimates"].as_u64(), Some(30), "{r}");
    let warned: Vec<&str> = stderr.lines().filter(|l| l.contains("outside what the area supports")).collect();
    assert_eq!(warned.len(), 1, "{stderr}");
    assert!(warned[0].contains("ncc fixes") && warned[0].contains("below 127 m"), "{}", warned[0]);
    let _ = std::fs::remove_dir_all(&root);
}
