//! One direct regression fix on CPU, one libtorch thread: the north-up view of a 320×240
//! frame, the network (frozen descriptor backbone + anchors head), and the whole fix; with the
//! shipped card's side discs, their mirror images and quarter turns (three discs, each also
//! mirrored and turned a quarter either way, their logits combined on the anchors), without the
//! quarter turns, without the mirror images either, and with the
//! centre disc alone; and the pair of heads read as one (`nn::regression_pair`).
//! `cargo bench --bench regression` (figures in docs/regression.md). Frames: 32 test views of
//! the camera date.

use criterion::{Criterion, criterion_group, criterion_main};
use pilotage::eval::regress::{RegressEvalConfig, test_set};
use pilotage::fix::regression::{Regression, RegressionFixConfig};
use pilotage::nn::regression::camera_input;
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    tch::set_num_threads(1);
    let data = pilotage::data_dir();
    let cam = pilotage::map::open(&data.join("tiles/wv3"))
        .unwrap_or_else(|e| panic!("{e}: run scripts/setup first"));
    let model =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/models/regression.safetensors");
    let r = Regression::load(&model, RegressionFixConfig::default()).unwrap();
    let set =
        test_set(cam.as_ref(), r.card(), &RegressEvalConfig { views: 32, seed: 5, ..Default::default() })
            .unwrap();
    // The same head reading the centre disc alone, the side discs without their mirror
    // images, and the side discs with their mirror images but no quarter turns: what each look
    // costs.
    let variant = |side_discs: bool, mirror_weight: f64| {
        let (mut net, mut card) =
            pilotage::nn::regression::RegressionNet::load(&model, tch::Device::Cpu).unwrap();
        (net.config.side_discs, card.config.side_discs) = (side_discs, side_discs);
        (net.config.mirror_weight, card.config.mirror_weight) = (mirror_weight, mirror_weight);
        (net.config.turn_weight, card.config.turn_weight) = (0.0, 0.0);
        Regression::new(net, card, RegressionFixConfig::default()).unwrap()
    };
    let (centre, plain, unturned) = (variant(false, 0.0), variant(true, 0.0), variant(true, 1.0));
    let discs = set.discs.clone().expect("the shipped card reads side discs");
    let mut g = c.benchmark_group("regression_fix_320x240");
    let mut i = 0;
    g.bench_function("whole fix", |b| {
        b.iter(|| {
            let v = &set.views[i % set.views.len()];
            i += 1;
            black_box(r.locate(&v.frame, v.width, v.height, v.mpp_measured, v.heading_measured).unwrap())
        })
    });
    // The pair (`fixtures/models/regression-pair.json`): both members read the frame, the
    // sharper prediction is the fix.
    let pair_card = model.with_file_name("regression-pair.json");
    let pair = Regression::load(&pair_card, RegressionFixConfig::default()).unwrap();
    g.bench_function("whole fix, pair", |b| {
        b.iter(|| {
            let v = &set.views[i % set.views.len()];
            i += 1;
            black_box(pair.locate(&v.frame, v.width, v.height, v.mpp_measured, v.heading_measured).unwrap())
        })
    });
    g.bench_function("whole fix, centre disc", |b| {
        b.iter(|| {
            let v = &set.views[i % set.views.len()];
            i += 1;
            black_box(centre.locate(&v.frame, v.width, v.height, v.mpp_measured, v.heading_measured).unwrap())
        })
    });
    g.bench_function("whole fix, no mirror images", |b| {
        b.iter(|| {
            let v = &set.views[i % set.views.len()];
            i += 1;
            black_box(plain.locate(&v.frame, v.width, v.height, v.mpp_measured, v.heading_measured).unwrap())
        })
    });
    g.bench_function("whole fix, no quarter turns", |b| {
        b.iter(|| {
            let v = &set.views[i % set.views.len()];
            i += 1;
            black_box(
                unturned.locate(&v.frame, v.width, v.height, v.mpp_measured, v.heading_measured).unwrap(),
            )
        })
    });
    g.bench_function("three discs' views", |b| {
        b.iter(|| {
            let v = &set.views[i % set.views.len()];
            i += 1;
            black_box(pilotage::nn::regression::camera_discs(r.config(), v).unwrap())
        })
    });
    g.bench_function("network and combination, three discs", |b| {
        b.iter(|| {
            let d = &discs[i % discs.len()];
            i += 1;
            black_box(r.net().predict_discs(std::slice::from_ref(d)).unwrap())
        })
    });
    g.bench_function("north-up view", |b| {
        b.iter(|| {
            let v = &set.views[i % set.views.len()];
            i += 1;
            black_box(camera_input(r.config(), v).unwrap())
        })
    });
    // The flat field (`RegressionConfig::flat_field`, off in the shipped card): fitting the
    // lens law to one frame and taking it out.
    g.bench_function("flat field", |b| {
        b.iter(|| {
            let v = &set.views[i % set.views.len()];
            i += 1;
            let mut f = v.frame.clone();
            black_box(pilotage::camera::flatten_vignetting(&mut f, v.width, v.height))
        })
    });
    g.bench_function("frame copy", |b| {
        b.iter(|| {
            let v = &set.views[i % set.views.len()];
            i += 1;
            black_box(v.frame.clone())
        })
    });
    g.bench_function("network, centre disc", |b| {
        b.iter(|| {
            let x = &set.inputs[i % set.inputs.len()];
            i += 1;
            black_box(r.net().predict(std::slice::from_ref(x)).unwrap())
        })
    });
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(40);
    targets = bench
}
criterion_main!(benches);
