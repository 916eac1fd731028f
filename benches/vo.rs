//! Pairs per second of the three VO methods on 320×240 frames, one core (libtorch and OpenCV
//! limited to one thread). `cargo bench --bench vo` (figures in docs/benchmarks.md).
//! Pairs: 32 mixed-effect pairs from the held-out region of the WorldView-3 tiles, each frame
//! new to the odometry (`features/mixed`, …); and a stream (`features/stream`): 33 frames along
//! a straight 10 Hz line at 15 m/s, 120 m AGL, where each pair shares a frame with the one
//! before, as in flight (FeatureOdometry detects each frame once).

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
    let stream = stream_frames(map.as_ref(), &hybrid.features.camera);
    let mut i = 0;
    let odo = &hybrid.features;
    g.bench_function("features/stream", |b| {
        b.iter(|| {
            let k = i % (stream.len() - 1);
            i += 1;
            black_box(odo.measure(&stream[k], 0.0, &stream[k + 1], 0.1, 120.0).ok())
        })
    });
    // The same stream with the frame cache emptied before every pair: both frames measured.
    g.bench_function("features/stream-uncached", |b| {
        b.iter(|| {
            let k = i % (stream.len() - 1);
            i += 1;
            odo.cache.clear();
            black_box(odo.measure(&stream[k], 0.0, &stream[k + 1], 0.1, 120.0).ok())
        })
    });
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

/// 33 frames 1.5 m apart heading east from a place of the held-out east of the map.
fn stream_frames(map: &dyn pilotage::map::MapSource, camera: &pilotage::camera::Camera) -> Vec<Vec<u8>> {
    use pilotage::geo::{Geodetic, LocalFrame, Ned};
    let b = map.bounds();
    let start = pilotage::geo::LatLon::new(0.5 * (b.south + b.north), b.west + 0.7 * (b.east - b.west));
    let lf = LocalFrame::new(Geodetic::new(start.lat, start.lon, 0.0));
    (0..33)
        .map(|k| {
            let position = lf.to_geodetic(Ned::new(0.0, 1.5 * k as f64, 0.0)).latlon();
            let pose = pilotage::camera::Pose {
                position,
                altitude_agl: 120.0,
                roll: 0.0,
                pitch: 0.0,
                yaw: std::f64::consts::FRAC_PI_2,
            };
            pilotage::sim::view::render_view(map, camera, &pose, None).expect("renders the stream").data
        })
        .collect()
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20).measurement_time(std::time::Duration::from_secs(4));
    targets = bench
}
criterion_main!(benches);
