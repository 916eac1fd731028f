//! The Siamese displacement network (issue 5): its geometric read-out against the camera model,
//! and the shipped model on held-out, cross-checked pairs.
#![cfg(feature = "nn")]

use pilotage::camera::{Camera, Intrinsics, Pose};
use pilotage::geo::{LatLon, Ned};
use pilotage::nn::siamese::{THETA_SCALE, procrustes_motion};
use tch::Tensor;

/// The Procrustes read-out turns exact cell correspondences (from the camera model) back into
/// the motion that produced them, for motions across the training range.
#[test]
fn geometric_readout_inverts_the_camera_model() {
    let cam = Camera::nadir(Intrinsics::from_hfov(320, 240, 60f64.to_radians()).unwrap());
    let (iw, ih) = (128.0, 96.0);
    let scale = 320.0 / iw;
    let mut cells = Vec::new();
    for j in 0..12 {
        for i in 0..16 {
            cells
                .push([(8.0 * i as f64 + 3.5 - 0.5 * (iw - 1.0)), (8.0 * j as f64 + 3.5 - 0.5 * (ih - 1.0))]);
        }
    }
    let p = Tensor::from_slice(&cells.iter().flatten().map(|&v| v as f32).collect::<Vec<_>>()).view([192, 2]);
    for (k, &(dx, dy, dth_deg, yaw_deg, alt)) in [
        (10.0, 0.0, 0.0, 0.0, 120.0),
        (0.0, -25.0, 0.0, 37.0, 100.0),
        (-30.0, 40.0, 20.0, -120.0, 150.0),
        (15.0, 5.0, -28.0, 200.0, 80.0),
    ]
    .iter()
    .enumerate()
    {
        let yaw = f64::to_radians(yaw_deg);
        let pose1 =
            Pose { position: LatLon::from_deg(40.1, -105.1), altitude_agl: alt, roll: 0.0, pitch: 0.0, yaw };
        let pose2 = Pose { yaw: yaw + f64::to_radians(dth_deg), ..pose1 };
        let (s, c) = yaw.sin_cos();
        let (dn, de) = (dx * c - dy * s, dx * s + dy * c);
        let cx = 0.5 * (320.0 - 1.0);
        let cy = 0.5 * (240.0 - 1.0);
        let mut q = Vec::new();
        for [x, y] in &cells {
            // Input px from the centre → camera px → ground → frame 2 px → input px.
            let (u, v) = (cx + x * scale, cy + y * scale);
            let g = cam.pixel_to_ground(&pose1, u, v).unwrap();
            let (u2, v2) = cam.ground_to_pixel(&pose2, Ned::new(g.n - dn, g.e - de, 0.0)).unwrap();
            q.push(((u2 - cx) / scale) as f32);
            q.push(((v2 - cy) / scale) as f32);
        }
        let q = Tensor::from_slice(&q).view([1, 192, 2]);
        let w = Tensor::ones([1, 192], (tch::Kind::Float, tch::Device::Cpu));
        let (geo, _, rms) = procrustes_motion(&p, &q, &w, iw);
        let g = Vec::<f32>::try_from(geo.flatten(0, -1)).unwrap();
        let footprint = 320.0 * alt / cam.intrinsics.fx;
        let want = [dx / footprint, dy / footprint, f64::to_radians(dth_deg) / THETA_SCALE];
        for i in 0..3 {
            // f32 arithmetic over ±64 px: 1e-4 of the footprint / of 30° is far below any
            // error the network makes (issue 5 asks for 5% and 2°).
            assert!((g[i] as f64 - want[i]).abs() < 1e-4, "case {k} output {i}: {} vs {}", g[i], want[i]);
        }
        assert!(rms.double_value(&[0]) < 1e-4, "case {k}: exact correspondences fit exactly");
    }
}

use pilotage::eval::vo::{set_pairs, standard_sets};
use pilotage::nn::train::evaluate;
use pilotage::nn::{NnError, PairConfig, SiameseDisplacementNet};
use std::path::{Path, PathBuf};

/// (median translation % of the footprint, median rotation °, 1σ coverage low, high): issue
/// 5's bounds (≤ 5%, ≤ 2°, 60–76%). The shipped model with its read-out gate measured
/// 0.87% of the footprint, 1.02° and 64% within 1σ on this test's pairs (release build; the head
/// alone, without the gate: 1.64%, 2.47°, 68%).
const SIAMESE_BOUNDS: (f64, f64, f64, f64) = (5.0, 2.0, 0.60, 0.76);

fn model_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/models/siamese.safetensors")
}

fn wv3() -> Box<dyn pilotage::map::MapSource> {
    pilotage::map::open(&pilotage::data_dir().join("tiles/wv3")).expect("run scripts/setup first")
}

/// The shipped model on 200 held-out pairs of the training distribution (mixed effects,
/// displacement 0–50% of the footprint, turn ±30°), drawn with a seed the training never used.
#[test]
fn shipped_model_on_held_out_pairs() {
    let (net, card) = SiameseDisplacementNet::load(&model_path(), tch::Device::Cpu).unwrap();
    assert_eq!(card.kind, pilotage::nn::siamese::CARD_KIND);
    let map = wv3();
    let mixed = standard_sets().into_iter().find(|s| s.name == "mixed").unwrap();
    let pairs = set_pairs(map.as_ref(), PairConfig::default(), &mixed, 200, 11).unwrap();
    let (m, _) = evaluate(&net, &pairs).unwrap();
    eprintln!("{m:?}");
    // Bounds: see SIAMESE_BOUNDS below.
    let b = SIAMESE_BOUNDS;
    assert!(
        m.median_translation_pct <= b.0,
        "median translation {:.2}% of the footprint",
        m.median_translation_pct
    );
    assert!(m.median_rotation_deg <= b.1, "median rotation {:.2}°", m.median_rotation_deg);
    assert!((b.2..=b.3).contains(&m.within_1sigma_all), "within 1σ {:.3}", m.within_1sigma_all);
}

/// A frame of the wrong size, a truncated weights file, a card of another architecture and a
/// missing card each give an error that names the problem (and the file).
#[test]
fn bad_model_files_and_frames_are_clear_errors() {
    let (net, _) = SiameseDisplacementNet::load(&model_path(), tch::Device::Cpu).unwrap();
    let frame = vec![128u8; 300 * 240];
    match net.predict(&frame, &frame, 300, 240) {
        Err(NnError::BadInput { what, got, .. }) => assert!(what.contains("frame size") && got == "300×240"),
        other => panic!("wrong-size frame: {:?}", other.map(|_| ())),
    }
    match net.predict(&frame[..1000], &frame, 320, 240) {
        Err(NnError::BadInput { what: "frame", .. }) => {}
        other => panic!("short frame: {:?}", other.map(|_| ())),
    }
    let dir = std::env::temp_dir().join(format!("pilotage-siamese-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let weights = std::fs::read(model_path()).unwrap();
    let card = std::fs::read_to_string(model_path().with_extension("json")).unwrap();
    // Truncated weights.
    let t = dir.join("truncated.safetensors");
    std::fs::write(&t, &weights[..weights.len() / 2]).unwrap();
    std::fs::write(t.with_extension("json"), &card).unwrap();
    let e = SiameseDisplacementNet::load(&t, tch::Device::Cpu).err().expect("truncated file loads");
    assert!(e.to_string().contains("truncated.safetensors"), "{e}");
    // Another architecture: the card says 8 base channels, the weights hold 16.
    let o = dir.join("other.safetensors");
    std::fs::write(&o, &weights).unwrap();
    std::fs::write(o.with_extension("json"), card.replace("\"base_channels\": 16", "\"base_channels\": 8"))
        .unwrap();
    let e = SiameseDisplacementNet::load(&o, tch::Device::Cpu).err().expect("other architecture loads");
    let msg = e.to_string();
    assert!(msg.contains("other.safetensors") && msg.contains("this architecture needs"), "{msg}");
    // No card.
    let n = dir.join("nocard.safetensors");
    std::fs::write(&n, &weights).unwrap();
    let e = SiameseDisplacementNet::load(&n, tch::Device::Cpu).err().expect("a model without its card loads");
    assert!(e.to_string().contains("nocard.json"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The read-out gate (fitted after training on the validation pairs, kept in the card): where
/// the trained fit's residual is small the prediction is the refined read-out's own motion
/// with the head's σ scaled, elsewhere the head's. `train siamese --fit-readout-gate` on a
/// copy reproduces the shipped card's gate without touching the weights, and a bad gate in a
/// card is an error that names the field and the card.
#[test]
fn the_readout_gate_is_reproducible_and_checked() {
    let (net, card) = SiameseDisplacementNet::load(&model_path(), tch::Device::Cpu).unwrap();
    let shipped = card.readout_gate.expect("the shipped card has a read-out gate");
    assert_eq!(net.readout_gate, Some(shipped));
    let map = wv3();
    let mixed = standard_sets().into_iter().find(|s| s.name == "mixed").unwrap();
    let pairs = set_pairs(map.as_ref(), PairConfig::default(), &mixed, 64, 5).unwrap();
    let prepared: Vec<_> = pairs
        .iter()
        .map(|p| (net.prepare(&p.f1, 320, 240).unwrap(), net.prepare(&p.f2, 320, 240).unwrap()))
        .collect();
    let reads = net.readout_prepared(&prepared).unwrap();
    let gated = net.predict_prepared(&prepared).unwrap();
    let mut taken = 0;
    for (r, g) in reads.iter().zip(&gated) {
        if r.fit_rms <= shipped.max_fit_rms {
            taken += 1;
            assert_eq!((g.dx, g.dy, g.dtheta), (r.fit.dx, r.fit.dy, r.fit.dtheta));
            for ((s, k), h) in g.sigma.iter().zip(shipped.sigma_scale).zip(r.head.sigma) {
                assert!((s - k * h).abs() <= 1e-12 * s.max(1.0), "{r:?}");
            }
        } else {
            assert_eq!(*g, r.head, "{r:?}");
        }
    }
    assert!((32..64).contains(&taken), "the read-out answered {taken} of 64");
    // Without the gate the network answers with its head.
    let mut bare = net;
    bare.readout_gate = None;
    let heads = bare.predict_prepared(&prepared).unwrap();
    assert!(heads.iter().zip(&reads).all(|(h, r)| *h == r.head));

    let dir = std::env::temp_dir().join(format!("pilotage-siamese-gate-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let copy = dir.join("copy.safetensors");
    std::fs::copy(model_path(), &copy).unwrap();
    let text = std::fs::read_to_string(model_path().with_extension("json")).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v.as_object_mut().unwrap().remove("readout_gate");
    std::fs::write(copy.with_extension("json"), serde_json::to_string_pretty(&v).unwrap()).unwrap();
    assert!(SiameseDisplacementNet::load(&copy, tch::Device::Cpu).unwrap().0.readout_gate.is_none());
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(["train", "siamese", "--fit-readout-gate", "--threads", "2", "--out"])
        .arg(&copy)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(std::fs::read(&copy).unwrap(), std::fs::read(model_path()).unwrap(), "weights rewritten");
    let refit = SiameseDisplacementNet::load(&copy, tch::Device::Cpu).unwrap().0.readout_gate.unwrap();
    assert_eq!(refit.pairs, shipped.pairs);
    assert!((refit.max_fit_rms / shipped.max_fit_rms - 1.0).abs() < 1e-3, "{refit:?} vs {shipped:?}");
    for i in 0..3 {
        assert!((refit.sigma_scale[i] / shipped.sigma_scale[i] - 1.0).abs() < 1e-3, "{refit:?}");
    }
    // A bad gate in a card: the field, the value and the card's path.
    for (field, value) in
        [("max_fit_rms", serde_json::json!(-0.1)), ("sigma_scale", serde_json::json!([1.0, 0.0, 1.0]))]
    {
        let mut bad = serde_json::from_str::<serde_json::Value>(&text).unwrap();
        bad["readout_gate"][field] = value;
        std::fs::write(copy.with_extension("json"), serde_json::to_string_pretty(&bad).unwrap()).unwrap();
        let e = SiameseDisplacementNet::load(&copy, tch::Device::Cpu)
            .err()
            .expect("a bad gate loads")
            .to_string();
        assert!(e.contains(&format!("readout_gate.{field}")) && e.contains("copy.json"), "{e}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// Save then load gives the same predictions, bit for bit.
#[test]
fn save_and_load_round_trip() {
    let (net, card) = SiameseDisplacementNet::load(&model_path(), tch::Device::Cpu).unwrap();
    let dir = std::env::temp_dir().join(format!("pilotage-siamese-rt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("copy.safetensors");
    net.save(&p, card.training.clone()).unwrap();
    let (back, _) = SiameseDisplacementNet::load(&p, tch::Device::Cpu).unwrap();
    let map = wv3();
    let s =
        pilotage::nn::PairSampler::new(map.as_ref(), PairConfig::default(), pilotage::nn::Region::HeldOut)
            .unwrap();
    let pair = s.sample(5).unwrap();
    let a = net.predict(&pair.f1, &pair.f2, 320, 240).unwrap();
    let b = back.predict(&pair.f1, &pair.f2, 320, 240).unwrap();
    assert_eq!(a, b);
    std::fs::remove_dir_all(&dir).ok();
}
