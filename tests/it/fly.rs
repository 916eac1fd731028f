//! `pilotage fly` end to end on the default run (issue 8): the 6.3 km Longmont survey with the
//! camera on WorldView-3 and the map fixes on WorldView-2, through the real binary. Checks the
//! accuracy bounds of the issue, the files, evo's agreement on the TUM files it wrote, and that
//! rerun accepts the recording.
#![cfg(all(feature = "vision", feature = "nn", feature = "rerun"))]

use crate::common;
use common::num;

use serde_json::Value;

#[test]
fn the_default_flight_stays_bounded_and_writes_its_files() {
    let _ = common::data();
    let out = std::env::temp_dir().join(format!("pilotage-fly-{}", std::process::id()));
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(["fly", "--json", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: Value = serde_json::from_slice(&o.stdout).unwrap();
    let s = &r["summary"];
    eprintln!("{}", serde_json::to_string_pretty(s).unwrap());

    // The route: at least 3 km (issue 8's default run).
    assert!(num(s, &["distance_m"]) >= 3000.0);
    // Issue 8's bounds for the fused estimate.
    let (mean, max) = (num(s, &["fused", "mean"]), num(s, &["fused", "max"]));
    assert!(mean <= 3.0, "fused mean {mean} m");
    assert!(max <= 10.0, "fused max {max} m");
    let head = num(s, &["heading_error_mean_deg"]);
    assert!(head <= 1.0, "heading error mean {head}°");
    // VO alone (issue 8: drift ≤ 1% of distance), KITTI style: the RPE over 100 m stretches
    // of the true path, which a start heading error (the compass's) does not enter.
    let drift = num(s, &["vo_drift_percent"]);
    assert!(drift <= 1.0, "VO drift {drift}% per 100 m");
    // Issue 46's bounds under the realistic camera: VO failures ≤ 2% of the frames, lost
    // ≤ 1%, fused mean ≤ 2 m and max ≤ 6 m (docs/camera.md).
    let frames = num(s, &["speed", "frames"]);
    assert!(num(s, &["vo_failures"]) <= 0.02 * frames, "{} VO failures", s["vo_failures"]);
    assert!(num(s, &["lost_frames"]) <= 0.01 * frames, "{} lost frames", s["lost_frames"]);
    assert!(mean <= 2.0 && max <= 6.0, "fused mean {mean} m, max {max} m (issue 46)");
    // The error stays inside the report's own 3σ: an honest covariance leaves 0.27% of the
    // frames outside; a flight's frames are correlated, so allow 1% (measured: 0%).
    let outside = num(s, &["beyond_3sigma"]);
    assert!(outside <= 0.01, "{:.2}% of the frames outside 3σ", 100.0 * outside);
    // The report states the camera: the realistic one.
    assert_eq!(r["config"]["photometric"]["shot_noise"].as_f64(), Some(0.059));
    // The filter helps: the fused estimate beats both baselines by a wide margin.
    let fixes_only = num(s, &["fixes_only", "mean"]);
    let vo_only = num(s, &["vo_only", "mean"]);
    assert!(mean * 5.0 < fixes_only, "fused {mean} vs fixes only {fixes_only}");
    assert!(mean * 5.0 < vo_only, "fused {mean} vs VO only {vo_only}");
    // Most fixes that were asked for were fused, and what was fused was good (the cross-date
    // matcher's own p95 is 2.5 m, DATA.md; 3σ of the 2 m fix σ is 6 m).
    let f = &s["fixes"];
    assert!(num(f, &["accepted"]) >= 0.6 * num(f, &["requested"]));
    assert!(num(f, &["fused_error_max"]) <= 6.0);

    // Files.
    for f in
        ["trajectory.csv", "truth.tum", "estimate.tum", "vo_only.tum", "fixes.csv", "report.json", "run.rrd"]
    {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    // trajectory.csv carries the filter's VO scale and the fixes' shared offset: the
    // simulated camera's true scale is 1 (flat ground at the telemetry's height), and the
    // offset's σ is 1.2 m (`[nav.filter] fix_bias_std`). Measured over the whole survey:
    // scale 0.996–1.008, |offset| ≤ 1.0 m; bounds 3% and 5σ.
    let csv = std::fs::read_to_string(out.join("trajectory.csv")).unwrap();
    let mut rows = csv.lines();
    let head: Vec<&str> = rows.next().unwrap().split(',').collect();
    let col = |name: &str| head.iter().position(|h| *h == name).unwrap_or_else(|| panic!("no {name} column"));
    let (cs, cn, ce) = (col("vo_scale"), col("fix_bias_n"), col("fix_bias_e"));
    for row in rows {
        let c: Vec<f64> = row.split(',').map(|v| v.parse().unwrap_or(f64::NAN)).collect();
        assert!((c[cs] - 1.0).abs() <= 0.03, "VO scale {} in {row}", c[cs]);
        assert!(c[cn].hypot(c[ce]) <= 6.0, "fix offset ({}, {}) in {row}", c[cn], c[ce]);
    }
    let png = image::open(out.join("trajectory.png")).unwrap();
    assert_eq!((png.width(), png.height()), (1600, 1000));

    // evo on the files we wrote gives the ATE we report.
    let script = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/peer/evo_stats.py");
    let e = std::process::Command::new(common::venv_bin("python"))
        .arg(script)
        .args(["evo_ape", "tum"])
        .args([out.join("truth.tum"), out.join("estimate.tum")])
        .output()
        .unwrap();
    assert!(e.status.success(), "{}", String::from_utf8_lossy(&e.stderr));
    let evo: Value = serde_json::from_slice(&e.stdout).unwrap();
    let (ours, theirs) = (num(s, &["fused", "ate_rmse"]), num(&evo, &["rmse"]));
    // The TUM files carry 9 decimals (1 nm): the only difference is that rounding.
    assert!((ours - theirs).abs() < 1e-6, "ATE ours {ours}, evo {theirs}");

    let v = std::process::Command::new(common::venv_bin("rerun"))
        .args(["rrd", "verify"])
        .arg(out.join("run.rrd"))
        .output()
        .unwrap();
    assert!(
        v.status.success(),
        "rerun rrd verify: {}{}",
        String::from_utf8_lossy(&v.stdout),
        String::from_utf8_lossy(&v.stderr)
    );
    // What the recording holds, as rerun itself lists it.
    let p = std::process::Command::new(common::venv_bin("rerun"))
        .args(["rrd", "print"])
        .arg(out.join("run.rrd"))
        .output()
        .unwrap();
    let listing = String::from_utf8_lossy(&p.stdout);
    for e in [
        "/camera/frame",
        "/camera/frame/matches",
        "/camera/frame/flow",
        "/fix/reference",
        "/fix/frame",
        "/world/fused/ellipse",
        "/map/truth/path",
        "/metrics/error/fused",
        "/log/fixes",
    ] {
        assert!(listing.contains(e), "{e} is not in run.rrd");
    }
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn a_bad_config_names_the_file_and_field() {
    let dir = std::env::temp_dir().join(format!("pilotage-flycfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("bad.toml");
    let fly = |text: &str| {
        std::fs::write(&cfg, text).unwrap();
        std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
            .args(["fly", "--max-frames", "3", "--out"])
            .arg(dir.join("out"))
            .arg("--config")
            .arg(&cfg)
            .output()
            .unwrap()
    };
    let o = fly("[nav]\nfix_evry = 5.0\n");
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("bad.toml") && err.contains("fix_evry"), "{err}");
    // Values out of range name their field and value: the VO's and the camera's.
    for (text, field, value) in [
        ("[nav.orb]\nstretch_percent = 80.0\n", "orb.stretch_percent", "80"),
        ("[nav.orb]\nfeatures = 2\n", "orb.features", "2"),
        ("[photometric]\ncloud_cover = 1.5\n", "cloud_cover", "1.5"),
        ("[photometric]\nexposure_ms = -2.0\n", "exposure_ms", "-2"),
        ("[photometric]\nnois_std = 1.0\n", "nois_std", "unknown field"),
    ] {
        let o = fly(text);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(field) && err.contains(value), "{text}: {err}");
    }
    // A thread count below one is named too.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(["fly", "--max-frames", "3", "--threads", "0", "--out"])
        .arg(dir.join("out"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("'0' for '--threads") && err.contains("at least 1"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_recorded_flight_flies_like_the_simulated_one() {
    // `pilotage sim` writes a recording; `pilotage fly --dataset` flies it. The same route,
    // seed and frames in-process must give the same result up to the CSV's rounding.
    let data = common::data();
    let dir = std::env::temp_dir().join(format!("pilotage-dataset-{}", std::process::id()));
    let route = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/routes/loop.toml");
    let bin = env!("CARGO_BIN_EXE_pilotage");
    let o = std::process::Command::new(bin)
        .args(["sim", "--max-frames", "300", "--seed", "3", "--map"])
        .arg(data.join("tiles/wv3"))
        .arg("--route")
        .arg(&route)
        .arg("--out")
        .arg(&dir)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // A fixed fix latency: a measured one differs from run to run (the two flights must match).
    let fixed = dir.join("fixed-latency.toml");
    std::fs::write(&fixed, "[nav]\nfix_latency = \"fixed\"\nfix_latency_s = 0.05\n").unwrap();
    let o = std::process::Command::new(bin)
        .args(["fly", "--json", "--dataset"])
        .arg(&dir)
        .arg("--config")
        .arg(&fixed)
        .arg("--out")
        .arg(dir.join("fly"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let recorded: Value = serde_json::from_slice(&o.stdout).unwrap();
    let o = std::process::Command::new(bin)
        .args(["fly", "--json", "--max-frames", "300", "--route"])
        .arg(&route)
        .arg("--out")
        .arg(dir.join("fly-sim"))
        .arg("--config")
        .arg({
            let c = dir.join("seed3.toml");
            std::fs::write(&c, "seed = 3\n[nav]\nfix_latency = \"fixed\"\nfix_latency_s = 0.05\n").unwrap();
            c
        })
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let simulated: Value = serde_json::from_slice(&o.stdout).unwrap();
    let (a, b) = (&recorded["summary"], &simulated["summary"]);
    eprintln!("recorded {}, simulated {}", a["fused"], b["fused"]);
    assert_eq!(num(a, &["speed", "frames"]), 300.0);
    for k in ["mean", "max", "final_m"] {
        let (x, y) = (num(a, &["fused", k]), num(b, &["fused", k]));
        // Only the rounding of sensors.csv differs (measured 2e-4 m).
        assert!((x - y).abs() < 0.01, "fused {k}: recorded {x}, simulated {y}");
    }
    // A broken recording names the file.
    std::fs::remove_file(dir.join("frames/000010.png")).unwrap();
    let o = std::process::Command::new(bin)
        .args(["fly", "--dataset"])
        .arg(&dir)
        .arg("--out")
        .arg(dir.join("x"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("000010.png"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn pilotage_config_prints_a_file_that_fly_accepts() {
    let dir = std::env::temp_dir().join(format!("pilotage-config-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bin = env!("CARGO_BIN_EXE_pilotage");
    let o = std::process::Command::new(bin).arg("config").output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout).into_owned();
    for key in
        ["[nav]", "[nav.filter]", "body_frame_velocity = true", "[nav.ncc]", "[photometric]", "seed = 1"]
    {
        assert!(text.contains(key), "{key} missing from:\n{text}");
    }
    // Round trip: the printed defaults, edited, are read back by `config --config`.
    let f = dir.join("c.toml");
    std::fs::write(&f, text.replace("fix_every = 5.0", "fix_every = 2.5")).unwrap();
    let o = std::process::Command::new(bin).args(["config", "--config"]).arg(&f).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("fix_every = 2.5"));
    // Every shipped config reads: the middle-effects camera sets its fields over the realistic
    // camera's (its shot noise kept).
    let mid =
        std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/configs/middle-effects.toml");
    let o = std::process::Command::new(bin).args(["config", "--config"]).arg(&mid).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let t = String::from_utf8_lossy(&o.stdout).into_owned();
    for key in ["noise_std = 4.0", "shot_noise = 0.059", "cloud_shadows = 3", "blur_px = 1.5"] {
        assert!(t.contains(key), "{key} missing from:\n{t}");
    }
    // A partial [nav.filter] keeps the navigator's other filter settings.
    std::fs::write(&f, "[nav.filter]\naccel_noise = 1.5\n").unwrap();
    let o = std::process::Command::new(bin).args(["config", "--config"]).arg(&f).output().unwrap();
    let t = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        t.contains("accel_noise = 1.5")
            && t.contains("body_frame_velocity = true")
            && t.contains("yaw_noise = 0.1"),
        "{t}"
    );
    // An unknown filter field is an error naming it and the file.
    std::fs::write(&f, "[nav.filter]\naccel_nois = 1.5\n").unwrap();
    let o = std::process::Command::new(bin).args(["config", "--config"]).arg(&f).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success() && e.contains("accel_nois") && e.contains("c.toml"), "{e}");
    // A bad value is an error naming the file, the field and the value.
    std::fs::write(&f, "[nav]\nlost_fix_every = -1\n").unwrap();
    let o = std::process::Command::new(bin).args(["config", "--config"]).arg(&f).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success() && e.contains("nav.lost_fix_every = -1") && e.contains("c.toml"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `pilotage fly --vo hybrid` (issue 5's hybrid in the navigator) over the first 1500 frames
/// of the survey, beside the default features on the same frames: it keeps the odometry alive
/// where ORB fails over the fields (measured 7 VO failures against 133, 1 lost-track frame
/// against 112) at the same fused accuracy (2.00 m against 1.92 m ATE).
#[test]
fn hybrid_odometry_flies_where_features_fail() {
    let bin = env!("CARGO_BIN_EXE_pilotage");
    let dir = std::env::temp_dir().join(format!("pilotage-fly-hybrid-{}", std::process::id()));
    let run = |vo: &str| -> Value {
        let o = std::process::Command::new(bin)
            .args(["fly", "--json", "--max-frames", "1500", "--vo", vo, "--out"])
            .arg(dir.join(vo))
            .output()
            .unwrap();
        assert!(o.status.success(), "{vo}: {}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice(&o.stdout).unwrap()
    };
    let (f, h) = (run("features"), run("hybrid"));
    assert_eq!(h["odometry"], "hybrid");
    let (fs, hs) = (&f["summary"], &h["summary"]);
    let (f_fail, h_fail) = (num(fs, &["vo_failures"]), num(hs, &["vo_failures"]));
    let (f_lost, h_lost) = (num(fs, &["lost_frames"]), num(hs, &["lost_frames"]));
    let (f_ate, h_ate) = (num(fs, &["fused", "ate_rmse"]), num(hs, &["fused", "ate_rmse"]));
    eprintln!(
        "VO failures {f_fail} → {h_fail}, lost frames {f_lost} → {h_lost}, fused ATE {f_ate:.2} → {h_ate:.2} m"
    );
    // The hybrid answers where features fail: at most a quarter of their failures remain.
    assert!(h_fail <= 0.25 * f_fail, "VO failures {h_fail} (features {f_fail})");
    assert!(h_lost <= 0.25 * f_lost.max(4.0), "lost-track frames {h_lost} (features {f_lost})");
    // And it does not cost accuracy: fused ATE within 20% (or 0.5 m) of the features'.
    assert!(h_ate <= (1.2 * f_ate).max(f_ate + 0.5), "fused ATE {h_ate} m (features {f_ate} m)");
    std::fs::remove_dir_all(&dir).ok();
}

/// Retrieval fixes (issue 6's source) in the navigator, on the 145 m survey (the height where a
/// frame holds the descriptor's 112 m view disc): the index searched within the filter's
/// uncertainty, widened when track is lost, each answer fused at its frame's time after its
/// measured latency. Measured over the whole survey (release, whitened index): fused mean
/// 1.42 m, max 4.06 m; 109 of 145 requests fused, none rejected by the filter's gate, fused
/// fixes' error max 2.8 m, their mean NIS 0.37. The first 2 500 frames here (both VO outages
/// of the survey).
#[test]
fn retrieval_fixes_fly_the_145m_survey() {
    let bin = env!("CARGO_BIN_EXE_pilotage");
    let dir = std::env::temp_dir().join(format!("pilotage-fly-retrieval-{}", std::process::id()));
    let route = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/routes/survey_145m.toml");
    let o = std::process::Command::new(bin)
        .args(["fly", "--json", "--fixes", "retrieval", "--max-frames", "2500", "--route"])
        .arg(&route)
        .arg("--out")
        .arg(&dir)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: Value = serde_json::from_slice(&o.stdout).unwrap();
    let s = &r["summary"];
    eprintln!("{}", serde_json::to_string_pretty(s).unwrap());
    // Issue 8's fused bounds hold with retrieval as the only fix source.
    let (mean, max) = (num(s, &["fused", "mean"]), num(s, &["fused", "max"]));
    assert!(mean <= 3.0 && max <= 10.0, "fused mean {mean} m, max {max} m");
    assert!(mean * 5.0 < num(s, &["vo_only", "mean"]));
    // What was fused was right: issue 6's wrong-fix bound is 20 m; the verified fixes' p95 is
    // 3.15 m on its test queries.
    let f = &s["fixes"];
    assert!(num(f, &["fused_error_max"]) <= 6.0, "{f}");
    assert!(num(f, &["accepted"]) >= 0.4 * num(f, &["requested"]), "{f}");
    assert!(num(f, &["rejected"]) <= 1.0, "{f}");
    // fixes.csv: every row is a retrieval request; fused ones arrived after their latency.
    let csv = std::fs::read_to_string(dir.join("fixes.csv")).unwrap();
    let mut fused = 0;
    for line in csv.lines().skip(1) {
        let c: Vec<&str> = line.split(',').collect();
        assert_eq!(c[1], "retrieval", "{line}");
        let (t, latency): (f64, f64) = (c[0].parse().unwrap(), c[11].parse().unwrap());
        assert!(latency > 0.0, "{line}");
        if let Ok(at) = c[12].parse::<f64>() {
            assert!(at >= t + latency - 1e-3, "{line}");
            fused += 1;
        }
    }
    assert!(fused as f64 >= num(f, &["accepted"]), "{fused} rows fused");
    // The recording shows the retrieved candidates.
    let p = std::process::Command::new(common::venv_bin("rerun"))
        .args(["rrd", "print"])
        .arg(dir.join("run.rrd"))
        .output()
        .unwrap();
    let listing = String::from_utf8_lossy(&p.stdout);
    for e in ["/map/candidates", "/world/candidates", "/log/fixes"] {
        assert!(listing.contains(e), "{e} is not in run.rrd");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// The perfect camera (fixtures/configs/perfect-camera.toml) over the whole survey: the config
/// turns every effect of the default camera off, and the flight holds issue 46's bounds for the
/// fused estimate, which are the whole flight's (mean ≤ 2 m, max ≤ 6 m; docs/camera.md: 1.39 and
/// 4.10 m; over the first 1500 frames alone, start included, the mean is 1.95–2.05 m).
#[test]
fn the_perfect_camera_config_turns_every_effect_off() {
    let v = fly_with_config("perfect-camera.toml");
    let p: pilotage::sim::Photometric = serde_json::from_value(v["config"]["photometric"].clone()).unwrap();
    assert!(p.is_perfect(), "{p:?}");
    let s = &v["summary"];
    assert_eq!(num(s, &["speed", "frames"]), 5122.0);
    let (mean, max) = (num(s, &["fused", "mean"]), num(s, &["fused", "max"]));
    assert!(mean <= 2.0 && max <= 6.0, "fused mean {mean} m, max {max} m");
}

/// Every camera effect at its middle value (fixtures/configs/middle-effects.toml, issue 46): no
/// divergence, and the error inside the report's 3σ. VO fails on 31% of the frames over the
/// texture-poor fields and the navigator is lost on 11%, where it asks for a map fix on every
/// frame; the filter models what those fixes share (the offset `pilotage eval ncc` fits,
/// docs/results.md). Measured on a quiet machine: fused mean 1.89 m, max 9.35 m, 1.46% of the
/// frames outside 3σ (6.17% with the fixes taken as independent; 0.27% for an honest
/// covariance). Bounds: mean ≤ 3 m and max ≤ 15 m (issue 8's default-flight bounds, with room for
/// a wrong peak), at most 15% of the frames lost, at most 3% outside 3σ (the answers reach the
/// filter after the time they took, which the suite's load changes).
#[test]
fn every_effect_at_its_middle_value_stays_inside_its_3sigma() {
    let v = fly_with_config("middle-effects.toml");
    let s = &v["summary"];
    eprintln!("{}", serde_json::to_string_pretty(s).unwrap());
    let frames = num(s, &["speed", "frames"]);
    let (mean, max) = (num(s, &["fused", "mean"]), num(s, &["fused", "max"]));
    assert!(mean <= 3.0 && max <= 15.0, "fused mean {mean} m, max {max} m");
    assert!(num(s, &["lost_frames"]) <= 0.15 * frames, "{} lost frames", s["lost_frames"]);
    let outside = num(s, &["beyond_3sigma"]);
    assert!(outside <= 0.03, "{:.2}% of the frames outside 3σ", 100.0 * outside);
}

/// `pilotage fly --json --config fixtures/configs/NAME` through the real binary, its report
/// read; a failing run fails the test with its stderr.
fn fly_with_config(name: &str) -> Value {
    let dir = std::env::temp_dir().join(format!("pilotage-fly-{name}-{}", std::process::id()));
    let cfg = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/configs").join(name);
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(["fly", "--json", "--config"])
        .arg(&cfg)
        .arg("--out")
        .arg(&dir)
        .env("PILOTAGE_DATA", common::data())
        .output()
        .unwrap();
    std::fs::remove_dir_all(&dir).ok();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}
