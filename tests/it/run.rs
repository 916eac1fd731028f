//! `pilotage run` (issue 39): a camera's recording folder (frames.csv, telemetry.csv,
//! calibration.yaml) navigated as the live process does, against `pilotage fly` over the same
//! recording, and what bad input gives.

use crate::common;
use std::path::{Path, PathBuf};

pub(crate) fn pilotage() -> std::process::Command {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"));
    c.env("PILOTAGE_DATA", common::data());
    c
}

/// The first `frames` frames of the loop at 10 Hz (seed 3), recorded by `pilotage sim`.
pub(crate) fn record(dir: &Path, frames: usize) {
    record_with(dir, frames, &[]);
}

/// [`record`] with more of `pilotage sim`'s flags.
fn record_with(dir: &Path, frames: usize, extra: &[&str]) {
    let route = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/routes/loop.toml");
    let o = pilotage()
        .args(["sim", "--seed", "3", "--max-frames", &frames.to_string()])
        .args(extra)
        .arg("--map")
        .arg(common::data().join("tiles/wv3"))
        .arg("--route")
        .arg(&route)
        .arg("--out")
        .arg(dir)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// `pilotage run --input REC --config CONFIG --format FORMAT --out OUT --report ROOT/report.json`,
/// with a fixed fix latency (a measured one would tie the answer to the machine's timing): the
/// report, read.
fn navigate(root: &Path, rec: &Path, format: &str, out: &Path) -> serde_json::Value {
    navigate_with(root, rec, format, out, "")
}

/// [`navigate`] with more lines of the config's [nav] table.
fn navigate_with(root: &Path, rec: &Path, format: &str, out: &Path, nav: &str) -> serde_json::Value {
    let (config, report) = (root.join("fixed-latency.toml"), root.join("report.json"));
    std::fs::write(&config, format!("[nav]\nfix_latency = \"fixed\"\nfix_latency_s = 0.05\n{nav}")).unwrap();
    let o = pilotage()
        .args(["run", "--format", format, "--input"])
        .arg(rec)
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(out)
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap()
}

/// A TUM file's rows (t, x, y).
fn tum(p: &Path) -> Vec<[f64; 3]> {
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            [v[0], v[1], v[2]]
        })
        .collect()
}

/// `pilotage eval ape tum REF EST --json`'s RMSE.
fn ape(reference: &Path, estimate: &Path) -> f64 {
    common::num(&ape_stats(reference, estimate), &["rmse"])
}

/// `pilotage eval ape tum REF EST --json`: rmse, mean, median, max…
fn ape_stats(reference: &Path, estimate: &Path) -> serde_json::Value {
    let o =
        pilotage().args(["eval", "ape", "tum"]).args([reference, estimate]).arg("--json").output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

/// Equivalence: 300 frames recorded by `pilotage sim`, flown by `pilotage fly --dataset` (the
/// simulator's reading of its own recording) and navigated by `pilotage run` from the folder's
/// frames.csv, telemetry.csv and calibration.yaml (the camera's reading, the start from the
/// telemetry's GNSS row): the same estimate at every frame to 1e-6 m (issue 39's bound;
/// measured 0: the same arithmetic on the same input). The fix latency is the config's fixed
/// one: a measured latency would make the two differ by the machine's timing. The truth is
/// scored from the outside, `pilotage eval ape` on the recording's groundtruth.tum, and is the
/// flight's own error.
#[test]
fn run_navigates_a_recording_as_fly_does() {
    let root = std::env::temp_dir().join(format!("pilotage-run-{}", std::process::id()));
    std::fs::remove_dir_all(&root).ok();
    let rec = root.join("rec");
    record(&rec, 300);
    let config = root.join("fixed-latency.toml");
    std::fs::write(&config, "[nav]\nfix_latency = \"fixed\"\nfix_latency_s = 0.05\n").unwrap();
    let o = pilotage()
        .args(["fly", "--json", "--dataset"])
        .arg(&rec)
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(root.join("fly"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let flown: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let out = root.join("run.tum");
    let r = navigate(&root, &rec, "tum", &out);
    for (k, want) in [("frames_read", 300.0), ("estimates", 300.0), ("dropped", 0.0), ("unreadable", 0.0)] {
        assert_eq!(common::num(&r, &[k]), want, "{k}: {r}");
    }
    assert!(common::num(&r, &["latency_p99_ms"]) >= common::num(&r, &["latency_p50_ms"]));
    let (a, b) = (tum(&root.join("fly/estimate.tum")), tum(&out));
    assert_eq!(a.len(), b.len());
    let worst = a.iter().zip(&b).map(|(p, q)| {
        assert!((p[0] - q[0]).abs() < 1e-6, "t {} against {}", p[0], q[0]);
        (p[1] - q[1]).hypot(p[2] - q[2])
    });
    let worst = worst.fold(0.0, f64::max);
    eprintln!("fly against run: largest difference {worst:e} m");
    assert!(worst <= 1e-6, "{worst} m");
    // Scored from the outside, against the recording's truth projected on the ground plane (the
    // estimate is horizontal: z 0): the flight's own ATE, as `fly` computed it inside the
    // evaluation.
    common::planar_tum(&rec.join("groundtruth.tum"), &root.join("truth.tum"));
    let rmse = ape(&root.join("truth.tum"), &out);
    let inside = common::num(&flown["summary"], &["fused", "ate_rmse"]);
    eprintln!("ATE of run's estimates: {rmse:.3} m (fly's own: {inside:.3} m)");
    assert!((rmse - inside).abs() <= 1e-3 * inside.max(1.0), "{rmse} against {inside}");
    std::fs::remove_dir_all(&root).ok();
}

/// A video (issue 39): 150 frames recorded by `pilotage sim --video` as video.mkv (FFV1,
/// lossless) with video.csv's stamps, navigated by `run --input video.mkv` with the telemetry and
/// calibration beside it: the same estimates as the folder's frames to 1e-6 m (lossless grey in,
/// the same arithmetic: measured 0). The stamps from `--fps 10` instead of the sidecar (the
/// frames were exposed at i / 10 s) give the same. A video shorter than its stamps counts the
/// stamps it has no frame for as unreadable and navigates the rest; a file that is no video, a
/// missing one and a video with no stamps are errors naming the file.
#[test]
fn a_video_is_navigated_as_its_folder_is() {
    let root = std::env::temp_dir().join(format!("pilotage-run-video-{}", std::process::id()));
    std::fs::remove_dir_all(&root).ok();
    let rec = root.join("rec");
    record_with(&rec, 150, &["--video"]);
    let video = rec.join("video.mkv");
    let folder = navigate(&root, &rec, "tum", &root.join("folder.tum"));
    let r = navigate(&root, &video, "tum", &root.join("video.tum"));
    assert_eq!((common::num(&r, &["estimates"]), common::num(&r, &["unreadable"])), (150.0, 0.0), "{r}");
    let largest = |a: &Path, b: &Path| {
        let (a, b) = (tum(a), tum(b));
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(&b)
            .map(|(p, q)| {
                assert!((p[0] - q[0]).abs() < 1e-6, "t {} against {}", p[0], q[0]);
                (p[1] - q[1]).hypot(p[2] - q[2])
            })
            .fold(0.0, f64::max)
    };
    let d = largest(&root.join("folder.tum"), &root.join("video.tum"));
    eprintln!("folder against video: largest difference {d:e} m; folder {folder}");
    assert!(d <= 1e-6, "{d} m");
    // The stamps from a frame rate.
    let (config, fps) = (root.join("fixed-latency.toml"), root.join("fps.tum"));
    let run = |input: &Path, extra: &[&str], out: &Path| {
        pilotage()
            .args(["run", "--format", "tum", "--input"])
            .arg(input)
            .arg("--config")
            .arg(&config)
            .arg("--out")
            .arg(out)
            .args(extra)
            .output()
            .unwrap()
    };
    let o = run(&video, &["--fps", "10", "--t0", "0"], &fps);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let d = largest(&root.join("folder.tum"), &fps);
    assert!(d <= 1e-6, "--fps 10: {d} m");
    // Ten stamps more than the video has frames: counted, the rest navigated.
    let stamps = std::fs::read_to_string(rec.join("video.csv")).unwrap();
    let more: String = (150..160).map(|i| format!("{:.4}\n", i as f64 / 10.0)).collect();
    std::fs::write(rec.join("video.csv"), format!("{stamps}{more}")).unwrap();
    let r = navigate(&root, &video, "tum", &root.join("short.tum"));
    assert_eq!((common::num(&r, &["estimates"]), common::num(&r, &["unreadable"])), (150.0, 10.0), "{r}");
    // Not a video, no such file, no stamps.
    let junk = root.join("junk.mkv");
    std::fs::write(&junk, b"not a video at all").unwrap();
    for (input, want) in
        [(junk.clone(), "cannot be opened as a video"), (root.join("missing.mkv"), "no such file")]
    {
        let o = run(&input, &["--calibration", rec.join("calibration.yaml").to_str().unwrap()], &fps);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && e.contains(input.to_str().unwrap()) && e.contains(want), "{e}");
    }
    std::fs::remove_file(rec.join("video.csv")).unwrap();
    let o = run(&video, &[], &fps);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("video.csv") && e.contains("no stamps"), "{e}");
    std::fs::remove_dir_all(&root).ok();
}

/// Any frame size (issue 39's 640×480 benchmark): the loop's first 300 frames recorded at
/// 320×240 and at 640×480 (the same 60° field of view, half the pixel size) both get their map
/// fixes: the wider frame is matched at half its resolution, in the windows set for 320 px
/// (`[nav] fix_match_width`), so it fuses as many and flies as well. Measured: 6 of 7 fused at
/// both sizes, ATE 1.897 m and 1.900 m; without the scaling, 0 of 300 (the 400 px window was
/// narrower than the frame).
#[test]
fn a_wider_frame_gets_the_same_map_fixes() {
    let root = std::env::temp_dir().join(format!("pilotage-run-size-{}", std::process::id()));
    std::fs::remove_dir_all(&root).ok();
    let mut ate = Vec::new();
    for (w, h) in [("320", "240"), ("640", "480")] {
        let rec = root.join(format!("rec-{w}"));
        record_with(&rec, 300, &["--width", w, "--height", h]);
        let out = root.join(format!("est-{w}.tum"));
        let r = navigate(&root, &rec, "tum", &out);
        let (fused, asked) = (common::num(&r, &["fixes_fused"]), common::num(&r, &["fixes_requested"]));
        assert!(fused >= 5.0 && asked <= 10.0, "{w}×{h}: {fused} fixes fused of {asked}: {r}");
        common::planar_tum(&rec.join("groundtruth.tum"), &root.join("truth.tum"));
        ate.push(ape(&root.join("truth.tum"), &out));
    }
    eprintln!("ATE 320×240 {:.3} m, 640×480 {:.3} m", ate[0], ate[1]);
    assert!(ate[1] <= 1.2 * ate[0], "{ate:?}");
    std::fs::remove_dir_all(&root).ok();
}

/// An AHRS that states its σ (issue 39: roll and pitch with σ): 600 frames of the loop on a
/// body swaying 3° at 0.3 Hz with an AHRS whose independent per-sample error is 0.02° (as
/// `[nav] level_with_attitude` documents, 0.06 m of false motion per frame and axis at 120 m),
/// levelled with it. Told the σ (telemetry.csv's `roll_sigma_deg`, `pitch_sigma_deg`), the
/// odometry carries the attitude's error and the consistency gate allows for it; not told,
/// the gate refuses half the steps as velocity jumps. Measured: told, 0 VO failures and a mean
/// error of 2.68 m; not told, 288 failures and 2.76 m (the map fixes bridge the refused steps,
/// so the error hardly differs: what the σ buys is odometry that is used, not thrown away).
#[test]
fn an_ahrs_sigma_keeps_levelled_odometry_through_the_gate() {
    let root = std::env::temp_dir().join(format!("pilotage-run-ahrs-{}", std::process::id()));
    std::fs::remove_dir_all(&root).ok();
    let rec = root.join("rec");
    record_with(&rec, 600, &["--oscillation-deg", "3", "--attitude-std-deg", "0.02"]);
    common::planar_tum(&rec.join("groundtruth.tum"), &root.join("truth.tum"));
    let fly = |name: &str| {
        let out = root.join(format!("{name}.tum"));
        let r = navigate_with(&root, &rec, "tum", &out, "level_with_attitude = true\n");
        let e = ape_stats(&root.join("truth.tum"), &out);
        (common::num(&r, &["vo_failures"]), common::num(&e, &["mean"]))
    };
    let (told_failures, told_mean) = fly("told");
    // The same telemetry without its σ columns.
    let text = std::fs::read_to_string(rec.join("telemetry.csv")).unwrap();
    let bare: Vec<String> =
        text.lines().map(|l| l.split(',').take(7).collect::<Vec<_>>().join(",")).collect();
    assert!(text.lines().next().unwrap().ends_with("roll_sigma_deg,pitch_sigma_deg"));
    std::fs::write(rec.join("telemetry.csv"), bare.join("\n")).unwrap();
    let (bare_failures, bare_mean) = fly("bare");
    eprintln!(
        "AHRS σ told: {told_failures} VO failures, mean error {told_mean:.2} m; not told: {bare_failures} failures, mean {bare_mean:.2} m"
    );
    assert!(told_failures <= 20.0, "{told_failures} VO failures with the σ told");
    assert!(
        bare_failures >= 5.0 * told_failures.max(10.0),
        "{bare_failures} without against {told_failures}"
    );
    assert!(told_mean <= 3.0, "mean error {told_mean} m with the σ told (issue 8's fused bound)");
    std::fs::remove_dir_all(&root).ok();
}

/// `--format jsonl`: one JSON object per estimate with everything the navigator returns (issue
/// 39: lat/lon, north/east, velocity, heading, the full covariance, health, resets, the
/// measurement records): 30 lines for 30 frames, times increasing, the whole 11 × 11 state
/// covariance symmetric, its position block the `position_cov` beside it.
#[test]
fn jsonl_estimates_carry_the_whole_covariance() {
    let root = std::env::temp_dir().join(format!("pilotage-run-jsonl-{}", std::process::id()));
    std::fs::remove_dir_all(&root).ok();
    let rec = root.join("rec");
    record(&rec, 30);
    let out = root.join("est.jsonl");
    navigate(&root, &rec, "jsonl", &out);
    let lines: Vec<serde_json::Value> =
        std::fs::read_to_string(&out).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 30);
    let mut last = f64::NEG_INFINITY;
    for e in &lines {
        let t = common::num(e, &["t"]);
        assert!(t > last, "{t} after {last}");
        last = t;
        for k in ["estimate", "estimate_ne", "velocity_ne", "yaw", "yaw_std", "health", "resets", "lost"] {
            assert!(!e[k].is_null(), "{k} missing: {e}");
        }
        let c: Vec<f64> = e["covariance"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        assert_eq!(c.len(), 121);
        for i in 0..11 {
            assert!(c[i * 11 + i] >= 0.0);
            for j in 0..11 {
                assert!((c[i * 11 + j] - c[j * 11 + i]).abs() <= 1e-9 * c[i * 11 + j].abs().max(1e-12));
            }
        }
        let pc = &e["position_cov"];
        assert_eq!(c[0], pc[0][0].as_f64().unwrap());
        assert_eq!(c[1], pc[0][1].as_f64().unwrap());
        assert_eq!(c[12], pc[1][1].as_f64().unwrap());
    }
    std::fs::remove_dir_all(&root).ok();
}

/// GNSS monitoring (issue 39: GNSS is read, never fused): 300 frames of the loop with a GNSS
/// reading every second (the truth plus 1.5 m of noise per axis), then the same recording with
/// the readings dragged north at 2 m/s from t = 15 s, as a spoofer drags a receiver. Honest,
/// every reading agrees with the estimate (measured: 30 checked, d² at most 5.2 under the
/// χ²₂ 99.9% gate of 13.8, largest distance 6.7 m); spoofed, none before 15 s disagrees, the
/// first disagreement comes within 10 s of the spoofing's start (measured 21 s, the reading 12 m
/// off), and every reading dragged 16 m or more (from 23 s; 7 of them) disagrees. The estimates of both runs are the same to the bit: nothing was fused.
#[test]
fn gnss_is_monitored_and_a_spoofed_drift_is_flagged() {
    use pilotage::geo::{Geodetic, LatLon, LocalFrame, Ned};
    let root = std::env::temp_dir().join(format!("pilotage-run-gnss-{}", std::process::id()));
    std::fs::remove_dir_all(&root).ok();
    let rec = root.join("rec");
    record_with(&rec, 300, &["--gnss-every", "1"]);
    let estimates = |out: &Path| -> Vec<(f64, String, Option<f64>)> {
        std::fs::read_to_string(out)
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| {
                let v: Vec<&str> = l.split(',').collect();
                (v[0].parse().unwrap(), v[..19].join(","), v[20].parse().ok())
            })
            .collect()
    };
    let r = navigate(&root, &rec, "csv", &root.join("honest.csv"));
    assert_eq!(common::num(&r, &["gnss_checked"]), 30.0, "{r}");
    assert_eq!(common::num(&r, &["gnss_disagreed"]), 0.0, "{r}");
    let honest = estimates(&root.join("honest.csv"));
    let worst = honest.iter().filter_map(|e| e.2).fold(0.0, f64::max);
    eprintln!(
        "honest: largest d² {worst:.2}, largest distance {} m",
        common::num(&r, &["gnss_max_distance_m"])
    );
    // Spoofed: every reading from 15 s on dragged north by 2 m/s.
    let text = std::fs::read_to_string(rec.join("telemetry.csv")).unwrap();
    let spoofed: Vec<String> = text
        .lines()
        .map(|l| {
            let v: Vec<&str> = l.split(',').collect();
            let (Ok(t), Ok(lat), Ok(lon)) = (v[0].parse::<f64>(), v[5].parse::<f64>(), v[6].parse::<f64>())
            else {
                return l.to_string();
            };
            if t < 15.0 {
                return l.to_string();
            }
            let lf = LocalFrame::new(Geodetic::new(lat.to_radians(), lon.to_radians(), 0.0));
            let p: LatLon = lf.to_geodetic(Ned::new(2.0 * (t - 15.0), 0.0, 0.0)).latlon();
            format!("{},{:.9},{:.9}", v[..5].join(","), p.lat_deg(), p.lon_deg())
        })
        .collect();
    std::fs::write(rec.join("telemetry.csv"), spoofed.join("\n")).unwrap();
    let r = navigate(&root, &rec, "csv", &root.join("spoofed.csv"));
    eprintln!("{r}");
    let first = common::num(&r, &["gnss_first_disagreement_t"]);
    assert!((15.0..25.0).contains(&first), "first disagreement at {first} s");
    let spoofed = estimates(&root.join("spoofed.csv"));
    assert_eq!(spoofed.len(), honest.len());
    let mut far = 0;
    for (h, s) in honest.iter().zip(&spoofed) {
        assert_eq!(h.1, s.1, "GNSS changed the estimate at t = {}", h.0);
        if let Some(d2) = s.2 {
            if h.0 < 15.0 {
                assert!(d2 <= 13.8, "t {}: d² {d2} before the spoofing", h.0);
            } else if h.0 >= 23.0 {
                assert!(d2 > 13.8, "t {}: d² {d2} with the reading 16 m off or more", h.0);
                far += 1;
            }
        }
    }
    assert_eq!(far, 7, "readings from 23 s on");
    std::fs::remove_dir_all(&root).ok();
}

/// Bad input: a missing and a truncated frame file are counted and skipped, the rest
/// navigated; a repeated and an out-of-order frame time, a non-finite telemetry value, an
/// unknown telemetry column, a calibration's bad field and a missing calibration are errors
/// naming the file, line and field; without a GNSS row the start must be given.
#[test]
fn run_names_bad_input() {
    let root = std::env::temp_dir().join(format!("pilotage-run-bad-{}", std::process::id()));
    std::fs::remove_dir_all(&root).ok();
    let rec = root.join("rec");
    record(&rec, 30);
    let run = |dir: &Path, extra: &[&str]| {
        let o = pilotage()
            .args(["run", "--input"])
            .arg(dir)
            .args(["--out", dir.join("est.csv").to_str().unwrap()])
            .args(["--report", dir.join("report.json").to_str().unwrap()])
            .args(extra)
            .output()
            .unwrap();
        (o.status.success(), String::from_utf8_lossy(&o.stderr).into_owned())
    };
    let frames = std::fs::read_to_string(rec.join("frames.csv")).unwrap();
    let telemetry = std::fs::read_to_string(rec.join("telemetry.csv")).unwrap();
    // A missing frame: counted, named, skipped.
    std::fs::remove_file(rec.join("frames/000010.png")).unwrap();
    let (ok, e) = run(&rec, &[]);
    assert!(ok && e.contains("frames/000010.png") && e.contains("line 12"), "{e}");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rec.join("report.json")).unwrap()).unwrap();
    assert_eq!((common::num(&r, &["unreadable"]), common::num(&r, &["estimates"])), (1.0, 29.0), "{r}");
    let csv = std::fs::read_to_string(rec.join("est.csv")).unwrap();
    assert_eq!(csv.lines().count(), 30, "header and 29 estimates");
    // A truncated image: counted, named with the decoder's words, skipped.
    let png = std::fs::read(rec.join("frames/000011.png")).unwrap();
    std::fs::write(rec.join("frames/000011.png"), &png[..png.len() / 2]).unwrap();
    let (ok, e) = run(&rec, &[]);
    assert!(ok && e.contains("frames/000011.png") && e.contains("line 13"), "{e}");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rec.join("report.json")).unwrap()).unwrap();
    assert_eq!((common::num(&r, &["unreadable"]), common::num(&r, &["estimates"])), (2.0, 28.0), "{r}");
    // An out-of-order frame time.
    let mut lines: Vec<String> = frames.lines().map(String::from).collect();
    lines.swap(7, 8);
    std::fs::write(rec.join("frames.csv"), lines.join("\n")).unwrap();
    let (ok, e) = run(&rec, &[]);
    assert!(!ok && e.contains("frames.csv, line 9") && e.contains("is before"), "{e}");
    std::fs::write(rec.join("frames.csv"), &frames).unwrap();
    // A calibration with a bad field.
    let cal = std::fs::read_to_string(rec.join("calibration.yaml")).unwrap();
    std::fs::write(rec.join("bad-cal.yaml"), cal.replace("image_width: 320", "image_width: -320")).unwrap();
    let (ok, e) = run(&rec, &["--calibration", rec.join("bad-cal.yaml").to_str().unwrap()]);
    assert!(!ok && e.contains("bad-cal.yaml") && e.contains("image_width"), "{e}");
    // A repeated frame time.
    let mut lines: Vec<String> = frames.lines().map(String::from).collect();
    let t4 = lines[4].split(',').next().unwrap().to_string();
    lines[5] = format!("{t4},{}", lines[5].split(',').nth(1).unwrap());
    std::fs::write(rec.join("frames.csv"), lines.join("\n")).unwrap();
    let (ok, e) = run(&rec, &[]);
    assert!(!ok && e.contains("frames.csv, line 6") && e.contains("repeats"), "{e}");
    std::fs::write(rec.join("frames.csv"), &frames).unwrap();
    // A non-finite telemetry value, and an unknown column.
    let bad = telemetry.replacen(
        &telemetry.lines().nth(3).unwrap().split(',').nth(4).unwrap().to_string(),
        "inf",
        1,
    );
    std::fs::write(rec.join("telemetry.csv"), bad).unwrap();
    let (ok, e) = run(&rec, &[]);
    assert!(!ok && e.contains("telemetry.csv") && e.contains("not finite"), "{e}");
    std::fs::write(rec.join("telemetry.csv"), telemetry.replacen("height_m", "hieght_m", 1)).unwrap();
    let (ok, e) = run(&rec, &[]);
    assert!(!ok && e.contains("unknown column `hieght_m`"), "{e}");
    // No GNSS row: the start must be given.
    let no_gnss: String = telemetry
        .lines()
        .map(|l| {
            let v: Vec<&str> = l.split(',').collect();
            if v[0] == "t" { l.to_string() } else { format!("{},,", v[..5].join(",")) }
        })
        .collect::<Vec<_>>()
        .join("\n");
    std::fs::write(rec.join("telemetry.csv"), no_gnss).unwrap();
    let (ok, e) = run(&rec, &[]);
    assert!(!ok && e.contains("--start"), "{e}");
    std::fs::write(rec.join("telemetry.csv"), &telemetry).unwrap();
    // No calibration file.
    std::fs::remove_file(rec.join("calibration.yaml")).unwrap();
    let (ok, e) = run(&rec, &[]);
    assert!(!ok && e.contains("calibration"), "{e}");
    std::fs::remove_dir_all(&root).ok();
}

/// `--realtime` with frames 1 ms apart, faster than any navigator here (a frame takes 5 ms or
/// more): the queue of 2 drops the oldest waiting frames and counts them, every frame read is
/// either navigated or counted as dropped, the estimates come out in time order, and the last
/// frame read is navigated (the end of the input flushes the queue).
#[test]
fn realtime_drops_the_oldest_frames_and_counts_them() {
    let root = std::env::temp_dir().join(format!("pilotage-run-rt-{}", std::process::id()));
    std::fs::remove_dir_all(&root).ok();
    let rec = root.join("rec");
    record(&rec, 30);
    let squeeze = |name: &str| {
        let text = std::fs::read_to_string(rec.join(name)).unwrap();
        let out: Vec<String> = text
            .lines()
            .enumerate()
            .map(|(i, l)| {
                if i == 0 {
                    return l.to_string();
                }
                let rest = l.split_once(',').unwrap().1;
                format!("{:.3},{rest}", (i - 1) as f64 * 0.001)
            })
            .collect();
        std::fs::write(rec.join(name), out.join("\n")).unwrap();
    };
    squeeze("frames.csv");
    squeeze("telemetry.csv");
    let (out, report) = (root.join("est.csv"), root.join("report.json"));
    let o = pilotage()
        .args(["run", "--realtime", "--queue", "2", "--input"])
        .arg(&rec)
        .arg("--out")
        .arg(&out)
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    let (read, est, dropped) =
        (common::num(&r, &["frames_read"]), common::num(&r, &["estimates"]), common::num(&r, &["dropped"]));
    eprintln!("{r}");
    assert_eq!(read, 30.0);
    assert!(dropped > 0.0 && est + dropped == read, "{r}");
    let t: Vec<f64> = std::fs::read_to_string(&out)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(t.len() as f64, est);
    assert!(t.windows(2).all(|w| w[1] > w[0]), "{t:?}");
    assert!((t[t.len() - 1] - 0.029).abs() < 1e-9, "the last frame: {t:?}");
    std::fs::remove_dir_all(&root).ok();
}

/// Timing faults (issue 39): 600 frames of the loop recorded with 5% of the frames never
/// arriving, ±5 ms of stamp jitter and a 2 s telemetry gap, navigated by `run`: no panic, an
/// estimate for every frame that arrived, each fault counted in the report (measured 29 gaps of
/// the 32 dropped frames, the others next to one another; jitter up to 9.4 ms between stamps;
/// 20 frames on held telemetry), and every estimate's error inside its own 3σ ellipse (the
/// truth's squared Mahalanobis distance under the reported covariance ≤ 9; measured at most
/// 1.58, mean error 1.35 m, max 2.66 m: the held heading is not fused as a compass reading
/// through the gap).
#[test]
fn timing_faults_are_counted_and_the_error_stays_inside_3_sigma() {
    use pilotage::geo::{Geodetic, LatLon, LocalFrame};
    let root = std::env::temp_dir().join(format!("pilotage-run-faults-{}", std::process::id()));
    std::fs::remove_dir_all(&root).ok();
    let rec = root.join("rec");
    record_with(&rec, 600, &["--drop-frames", "0.05", "--jitter-ms", "5", "--telemetry-gap", "20,2"]);
    let out = root.join("est.csv");
    let r = navigate(&root, &rec, "csv", &out);
    eprintln!("{r}");
    let frames: Vec<(f64, usize)> = std::fs::read_to_string(rec.join("frames.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| {
            let (t, f) = l.split_once(',').unwrap();
            (t.parse().unwrap(), f[7..13].parse().unwrap())
        })
        .collect();
    let arrived = frames.len() as f64;
    assert!((540.0..=590.0).contains(&arrived), "{arrived} frames of 600 arrived");
    assert_eq!(common::num(&r, &["estimates"]), arrived);
    let gaps = common::num(&r, &["timing", "gaps"]);
    assert!(gaps >= 0.8 * (600.0 - arrived) && gaps <= 600.0 - arrived, "{gaps} gaps");
    let jitter = common::num(&r, &["timing", "max_jitter_ms"]);
    assert!((5.0..=10.0).contains(&jitter), "jitter {jitter} ms");
    // The 2 s gap at 10 Hz: about 20 frames read on held telemetry (fewer where frames dropped).
    assert!((15.0..=21.0).contains(&common::num(&r, &["stale_telemetry"])), "{r}");
    let truth: Vec<LatLon> = std::fs::read_to_string(rec.join("groundtruth.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
            LatLon::from_deg(v[1], v[2])
        })
        .collect();
    let lf = LocalFrame::new(Geodetic::new(truth[0].lat, truth[0].lon, 0.0));
    let (mut worst, mut sum, mut max) = (0.0f64, 0.0, 0.0f64);
    let rows: Vec<Vec<f64>> = std::fs::read_to_string(&out)
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').take(12).map(|x| x.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), frames.len());
    for (e, (t, i)) in rows.iter().zip(&frames) {
        assert_eq!(e[0], *t);
        let g = lf.latlon_to_ned(truth[*i]);
        let p = lf.latlon_to_ned(LatLon::from_deg(e[1], e[2]));
        let (dn, de) = (g.n - p.n, g.e - p.e);
        let (a, b, d) = (e[9], e[10], e[11]);
        let d2 = (d * dn * dn - 2.0 * b * dn * de + a * de * de) / (a * d - b * b);
        worst = worst.max(d2);
        sum += dn.hypot(de);
        max = max.max(dn.hypot(de));
    }
    eprintln!("mean error {:.2} m, max {max:.2} m, largest d² {worst:.2}", sum / rows.len() as f64);
    assert!(worst <= 9.0, "an estimate outside its 3σ ellipse: d² {worst}");
    std::fs::remove_dir_all(&root).ok();
}

/// A compass σ in telemetry.csv (`heading_sigma_deg`) is the σ the filter fuses the heading
/// with: over 30 frames (three compass fuses at 1 s) the heading's σ ends lower with readings
/// of σ 0.5° than of σ 10°, and the navigator's 3° (no column) lies between; a σ of 0 is an
/// error naming the field.
#[test]
fn a_compass_sigma_per_sample_reaches_the_filter() {
    let root = std::env::temp_dir().join(format!("pilotage-run-sigma-{}", std::process::id()));
    std::fs::remove_dir_all(&root).ok();
    let rec = root.join("rec");
    record(&rec, 30);
    let telemetry = std::fs::read_to_string(rec.join("telemetry.csv")).unwrap();
    let with_sigma = |sigma: &str| -> String {
        telemetry
            .lines()
            .enumerate()
            .map(|(i, l)| format!("{l},{}\n", if i == 0 { "heading_sigma_deg" } else { sigma }))
            .collect()
    };
    let last_heading_std = |name: &str| -> f64 {
        let out = root.join(format!("{name}.csv"));
        navigate(&root, &rec, "csv", &out);
        let text = std::fs::read_to_string(&out).unwrap();
        text.lines().last().unwrap().split(',').nth(8).unwrap().parse().unwrap()
    };
    let default = last_heading_std("default");
    std::fs::write(rec.join("telemetry.csv"), with_sigma("0.5")).unwrap();
    let sharp = last_heading_std("sharp");
    std::fs::write(rec.join("telemetry.csv"), with_sigma("10")).unwrap();
    let wide = last_heading_std("wide");
    eprintln!("heading σ after 30 frames: {sharp:.3}° (σ 0.5°), {default:.3}° (3°), {wide:.3}° (10°)");
    assert!(sharp < default && default < wide, "{sharp} {default} {wide}");
    std::fs::write(rec.join("telemetry.csv"), with_sigma("0")).unwrap();
    let o = pilotage().args(["run", "--input"]).arg(&rec).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("heading_sigma_deg") && e.contains("line 2"), "{e}");
    std::fs::remove_dir_all(&root).ok();
}

/// `--rerun save FILE`: a recording that rerun itself verifies, holding the camera frames, the
/// estimate and its 2σ ellipse in the local frame and on the map, and its σ over time (as
/// `rerun rrd print` lists them); the estimates are those of a run without it. A mode that does
/// not exist is named.
#[test]
fn run_records_what_it_navigates_for_rerun() {
    let root = std::env::temp_dir().join(format!("pilotage-run-rrd-{}", std::process::id()));
    std::fs::remove_dir_all(&root).ok();
    let rec = root.join("rec");
    record(&rec, 30);
    let plain = root.join("plain.csv");
    navigate(&root, &rec, "csv", &plain);
    let (rrd, out) = (root.join("live.rrd"), root.join("est.csv"));
    let o = pilotage()
        .args(["run", "--input"])
        .arg(&rec)
        .arg("--config")
        .arg(root.join("fixed-latency.toml"))
        .arg("--out")
        .arg(&out)
        .args(["--rerun", "save"])
        .arg(&rrd)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(std::fs::read_to_string(&out).unwrap(), std::fs::read_to_string(&plain).unwrap());
    let listing = common::rrd_listing(&rrd);
    for e in ["/camera/frame", "/world/estimate/ellipse", "/map/estimate/now", "/metrics/sigma_m"] {
        assert!(listing.contains(e), "{e} is not in the recording:\n{listing}");
    }
    let o = pilotage().args(["run", "--input"]).arg(&rec).args(["--rerun", "show"]).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("--rerun show"), "{e}");
    std::fs::remove_dir_all(&root).ok();
}
