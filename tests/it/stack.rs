//! The heavy stack links and runs: libtorch through tch (without LD_LIBRARY_PATH), rerun
//! recordings that the real `rerun` CLI accepts, and the CLI's honesty about unfinished commands.

use crate::common;

#[cfg(feature = "nn")]
#[test]
fn libtorch_runs_a_convolution() {
    use tch::{Kind, Tensor};
    // A horizontal ramp 0,1,2,... convolved with the Sobel x kernel gives 8 everywhere inside
    // (central difference 2 × weights 1+2+1).
    let ramp = Tensor::arange(8, (Kind::Float, tch::Device::Cpu)).repeat([8, 1]).view([1, 1, 8, 8]);
    let k = Tensor::from_slice(&[-1.0f32, 0.0, 1.0, -2.0, 0.0, 2.0, -1.0, 0.0, 1.0]).view([1, 1, 3, 3]);
    let out = ramp.conv2d(&k, None::<Tensor>, [1, 1], [0, 0], [1, 1], 1);
    assert_eq!(out.size(), vec![1, 1, 6, 6]);
    let min = out.min().double_value(&[]);
    let max = out.max().double_value(&[]);
    assert_eq!((min, max), (8.0, 8.0));
}

#[cfg(all(feature = "rerun", feature = "vision"))]
#[test]
fn locate_writes_a_recording_that_rerun_verifies() {
    let out = std::env::temp_dir().join(format!("pilotage-test-locate-{}", std::process::id()));
    let data = common::data();
    let st = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(["locate", "--out"])
        .arg(&out)
        .env("PILOTAGE_DATA", &data)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&st.stdout);
    assert!(st.status.success(), "locate failed: {stdout}\n{}", String::from_utf8_lossy(&st.stderr));
    // The printed error is a real number below the cross-date bound of tests/it/locate.rs.
    let line = stdout.lines().find(|l| l.starts_with("error")).expect("an error line");
    let err_m: f64 = line.split_whitespace().nth(1).unwrap().parse().unwrap();
    assert!(err_m < 5.0, "{line}");
    common::rrd_listing(&out.join("locate.rrd"));
    for f in ["frame.png", "reference.png"] {
        let img = image::open(out.join(f)).unwrap();
        assert!(img.width() >= 320);
    }
    std::fs::remove_dir_all(&out).ok();
}

#[cfg(all(feature = "vision", feature = "nn", feature = "rerun"))]
#[test]
fn bench_times_each_stage_and_writes_nothing() {
    let _ = common::data();
    let dir = std::env::temp_dir().join(format!("pilotage-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // Run from another folder: the default route is named (the binary finds its shipped files
    // in a checkout only when run from it, tests/it/install.rs).
    let route = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/routes/survey.toml");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(["bench", "--json", "--max-frames", "200", "--route"])
        .arg(&route)
        .current_dir(&dir)
        .env("PILOTAGE_DATA", common::data())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let b: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(b["frames"], 200);
    let stages: Vec<&str> =
        b["stages"].as_array().unwrap().iter().map(|s| s["stage"].as_str().unwrap()).collect();
    assert_eq!(stages, ["VO", "filter", "fix request", "navigator step"]);
    for s in b["stages"].as_array().unwrap() {
        let (mean, max) = (s["mean_ms"].as_f64().unwrap(), s["max_ms"].as_f64().unwrap());
        assert!(mean > 0.0 && mean <= max, "{s}");
    }
    // 200 frames at 10 Hz: 19.9 s of flight; fixes every 5 s at least.
    assert!((b["duration_s"].as_f64().unwrap() - 19.9).abs() < 0.2);
    assert!(b["stages"][2]["calls"].as_u64().unwrap() >= 3);
    assert!(b["navigator_real_time_factor"].as_f64().unwrap() >= b["real_time_factor"].as_f64().unwrap());
    // Nothing written: no out/ folder where it ran.
    assert!(!dir.join("out").exists());
    let e = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(["bench", "--out", "x"])
        .output()
        .unwrap();
    assert!(!e.status.success() && String::from_utf8_lossy(&e.stderr).contains("--out"));
    std::fs::remove_dir_all(&dir).ok();
}
