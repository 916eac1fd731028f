//! Two regression heads read as one (issue 7, `nn::regression_pair`): the pair's card (its
//! members' fingerprints, their views, foreign files), and the shipped pair on the test views of
//! the date it was never trained on. The pick, the folded calibration, the fused mean and the
//! tone curve against their closed forms are unit tests beside them (`cargo test --lib`).
#![cfg(feature = "nn")]

use crate::common;
use common::{eval_json, num};

use pilotage::fix::regression::{Regression, RegressionFixConfig};
use pilotage::nn::regression::{FrameTone, NOMINAL_COVERAGE};
use pilotage::nn::regression_pair::{PairOptions, RegressionPair};
use std::path::{Path, PathBuf};

/// The shipped models' folder, libtorch at one thread (the tests run two at a time on the
/// 2-core machines).
fn models() -> PathBuf {
    tch::set_num_threads(1);
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/models")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pilotage-pair-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The files of the shipped pair: its card, both members and their backbones.
const PAIR_FILES: [&str; 9] = [
    "regression-pair.json",
    "regression.safetensors",
    "regression.json",
    "retrieval.safetensors",
    "retrieval.json",
    "regression-dark.safetensors",
    "regression-dark.json",
    "regression-dark-backbone.safetensors",
    "regression-dark-backbone.json",
];

fn copy_pair(dir: &Path) {
    for f in PAIR_FILES {
        std::fs::copy(models().join(f), dir.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
    }
}

/// A pair whose members read the frames through different curves: the first member's readings
/// change and the second's do not (it reads the frames again through its own), and the fix
/// source's reading of each frame (`read_frame`, each member's discs through its own curve) is
/// the set's reading, to the 1e-4 of the fix agreement bound (a fraction of the ROI).
#[test]
fn each_member_reads_the_frames_through_its_own_tone() {
    let dir = tmp("tone");
    copy_pair(&dir);
    let card = dir.join("regression-pair.json");
    let map = common::wv3();
    // The shipped card's curves (`lift:80` for the first member) put aside: both plain.
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&card).unwrap()).unwrap();
    v["tone"] = serde_json::to_value([FrameTone::IDENTITY, FrameTone::IDENTITY]).unwrap();
    std::fs::write(&card, v.to_string()).unwrap();
    let mut plain = RegressionPair::load(&card).unwrap();
    assert_eq!(plain.config().tone, FrameTone::IDENTITY);
    let set = pilotage::nn::regression::validation_views(&map, plain.first_card(), None, Some(24)).unwrap();
    let a = plain.read_set(&set).unwrap();
    v["tone"] =
        serde_json::to_value(["lift:110".parse::<FrameTone>().unwrap(), FrameTone::IDENTITY]).unwrap();
    std::fs::write(&card, v.to_string()).unwrap();
    let mut toned = RegressionPair::load(&card).unwrap();
    assert_eq!(toned.config().tone.lift_to, 110.0);
    // The views sampled for it read the first member's frames through its curve.
    let tset = pilotage::nn::regression::validation_views(&map, toned.first_card(), None, Some(24)).unwrap();
    let b = toned.read_set(&tset).unwrap();
    let moved =
        a.calibrated[0].iter().zip(&b.calibrated[0]).filter(|(p, q)| p.x != q.x || p.y != q.y).count();
    // The mix's frames are nearly all darker than grey 110, so nearly every one is lifted; the
    // bound asks for half of them to move.
    assert!(moved >= 12, "the curve moved {moved} of 24 first-member means");
    for (p, q) in a.calibrated[1].iter().zip(&b.calibrated[1]) {
        assert!((p.x - q.x).abs() < 1e-9 && (p.y - q.y).abs() < 1e-9, "second member changed");
    }
    let fused = b.picked_calibrated();
    for (view, want) in tset.views.iter().zip(&fused) {
        let (got, _) = toned
            .read_frame(&view.frame, view.width, view.height, view.mpp_measured, view.heading_measured)
            .unwrap();
        assert!((got.x - want.x).abs() < 1e-4 && (got.y - want.y).abs() < 1e-4, "{got:?} {want:?}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// The pair's card names its members by file and fingerprint: a changed member, a card of
/// another kind, a third member, a softened logit scale or a negative disagreement are
/// refused, naming the card and the field; a member without σ cannot join a pair.
#[test]
fn a_pair_refuses_a_changed_member_and_a_foreign_card() {
    let dir = tmp("card");
    copy_pair(&dir);
    let card = dir.join("regression-pair.json");
    let pair = RegressionPair::load(&card).unwrap();
    assert_eq!(pair.card.members[0].file, "regression.safetensors");
    assert_eq!(pair.card.members[1].file, "regression-dark.safetensors");
    drop(pair);
    // The fix source reads the pair's calibration and its deployed stage.
    let r = Regression::load(&card, RegressionFixConfig::default()).unwrap();
    let pc: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&card).unwrap()).unwrap();
    assert_eq!(r.sigma_scale(), pc["deployed"]["scale"].as_f64().unwrap());
    assert_eq!(r.calibration().temperature, pc["calibration"]["temperature"].as_f64().unwrap());
    assert!(r.pair().is_some());
    drop(r);
    let edit = |f: &dyn Fn(&mut serde_json::Value)| {
        let mut v = pc.clone();
        f(&mut v);
        std::fs::write(&card, v.to_string()).unwrap();
        RegressionPair::load(&card).err().expect("loaded").to_string()
    };
    let e = edit(&|v| v["kind"] = "pilotage.regression".into());
    assert!(e.contains("regression-pair.json") && e.contains("not a regression pair"), "{e}");
    let e = edit(&|v| {
        let m = v["members"][0].clone();
        v["members"].as_array_mut().unwrap().push(m);
    });
    assert!(e.contains("members: 3 given"), "{e}");
    let e = edit(&|v| v["calibration"]["logit_scale"] = 0.5.into());
    assert!(e.contains("logit_scale"), "{e}");
    let e = edit(&|v| v["disagreement"] = (-1.0).into());
    assert!(e.contains("regression-pair.json") && e.contains("disagreement = -1"), "{e}");
    let e = edit(&|v| v["fuse_within_m"] = (-3.0).into());
    assert!(e.contains("regression-pair.json") && e.contains("fuse_within_m = -3"), "{e}");
    let e = edit(&|v| v["tone"] = serde_json::json!([{"lift_to": 0.0}, {"lift_to": 9.0}]));
    assert!(e.contains("regression-pair.json") && e.contains("tone.lift_to[1] = 9"), "{e}");
    std::fs::write(&card, pc.to_string()).unwrap();
    // A member changed after the pair was fitted.
    let head = dir.join("regression-dark.safetensors");
    let mut bytes = std::fs::read(&head).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x55;
    std::fs::write(&head, &bytes).unwrap();
    let e = RegressionPair::load(&card).err().unwrap().to_string();
    assert!(
        e.contains("members[1]") && e.contains("regression-dark.safetensors") && e.contains("changed"),
        "{e}"
    );
    // A member without σ (the MSE head) cannot join a pair.
    for f in ["regression-mse.safetensors", "regression-mse.json"] {
        std::fs::copy(models().join(f), dir.join(f)).unwrap();
    }
    let map = common::wv3();
    let refused = |second: &str, o: PairOptions| {
        let r = pilotage::nn::regression_pair::fit_pair(
            &dir.join("regression.safetensors"),
            &dir.join(second),
            &dir.join("other-pair.json"),
            &map,
            None,
            o,
            "test",
        );
        r.expect_err("fitted").to_string()
    };
    let e = refused("regression-mse.safetensors", PairOptions::default());
    assert!(e.contains("members[1]") && e.contains("mse"), "{e}");
    assert!(!dir.join("other-pair.json").exists());
    // The fit's own settings out of range are refused by name before any view is read.
    for (o, field, value) in [
        (PairOptions { disagreement: -0.5, ..Default::default() }, "disagreement", "-0.5"),
        (PairOptions { disagreement: f64::NAN, ..Default::default() }, "disagreement", "NaN"),
        (PairOptions { fuse_within_m: -1.0, ..Default::default() }, "fuse_within_m", "-1"),
        (PairOptions { fuse_within_m: f64::INFINITY, ..Default::default() }, "fuse_within_m", "inf"),
        (PairOptions { familiarity_gain: Some(-1.0), ..Default::default() }, "familiarity_gain", "-1"),
        (PairOptions { familiarity_gain: Some(40.0), ..Default::default() }, "familiarity_gain", "40"),
        (PairOptions { views: Some(5), ..Default::default() }, "views", "5"),
        (
            PairOptions { tone: [FrameTone::IDENTITY, FrameTone { lift_to: 250.0 }], ..Default::default() },
            "tone.lift_to",
            "250",
        ),
        (PairOptions { views: Some(50_000), ..Default::default() }, "views", "50000"),
    ] {
        let e = refused("regression-dark.safetensors", o);
        assert!(e.contains(field) && e.contains(value), "{e}");
    }
    assert!(!dir.join("other-pair.json").exists());
    std::fs::remove_dir_all(&dir).ok();
}

/// The shipped pair on the 500 test views of the camera date (seed 11, the photometric mix:
/// `eval regress`'s protocol), beside the shipped single head on the same views: issue 7's
/// bounds, each measured figure in docs/regression.md.
#[test]
fn the_shipped_pair_on_the_other_date() {
    let png = tmp("eval").join("reliability.png");
    let pair = models().join("regression-pair.json");
    let single = models().join("regression.safetensors");
    let r = eval_json(&[
        "--model",
        pair.to_str().unwrap(),
        "--compare",
        single.to_str().unwrap(),
        "--views",
        "500",
        "--seed",
        "11",
        "--png",
        png.to_str().unwrap(),
    ]);
    assert!(png.is_file(), "no reliability plot");
    let models = r["models"].as_array().unwrap();
    let (m, one) = (&models[0], &models[1]);
    eprintln!("{}", serde_json::to_string_pretty(m).unwrap());
    // Issue 7's bound: the mean error at most 8% of the footprint. Measured 12.64 m, 7.45% for
    // the picked raw means (median 5.58 m, p95 18.0 m), 12.41 m, 7.32% for the fix's (the
    // members' means fused where they agree within 40 m; median 5.41 m), the first member
    // reading the frames through `lift:80`; the single head 14.53 m, 8.6%; the members alone
    // 14.73 and 13.98 m. Over 2000 views of seed 11: 12.44 m, 7.35%: the mean's tail is
    // heavy (the 2.8% of views over 100 m off carried half of it), so the bound guards this set
    // against getting worse, and the 2000 views are the figure that shows the 8%.
    assert!(num(m, &["errors", "mean_of_footprint"]) <= 0.08, "{}", m["errors"]);
    assert!(num(m, &["errors_calibrated", "mean_of_footprint"]) <= 0.08, "{}", m["errors_calibrated"]);
    // The pair beats the single head it contains on the same views.
    assert!(num(m, &["errors", "mean_m"]) < num(one, &["errors", "mean_m"]));
    // Both members are picked: measured 161 and 339 of 500 (439 and 761 of the 1200 validation).
    let k = [0, 1].map(|i| m["picked"][i].as_f64().expect("picked counts"));
    assert_eq!(k[0] + k[1], 500.0);
    assert!(k[0] >= 75.0 && k[1] >= 75.0, "{k:?}");
    // Issue 7's calibration bound: nominal ± 5 points at 1σ / 2σ / 3σ. Measured 43.8 / 86.4 /
    // 99.2% (2000 views: 43.8 / 88.2 / 99.05%), the calibration fitted on 1200 validation views
    // (39.3 / 86.5 / 98.9% there, its familiarity gain held at 0; fitted, it is 0 too) over the
    // members' average covariance widened by their disagreement, around the fused mean. 400
    // validation views would hold the 1σ share to only about ±2.4 points (binomial sd),
    // docs/regression.md.
    assert!(m["calibration"]["radial"]["radius"].is_array(), "no quantile recalibration");
    let c: Vec<f64> = (0..3).map(|k| m["coverage_calibrated"][k].as_f64().unwrap()).collect();
    for k in 0..3 {
        assert!((c[k] - NOMINAL_COVERAGE[k]).abs() <= 0.05, "{}σ: {c:?}", k + 1);
    }
    // Measured NLL 6.88 calibrated, 14.48 raw.
    assert_eq!(m["calibration"]["views"], 1200);
    assert!(num(m, &["nll_calibrated"]) < num(m, &["nll_raw"]));
    // The fix source, end to end on the first 50 views, reads what the evaluation read (both
    // members, the pick, both covariances, the disagreement, the calibrations, the tone curve): measured 3.5e-5
    // (3.6e-5 on clean views); bound 1e-4 as for one head.
    assert!(num(m, &["fix_agreement"]) <= 1e-4, "{}", m["fix_agreement"]);
    assert!(num(m, &["latency_ms"]) > 0.0);
}

/// The pair's deployed stage (fitted on clean validation views) on the 500 clean test views:
/// the fixes it returns have the mean squared Mahalanobis distance a filter's NIS test
/// expects, issue 7's 2 ± 0.5. Measured 1.69 inside the filter's 5σ gate (1.84 with those
/// outside it), 95.0% returned; the fix's mean error on these clean views 7.31 m (the picked
/// means' 7.59 m, 4.5% of the footprint; the members alone 9.21 and 12.28 m; the single head:
/// 9.3 m), the returned fixes' 6.72 m.
#[test]
fn the_pairs_deployed_stage_gives_clean_fixes_a_consistent_nis() {
    let pair = models().join("regression-pair.json");
    let png = tmp("clean").join("reliability.png");
    let r =
        eval_json(&["--model", pair.to_str().unwrap(), "--effects", "clean", "--png", png.to_str().unwrap()]);
    let m = &r["models"][0];
    eprintln!("{}", serde_json::to_string_pretty(m).unwrap());
    let d2 = num(m, &["accepted_mean_d2_gated"]);
    assert!((1.5..=2.5).contains(&d2), "{d2}");
    // Returned: bound 0.8× the measured share.
    assert!(num(m, &["accepted"]) >= 0.78);
}

/// `train regress-pair` on copies of the members, with its defaults, writes the shipped
/// pair's card again: the same settings, picks, calibration and quantile map, within the
/// spread between CPUs (the card is what the command makes with no settings given). With
/// `--deployed-effects none`: the deployed stage reads the 1200 views again, rendered clean
/// (another 170 s), and its effect is held by the test above.
#[test]
fn the_pair_command_reproduces_the_shipped_card() {
    let dir = tmp("refit");
    copy_pair(&dir);
    let out = dir.join("refit-pair.json");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(["train", "regress-pair", "--first"])
        .arg(dir.join("regression.safetensors"))
        .arg("--second")
        .arg(dir.join("regression-dark.safetensors"))
        .arg("--out")
        .arg(&out)
        .args(["--deployed-effects", "none"])
        .env("PILOTAGE_DATA", common::data())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let read = |p: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };
    let (a, b) = (read(&models().join("regression-pair.json")), read(&out));
    assert_eq!(a["members"], b["members"]);
    assert_eq!(a["fit"]["picked"], b["fit"]["picked"]);
    for key in ["temperature", "exponent", "familiarity_gain"] {
        let (x, y) = (num(&a["calibration"], &[key]), num(&b["calibration"], &[key]));
        assert!((x - y).abs() <= 1e-6 * x.abs().max(1.0), "{key}: {x} {y}");
    }
    assert_eq!(a["fit"]["views"], b["fit"]["views"]);
    assert_eq!(a["disagreement"], b["disagreement"]);
    assert_eq!(a["fuse_within_m"], 40.0);
    assert_eq!(b["fuse_within_m"], 40.0);
    assert_eq!(a["tone"], b["tone"]);
    assert_eq!(a["tone"][0]["lift_to"], 80.0);
    assert_eq!(a["tone"][1]["lift_to"], 0.0);
    let radii = |v: &serde_json::Value| -> Vec<f64> {
        v["calibration"]["radial"]["radius"].as_array().unwrap().iter().map(|r| r.as_f64().unwrap()).collect()
    };
    let (ra, rb) = (radii(&a), radii(&b));
    assert_eq!(ra.len(), rb.len());
    // 5e-4 of each knot: the knots are quantiles of the 1200 validation views' radii, read
    // through both members' float32 backbones, whose last bits differ between CPUs. The card
    // refitted on an AMD EPYC (AVX2) differs from the shipped one (fitted on an Intel Xeon) by
    // up to 3.7e-5 of a knot (1.4e-5 absolute); the bound is 13x that. A card of other settings
    // is far outside it: a pair read without the tone curve differs by up to 0.165 of a knot.
    for (x, y) in ra.iter().zip(&rb) {
        assert!((x - y).abs() <= 5e-4 * x, "knot {x} refitted as {y}: {ra:?} {rb:?}");
    }
    assert!(b["deployed"].is_null());
    std::fs::remove_dir_all(&dir).ok();
}

/// `train regress-pair` and `eval regress` read `--deployed-effects` alike: an unknown name is
/// refused by both, naming the flag and the value, before any view is rendered.
#[test]
fn both_commands_refuse_an_unknown_deployed_camera() {
    let pair = models().join("regression-pair.json");
    let first = models().join("regression.safetensors");
    let second = models().join("regression-dark.safetensors");
    let out = tmp("effects").join("never-pair.json");
    let runs: [Vec<&str>; 2] = [
        vec![
            "train",
            "regress-pair",
            "--first",
            first.to_str().unwrap(),
            "--second",
            second.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--deployed-effects",
            "foggy",
        ],
        vec!["eval", "regress", "--model", pair.to_str().unwrap(), "--deployed-effects", "foggy"],
    ];
    for args in runs {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
            .args(&args)
            .env("PILOTAGE_DATA", common::data())
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?} succeeded");
        assert!(
            err.contains("--deployed-effects") && err.contains("\"foggy\"") && err.contains("none"),
            "{err}"
        );
        assert!(!err.contains("rendering"), "{err}");
    }
    assert!(!out.exists());
}
