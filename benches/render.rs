//! Nadir frames rendered from the real tile pyramid, warm cache, one core.
//! `cargo bench --no-default-features --bench render` (figures in docs/benchmarks.md).

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use pilotage::geo::{Geodetic, LocalFrame, Ned};
use pilotage::map::{MapSource, RenderRequest, XyzTiles};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let dir = pilotage::data_dir().join("tiles/wv3");
    let map = XyzTiles::open(&dir).unwrap_or_else(|e| panic!("{e}: run scripts/setup first"));
    let centre = map.bounds().centre();
    let lf = LocalFrame::new(Geodetic::new(centre.lat, centre.lon, 0.0));
    let mut g = c.benchmark_group("render_nadir");
    for (w, h) in [(320u32, 240u32), (640, 480)] {
        g.throughput(Throughput::Elements(1));
        // A small survey pattern over the centre, 0.5 m/px, heading changing: all tiles it
        // touches stay in the cache after the first pass (warm cache).
        let poses: Vec<_> = (0..64)
            .map(|i| {
                let a = i as f64 * 0.1;
                let p = lf.to_geodetic(Ned::new(100.0 * a.sin(), 100.0 * (2.0 * a).cos(), 0.0)).latlon();
                RenderRequest::north_up(p, w, h, 0.5).with_rotation(a)
            })
            .collect();
        for r in &poses {
            map.render(r).unwrap();
        }
        let mut i = 0;
        g.bench_function(format!("{w}x{h}"), |b| {
            b.iter(|| {
                i = (i + 1) % poses.len();
                black_box(map.render(black_box(&poses[i])).unwrap())
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
