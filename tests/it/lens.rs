//! A camera with a real lens (issue 39): `pilotage sim --lens` records a flight taken through
//! Brown–Conrady distortion with its calibration file, and `pilotage fly --dataset` undistorts
//! every frame with it before VO and the fixes see it.
#![cfg(all(feature = "vision", feature = "nn", feature = "rerun"))]

use crate::common;
use common::num;

use serde_json::Value;
use std::path::{Path, PathBuf};

fn record(dir: &Path, lens: Option<&str>) {
    let route = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/routes/loop.toml");
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"));
    c.args(["sim", "--max-frames", "600", "--seed", "3", "--map"])
        .arg(common::data().join("tiles/wv3"))
        .arg("--route")
        .arg(&route)
        .arg("--out")
        .arg(dir);
    if let Some(l) = lens {
        c.args(["--lens", l]);
    }
    let o = c.output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

fn fly(dir: &Path, config: &Path) -> Value {
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(["fly", "--json", "--dataset"])
        .arg(dir)
        .arg("--config")
        .arg(config)
        .arg("--out")
        .arg(dir.join("fly"))
        .env("PILOTAGE_DATA", common::data())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

/// The lens (k1 −0.25, k2 0.08: barrel, the corners of a 320×240 frame of 60° drawn 21 px
/// inwards)
/// over the first 60 s of the loop, seed 3, against the same flight through an ideal lens:
/// with its calibration the fused mean and max error within 10% of the ideal flight's (issue
/// 39's bound; measured 1.62 m and 2.51 m against 1.66 m and 2.57 m), without it (the distorted
/// frames read as a pinhole's) clearly worse. The calibrated recording through `pilotage run`
/// gives the same fused mean and max, scored by `pilotage eval ape`.
#[test]
fn a_distorted_recording_flies_with_its_calibration_as_the_ideal_one() {
    let root = std::env::temp_dir().join(format!("pilotage-lens-{}", std::process::id()));
    let (ideal, distorted, bare) = (root.join("ideal"), root.join("distorted"), root.join("bare"));
    record(&ideal, None);
    record(&distorted, Some("-0.25,0.08"));
    // The ideal lens's recording carries its calibration too, without distortion.
    let plain = pilotage::camera::Calibration::load(ideal.join("calibration.yaml")).unwrap();
    assert!(plain.distortion.is_none());
    let cal = pilotage::camera::Calibration::load(distorted.join("calibration.yaml")).unwrap();
    assert_eq!(cal.distortion, pilotage::camera::Distortion::radial(-0.25, 0.08));
    // The same recording without its calibration file.
    std::fs::create_dir_all(&bare).unwrap();
    for f in ["run.toml", "groundtruth.csv", "sensors.csv"] {
        std::fs::copy(distorted.join(f), bare.join(f)).unwrap();
    }
    std::os::unix::fs::symlink(distorted.join("frames"), bare.join("frames")).unwrap();
    // A fixed fix latency: the flights are compared with each other.
    let config = root.join("fixed-latency.toml");
    std::fs::write(&config, "[nav]\nfix_latency = \"fixed\"\nfix_latency_s = 0.05\n").unwrap();
    let runs = [&ideal, &distorted, &bare].map(|d| fly(d, &config));
    let fused = |r: &Value, k: &str| num(&r["summary"], &["fused", k]);
    let vo = |r: &Value| num(&r["summary"], &["vo_only", "mean"]);
    for (name, r) in ["ideal", "calibrated", "uncalibrated"].iter().zip(&runs) {
        eprintln!(
            "{name}: fused mean {:.3} m, max {:.3} m; VO alone mean {:.2} m; fixes {}",
            fused(r, "mean"),
            fused(r, "max"),
            vo(r),
            r["summary"]["fixes"]
        );
    }
    let [i, c, b] = &runs;
    // The calibration leaves nothing of the lens's bending: no worse than the ideal flight by
    // more than 10% (the undistorted frames are resampled, so the two flights' VO differ frame
    // by frame and either may come out ahead: measured calibrated 1.59 m mean, ideal 1.78 m).
    for k in ["mean", "max"] {
        assert!(
            fused(c, k) <= 1.1 * fused(i, k),
            "fused {k}: calibrated {}, ideal {}",
            fused(c, k),
            fused(i, k)
        );
    }
    // Without its calibration the VO reads the lens's bending as motion: measured VO alone
    // 9.36 m against 6.10 m (1.53×), the fused max 3.83 m against 2.51 m (1.53×), the fused mean
    // 1.81 m against 1.62 m (1.12×: the map fixes every 5 s hold it); bounds 1.25× for the first
    // two.
    assert!(vo(b) >= 1.25 * vo(c), "VO alone: uncalibrated {}, calibrated {}", vo(b), vo(c));
    assert!(fused(b, "max") >= 1.25 * fused(c, "max"), "{} {}", fused(b, "max"), fused(c, "max"));
    // The calibrated recording through `pilotage run` (the camera folder's reading, issue 39's
    // path): the same flight, so the same fused mean and max, scored from the outside by
    // `pilotage eval ape` on the recording's truth on the ground plane.
    let est = root.join("run.tum");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(["run", "--format", "tum", "--input"])
        .arg(&distorted)
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(&est)
        .env("PILOTAGE_DATA", common::data())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    common::planar_tum(&distorted.join("groundtruth.tum"), &root.join("truth.tum"));
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(["eval", "ape", "tum"])
        .args([root.join("truth.tum"), est])
        .arg("--json")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ape: Value = serde_json::from_slice(&o.stdout).unwrap();
    for k in ["mean", "max"] {
        let (a, b) = (num(&ape, &[k]), fused(c, k));
        assert!((a - b).abs() <= 1e-3 * b, "run's {k} {a} against fly's {b}");
    }
    // A calibration of another frame size is refused, naming the file and the field.
    std::fs::write(
        bare.join("calibration.yaml"),
        cal.to_yaml().replace("image_width: 320", "image_width: 640"),
    )
    .unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(["fly", "--dataset"])
        .arg(&bare)
        .arg("--out")
        .arg(bare.join("x"))
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("calibration.yaml") && e.contains("640×240"), "{e}");
    std::fs::remove_dir_all(&root).ok();
}

/// The simulator's lens is the calibration's: a view rendered through the lens and then
/// undistorted is the view an ideal lens renders, on the real map (level and tilted, turned),
/// to the second bilinear resampling's blur: measured mean |difference| 1.36 (level) and 0.76
/// (tilted 20°) grey levels over the frame but a 4 px border, against 8.1 and 6.9 for the
/// distorted view itself; bounds 3, and a third of the distorted view's.
#[test]
fn a_view_through_the_lens_undistorts_to_the_ideal_view() {
    use pilotage::camera::{Calibration, Camera, Distortion, Intrinsics, Pose, Undistorter};
    use pilotage::geo::LatLon;
    let map = common::wv3();
    let k = Intrinsics::from_hfov(320, 240, 60f64.to_radians()).unwrap();
    let cal = Calibration::new(k, Distortion::radial(-0.25, 0.08), Path::new("test")).unwrap();
    let und = Undistorter::new(&cal);
    for (tilt_deg, roll, yaw) in [(0.0, 0.0, 0.0), (20.0, 0.05, 1.1)] {
        let camera = Camera { intrinsics: k, tilt: f64::to_radians(tilt_deg) };
        let pose = Pose {
            position: LatLon::from_deg(40.1377, -105.1403),
            altitude_agl: 120.0,
            roll,
            pitch: 0.0,
            yaw,
        };
        let ideal = pilotage::sim::render_view(&map, &camera, &pose, None).unwrap();
        let through =
            pilotage::sim::render_view_through(&map, &camera, &cal.distortion, &pose, None).unwrap();
        let back = und.apply(&through.data).unwrap();
        let (mut sum, mut n, mut raw) = (0.0, 0.0, 0.0);
        for v in 4..236 {
            for u in 4..316 {
                let i = v * 320 + u;
                sum += (back[i] as f64 - ideal.data[i] as f64).abs();
                raw += (through.data[i] as f64 - ideal.data[i] as f64).abs();
                n += 1.0;
            }
        }
        let (mean, mean_raw) = (sum / n, raw / n);
        eprintln!("tilt {tilt_deg}°: undistorted {mean:.2}, through the lens {mean_raw:.2} grey levels");
        assert!(mean <= 3.0 && mean_raw > 3.0 * mean, "tilt {tilt_deg}°: {mean} {mean_raw}");
    }
}
