//! Pairs per second of the three VO methods on 320×240 frames, one core (libtorch and OpenCV
//! limited to one thread). `cargo bench --bench vo` (figures in docs/benchmarks.md).
//! Pairs: 32 mixed-effect pairs from the held-out region of the WorldView-3 tiles.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use pilotage::eval::vo::{set_pairs, standard_sets};
use pilotage::nn::PairConfig;
use pilotage::vo::hybrid::HybridOdometry;
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    tch::set_num_threads(1);
    opencv::core::set_num_threads(1).unwrap();
    let map = pilotage::map::open(&pilotage::data_dir().join("tiles/wv3"))
        .unwrap_or_else(|e| panic!("{e}: run scripts/setup first"));
    let model = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/models/siamese.safetensors");
    let base = PairConfig::default();
    let hybrid = HybridOdometry::load(&model, base.camera().unwrap()).unwrap();
    let mut g = c.benchmark_group("vo_pair_320x240");
    g.throughput(Throughput::Elements(1));
    for set in standard_sets().into_iter().filter(|s| s.name == "mixed" || s.name == "blur") {
        let pairs = set_pairs(map.as_ref(), base, &set, 32, 3).unwrap();
        let mut i = 0;
        g.bench_function(format!("features/{}", set.name), |b| {
            b.iter(|| {
                let p = &pairs[i % pairs.len()];
                i += 1;
                black_box(hybrid.features.measure(&p.f1, 0.0, &p.f2, 0.1, p.altitude).ok())
            })
        });
        g.bench_function(format!("siamese/{}", set.name), |b| {
            b.iter(|| {
                let p = &pairs[i % pairs.len()];
                i += 1;
                black_box(hybrid.network.measure(&p.f1, 0.0, &p.f2, 0.1, p.altitude).unwrap())
            })
        });
        g.bench_function(format!("hybrid/{}", set.name), |b| {
            b.iter(|| {
                let p = &pairs[i % pairs.len()];
                i += 1;
                black_box(hybrid.measure(&p.f1, 0.0, &p.f2, 0.1, p.altitude).unwrap())
            })
        });
    }
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20).measurement_time(std::time::Duration::from_secs(4));
    targets = bench
}
criterion_main!(benches);
