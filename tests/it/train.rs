//! `pilotage train siamese`'s loop (issue 5): a checkpoint after every epoch, resume from it,
//! and refusal to resume a different run. A tiny run (2 + 1 epochs of 64 pairs): what is
//! tested is the bookkeeping, not what the network learns (fixtures/models/README.md).
#![cfg(feature = "nn")]

use pilotage::nn::SiameseDisplacementNet;
use pilotage::nn::train::{TrainConfig, TrainState, checkpoint_path, train};

fn card(path: &std::path::Path) -> TrainState {
    let text = std::fs::read_to_string(path.with_extension("json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    serde_json::from_value(v["training"].clone()).unwrap()
}

#[test]
fn checkpoints_resume_and_refuse_another_run() {
    tch::set_num_threads(1);
    let map = pilotage::map::open(&pilotage::data_dir().join("tiles/wv3")).expect("run scripts/setup first");
    let dir = std::env::temp_dir().join(format!("pilotage-train-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("tiny.safetensors");
    let cfg =
        TrainConfig { epochs: 2, batch: 8, pairs_per_epoch: 64, val_pairs: 48, ..TrainConfig::default() };
    let st = train(map.as_ref(), &cfg, tch::Device::Cpu, &out, false, "test", &mut ()).unwrap();
    assert_eq!(st.epoch, 2);
    assert_eq!(st.history.len(), 2);
    let ckpt = checkpoint_path(&out);
    assert!(out.exists() && ckpt.exists(), "model and checkpoint written");
    let first = card(&ckpt);
    assert_eq!(first.epoch, 2);
    for r in &first.history {
        assert!(r.train_nll.is_finite() && r.val.pairs == 48, "{r:?}");
    }
    // Resume to 3 epochs: the first two records are kept as they were, one more is added.
    let more = TrainConfig { epochs: 3, ..cfg.clone() };
    let st = train(map.as_ref(), &more, tch::Device::Cpu, &out, true, "test --resume", &mut ()).unwrap();
    assert_eq!(st.epoch, 3);
    assert_eq!(st.history.len(), 3);
    for (a, b) in first.history.iter().zip(&st.history) {
        assert_eq!((a.epoch, a.train_nll.to_bits()), (b.epoch, b.train_nll.to_bits()));
    }
    assert_eq!(card(&ckpt).epoch, 3);
    // The best model loads, with the read-out gate fitted on the 48 validation pairs after the
    // last epoch (the checkpoint has none: it is what training resumes from).
    let (net, _) = SiameseDisplacementNet::load(&out, tch::Device::Cpu).unwrap();
    assert_eq!(net.config, cfg.net);
    let g = net.readout_gate.expect("a read-out gate");
    assert_eq!((g.pairs, g.seed), (48, cfg.seed));
    assert!(g.max_fit_rms >= 0.0 && g.sigma_scale.iter().all(|k| k.is_finite() && *k > 0.0), "{g:?}");
    assert!(g.median_rotation_gated_deg <= g.median_rotation_head_deg, "{g:?}");
    assert!(SiameseDisplacementNet::load(&ckpt, tch::Device::Cpu).unwrap().0.readout_gate.is_none());
    // Resuming with another seed is refused, naming the checkpoint's card.
    let other = TrainConfig { epochs: 4, seed: 2, ..cfg.clone() };
    let e = train(map.as_ref(), &other, tch::Device::Cpu, &out, true, "x", &mut ())
        .expect_err("resumed another run");
    assert!(e.to_string().contains("tiny.ckpt.json"), "{e}");
    // Bad settings are errors that name the field.
    let bad = TrainConfig { batch: 1, ..cfg };
    let e =
        train(map.as_ref(), &bad, tch::Device::Cpu, &out, false, "x", &mut ()).expect_err("batch 1 trained");
    assert!(e.to_string().contains("batch"), "{e}");
    // Too few validation pairs for the gate: refused before any training, naming the field.
    let few = TrainConfig { val_pairs: 16, ..more };
    let e =
        train(map.as_ref(), &few, tch::Device::Cpu, &out, false, "x", &mut ()).expect_err("gate on 16 pairs");
    assert!(e.to_string().contains("val_pairs = 16") && e.to_string().contains("readout_gate"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[cfg(all(feature = "vision", feature = "rerun"))]
#[test]
fn the_cli_names_a_bad_device_and_prints_its_config() {
    let bin = env!("CARGO_BIN_EXE_pilotage");
    let o = std::process::Command::new(bin)
        .args(["train", "siamese", "--out", "/tmp/never.safetensors", "--device", "tpu"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("device") && err.contains("tpu"), "{err}");
    let o = std::process::Command::new(bin)
        .args(["train", "siamese", "--out", "/tmp/never.safetensors", "--print-config", "--epochs", "3"])
        .output()
        .unwrap();
    assert!(o.status.success());
    let cfg: TrainConfig = toml::from_str(&String::from_utf8_lossy(&o.stdout)).unwrap();
    assert_eq!(cfg.epochs, 3);
}

/// A settings file for `train regress` that names one field keeps every other at its
/// documented default: the matched pairs of the learnt whitening among them (a file without
/// `matched_pairs` used to train with the bank's PCA whitening instead, silently).
#[cfg(all(feature = "vision", feature = "rerun"))]
#[test]
fn a_regression_settings_file_keeps_the_other_defaults() {
    use pilotage::nn::regression::RegressionTrainConfig;
    let dir = std::env::temp_dir().join(format!("pilotage-regress-config-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("mixed.toml");
    std::fs::write(&file, "effects = \"mixed\"\n").unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(["train", "regress", "--out", "/tmp/never.safetensors", "--print-config", "--config"])
        .arg(&file)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let cfg: RegressionTrainConfig = toml::from_str(&String::from_utf8_lossy(&o.stdout)).unwrap();
    let d = RegressionTrainConfig::default();
    assert_eq!(cfg.effects, pilotage::nn::pairs::Effects::Mixed);
    assert_eq!((cfg.matched_pairs, d.matched_pairs), (8_000, 8_000));
    assert_eq!((cfg.bank_views, cfg.epochs, cfg.seed), (d.bank_views, d.epochs, d.seed));
    std::fs::remove_dir_all(&dir).ok();
}

/// The defaults are the shipped head's: `RegressionConfig::default()` is the shipped card's
/// reading field for field, and `RegressionTrainConfig::default()` its training's settings
/// (but where the recipe's record differs by design: the epochs read without the looks, whose
/// weights the card's `config` holds, and the training's own calibration was the spread, the
/// quantile map fitted after it), so `train regress --out X` with no other flag trains it.
#[test]
fn the_regression_defaults_are_the_shipped_card() {
    use pilotage::nn::regression::{CalibrationMode, RegressionConfig, RegressionTrainConfig};
    let models = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/models");
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(models.join("regression.json")).unwrap()).unwrap();
    let shipped: RegressionConfig = serde_json::from_value(card["config"].clone()).unwrap();
    assert_eq!(RegressionConfig::default(), shipped);
    // Every setting the record holds (a setting added since, such as the camera's dark share,
    // is at its neutral default in the record's absence).
    fn same(default: &serde_json::Value, record: &serde_json::Value, at: &str) {
        match record.as_object() {
            Some(o) => o.iter().for_each(|(k, v)| same(&default[k], v, &format!("{at}.{k}"))),
            None => assert_eq!(default, record, "training setting {at}"),
        }
    }
    let d = serde_json::to_value(RegressionTrainConfig::default()).unwrap();
    let trained = card["training"]["config"].as_object().unwrap();
    for (k, v) in trained {
        if !["net", "calibration", "init_backbone"].contains(&k.as_str()) {
            same(&d[k], v, k);
        }
    }
    assert_eq!(d["camera"]["dark_share"], 0.0);
    assert_eq!(RegressionTrainConfig::default().calibration, CalibrationMode::Quantile);
    // The epochs read the views as the shipped head was trained: no looks, no refinement.
    let net = &trained["net"];
    assert_eq!((net["mirror_weight"].as_f64(), net["whitening"].as_f64()), (Some(0.0), Some(0.01)));
    assert_eq!(net["flat_field"], true);
}

/// `pilotage train retrieval`'s loop: the same bookkeeping (checkpoint every epoch, resume
/// keeps the history, another seed refused, bad settings named), on a tiny run of 2 + 1
/// epochs of 3 batches.
#[cfg(feature = "vision")]
#[test]
fn retrieval_training_checkpoints_resumes_and_refuses_another_run() {
    use pilotage::nn::retrieval::{RetrievalTrainConfig, RetrievalTrainState, checkpoint_path, train};
    tch::set_num_threads(1);
    let data = pilotage::data_dir();
    let cam = pilotage::map::open(&data.join("tiles/wv3")).expect("run scripts/setup first");
    let reference = pilotage::map::open(&data.join("tiles/wv2")).unwrap();
    let dir = std::env::temp_dir().join(format!("pilotage-train-retrieval-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("tiny.safetensors");
    let cfg = RetrievalTrainConfig {
        epochs: 2,
        batch: 8,
        batches_per_epoch: 3,
        val_queries: 8,
        batch_rotations: true,
        net: pilotage::nn::DescriptorConfig { base_channels: 8, ..Default::default() },
        ..RetrievalTrainConfig::default()
    };
    let st = train(cam.as_ref(), reference.as_ref(), &cfg, tch::Device::Cpu, &out, false, "test", &mut ())
        .unwrap();
    assert_eq!((st.epoch, st.history.len()), (2, 2));
    for r in &st.history {
        // 8 views: 56 triplets; the loss of unit descriptors is ln(1 + e^(10 Δd)) with |Δd| ≤ 2.
        assert!(r.train_loss.is_finite() && r.train_loss < 20.1 && r.val.queries == 8, "{r:?}");
        assert!((1.0..10.0).contains(&r.gem_p), "{r:?}");
    }
    let ckpt = checkpoint_path(&out);
    assert!(out.exists() && ckpt.exists());
    let more = RetrievalTrainConfig { epochs: 3, ..cfg.clone() };
    let st2 = train(cam.as_ref(), reference.as_ref(), &more, tch::Device::Cpu, &out, true, "resume", &mut ())
        .unwrap();
    assert_eq!(st2.history.len(), 3);
    for (a, b) in st.history.iter().zip(&st2.history) {
        assert_eq!(a.train_loss.to_bits(), b.train_loss.to_bits());
    }
    let text = std::fs::read_to_string(ckpt.with_extension("json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let saved: RetrievalTrainState = serde_json::from_value(v["training"].clone()).unwrap();
    assert_eq!(saved.epoch, 3);
    let other = RetrievalTrainConfig { epochs: 4, seed: 9, ..cfg.clone() };
    let e = train(cam.as_ref(), reference.as_ref(), &other, tch::Device::Cpu, &out, true, "x", &mut ())
        .expect_err("resumed another run");
    assert!(e.to_string().contains("tiny.ckpt.json"), "{e}");
    let bad = RetrievalTrainConfig { alpha: 0.0, ..cfg.clone() };
    let e = train(cam.as_ref(), reference.as_ref(), &bad, tch::Device::Cpu, &out, false, "x", &mut ())
        .expect_err("alpha 0 trained");
    assert!(e.to_string().contains("alpha"), "{e}");
    // Fine-tuning from the model on map ground only (every batch's views from the reference
    // date, anywhere in the area): it loads the model and trains.
    let tuned = dir.join("tuned.safetensors");
    let ft = RetrievalTrainConfig { epochs: 1, map_ground: 1.0, init: Some(out.clone()), ..cfg.clone() };
    let st3 = train(cam.as_ref(), reference.as_ref(), &ft, tch::Device::Cpu, &tuned, false, "tune", &mut ())
        .unwrap();
    assert!(tuned.exists() && st3.history[0].train_loss.is_finite(), "{:?}", st3.history);
    let bad = RetrievalTrainConfig { map_ground: 1.5, ..ft.clone() };
    let e = train(cam.as_ref(), reference.as_ref(), &bad, tch::Device::Cpu, &tuned, false, "x", &mut ())
        .expect_err("map_ground 1.5 trained");
    assert!(e.to_string().contains("map_ground") && e.to_string().contains("1.5"), "{e}");
    // A model of other network settings (width 8, not 16) is refused as the start.
    let other_net = RetrievalTrainConfig { net: pilotage::nn::DescriptorConfig::default(), ..ft };
    let e =
        train(cam.as_ref(), reference.as_ref(), &other_net, tch::Device::Cpu, &tuned, false, "x", &mut ())
            .expect_err("init from another network");
    assert!(e.to_string().contains("init") && e.to_string().contains("tiny.safetensors"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `train regress` on a tiny budget: a head over the shipped descriptor, its looks, calibration
/// and stage fitted at the end, checkpoint, resume, refusal of another run and of bad
/// settings, with the loss finite and the card complete.
#[test]
fn regression_training_checkpoints_resumes_and_refuses_another_run() {
    use pilotage::nn::regression::{
        Loss, RegressionConfig, RegressionNet, RegressionTrainConfig, checkpoint_path, train,
    };
    tch::set_num_threads(1);
    let data = pilotage::data_dir();
    let cam = pilotage::map::open(&data.join("tiles/wv3")).expect("run scripts/setup first");
    let reference = pilotage::map::open(&data.join("tiles/wv2")).unwrap();
    let dir = std::env::temp_dir().join(format!("pilotage-train-regress-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("head.safetensors");
    let backbone =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/models/retrieval.safetensors");
    let cfg = RegressionTrainConfig {
        epochs: 2,
        batch: 16,
        bank_views: 160,
        // The whitening learnt from 200 matched pairs (camera views west of the held-out part
        // and the carried map at their places), more than the descriptor's D = 128; the bank's
        // views centre it.
        matched_pairs: 200,
        // 20: the least the quantile map takes.
        val_views: 20,
        init_backbone: Some(backbone.clone()),
        net: RegressionConfig { anchors: 32, ..Default::default() },
        ..RegressionTrainConfig::default()
    };
    let st = train(reference.as_ref(), cam.as_ref(), &cfg, tch::Device::Cpu, &out, false, "test", &mut ())
        .unwrap();
    assert_eq!((st.epoch, st.history.len()), (2, 2));
    for r in &st.history {
        assert!(r.train_loss.is_finite() && r.val.views == 20 && r.val.mean_m.is_finite(), "{r:?}");
    }
    assert!(checkpoint_path(&out).exists());
    let (_, card) = RegressionNet::load(&out, tch::Device::Cpu).unwrap();
    assert!(card.calibration.is_some() && card.backbone.is_some());
    // Read as the defaults say at the end: the looks' prototypes fitted on the carried map, the
    // refinement, the quantile map.
    assert_eq!(
        (card.config.mirror_weight, card.config.turn_weight, card.config.refine_scale),
        (1.0, 0.4, 0.1)
    );
    assert!(card.calibration.unwrap().radial.is_some(), "no quantile map");
    // The deployed camera's stage, when any of the 20 clean views passes the 60 m limit.
    if let Some(d) = card.deployed {
        assert!(d.scale.is_finite() && d.scale > 0.0 && d.views == 20 && d.kept > 0, "{d:?}");
    }
    // The whitening travels in the head file: a fresh load predicts what the trained head did
    // on its validation views, and the head was fitted with the default shrinkage.
    assert_eq!(card.config.whitening, 0.01);
    let tensors = tch::Tensor::read_safetensors(&out).unwrap();
    let names: Vec<&str> = tensors.iter().map(|(n, _)| n.as_str()).collect();
    assert!(names.contains(&"whiten.mean") && names.contains(&"whiten.matrix"), "{names:?}");
    let matrix = &tensors.iter().find(|(n, _)| n == "whiten.matrix").unwrap().1;
    assert!(matrix.abs().sum(tch::Kind::Double).double_value(&[]) > 1.0, "the whitening was never fitted");
    // Too few matched pairs for a learnt whitening of D 128: the field is named.
    let e = RegressionTrainConfig { matched_pairs: 100, ..cfg.clone() }.validate().unwrap_err();
    assert!(e.to_string().contains("matched_pairs") && e.to_string().contains("100"), "{e}");
    // Without matched pairs the whitening is the bank's PCA, and it needs more bank views than
    // D 128: the field is named.
    let few = RegressionTrainConfig { bank_views: 64, matched_pairs: 0, ..cfg.clone() };
    let e = train(
        reference.as_ref(),
        cam.as_ref(),
        &few,
        tch::Device::Cpu,
        &dir.join("few.safetensors"),
        false,
        "x",
        &mut (),
    )
    .expect_err("whitened 128-D descriptors on 64 views");
    assert!(e.to_string().contains("whitening") && e.to_string().contains("64 bank views"), "{e}");
    // The head file holds no backbone: it is a fraction of the descriptor's size.
    assert!(std::fs::metadata(&out).unwrap().len() * 4 < std::fs::metadata(&backbone).unwrap().len());
    let more = RegressionTrainConfig { epochs: 3, ..cfg.clone() };
    let st2 = train(reference.as_ref(), cam.as_ref(), &more, tch::Device::Cpu, &out, true, "resume", &mut ())
        .unwrap();
    assert_eq!(st2.history.len(), 3);
    // The resumed run keeps the first run's record (read back from the checkpoint's JSON card,
    // whose float parsing may land one ulp off: serde_json is built without float_roundtrip).
    for (a, b) in st.history.iter().zip(&st2.history) {
        assert!((a.train_loss - b.train_loss).abs() <= 1e-12 * a.train_loss.abs(), "{a:?} {b:?}");
    }
    let other = RegressionTrainConfig { loss: Loss::Mse, epochs: 4, ..cfg.clone() };
    let e = train(reference.as_ref(), cam.as_ref(), &other, tch::Device::Cpu, &out, true, "x", &mut ())
        .expect_err("resumed another run");
    assert!(e.to_string().contains("head.ckpt.json"), "{e}");
    // Without the descriptor model to read: the field is named.
    let bad = RegressionTrainConfig { init_backbone: None, ..cfg.clone() };
    let e = train(reference.as_ref(), cam.as_ref(), &bad, tch::Device::Cpu, &out, false, "x", &mut ())
        .expect_err("trained without a backbone");
    assert!(e.to_string().contains("init_backbone"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Every shipped model card carries the card format this build reads (`nn::CARD_FORMAT`), and
/// a card of another format, or of none (a card from before the format), is refused on load
/// naming the card file and the value, for each kind of model: the Siamese VO network, the
/// place descriptor, the position regressor and the regression pair.
#[test]
fn every_card_carries_the_format_this_build_reads() {
    use pilotage::nn::CARD_FORMAT;
    use pilotage::nn::descriptor::DescriptorNet;
    use pilotage::nn::regression::RegressionNet;
    use pilotage::nn::regression_pair::RegressionPair;
    let models = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/models");
    let dir = std::env::temp_dir().join(format!("pilotage-card-format-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for e in std::fs::read_dir(&models).unwrap() {
        let p = e.unwrap().path();
        if matches!(p.extension().and_then(|x| x.to_str()), Some("json" | "safetensors")) {
            std::fs::copy(&p, dir.join(p.file_name().unwrap())).unwrap();
        }
    }
    type Load = fn(&std::path::Path) -> Result<(), String>;
    let loads: [(&str, Load); 4] = [
        ("siamese", |p| {
            SiameseDisplacementNet::load(p, tch::Device::Cpu).map(drop).map_err(|e| e.to_string())
        }),
        ("retrieval", |p| DescriptorNet::load(p, tch::Device::Cpu).map(drop).map_err(|e| e.to_string())),
        ("regression", |p| RegressionNet::load(p, tch::Device::Cpu).map(drop).map_err(|e| e.to_string())),
        ("regression-pair", |p| RegressionPair::load(p).map(drop).map_err(|e| e.to_string())),
    ];
    for (name, load) in loads {
        let weights = dir.join(format!("{name}.safetensors"));
        let card = dir.join(format!("{name}.json"));
        let text = std::fs::read_to_string(&card).unwrap();
        let shipped: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(shipped["format"], CARD_FORMAT, "{name}.json");
        load(&weights).unwrap_or_else(|e| panic!("{name}: {e}"));
        let mut v = shipped.clone();
        // A newer format, and the older one (whose regression cards held the heads removed since).
        for other in [CARD_FORMAT + 1, CARD_FORMAT - 1] {
            v["format"] = other.into();
            std::fs::write(&card, v.to_string()).unwrap();
            let e = load(&weights).expect_err("loaded a card of another format");
            assert!(e.contains(&format!("{name}.json")) && e.contains(&format!("format = {other}")), "{e}");
        }
        v.as_object_mut().unwrap().remove("format");
        std::fs::write(&card, v.to_string()).unwrap();
        let e = load(&weights).expect_err("loaded a card without a format");
        assert!(e.contains(&format!("{name}.json")) && e.contains("no format"), "{e}");
        std::fs::write(&card, text).unwrap();
    }
    // The other shipped cards carry it too.
    for f in ["regression-dark", "regression-dark-backbone", "regression-mse", "regression-euclidean"] {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(models.join(format!("{f}.json"))).unwrap())
                .unwrap();
        assert_eq!(v["format"], CARD_FORMAT, "{f}.json");
    }
    std::fs::remove_dir_all(&dir).ok();
}
