//! Direct regression fixes (issue 7). The loss and calibration arithmetic against closed forms is
//! unit-tested beside it (`cargo test --lib`); here: the model files (shared frozen backbone, its
//! fingerprint, foreign files), the fix source's typed errors, and the shipped model on test
//! views of the date it was never trained on.
#![cfg(feature = "nn")]
#![allow(clippy::needless_range_loop)]

use crate::common;
use common::{eval_json, num};

use pilotage::fix::FixError;
use pilotage::fix::regression::{Regression, RegressionFixConfig, RegressionRejection, major_sigma};
use pilotage::map::GeoBounds;
use pilotage::nn::regression::{Calibration, NOMINAL_COVERAGE, Prediction, RegressionNet, Roi};
use rand::SeedableRng;
use std::path::{Path, PathBuf};
use tch::Tensor;

/// The shipped models' folder. Every test that reads a model comes through here, and so sets
/// libtorch to one thread: the tests run two at a time on the 2-core machines, and two threads
/// each beside another test's work halve the speed (docs/benchmarks.md).
fn models() -> PathBuf {
    tch::set_num_threads(1);
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/models")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pilotage-regression-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The shipped head's 500 test views (the camera date's test squares, seed 11, the photometric
/// mix: `eval regress`'s default set) and their discs' cosines in every look the card reads,
/// described once per test process: the tests of the looks and of the refinement read them
/// under other configs (`RegressionNet::predict_cosines`), the first 200 views where their
/// figures were measured on those (the first 200 of the 500 are the set of 200 of that seed).
struct Shipped {
    set: pilotage::nn::regression::ViewSet,
    cos: pilotage::nn::regression::DiscCosines,
}

fn shipped() -> std::sync::MutexGuard<'static, Shipped> {
    use pilotage::eval::regress::{RegressEvalConfig, test_set};
    static CELL: std::sync::OnceLock<std::sync::Mutex<Shipped>> = std::sync::OnceLock::new();
    CELL.get_or_init(|| {
        let (net, card) =
            RegressionNet::load(&models().join("regression.safetensors"), tch::Device::Cpu).unwrap();
        let set = test_set(&common::wv3(), &card, &RegressEvalConfig::default()).unwrap();
        assert_eq!(set.views.len(), 500);
        let cos = net.disc_cosines(set.discs.as_ref().unwrap()).unwrap();
        std::sync::Mutex::new(Shipped { set, cos })
    })
    .lock()
    .unwrap_or_else(|e| e.into_inner())
}

/// The shipped head and its card.
fn shipped_net() -> (RegressionNet, pilotage::nn::regression::RegressionCard) {
    RegressionNet::load(&models().join("regression.safetensors"), tch::Device::Cpu).unwrap()
}

/// The whitening learnt from matching pairs (`whiten::fit_matched`, the shipped heads'): on
/// synthetic places seen two ways, where the second view adds a large
/// nuisance along two known directions, it equals numpy's eigen-decomposition of the same
/// second moment of the differences, it quiets those two directions against the others (the
/// PCA whitening of the views does the opposite: it has no way to tell nuisance from place),
/// and bad rows are typed errors.
#[test]
fn the_matched_whitening_agrees_with_numpy_and_quiets_the_nuisance() {
    use pilotage::whiten::{WhitenError, fit, fit_matched};
    use rand::Rng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
    let (n, d, s) = (600usize, 16usize, 0.04);
    let (mut q, mut r) = (Vec::new(), Vec::new());
    for _ in 0..n {
        let place: Vec<f32> = (0..d).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let (a, b) = (rng.random_range(-1.0f32..1.0), rng.random_range(-1.0f32..1.0));
        for k in 0..d {
            let nuisance = if k == 0 {
                2.0 * a
            } else if k == 1 {
                2.0 * b
            } else {
                0.0
            };
            q.push(place[k] + nuisance + rng.random_range(-0.05f32..0.05));
            r.push(place[k] + rng.random_range(-0.05f32..0.05));
        }
    }
    let w = fit_matched(&q, &r, &r, d, s).unwrap();
    let dir = tmp("matched");
    let file = |name: &str, x: &[f32]| {
        let p = dir.join(name);
        std::fs::write(&p, x.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>()).unwrap();
        p
    };
    let (qf, rf) = (file("q.f32", &q), file("r.f32", &r));
    let script = r#"
import sys, numpy as np
d = int(sys.argv[3]); s = float(sys.argv[4])
q = np.fromfile(sys.argv[1], dtype="<f4").reshape(-1, d).astype(np.float64)
r = np.fromfile(sys.argv[2], dtype="<f4").reshape(-1, d).astype(np.float64)
x = (q.astype(np.float32) - r.astype(np.float32)).astype(np.float64)
lam, v = np.linalg.eigh(x.T @ x / len(x))
lam = np.maximum(lam, 0)
w = v @ np.diag((lam + s * lam.mean()) ** -0.5) @ v.T
print(" ".join("%.17g" % v for v in np.concatenate([r.mean(0), w.ravel()])))
"#;
    let (ds, ss) = (d.to_string(), s.to_string());
    let theirs = common::python_numbers(script, &[qf.as_os_str(), rf.as_os_str(), ds.as_ref(), ss.as_ref()]);
    assert_eq!(theirs.len(), d * (d + 1));
    let ours: Vec<f64> = w.mean.iter().chain(&w.matrix).map(|x| *x as f64).collect();
    let worst = ours.iter().zip(&theirs).map(|(a, b)| (a - b).abs() / (1.0 + b.abs())).fold(0.0, f64::max);
    assert!(worst < 1e-4, "the matched whitening differs from numpy's by {worst:.2e} (relative)");
    // Gain of a unit step along axis k through the matrix.
    let gain = |m: &[f32], k: usize| (0..d).map(|i| (m[i * d + k] as f64).powi(2)).sum::<f64>().sqrt();
    let nuisance = gain(&w.matrix, 0).max(gain(&w.matrix, 1));
    let place = (2..d).map(|k| gain(&w.matrix, k)).fold(f64::INFINITY, f64::min);
    // The nuisance's differences have a standard deviation of 2/√3 ≈ 1.15 against the noise's
    // 0.04: whitened, a step along them counts for under a tenth of one along a place axis
    // (measured 0.86 against 10.7: 0.08, which the arithmetic of the shrinkage gives too).
    eprintln!("nuisance gain {nuisance:.3}, place gain {place:.3}");
    assert!(nuisance < 0.1 * place, "nuisance gain {nuisance:.3}, place gain {place:.3}");
    // The PCA whitening of the camera views amplifies the place axes relative to the nuisance
    // far less (it sees the two as one spread: measured ratio 0.49, √(1/5) = 0.45 in theory).
    let pca = fit(&q, d, s).unwrap();
    let pca_ratio = gain(&pca.matrix, 0) / (2..d).map(|k| gain(&pca.matrix, k)).fold(f64::INFINITY, f64::min);
    eprintln!("PCA gain ratio {pca_ratio:.3}");
    assert!(pca_ratio > 0.3, "PCA gain ratio {pca_ratio:.3}");
    // Typed errors: too few pairs, mismatched rows, a NaN, no shrinkage.
    assert_eq!(
        fit_matched(&q[..d * d], &r[..d * d], &r, d, s),
        Err(WhitenError::TooFewRows { rows: d, dim: d })
    );
    assert_eq!(fit_matched(&q, &r[..r.len() - d], &r, d, s), Err(WhitenError::BadRows));
    let mut nan = q.clone();
    nan[5] = f32::NAN;
    assert_eq!(fit_matched(&nan, &r, &r, d, s), Err(WhitenError::BadRows));
    assert_eq!(fit_matched(&q, &r, &r, d, 0.0), Err(WhitenError::Shrinkage));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn roi_coordinates_and_ellipse_axes() {
    let wv2 = common::wv2();
    let roi = Roi::new(pilotage::map::MapSource::bounds(&wv2));
    // The Longmont tiles span about a kilometre each way (DATA.md: E 487548–488548,
    // N 4442552–4443554 in UTM; the XYZ tiles' rectangle reaches a little beyond).
    assert!((950.0..1300.0).contains(&roi.width_m) && (950.0..1300.0).contains(&roi.height_m), "{roi:?}");
    let c = roi.denormalise(0.25, 0.75);
    let (x, y) = roi.normalise(c);
    assert!((x - 0.25).abs() < 1e-12 && (y - 0.75).abs() < 1e-12);
    // σ and ρ in normalised units → metres: the major axis of [[4, 1.5], [1.5, 1]] m² is
    // √(2.5 + √(2.25 + 2.25)) m.
    let c = nalgebra::Matrix2::new(4.0, 1.5, 1.5, 1.0);
    assert!((major_sigma(&c) - (2.5f64 + 4.5f64.sqrt()).sqrt()).abs() < 1e-12);
    let p = Prediction { x: 0.5, y: 0.5, sigma_x: 0.01, sigma_y: 0.02, rho: 0.5, familiarity: 0.75 };
    // A temperature of 2 (exponent 1; the familiarity at the reference adds nothing).
    let cal = Calibration { temperature: 2.0, familiarity_gain: 5.0, ..Calibration::IDENTITY };
    let m = p.covariance_ne(&roi, &cal);
    let (sn, se) = (0.02 * roi.height_m * 2.0, 0.01 * roi.width_m * 2.0);
    assert!((m[(0, 0)] - sn * sn).abs() < 1e-9 && (m[(1, 1)] - se * se).abs() < 1e-9);
    assert!((m[(0, 1)] - 0.5 * sn * se).abs() < 1e-9);
    // A ROI read from a file must be one its bounds make: each bad field is named.
    assert_eq!(roi.check(), Ok(()));
    let b = roi.bounds;
    for (bad, field) in [
        (Roi { bounds: GeoBounds { north: b.south, ..b }, ..roi }, "roi.bounds"),
        (Roi { bounds: GeoBounds { west: f64::NAN, ..b }, ..roi }, "roi.bounds.west = NaN"),
        (Roi { bounds: GeoBounds { north: 2.0, ..b }, ..roi }, "roi.bounds.north = 2"),
        (Roi { width_m: 2.0 * roi.width_m, ..roi }, "roi.width_m"),
        (Roi { height_m: f64::INFINITY, ..roi }, "roi.height_m = inf"),
    ] {
        let e = bad.check().expect_err("accepted");
        assert!(e.contains(field), "{e}");
    }
}

/// The shipped model is a head over the retrieval model's frozen backbone: it names that file
/// and its fingerprint, and a changed backbone is refused, naming both.
#[test]
fn a_head_refuses_a_backbone_it_was_not_trained_on() {
    let (net, card) =
        RegressionNet::load(&models().join("regression.safetensors"), tch::Device::Cpu).unwrap();
    let b = card.backbone.clone().expect("the shipped head shares the retrieval backbone");
    assert_eq!(b.file, "retrieval.safetensors");
    assert!(card.calibration.is_some_and(|c| c.temperature > 0.0));
    drop(net);
    let dir = tmp("backbone");
    for f in ["regression.safetensors", "regression.json", "retrieval.json"] {
        std::fs::copy(models().join(f), dir.join(f)).unwrap();
    }
    let mut bytes = std::fs::read(models().join("retrieval.safetensors")).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x55;
    std::fs::write(dir.join("retrieval.safetensors"), &bytes).unwrap();
    let e =
        RegressionNet::load(&dir.join("regression.safetensors"), tch::Device::Cpu).err().unwrap().to_string();
    assert!(
        e.contains("regression.json") && e.contains("retrieval.safetensors") && e.contains("changed"),
        "{e}"
    );
    // Without the backbone file at all.
    std::fs::remove_file(dir.join("retrieval.safetensors")).unwrap();
    let e =
        RegressionNet::load(&dir.join("regression.safetensors"), tch::Device::Cpu).err().unwrap().to_string();
    assert!(e.contains("retrieval.safetensors"), "{e}");
    // Another kind of model under the regression name.
    let e = RegressionNet::load(&models().join("retrieval.safetensors"), tch::Device::Cpu)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("not a position regressor"), "{e}");
    // A card whose ROI its bounds do not make (here a width twice theirs) is refused by name,
    // before its weights are read.
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("regression.json")).unwrap()).unwrap();
    let w = v["roi"]["width_m"].as_f64().unwrap();
    v["roi"]["width_m"] = (2.0 * w).into();
    std::fs::write(dir.join("regression.json"), v.to_string()).unwrap();
    let e =
        RegressionNet::load(&dir.join("regression.safetensors"), tch::Device::Cpu).err().unwrap().to_string();
    assert!(e.contains("regression.json") && e.contains("roi.width_m"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_fix_source_gives_typed_errors_for_bad_frames() {
    let r =
        Regression::load(&models().join("regression.safetensors"), RegressionFixConfig::default()).unwrap();
    // Too few bytes for the size.
    let e = r.locate(&[0u8; 100], 320, 240, 0.55, 0.0).err().unwrap();
    assert!(matches!(e, FixError::BadFrame { width: 320, height: 240, len: 100 }), "{e}");
    let frame = vec![128u8; 320 * 240];
    // A NaN altimeter and a footprint smaller than the view disc (120 m AGL: 0.43 m/px).
    for (mpp, want) in [(f64::NAN, "finite"), (0.43, "112 m view disc")] {
        let e = r.locate(&frame, 320, 240, mpp, 0.0).err().unwrap().to_string();
        assert!(e.contains(want), "{e}");
    }
    // A flat frame is not a place: the network answers, and the fix source says what it
    // thinks of it (a fix with its covariance, or a typed rejection), never a panic.
    let o = r.locate(&frame, 320, 240, 0.55, 0.3).unwrap();
    match o.result {
        Ok(f) => assert!(f.sigma_major_m.is_finite() && f.sigma_major_m <= 60.0),
        Err(RegressionRejection::TooUncertain { sigma_m, max_m }) => assert!(sigma_m > max_m),
        Err(RegressionRejection::OutsideArea { .. }) => {}
    }
    // Bad settings name their field.
    let e = Regression::load(
        &models().join("regression.safetensors"),
        RegressionFixConfig { max_sigma_m: -1.0, ..Default::default() },
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("max_sigma_m"), "{e}");
    // The card's deployed stage multiplies the calibrated σ; `deployed_scale = false` keeps the
    // validation camera's σ, and an uncalibrated source uses neither.
    let s = r.card().deployed.expect("the shipped card has a deployed stage").scale;
    assert!((0.3..1.5).contains(&s) && r.sigma_scale() == s, "{s}");
    let plain = Regression::load(
        &models().join("regression.safetensors"),
        RegressionFixConfig { deployed_scale: false, ..Default::default() },
    )
    .unwrap();
    assert_eq!(plain.sigma_scale(), 1.0);
    let p = o.prediction;
    let (a, b) = (r.covariance(&p), plain.covariance(&p));
    assert!(((a[(0, 0)] / b[(0, 0)]) - s * s).abs() < 1e-9 && ((a[(1, 0)] / b[(1, 0)]) - s * s).abs() < 1e-9);
    let raw = Regression::load(
        &models().join("regression.safetensors"),
        RegressionFixConfig { calibrated: false, ..Default::default() },
    )
    .unwrap();
    assert_eq!(raw.sigma_scale(), 1.0);
}

fn path_str(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A card holding a quantile map that is not increasing is refused at load, naming the field.
#[test]
fn a_card_whose_quantile_map_is_not_increasing_is_refused() {
    let dir = tmp("radial");
    for f in ["regression.safetensors", "retrieval.safetensors", "retrieval.json"] {
        std::fs::copy(models().join(f), dir.join(f)).unwrap();
    }
    let mut card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(models().join("regression.json")).unwrap()).unwrap();
    card["calibration"]["radial"]["radius"][3] = serde_json::json!(-1.0);
    std::fs::write(dir.join("regression.json"), card.to_string()).unwrap();
    let e = RegressionNet::load(&dir.join("regression.safetensors"), tch::Device::Cpu).err().expect("loaded");
    assert!(e.to_string().contains("calibration.radial") && e.to_string().contains("radius[3]"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// A card whose training record cannot be read (its split, camera and seeds) is an error when
/// its views are rebuilt, naming the model and the field, never a default split.
#[test]
fn a_card_without_a_readable_training_record_is_refused() {
    let dir = tmp("training");
    for f in ["regression.safetensors", "retrieval.safetensors", "retrieval.json"] {
        std::fs::copy(models().join(f), dir.join(f)).unwrap();
    }
    let mut card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(models().join("regression.json")).unwrap()).unwrap();
    card["training"] = serde_json::json!({ "epoch": "many" });
    std::fs::write(dir.join("regression.json"), card.to_string()).unwrap();
    let model = dir.join("regression.safetensors");
    let (_, c) = RegressionNet::load(&model, tch::Device::Cpu).unwrap();
    let e = c.training_state().expect_err("read").to_string();
    assert!(e.contains("training"), "{e}");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(["eval", "regress", "--no-compare", "--views", "10", "--model"])
        .arg(&model)
        .env("PILOTAGE_DATA", common::data())
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("training") && e.contains("regression.json"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The shipped models on the 500 test views of the camera date (test squares of the held-out
/// east, seed 11), through `pilotage eval regress`: the loss comparison, the calibration, the
/// fix source and the figures docs/regression.md reports, each bound from its measurement.
#[test]
fn the_shipped_model_on_the_other_date() {
    let png = tmp("eval").join("reliability.png");
    let r = eval_json(&["--views", "500", "--seed", "11", "--png", path_str(&png)]);
    assert!(png.is_file(), "no reliability plot");
    let models = r["models"].as_array().unwrap();
    let names: Vec<&str> = models.iter().map(|m| m["model"].as_str().unwrap()).collect();
    assert_eq!(names, ["regression", "regression-mse", "regression-euclidean"]);
    let m = &models[0];
    eprintln!("{}", serde_json::to_string_pretty(m).unwrap());
    // Read as shipped (side discs, mirror images, quarter turns, the refinement, the flat
    // field), measured mean 14.5 m NLL, 16.4 m MSE, 17.7 m Euclidean: the paper's ordering;
    // bound: the NLL within 1.1× the best of the other two (measured 0.88×). The paper's
    // ordering holds for the networks as trained too, below (the centre disc alone).
    let mean = |m: &serde_json::Value| num(m, &["errors", "mean_m"]);
    assert!(
        mean(m) <= 1.1 * mean(&models[1]).min(mean(&models[2])),
        "{} {} {}",
        mean(m),
        mean(&models[1]),
        mean(&models[2])
    );
    // The shipped reading (side discs, looks, refinement): measured mean 14.5 m, median
    // 6.4 m, 8.6% of the footprint (issue 7's 8% is reached by the pair, not by this head
    // alone: docs/regression.md); bounds 1.25× those.
    assert!(mean(m) <= 18.2);
    assert!(num(m, &["errors", "median_m"]) <= 8.0);
    // The shipped calibration: the spread of least validation NLL (the likelihood of the truth,
    // measured 14.92 → 8.71; its own ellipses 51.6 / 89.6 / 96.6%, underconfident at 1σ as the
    // paper found), then the quantile recalibration of the ellipses' size fitted on the same
    // 400 validation views. Issue 7's bound, nominal ± 5 points at 1σ / 2σ / 3σ on these test
    // views: measured 38.2 / 85.4 / 98.8%.
    assert!(num(m, &["nll_calibrated"]) < num(m, &["nll_raw"]));
    assert!(m["calibration"]["radial"]["radius"].is_array(), "no quantile recalibration");
    let c: Vec<f64> = (0..3).map(|k| m["coverage_calibrated"][k].as_f64().unwrap()).collect();
    for k in 0..3 {
        assert!((c[k] - NOMINAL_COVERAGE[k]).abs() <= 0.05, "{}σ: {c:?}", k + 1);
    }
    // The fix source, with the clean camera's stage on these views of the photometric mix
    // (σ × 0.937): measured 92.6% returned, median 6.0 m, p95 17.4 m; bounds 1.25× those (the
    // share returned: 0.8× it).
    assert!((0.8..1.25).contains(&num(m, &["fix_sigma_scale"])));
    assert!(num(m, &["accepted"]) >= 0.74);
    assert!(num(m, &["accepted_errors", "median_m"]) <= 7.5);
    assert!(num(m, &["accepted_errors", "p95_m"]) <= 21.7);
    // The time per fix is reported (its figure is the benchmark's, docs/regression.md; no bound
    // here: this machine is shared).
    assert!(num(m, &["latency_ms"]) > 0.0);
    // The fix source, run end to end on the first 50 views, predicts what the evaluation read
    // from the set's discs (it judges the others from those predictions): the same discs,
    // described one frame at a time, to float32's last bits: measured 1.0e-5 (σ, relative);
    // bound 1e-4, 6 mm of the source's 60 m limit on σ.
    for o in models {
        assert!(num(o, &["fix_agreement"]) <= 1e-4, "{}: {}", o["model"], o["fix_agreement"]);
    }
    // MSE and Euclidean heads have no σ: no calibration, no coverage.
    for o in &models[1..] {
        assert!(o["calibration"].is_null() && o["coverage_calibrated"].is_null());
    }
    // The loss comparison of the networks as trained (issue 7's table, at one budget): the
    // centre disc alone, no mirror image, on the same 500 test views. Measured mean 56.9 m NLL,
    // 72.0 m MSE, 76.3 m Euclidean (the PCA-whitened heads: 76.3, 88.2, 94.3 m): the NLL wins,
    // as in the paper (0.0041 / 0.0198 / 0.0232 there); bound: 1.25× the NLL's.
    // The three were trained over one ROI, split and camera: their test views are the shipped
    // head's (rendered once, `shipped()`), each read by its own network.
    let (_, reference) = shipped_net();
    let s = shipped();
    let centre: Vec<f64> = ["regression", "regression-mse", "regression-euclidean"]
        .iter()
        .map(|name| {
            let (mut net, card) =
                RegressionNet::load(&self::models().join(format!("{name}.safetensors")), tch::Device::Cpu)
                    .unwrap();
            assert_eq!(card.roi, reference.roi, "{name}");
            for key in ["/config/held_out", "/config/camera"] {
                assert_eq!(card.training.pointer(key), reference.training.pointer(key), "{name}: {key}");
            }
            assert_eq!(card.config.view(), reference.config.view(), "{name}");
            assert_eq!(card.config.flat_field, reference.config.flat_field, "{name}");
            // The centre disc alone: no side discs, mirror images, quarter turns or refinement.
            net.config.side_discs = false;
            net.config.mirror_weight = 0.0;
            net.config.turn_weight = 0.0;
            net.config.refine_scale = 0.0;
            let sc = pilotage::nn::regression::score(&net, &s.set).unwrap();
            sc.iter().map(|s| s.error()).sum::<f64>() / sc.len() as f64
        })
        .collect();
    drop(s);
    eprintln!(
        "centre disc alone: NLL {:.1} m, MSE {:.1} m, Euclidean {:.1} m",
        centre[0], centre[1], centre[2]
    );
    assert!(centre[0] < centre[1] && centre[0] < centre[2], "{centre:?}");
    assert!(centre[0] <= 71.1, "{centre:?}");
}

/// The fix source's deployed stage (fitted on clean validation views: σ × 0.937) on the 500
/// clean test views: the fixes it returns have the mean squared Mahalanobis distance a filter's
/// NIS test expects, issue 7's 2 ± 0.5 (χ²₂'s mean). Measured 1.86 inside the filter's 5σ gate
/// (1 outside it; 1.95 with it), 94.8% returned, median 5.9 m; the network's mean error on these
/// clean views 9.3 m, 5.5% of the footprint.
#[test]
fn the_deployed_stage_gives_clean_fixes_a_consistent_nis() {
    // A photometric setting that does not exist is named.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(["eval", "regress", "--effects", "foggy"])
        .env("PILOTAGE_DATA", common::data())
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("--effects") && e.contains("foggy"), "{e}");
    let png = tmp("clean").join("reliability.png");
    let r = eval_json(&[
        "--no-compare",
        "--effects",
        "clean",
        "--views",
        "500",
        "--seed",
        "11",
        "--png",
        path_str(&png),
    ]);
    let m = &r["models"][0];
    eprintln!("{}", serde_json::to_string_pretty(m).unwrap());
    assert_eq!(m["deployed"]["effects"], "clean");
    // As on the photometric mix (the shipped model's test): measured 1.1e-5, bound 1e-4.
    assert!(num(m, &["fix_agreement"]) <= 1e-4, "{}", m["fix_agreement"]);
    let d2 = num(m, &["accepted_mean_d2_gated"]);
    assert!((1.5..=2.5).contains(&d2), "mean d² {d2}");
    assert!(num(m, &["accepted_mean_d2"]) <= 3.5);
    assert!(num(m, &["accepted_outside_gate"]) <= 0.02 * 500.0);
    assert!(num(m, &["accepted"]) >= 0.76);
    assert!(num(m, &["accepted_errors", "median_m"]) <= 7.4);
    // Bounds 1.25× the measured (0.8× for the share returned); as a fraction of the footprint
    // (171 m) the mean is 5.5%, on the photometric mix 8.6%: issue 7's 8% is not met there.
    let footprint = num(&r, &["mean_footprint_m"]);
    assert!(num(m, &["errors", "mean_m"]) <= 11.6, "footprint {footprint} m");
    std::fs::remove_dir_all(png.parent().unwrap()).ok();
}

/// The shipped calibration is what its command gives: refit on a copy of the shipped model
/// (`eval regress --recalibrate`, no other flag: the card's looks and refinement, the quantile
/// map, the clean camera's stage) on the 400 validation views, the copy's card matches the shipped one's
/// (logit scale 0.3, the spread only, the same quantile map to 1e-4), its weights file too (the
/// mirror and quarter turns' prototypes refitted from the carried map, to 1e-5: float32 differs
/// in the last bits between CPUs), and the 500 test views
/// then meet issue 7's coverage bound (39.3% / 86.5% / 98.9% ± 5 points; measured 38.2 / 85.4 /
/// 98.8%; the likelihood spread alone, without the quantile map: 51.6 / 89.6 / 96.6%).
#[test]
fn the_quantile_calibration_reproduces_the_shipped_card() {
    let dir = tmp("coverage");
    for f in ["regression.safetensors", "regression.json", "retrieval.safetensors", "retrieval.json"] {
        std::fs::copy(models().join(f), dir.join(f)).unwrap();
    }
    let model = dir.join("regression.safetensors");
    let r = eval_json(&[
        "--model",
        path_str(&model),
        "--no-compare",
        "--recalibrate",
        "--views",
        "500",
        "--seed",
        "11",
        "--png",
        path_str(&dir.join("r.png")),
    ]);
    let m = &r["models"][0];
    assert_eq!(num(m, &["errors_calibrated", "mean_m"]), num(m, &["errors", "mean_m"]));
    for k in 0..3 {
        let c = m["coverage_calibrated"][k].as_f64().unwrap();
        assert!((c - NOMINAL_COVERAGE[k]).abs() <= 0.05, "{}σ: {c} vs {}", k + 1, NOMINAL_COVERAGE[k]);
    }
    let shipped: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(models().join("regression.json")).unwrap()).unwrap();
    let copy: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("regression.json")).unwrap()).unwrap();
    assert!((num(&shipped, &["calibration", "logit_scale"]) - 0.3).abs() < 1e-9, "{shipped}");
    assert_eq!(num(&copy, &["config", "mirror_weight"]), 1.0);
    assert_eq!(num(&copy, &["config", "turn_weight"]), 0.4);
    assert_eq!(num(&copy, &["config", "refine_scale"]), 0.1);
    assert_eq!(num(&copy, &["config", "refine_radius_m"]), 50.0);
    assert_eq!(copy["config"]["flat_field"], true);
    // The shipped head's whitening was learnt from 8 000 matched pairs.
    assert_eq!(num(&shipped, &["training", "config", "matched_pairs"]), 8000.0);
    // The same weights, the mirror and turns' prototypes included (refitted from the carried map).
    let read = |p: &Path| -> std::collections::HashMap<String, Tensor> {
        Tensor::read_safetensors(p).unwrap().into_iter().collect()
    };
    let (a, b) = (read(&models().join("regression.safetensors")), read(&model));
    assert_eq!(a.len(), b.len());
    for (k, t) in &a {
        let d = (t - &b[k]).abs().max().double_value(&[]);
        // 1e-5: the prototypes are refitted through the backbone, whose float32 differs in the
        // last bits between CPUs (measured 1.7e-6 on an AMD EPYC with AVX2).
        assert!(d <= 1e-5, "{k}: max |difference| {d}");
    }
    for key in ["logit_scale", "temperature", "exponent"] {
        let (a, b) = (num(&shipped, &["calibration", key]), num(&copy, &["calibration", key]));
        assert!((a - b).abs() <= 1e-6 * a.abs(), "{key}: shipped {a}, refit {b}");
    }
    for j in 0..pilotage::nn::regression::RADIAL_KNOTS {
        let a = shipped["calibration"]["radial"]["radius"][j].as_f64().unwrap();
        let b = copy["calibration"]["radial"]["radius"][j].as_f64().unwrap();
        // 1e-4: quantiles of the validation views' d², which move with the last bits of the
        // backbone's float32 (measured 1.2e-5 on an AMD EPYC with AVX2 against the shipped
        // card, fitted on an Intel Xeon).
        assert!((a - b).abs() <= 1e-4 * a, "knot {j}: shipped {a}, refit {b}");
    }
    // A deployed stage that no view can pass is refused, naming the limit, and the copy's card
    // is left as it was.
    let before = std::fs::read_to_string(dir.join("regression.json")).unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(["eval", "regress", "--no-compare", "--recalibrate", "--max-sigma", "0.001", "--model"])
        .arg(&model)
        .env("PILOTAGE_DATA", common::data())
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("max_sigma_m = 0.001"), "{e}");
    assert_eq!(std::fs::read_to_string(dir.join("regression.json")).unwrap(), before);
    std::fs::remove_dir_all(&dir).ok();
}

/// The regression alone as the filter's fix source over the 6.3 km survey at 145 m AGL (the
/// camera on the date the network was never trained on): `fly`'s default model, the shipped
/// pair (`fixtures/models/regression-pair.json`: the sharper head's mean, or both heads' means
/// fused where they agree within 40 m, both heads' average covariance widened by their
/// disagreement, the pair's clean-camera stage), each answer fused
/// 0.1 s after its request (the config's fixed latency: the flight is the same on any
/// machine), while lost a fix at most every 1 s (`lost_fix_every`), the fixes' shared error
/// modelled as the config says (0.65 of each fix's smallest variance, over 67 m, as `eval
/// regress --validation` fits: EQUATIONS.md §2c).
///
/// Measured so (seed 1):
/// fused mean 2.88 m, max 8.15 m; 110 requested, 99 reached the gate; mean NIS 2.18 (issue 7:
/// 2 ± 0.5), 1.32 over the accepted; the fused fixes' own d² (the truth under each fix's
/// covariance) 1.56. Seeds 2–5: NIS 1.96, 2.64, 2.14 and 2.68, d² 1.83, 1.63, 1.68 and 1.56;
/// the held-out east (seeds 1–3): 1.60 / 1.74 / 1.65; the five survey flights' mean 2.32. A
/// flight's NIS is high where the fixes at t = 89.6
/// and 90.6 s (and on some seeds 160.7 s), where the VO is lost over the fields, are 125–135 m
/// off and both heads place them there, with σ 15–23 m as the seed's camera noise falls: the
/// gate rejects them (NIS 30–78), and on seeds 3 and 5 they add 1.2–1.3 to the mean; this
/// test's seed is not the worst one. So the test flies seeds 1–3 side by side and holds
/// issue 7's 2 ± 0.5 on their fixes pooled, the NIS averaged over Monte Carlo runs as the
/// filter consistency test takes it (Bar-Shalom, Li & Kirubarajan 2001, §5.4; measured 2.26
/// over 297, the χ²₂ 95% band of such a mean 1.77–2.23; seeds 1–5: 2.32), each
/// flight within 2 ± 1, and seed 1 to 2 ± 0.5.
///
/// The single head (`--regression-model fixtures/models/regression.safetensors`): fused mean 3.11 m, max 8.41 m, NIS 2.03, 1.66 accepted, own d² 1.81
/// (seeds 2 and 3: 1.88 and 2.40). Without the shared error (the single head): NIS 1.83 but
/// own d² above it, because consecutive fixes' errors are correlated; so issue 7's 2 ± 0.5
/// bounds the own d² too. Bounds otherwise: the measured ones (1.25×; the count 0.8×).
#[test]
fn regression_fixes_alone_keep_the_filter_bounded() {
    let dir = tmp("fly");
    // A fix every 5 s, not whenever σ is large (the file says why).
    let cfg = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/configs/regression-fixes.toml");
    let route = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/routes/survey_145m.toml");
    // Seed 1 is the config as it is; seeds 2 and 3 fly beside it (the camera's noise and the
    // VO's draws), the same config with its seed set.
    let text = std::fs::read_to_string(&cfg).unwrap();
    let flights: Vec<_> = (1..=3)
        .map(|seed| {
            let c = if seed == 1 {
                cfg.clone()
            } else {
                let c = dir.join(format!("seed{seed}.toml"));
                std::fs::write(&c, format!("seed = {seed}\n{text}")).unwrap();
                c
            };
            std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
                .args(["fly", "--json", "--fixes", "regression", "--route"])
                .arg(&route)
                .arg("--config")
                .arg(&c)
                .arg("--out")
                .arg(dir.join(format!("out{seed}")))
                .env("PILOTAGE_DATA", common::data())
                .stdout(std::process::Stdio::piped())
                .stderr(std::process::Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    let runs: Vec<serde_json::Value> = flights
        .into_iter()
        .map(|child| {
            let o = child.wait_with_output().unwrap();
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            serde_json::from_slice(&o.stdout).unwrap()
        })
        .collect();
    // Issue 7's bound on the fixes of the three flights pooled; each flight's own mean within
    // 2 ± 1 (five seeds of two cards measured 1.96–2.68: one or two fixes of another place,
    // rejected by the gate, add up to 1.3 to a flight's mean of about 100).
    let (mut sum, mut count, mut d2_sum) = (0.0, 0.0, 0.0);
    for (k, r) in runs.iter().enumerate() {
        let f = &r["summary"]["fixes"];
        let (nis, n) = (num(f, &["nis_mean"]), num(f, &["nis_count"]));
        eprintln!("seed {}: NIS {nis} over {n}, accepted {}", k + 1, f["nis_mean_accepted"]);
        assert!(n >= 80.0 && (1.0..=3.0).contains(&nis), "seed {}: NIS {nis} over {n}", k + 1);
        assert!(num(&r["summary"], &["fused", "mean"]) <= 4.0, "seed {}: {}", k + 1, r["summary"]["fused"]);
        sum += nis * n;
        count += n;
        d2_sum += num(f, &["fused_d2_mean"]);
    }
    let (pooled, d2_pooled) = (sum / count, d2_sum / 3.0);
    eprintln!("pooled NIS {pooled} over {count}, own d² {d2_pooled}");
    assert!((1.5..=2.5).contains(&pooled), "pooled NIS {pooled} over {count} fixes");
    assert!((1.5..=2.5).contains(&d2_pooled), "pooled own d² {d2_pooled}");
    let r = &runs[0];
    let s = &r["summary"];
    eprintln!("{}", serde_json::to_string_pretty(s).unwrap());
    assert!(
        r["regression_model"].as_str().unwrap().ends_with("fixtures/models/regression-pair.json"),
        "{}",
        r["regression_model"]
    );
    let f = &s["fixes"];
    let (nis, n) = (num(f, &["nis_mean"]), num(f, &["nis_count"]));
    assert!(n >= 80.0, "only {n} fixes reached the gate");
    let acc = num(f, &["nis_mean_accepted"]);
    assert!(
        (1.0..=2.5).contains(&acc) && (1.5..=2.5).contains(&nis),
        "mean NIS {acc} accepted, {nis} over {n} fixes"
    );
    assert!(num(f, &["nis_within_95"]) >= 0.9);
    let d2 = num(f, &["fused_d2_mean"]);
    assert!((1.5..=2.5).contains(&d2), "fixes' own d² {d2}, NIS {nis}");
    let fused = num(s, &["fused", "mean"]);
    assert!(fused <= 4.0 && num(s, &["fused", "max"]) <= 11.0, "fused {fused}");
    assert!(fused * 2.0 < num(s, &["vo_compass", "mean"]), "fused {fused}");
    assert!(fused * 5.0 < num(s, &["fixes_only", "mean"]), "fused {fused}");
    // The flight does get lost (VO failing over the fields, t = 87–91 s), and there the
    // requests are spaced by lost_fix_every, not asked every frame: consecutive requests at
    // least 1 s apart (measured 8 gaps of 1.0 s).
    assert!(num(s, &["lost_frames"]) >= 20.0, "{s}");
    let csv = std::fs::read_to_string(dir.join("out1/fixes.csv")).unwrap();
    let t: Vec<f64> = csv.lines().skip(1).map(|l| l.split(',').next().unwrap().parse().unwrap()).collect();
    let gaps: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
    assert!(gaps.iter().all(|g| *g >= 1.0 - 1e-6), "{gaps:?}");
    assert!(gaps.iter().filter(|g| **g < 1.5).count() >= 3, "no request while lost: {gaps:?}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `fixtures/routes/survey_east_145m.toml` (docs/log/regression.md, "Why the refined flight's NIS
/// is low"): the regression-alone flight over ground where neither the descriptor backbone nor
/// the head saw the camera's date. Every waypoint, and so every leg, lies in the card's held-out
/// east (the eastern `held_out` share of its area: 35%, east of 684.7 m), inside both maps, at
/// the height the 112 m view disc needs.
#[test]
fn the_east_survey_flies_the_held_out_east_only() {
    use pilotage::map::MapSource;
    use pilotage::sim::Route;
    let (_, card) = pilotage::nn::regression::RegressionNet::load(
        &models().join("regression.safetensors"),
        tch::Device::Cpu,
    )
    .unwrap();
    let held_out = card.training["config"]["held_out"].as_f64().unwrap();
    assert!((held_out - 0.35).abs() < 1e-12, "{held_out}");
    let b = card.roi.bounds;
    let split_deg = (b.west + (1.0 - held_out) * (b.east - b.west)).to_degrees();
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/routes/survey_east_145m.toml");
    let r = Route::load(&path).unwrap();
    for m in [common::wv3(), common::wv2()] {
        r.check_inside(&path, &m.bounds(), &m.name()).unwrap();
    }
    for w in &r.waypoints {
        assert!(
            w.lon_deg > split_deg && w.lat_deg.to_radians() > b.south && w.lat_deg.to_radians() < b.north
        );
        assert!(w.alt_m >= 130.0, "{}", w.alt_m);
    }
    assert!((2900.0..3100.0).contains(&r.length()), "{}", r.length());
}

/// The sub-anchor refinement (`RegressionConfig::refine_scale`, the shipped card's 0.1 within
/// 50 m): the trained posterior sits almost whole on one anchor, so its mean is
/// quantised to the anchors' spacing (about 24 m); softening the logits (× 0.1) over the
/// anchors within 50 m of the most likely one puts the estimate between them. Read as shipped
/// otherwise (quarter turns included), on the first 200 test views (photometric mix) against
/// the same head unrefined: measured median 6.0 against 8.8 m, mean 13.9 against 16.8 m
/// (without the quarter turns: median 5.7 against 8.7 m, mean 13.8 against 17.0 m; all 500,
/// recalibrated: median 6.1 against 9.2 m, mean 17.1 against 19.0 m). Bounds: the median at
/// least 20% lower, the mean not higher. Bad values are refused by name.
#[test]
fn the_refinement_places_the_camera_between_anchors() {
    use pilotage::nn::regression::score_cosines;
    let (mut net, card) = shipped_net();
    assert_eq!(card.config.refine_scale, 0.1, "the shipped card refines (docs/regression.md)");
    assert_eq!(card.config.refine_radius_m, 50.0);
    let s = shipped();
    let (set, cos) = (s.set.first(200), s.cos.first(200));
    let stats = |net: &RegressionNet| {
        let mut e: Vec<f64> = score_cosines(net, &set, &cos).unwrap().iter().map(|s| s.error()).collect();
        e.sort_by(f64::total_cmp);
        (e[e.len() / 2], e.iter().sum::<f64>() / e.len() as f64)
    };
    let (med, mean) = stats(&net);
    net.config.refine_scale = 0.0;
    let (med_plain, mean_plain) = stats(&net);
    net.config.refine_scale = card.config.refine_scale;
    eprintln!(
        "refined: median {med:.2} m, mean {mean:.2} m; plain: median {med_plain:.2} m, mean {mean_plain:.2} m"
    );
    assert!(med <= 0.8 * med_plain, "median {med:.2} against {med_plain:.2} m");
    assert!(mean <= mean_plain, "mean {mean:.2} against {mean_plain:.2} m");
    // Calibrated (a logit scale on the spread), the refined mean is the same: it reads the raw
    // logits.
    let a = net.predict_discs(&set.discs.as_ref().unwrap()[..20]).unwrap();
    net.set_logit_scale(0.4);
    let b = net.predict_discs(&set.discs.as_ref().unwrap()[..20]).unwrap();
    for (p, q) in a.iter().zip(&b) {
        assert!((p.x - q.x).abs() < 1e-6 && (p.y - q.y).abs() < 1e-6);
    }
    // Bad values name the field.
    for (k, r, field) in
        [(f64::NAN, 50.0, "refine_scale"), (-1.0, 50.0, "refine_scale"), (0.1, 0.0, "refine_radius_m")]
    {
        let mut c = card.config;
        c.refine_scale = k;
        c.refine_radius_m = r;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains(field), "{e}");
    }
}

/// The discs' cosines computed once (`disc_cosines`) and read under other configs
/// (`predict_cosines`) give what the discs described again give (`predict_discs`, and
/// `predict` for the centre disc alone): the shipped reading, each look off, the refinement
/// off, a calibrated logit scale, on the first 20 of the shipped set's views, to 1e-6 (the
/// cosines were described 64 views a batch, the discs here 20). Cosines of other views, and a
/// look they were computed without, are refused by name.
#[test]
fn the_discs_cosines_read_as_the_discs_do() {
    let (mut net, _) = shipped_net();
    let s = shipped();
    let set = s.set.first(20);
    let cos = s.cos.first(20);
    assert_eq!((cos.views(), s.cos.views()), (20, 500));
    let discs = set.discs.as_ref().unwrap();
    let close = |a: &[Prediction], b: &[Prediction], what: &str| {
        assert_eq!(a.len(), b.len());
        for (i, (p, q)) in a.iter().zip(b).enumerate() {
            let d = [p.x - q.x, p.y - q.y, p.sigma_x - q.sigma_x, p.sigma_y - q.sigma_y, p.rho - q.rho];
            assert!(d.iter().all(|x| x.abs() < 1e-6), "{what}, view {i}: {d:?}");
        }
    };
    let shipped_config = net.config;
    type Change = fn(&mut RegressionNet);
    let variants: [(&str, Change); 5] = [
        ("as shipped", |_| {}),
        ("no mirror images", |n| n.config.mirror_weight = 0.0),
        ("no quarter turns", |n| n.config.turn_weight = 0.0),
        ("no refinement", |n| n.config.refine_scale = 0.0),
        ("logit scale 0.4", |n| n.set_logit_scale(0.4)),
    ];
    for (what, change) in variants {
        net.config = shipped_config;
        net.set_logit_scale(1.0);
        change(&mut net);
        close(&net.predict_cosines(discs, &cos).unwrap(), &net.predict_discs(discs).unwrap(), what);
    }
    net.set_logit_scale(1.0);
    net.config = shipped_config;
    net.config.side_discs = false;
    close(&net.predict_cosines(discs, &cos).unwrap(), &net.predict(&set.inputs).unwrap(), "centre disc");
    net.config = shipped_config;
    let e = net.predict_cosines(&discs[..19], &cos).unwrap_err().to_string();
    assert!(e.contains("cosines"), "{e}");
    net.config.turn_weight = 0.0;
    let without = net.disc_cosines(&discs[..2]).unwrap();
    net.config.turn_weight = 0.4;
    let e = net.predict_cosines(&discs[..2], &without).unwrap_err().to_string();
    assert!(e.contains("turn_weight"), "{e}");
}

/// The quarter turns' prototypes are the carried map's north-up views at the anchors' learned
/// places, turned by `TURNS` and described by the head's own (whitened) descriptor, one block
/// of anchors per turn; refitted, they are the shipped file's; they are saved with the head and
/// read back; bad weights, and a card that claims prototypes its file lacks, are refused by name.
#[test]
fn quarter_turn_prototypes_are_the_carried_maps_turned_views() {
    use pilotage::nn::descriptor::views_batch;
    use pilotage::nn::regression::{RegressionConfig, RegressionNet, TURNS};
    use pilotage::nn::retrieval::reference_view;
    let shipped = models().join("regression.safetensors");
    let (mut net, card) = RegressionNet::load(&shipped, tch::Device::Cpu).unwrap();
    let wv2 = common::wv2();
    assert!(net.fit_turn_prototypes(&wv2, 0.0).unwrap_err().to_string().contains("turn_weight"));
    let shipped_file: std::collections::HashMap<String, Tensor> =
        Tensor::read_safetensors(&shipped).unwrap().into_iter().collect();
    let off_map = net.fit_turn_prototypes(&wv2, 0.4).unwrap();
    assert_eq!(net.config.turn_weight, 0.4);
    assert!(off_map < 100, "{off_map} of 2048 anchors off the map");
    // Saved with the head and read back by a card that says so.
    let dir = tmp("turns");
    for f in ["retrieval.safetensors", "retrieval.json"] {
        std::fs::copy(models().join(f), dir.join(f)).unwrap();
    }
    let path = dir.join("regression.safetensors");
    net.save(&path, card.loss, card.calibration, card.training.clone()).unwrap();
    let file: std::collections::HashMap<String, Tensor> =
        Tensor::read_safetensors(&path).unwrap().into_iter().collect();
    let (x, y, p) = (&file["anchors.x"], &file["anchors.y"], &file["anchors.turn_prototypes"]);
    let m = x.size()[0];
    assert_eq!(p.size(), [TURNS.len() as i64 * m, 128]);
    let d = (p - &shipped_file["anchors.turn_prototypes"]).abs().max().double_value(&[]);
    // 1e-5, as the descriptors below: float32 through the backbone differs in the last bits
    // between CPUs (refitted on an AMD EPYC with AVX2 against the shipped file, fitted on an
    // Intel Xeon: 1.8e-6); a wrong place or turn differs by more than 1e-2 (below).
    assert!(d <= 1e-5, "refitted against shipped: max |difference| {d}");
    let vc = net.config.view();
    for i in [0i64, 777, 2047] {
        let (xi, yi) = (x.double_value(&[i]).clamp(0.0, 1.0), y.double_value(&[i]).clamp(0.0, 1.0));
        let v = views_batch(&[reference_view(&wv2, &vc, net.roi.denormalise(xi, yi)).unwrap()], vc.input)
            .unwrap();
        for (b, k) in TURNS.iter().enumerate() {
            let f = tch::no_grad(|| net.features_t(&v.rot90(*k, [2i64, 3].as_slice()), false));
            let err = (f.squeeze_dim(0) - p.get(b as i64 * m + i)).abs().max().double_value(&[]);
            assert!(err < 1e-5, "anchor {i}, turn {k}: max |difference| {err}");
        }
        // Not the unturned view's descriptor.
        let g = tch::no_grad(|| net.features_t(&v, false));
        assert!((g.squeeze_dim(0) - p.get(i)).abs().max().double_value(&[]) > 1e-2, "anchor {i}");
    }
    let (back, back_card) = RegressionNet::load(&path, tch::Device::Cpu).unwrap();
    assert_eq!(back_card.config.turn_weight, 0.4);
    assert_eq!(back.config.turn_weight, 0.4);
    // Weights that are not finite, too large, or set without the side discs are refused.
    for (w, side) in [(f64::NAN, true), (5.0, true), (-1.0, true), (1.0, false)] {
        let c = RegressionConfig {
            turn_weight: w,
            side_discs: side,
            mirror_weight: 0.0,
            ..RegressionConfig::default()
        };
        let e = c.validate().expect_err("accepted a bad quarter turns' weight");
        assert!(e.to_string().contains("turn_weight"), "{e}");
    }
    // The shipped card over its weights without the turns' prototypes.
    std::fs::copy(models().join("regression.json"), dir.join("regression.json")).unwrap();
    let kept: Vec<(String, Tensor)> = shipped_file
        .iter()
        .filter(|(k, _)| !k.contains("turn_prototypes"))
        .map(|(k, t)| (k.clone(), t.shallow_clone()))
        .collect();
    Tensor::write_safetensors(&kept, &path).unwrap();
    let e = RegressionNet::load(&path, tch::Device::Cpu).err().unwrap().to_string();
    assert!(e.contains("turn_prototypes"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The side discs (`RegressionConfig::side_discs`, the shipped card's): a view of one disc is
/// read as the plain head (without the looks and the refinement, the combined logits are the
/// centre disc's own, to 1e-6 on the first 20 test views), and a view of no disc is an error,
/// not a panic.
#[test]
fn one_disc_reads_as_the_plain_head() {
    let (mut net, card) = shipped_net();
    assert!(card.config.side_discs && net.uses_side_discs());
    net.config.mirror_weight = 0.0;
    net.config.turn_weight = 0.0;
    net.config.refine_scale = 0.0;
    let s = shipped();
    let set = s.set.first(20);
    let discs = set.discs.as_ref().unwrap();
    assert!(discs.iter().all(|d| d.len() == 3));
    let one: Vec<Vec<_>> = discs.iter().map(|d| vec![d[0].clone()]).collect();
    let a = net.predict_discs(&one).unwrap();
    let b = net.predict(&set.inputs).unwrap();
    for (p, q) in a.iter().zip(&b) {
        assert!((p.x - q.x).abs() < 1e-6 && (p.y - q.y).abs() < 1e-6 && (p.sigma_x - q.sigma_x).abs() < 1e-6);
    }
    assert!(net.predict_discs(&[vec![]]).unwrap_err().to_string().contains("centre disc"));
}

/// The mirror prototypes are the carried map's mirrored north-up views at the anchors' learned
/// places, described by the head's own (whitened) descriptor; bad weights and a card that
/// claims prototypes its file lacks are refused by name.
#[test]
fn mirror_prototypes_are_the_carried_maps_mirrored_views() {
    use pilotage::nn::descriptor::{mirror_view, views_batch};
    use pilotage::nn::regression::{RegressionConfig, RegressionNet};
    use pilotage::nn::retrieval::reference_view;
    let shipped = models().join("regression.safetensors");
    let (net, _) = RegressionNet::load(&shipped, tch::Device::Cpu).unwrap();
    let file: std::collections::HashMap<String, Tensor> =
        Tensor::read_safetensors(&shipped).unwrap().into_iter().collect();
    let (x, y, p) = (&file["anchors.x"], &file["anchors.y"], &file["anchors.mirror_prototypes"]);
    let wv2 = common::wv2();
    let vc = net.config.view();
    let n = vc.input as usize;
    for i in [0i64, 777, 2047] {
        let (xi, yi) = (x.double_value(&[i]).clamp(0.0, 1.0), y.double_value(&[i]).clamp(0.0, 1.0));
        let v = reference_view(&wv2, &vc, net.roi.denormalise(xi, yi)).unwrap();
        let f =
            tch::no_grad(|| net.features_t(&views_batch(&[mirror_view(&v, n)], vc.input).unwrap(), false));
        let err = (f.squeeze_dim(0) - p.get(i)).abs().max().double_value(&[]);
        assert!(err < 1e-5, "anchor {i}: max |difference| {err}");
        // Not the unmirrored view's descriptor.
        let g = tch::no_grad(|| net.features_t(&views_batch(&[v], vc.input).unwrap(), false));
        assert!((g.squeeze_dim(0) - p.get(i)).abs().max().double_value(&[]) > 1e-2, "anchor {i}");
    }
    // Weights that are not finite, too large, or set without the side discs are refused.
    for (w, side) in [(f64::NAN, true), (5.0, true), (-1.0, true), (1.0, false)] {
        let c = RegressionConfig { mirror_weight: w, side_discs: side, ..RegressionConfig::default() };
        let e = c.validate().expect_err("accepted a bad mirror weight");
        assert!(e.to_string().contains("mirror_weight"), "{e}");
    }
    let (mut net, _) = RegressionNet::load(&shipped, tch::Device::Cpu).unwrap();
    assert!(net.fit_mirror_prototypes(&wv2, 0.0).unwrap_err().to_string().contains("mirror_weight"));
    // A card that says mirror_weight 1 over a file without the prototypes.
    let dir = tmp("no-mirror");
    for f in ["regression.json", "retrieval.safetensors", "retrieval.json"] {
        std::fs::copy(models().join(f), dir.join(f)).unwrap();
    }
    let kept: Vec<(String, Tensor)> = file
        .iter()
        .filter(|(k, _)| !k.contains("mirror"))
        .map(|(k, t)| (k.clone(), t.shallow_clone()))
        .collect();
    Tensor::write_safetensors(&kept, dir.join("regression.safetensors")).unwrap();
    let e =
        RegressionNet::load(&dir.join("regression.safetensors"), tch::Device::Cpu).err().unwrap().to_string();
    assert!(e.contains("mirror_prototypes"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The fix offset's settings the regression-fixes flights use (`fixtures/configs/
/// regression-fixes.toml`: `fix_bias_share` 0.65, `fix_bias_length` 67 m, `fix_bias_std` 4.7
/// m) are what `eval regress --validation --effects clean` fits on the clean validation views
/// of the flights' fix source, the shipped pair (the fixes returned and inside the filter's
/// gate; measured 0.70, 80 m, 4.5 m over 386 fixes; the file's figures were fitted on the
/// single head's, 0.65, 67 m, 4.7 m over 385 fixes). Bounds: the share
/// within 0.1 of the file's, the length within a factor of 1.5, σ within 1 m (the spread of the fit on twenty synthetic fields of
/// known sharing, above, is ±0.12 and ±30%; a fit by hand on the same views, keeping the fixes
/// within 50 m of the truth, had 0.59, 80 m and 4.5 m, and the flights' NIS differed by 0.02),
/// and the correlation falling with separation. The test views never enter.
#[test]
fn the_flights_fix_offset_is_what_the_validation_views_measure() {
    let png = tmp("corr").join("reliability.png");
    let pair = models().join("regression-pair.json");
    let r = eval_json(&[
        "--validation",
        "--effects",
        "clean",
        "--no-compare",
        "--model",
        path_str(&pair),
        "--png",
        path_str(&png),
    ]);
    assert_eq!(r["part"], "validation");
    assert_eq!(num(&r, &["views"]), 400.0);
    let c = &r["models"][0]["error_correlation"];
    let f = &c["fit"];
    let cfg: toml::Value = toml::from_str(
        &std::fs::read_to_string(
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/configs/regression-fixes.toml"),
        )
        .unwrap(),
    )
    .unwrap();
    let share = cfg["nav"]["fix_bias_share"].as_float().unwrap();
    let length = cfg["nav"]["filter"]["fix_bias_length"].as_float().unwrap();
    let std = cfg["nav"]["filter"]["fix_bias_std"].as_float().unwrap();
    eprintln!("{}", serde_json::to_string_pretty(c).unwrap());
    assert!(num(c, &["fixes"]) >= 350.0, "{c}");
    assert!((num(f, &["share"]) - share).abs() <= 0.1, "{f} against {share}");
    let l = num(f, &["length_m"]);
    assert!(l >= length / 1.5 && l <= length * 1.5, "{f} against {length}");
    assert!((num(f, &["bias_std_m"]) - std).abs() <= 1.0, "{f} against {std}");
    let b = &c["bins"];
    assert!(num(&b[0], &["correlation"]) > num(&b[4], &["correlation"]));
    assert!(num(&b[4], &["correlation"]) > num(&b[8], &["correlation"]));
    // --views and --seed pick test views, which --validation does not score.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(["eval", "regress", "--validation", "--views", "100"])
        .env("PILOTAGE_DATA", common::data())
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--validation"));
}
