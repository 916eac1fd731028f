//! One whole retrieval fix on CPU, one core (libtorch and OpenCV limited to one thread):
//! network + exact kNN search + NCC verification (default; without the deeper verification
//! of weak answers; without the mirror images; the centre disc alone with the top 20 in score
//! order), and each stage alone.
//! `cargo bench --bench retrieval` (figures in docs/retrieval.md). The two indexes (default
//! options, and the same without mirror images) are built from the shipped model into
//! target/ once (about a minute each). Queries: 32 held-out WorldView-3 views.

use criterion::{Criterion, criterion_group, criterion_main};
use pilotage::eval::fixes::{FixEvalConfig, queries};
use pilotage::fix::index::{DescriptorIndex, DiscQuery};
use pilotage::fix::retrieval::{IndexOptions, Retrieval, RetrievalConfig, build_index};
use pilotage::nn::DescriptorNet;
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    tch::set_num_threads(1);
    opencv::core::set_num_threads(1).unwrap();
    let data = pilotage::data_dir();
    let cam = pilotage::map::open(&data.join("tiles/wv3"))
        .unwrap_or_else(|e| panic!("{e}: run scripts/setup first"));
    let reference = pilotage::map::open(&data.join("tiles/wv2")).unwrap();
    let model =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/models/retrieval.safetensors");
    let target = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target");
    let (net, _) = DescriptorNet::load(&model, tch::Device::Cpu).unwrap();
    let plain = IndexOptions { mirrored: false, ..IndexOptions::default() };
    // Reused only when built by this model with these options.
    let index_for = |dir: &std::path::Path, opts: IndexOptions| match DescriptorIndex::open(dir) {
        Ok(i)
            if i.fingerprint() == net.fingerprint
                && i.manifest.mirrored == opts.mirrored
                && i.manifest.reference_offset_m == opts.reference_offset_m =>
        {
            i
        }
        _ => build_index(&net, &model, reference.as_ref(), opts, dir, "bench", &mut |_, _| {}).unwrap(),
    };
    let (dir, dir_plain) = (target.join("bench-retrieval-index"), target.join("bench-retrieval-index-plain"));
    drop(index_for(&dir, IndexOptions::default()));
    drop(index_for(&dir_plain, plain));
    let with_index = |dir: &std::path::Path, cfg: RetrievalConfig| {
        let (net, _) = DescriptorNet::load(&model, tch::Device::Cpu).unwrap();
        Retrieval::new(net, DescriptorIndex::open(dir).unwrap(), reference.as_ref(), cfg).unwrap()
    };
    let r = with_index(&dir, RetrievalConfig::default());
    let with = |cfg: RetrievalConfig| with_index(&dir, cfg);
    // The same fix without the deeper verification of weak answers (the top 10 for every query).
    let r10 = with(RetrievalConfig { extend_top_k: 10, ..RetrievalConfig::default() });
    // The centre disc only, the top 20 (40 for
    // weak answers) in score order, no separation.
    let before = RetrievalConfig {
        side_discs: false,
        top_k: 20,
        extend_top_k: 40,
        candidate_separation_m: 0.0,
        ..RetrievalConfig::default()
    };
    let r_before = with_index(&dir_plain, before);
    // The default fix without the mirror images.
    let r_plain = with_index(&dir_plain, RetrievalConfig::default());
    let views = queries(
        cam.as_ref(),
        reference.as_ref(),
        &FixEvalConfig { queries: 32, seed: 5, ..Default::default() },
    )
    .unwrap();
    let descriptors: Vec<Vec<f32>> = views
        .iter()
        .map(|v| r.describe(&v.frame, v.width, v.height, v.mpp_measured, v.heading_measured).unwrap())
        .collect();
    let mut g = c.benchmark_group("retrieval_fix_320x240");
    let mut i = 0;
    g.bench_function("whole fix", |b| {
        b.iter(|| {
            let v = &views[i % views.len()];
            i += 1;
            black_box(r.locate(&v.frame, v.width, v.height, v.mpp_measured, v.heading_measured).unwrap())
        })
    });
    for (name, rr) in [
        ("whole fix, top 10 only", &r10),
        ("whole fix, no mirror images", &r_plain),
        ("whole fix, centre disc, top 20/40, no mirror images", &r_before),
    ] {
        g.bench_function(name, |b| {
            b.iter(|| {
                let v = &views[i % views.len()];
                i += 1;
                black_box(rr.locate(&v.frame, v.width, v.height, v.mpp_measured, v.heading_measured).unwrap())
            })
        });
    }
    g.bench_function("network, three discs", |b| {
        b.iter(|| {
            let v = &views[i % views.len()];
            i += 1;
            black_box(
                r.describe_discs(&v.frame, v.width, v.height, v.mpp_measured, v.heading_measured).unwrap(),
            )
        })
    });
    g.bench_function("network, three discs, no mirror images", |b| {
        b.iter(|| {
            let v = &views[i % views.len()];
            i += 1;
            black_box(
                r_plain
                    .describe_discs(&v.frame, v.width, v.height, v.mpp_measured, v.heading_measured)
                    .unwrap(),
            )
        })
    });
    g.bench_function("network, centre disc and its mirror image", |b| {
        b.iter(|| {
            let v = &views[i % views.len()];
            i += 1;
            black_box(r.describe(&v.frame, v.width, v.height, v.mpp_measured, v.heading_measured).unwrap())
        })
    });
    let discs: Vec<Vec<pilotage::fix::retrieval::DiscDescriptor>> = views
        .iter()
        .map(|v| r.describe_discs(&v.frame, v.width, v.height, v.mpp_measured, v.heading_measured).unwrap())
        .collect();
    g.bench_function("search, three discs, top 20 separated", |b| {
        b.iter(|| {
            let d = &discs[i % discs.len()];
            i += 1;
            let q: Vec<DiscQuery> = d.iter().map(|x| x.query()).collect();
            black_box(r.index.search_discs(&q, 7.0, 20, None, 20.0).unwrap())
        })
    });
    // In flight: within the navigator's prior, 150 m around the camera (the grid's nodes there).
    g.bench_function("search, three discs, top 20 separated, 150 m prior", |b| {
        b.iter(|| {
            let k = i % discs.len();
            i += 1;
            let q: Vec<DiscQuery> = discs[k].iter().map(|x| x.query()).collect();
            black_box(r.index.search_discs(&q, 7.0, 20, Some((views[k].position, 150.0)), 20.0).unwrap())
        })
    });
    g.bench_function("search top 20, one disc, D 256", |b| {
        b.iter(|| {
            let q = &descriptors[i % descriptors.len()];
            i += 1;
            black_box(r.index.search(q, 20).unwrap())
        })
    });
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = bench
}
criterion_main!(benches);
