//! Retrieval fixes (issue 6): the descriptor view geometry, the on-disk index and its checks,
//! the triplet loss, and the shipped model against the issue's bounds on held-out queries of
//! the other date, with an index built by the CLI. The exact search is checked against faiss.
#![cfg(all(feature = "vision", feature = "nn"))]

use crate::common;

use pilotage::fix::FixError;
use pilotage::fix::index::{DescriptorIndex, IndexManifest, search_exact};
use pilotage::fix::retrieval::{Retrieval, RetrievalConfig};
use pilotage::geo::LatLon;
use pilotage::map::{MapSource, RenderRequest};
use pilotage::nn::DescriptorNet;
use pilotage::nn::descriptor::{disc_mask, north_up_view, prepare_view};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

fn model_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/models/retrieval.safetensors")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pilotage-retrieval-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The index of the reference date, built once per test run through `pilotage index build`.
pub(crate) fn shipped_index() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let out = tmp("index");
        let st = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
            .args(["index", "build", "--threads", "2", "--out"])
            .arg(&out)
            .env("PILOTAGE_DATA", common::data())
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&st.stdout);
        assert!(st.status.success(), "index build failed: {stdout}\n{}", String::from_utf8_lossy(&st.stderr));
        assert!(stdout.contains("reference views"), "{stdout}");
        out
    })
}

/// The shipped model with the CLI's index, default configuration.
fn shipped_retrieval(map: &pilotage::map::XyzTiles) -> Retrieval<'_> {
    let (net, _) = DescriptorNet::load(&model_path(), tch::Device::Cpu).unwrap();
    Retrieval::new(net, DescriptorIndex::open(shipped_index()).unwrap(), map, RetrievalConfig::default())
        .unwrap()
}

#[test]
fn north_up_view_of_a_turned_frame_matches_a_north_up_render() {
    // A frame turned 37° (what a camera yawed 37° sees), sampled north-up by the query code,
    // against the map rendered north-up directly: both are bilinear samplings of the same
    // tiles, so they differ only by one extra interpolation (correlation bound 0.95).
    let map = common::wv3();
    let p = map.bounds().centre();
    let (mpp, heading) = (0.5, 37f64.to_radians());
    let frame = map.render(&RenderRequest::north_up(p, 320, 240, mpp).with_rotation(heading)).unwrap();
    let cfg = pilotage::nn::DescriptorConfig::default();
    let s = cfg.sample_px();
    let v = north_up_view(&frame.data, 320, 240, mpp, heading, cfg.view_m, s).unwrap();
    let direct = map.render(&RenderRequest::north_up(p, s, s, cfg.view_m / s as f64)).unwrap();
    let (a, b) = (prepare_view(&cfg, &v).unwrap(), prepare_view(&cfg, &direct.data).unwrap());
    let mask = disc_mask(cfg.input as usize);
    let n = mask.iter().filter(|m| **m).count() as f64;
    let corr: f64 =
        a.iter().zip(&b).zip(&mask).filter(|(_, m)| **m).map(|((x, y), _)| (*x * *y) as f64).sum::<f64>() / n;
    assert!(corr > 0.95, "correlation {corr:.3}");
    // Outside the disc the input is zero.
    assert!(a.iter().zip(&mask).all(|(x, m)| *m || *x == 0.0));
    // The same frame described with a compass 90° off does not match (the rotation is used).
    let off = north_up_view(&frame.data, 320, 240, mpp, heading + 1.57, cfg.view_m, s).unwrap();
    let c = prepare_view(&cfg, &off).unwrap();
    let corr_off: f64 =
        c.iter().zip(&b).zip(&mask).filter(|(_, m)| **m).map(|((x, y), _)| (*x * *y) as f64).sum::<f64>() / n;
    assert!(corr_off < 0.5, "a 90° compass error still correlates {corr_off:.3}");

    // The side discs of a multi-disc query: the disc shifted along the frame's long axis as
    // far as it stays inside (46 px here), against the map rendered north-up at the ground
    // point `frame_shift_ne` names. The same bound; the opposite side must not match.
    use pilotage::nn::descriptor::{frame_shift_ne, north_up_view_shifted, side_disc_shift_px};
    let m = side_disc_shift_px(320, 240, mpp, cfg.view_m).unwrap();
    assert_eq!(m, 46.0);
    let lf = pilotage::geo::LocalFrame::new(pilotage::geo::Geodetic::new(p.lat, p.lon, 0.0));
    let at = |o: [f64; 2]| lf.to_geodetic(pilotage::geo::Ned::new(o[0], o[1], 0.0)).latlon();
    for shift in [-m, m] {
        let v = north_up_view_shifted(&frame.data, 320, 240, mpp, heading, cfg.view_m, s, shift).unwrap();
        let o = frame_shift_ne(shift, mpp, heading);
        assert!((o[0].hypot(o[1]) - 23.0).abs() < 1e-9);
        let corr_at = |place| {
            let d = map.render(&RenderRequest::north_up(place, s, s, cfg.view_m / s as f64)).unwrap();
            let (a, b) = (prepare_view(&cfg, &v).unwrap(), prepare_view(&cfg, &d.data).unwrap());
            a.iter().zip(&b).zip(&mask).filter(|(_, m)| **m).map(|((x, y), _)| (*x * *y) as f64).sum::<f64>()
                / n
        };
        let (right, wrong) = (corr_at(at(o)), corr_at(at([-o[0], -o[1]])));
        assert!(
            right > 0.95 && wrong < 0.7,
            "shift {shift}: correlation {right:.3}, opposite side {wrong:.3}"
        );
    }
    // One more pixel and the disc leaves the frame: refused, naming the footprint.
    let e = north_up_view_shifted(&frame.data, 320, 240, mpp, heading, cfg.view_m, s, m + 2.0).unwrap_err();
    assert!(e.to_string().contains("view disc"), "{e}");
    // A frame whose long side barely holds the disc has no side discs.
    assert_eq!(side_disc_shift_px(230, 240, mpp, cfg.view_m), None);
}

#[test]
fn multi_disc_search_matches_a_brute_force() {
    // A 21×21 grid of 15 m with some nodes missing (as where the map has no data), random
    // unit descriptors; three discs at ±(23.4 N, −11.2 E) m and zero. Every entry's score must
    // be the mean over the discs of the Gaussian-kernel (σ 7 m, cut at 3σ) average of the
    // similarities around its shifted point, computed here in f64 from the positions alone.
    use pilotage::fix::index::DiscQuery;
    use pilotage::map::ReferenceGrid;
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let grid = ReferenceGrid {
        origin_lat_deg: 40.138,
        origin_lon_deg: -105.14,
        north0: -150.0,
        east0: -150.0,
        spacing_m: 15.0,
        rows: 21,
        cols: 21,
    };
    let d = 16;
    let nodes: Vec<usize> = (0..grid.len()).filter(|i| i % 7 != 3).collect();
    let ne: Vec<(f64, f64)> = nodes.iter().map(|&i| grid.node_ne(i)).collect();
    let positions: Vec<LatLon> = nodes.iter().map(|&i| grid.node(i)).collect();
    let unit = |rng: &mut rand_chacha::ChaCha8Rng| {
        let v: Vec<f32> = (0..d).map(|_| rng.random_range(-1.0..1.0)).collect();
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.iter().map(|x| x / norm).collect::<Vec<f32>>()
    };
    let vectors: Vec<Vec<f32>> = (0..nodes.len()).map(|_| unit(&mut rng)).collect();
    let mut m = manifest(d, nodes.len(), 0xD15C);
    m.grid = serde_json::to_value(grid).unwrap();
    let dir = tmp("discs");
    DescriptorIndex::write(&dir, &m, 0xD15C, &vectors, &positions, None).unwrap();
    let idx = DescriptorIndex::open(&dir).unwrap();
    let q: Vec<Vec<f32>> = (0..3).map(|_| unit(&mut rng)).collect();
    let offsets = [[0.0, 0.0], [23.4, -11.2], [-23.4, 11.2]];
    let discs: Vec<DiscQuery> =
        q.iter().zip(offsets).map(|(x, o)| DiscQuery { descriptor: x, offset_ne: o }).collect();
    let sim = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum::<f64>();
    let sigma = 7.0;
    let brute: Vec<f64> = (0..nodes.len())
        .map(|g| {
            let (mut sum, mut n) = (0.0, 0);
            for (x, o) in q.iter().zip(offsets) {
                if o == [0.0, 0.0] {
                    sum += sim(x, &vectors[g]);
                    n += 1;
                    continue;
                }
                let p = (ne[g].0 + o[0], ne[g].1 + o[1]);
                let (mut ws, mut s) = (0.0, 0.0);
                for (j, v) in vectors.iter().enumerate() {
                    let r = (ne[j].0 - p.0).hypot(ne[j].1 - p.1);
                    if r <= 3.0 * sigma {
                        let w = (-0.5 * (r / sigma).powi(2)).exp();
                        ws += w;
                        s += w * sim(x, v);
                    }
                }
                if ws > 0.0 {
                    sum += s / ws;
                    n += 1;
                }
            }
            sum / n as f64
        })
        .collect();
    let mut order: Vec<usize> = (0..nodes.len()).collect();
    order.sort_by(|a, b| brute[*b].total_cmp(&brute[*a]));
    let hits = idx.search_discs(&discs, sigma, 10, None, 0.0).unwrap();
    assert_eq!(hits.iter().map(|h| h.id).collect::<Vec<_>>(), order[..10].to_vec());
    for h in &hits {
        assert!(
            (h.similarity as f64 - brute[h.id]).abs() < 1e-5,
            "entry {}: {} vs {}",
            h.id,
            h.similarity,
            brute[h.id]
        );
    }
    // Separated: the greedy list of the brute force, every pair at least 40 m apart.
    let sep = idx.search_discs(&discs, sigma, 8, None, 40.0).unwrap();
    let mut want: Vec<usize> = Vec::new();
    for &g in &order {
        if want.len() < 8 && want.iter().all(|&t| (ne[t].0 - ne[g].0).hypot(ne[t].1 - ne[g].1) >= 40.0) {
            want.push(g);
        }
    }
    assert_eq!(sep.iter().map(|h| h.id).collect::<Vec<_>>(), want);
    // Within an area: only entries there.
    let centre = positions[200];
    let near = idx.search_discs(&discs, sigma, 5, Some((centre, 50.0)), 0.0).unwrap();
    let lf = pilotage::geo::LocalFrame::new(pilotage::geo::Geodetic::new(centre.lat, centre.lon, 0.0));
    assert_eq!(near.len(), 5);
    assert!(near.iter().all(|h| lf.latlon_to_ned(positions[h.id]).horizontal_norm() <= 50.0));
    // One disc at zero offset is the plain search.
    let one = [DiscQuery { descriptor: &q[0], offset_ne: [0.0, 0.0] }];
    assert_eq!(idx.search_discs(&one, sigma, 5, None, 0.0).unwrap(), idx.search(&q[0], 5).unwrap());
    // What it cannot do is a clear error.
    let bad = |r: Result<Vec<pilotage::fix::index::Hit>, FixError>| r.unwrap_err().to_string();
    assert!(bad(idx.search_discs(&discs, 0.0, 5, None, 0.0)).contains("kernel 0 m"));
    assert!(bad(idx.search_discs(&discs, sigma, 5, None, -1.0)).contains("separation -1 m"));
    let nan = [DiscQuery { descriptor: &q[1], offset_ne: [f64::NAN, 0.0] }];
    assert!(bad(idx.search_discs(&nan, sigma, 5, None, 0.0)).contains("not finite"));
    assert!(bad(idx.search_discs(&[], sigma, 5, None, 0.0)).contains("at least one disc"));
    // An index whose manifest has no grid (written by hand) cannot interpolate.
    let off_grid = tmp("discs-nogrid");
    DescriptorIndex::write(&off_grid, &manifest(d, nodes.len(), 0xD15C), 0xD15C, &vectors, &positions, None)
        .unwrap();
    let e = bad(DescriptorIndex::open(&off_grid).unwrap().search_discs(&discs, sigma, 5, None, 0.0));
    assert!(e.contains("grid") && e.contains("rebuild"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
    std::fs::remove_dir_all(&off_grid).ok();
}

#[test]
fn index_round_trip_and_exact_search() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let (n, d) = (500, 64);
    let vectors: Vec<Vec<f32>> = (0..n)
        .map(|_| {
            let v: Vec<f32> = (0..d).map(|_| rng.random_range(-1.0..1.0)).collect();
            let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            v.iter().map(|x| x / norm).collect()
        })
        .collect();
    let positions: Vec<LatLon> =
        (0..n).map(|i| LatLon::from_deg(40.1 + i as f64 * 1e-5, -105.1 - i as f64 * 1e-5)).collect();
    let dir = tmp("roundtrip");
    DescriptorIndex::write(&dir, &manifest(d, n, 0xABCD), 0xABCD, &vectors, &positions, None).unwrap();
    let idx = DescriptorIndex::open(&dir).unwrap();
    assert_eq!((idx.len(), idx.dim(), idx.fingerprint()), (n, d, 0xABCD));
    for i in [0, 17, n - 1] {
        let p = idx.position(i);
        assert!((p.lat_deg() - positions[i].lat_deg()).abs() < 1e-12);
        assert!((p.lon_deg() - positions[i].lon_deg()).abs() < 1e-12);
    }
    // Every entry finds itself first; the top 5 equal an f64 brute force.
    for qi in [3usize, 250, 499] {
        let q = &vectors[qi];
        let hits = idx.search(q, 5).unwrap();
        assert_eq!(hits[0].id, qi);
        let mut exact: Vec<(f64, usize)> = vectors
            .iter()
            .enumerate()
            .map(|(i, v)| (v.iter().zip(q).map(|(a, b)| *a as f64 * *b as f64).sum(), i))
            .collect();
        exact.sort_by(|a, b| b.0.total_cmp(&a.0));
        let want: Vec<usize> = exact.iter().take(5).map(|e| e.1).collect();
        assert_eq!(hits.iter().map(|h| h.id).collect::<Vec<_>>(), want);
        let flat: Vec<f32> = vectors.concat();
        assert_eq!(search_exact(&flat, d, q, 5), hits);
    }
    // Searched near a place (the navigator's estimate and radius): the top 5 among the entries
    // within the radius only, as a brute force over those (geographiclib-free: positions step
    // 1e-5° in both, ~1.4 m apart along the diagonal, so 100 m holds about 140 of them).
    let centre = positions[250];
    let lf = pilotage::geo::LocalFrame::new(pilotage::geo::Geodetic::new(centre.lat, centre.lon, 0.0));
    let q = &vectors[10];
    let near = idx.search_near(q, 5, centre, 100.0).unwrap();
    let inside: Vec<usize> =
        (0..n).filter(|&i| lf.latlon_to_ned(positions[i]).horizontal_norm() <= 100.0).collect();
    assert!((130..160).contains(&inside.len()), "{} inside", inside.len());
    let mut exact: Vec<(f64, usize)> = inside
        .iter()
        .map(|&i| (vectors[i].iter().zip(q).map(|(a, b)| *a as f64 * *b as f64).sum(), i))
        .collect();
    exact.sort_by(|a, b| b.0.total_cmp(&a.0));
    assert_eq!(
        near.iter().map(|h| h.id).collect::<Vec<_>>(),
        exact.iter().take(5).map(|e| e.1).collect::<Vec<_>>()
    );
    assert!(!near.iter().any(|h| h.id == 10), "entry 10 is ~340 m away");
    assert!(idx.search_near(q, 5, centre, f64::NAN).is_err());
    // A query of another D, or not finite, is an error.
    assert!(idx.search(&vectors[0][..32], 5).is_err());
    let mut nan = vectors[0].clone();
    nan[3] = f32::NAN;
    assert!(idx.search(&nan, 5).unwrap_err().to_string().contains("not finite"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn whitening_agrees_with_numpy_and_survives_a_round_trip() {
    // Descriptors whose variance falls off over the dimensions (like a network's: a few
    // directions carry most of it), normalised. The whitening must equal numpy's
    // eigen-decomposition of the same covariance, travel with the index, and turn every query
    // the way it turned the stored vectors.
    use pilotage::fix::index::{Whitening, WhiteningInfo};
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let (n, d, s) = (400, 16, 0.04);
    let vectors: Vec<Vec<f32>> = (0..n)
        .map(|_| {
            let v: Vec<f32> =
                (0..d).map(|k| rng.random_range(-1.0f32..1.0) * 0.7f32.powi(k as i32) + 0.3).collect();
            let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            v.iter().map(|x| x / norm).collect()
        })
        .collect();
    let w = Whitening::fit(&vectors, s).unwrap();
    assert_eq!(w.info, WhiteningInfo { shrinkage: s, fitted_on: n });
    let dir = tmp("whitening");
    let raw = dir.join("raw.f32");
    std::fs::write(&raw, vectors.iter().flatten().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>())
        .unwrap();
    let script = r#"
import sys, numpy as np
x = np.fromfile(sys.argv[1], dtype="<f4").reshape(-1, int(sys.argv[2])).astype(np.float64)
s = float(sys.argv[3])
mu = x.mean(0)
lam, v = np.linalg.eigh(np.cov((x - mu).T, bias=True))
lam = np.maximum(lam, 0)
w = v @ np.diag((lam + s * lam.mean()) ** -0.5) @ v.T
print(" ".join("%.17g" % v for v in np.concatenate([mu, w.ravel()])))
"#;
    let (ds, ss) = (d.to_string(), s.to_string());
    let theirs = common::python_numbers(script, &[raw.as_os_str(), ds.as_ref(), ss.as_ref()]);
    assert_eq!(theirs.len(), d * (d + 1));
    let ours: Vec<f64> = w.mean.iter().chain(&w.matrix).map(|x| *x as f64).collect();
    let worst = ours.iter().zip(&theirs).map(|(a, b)| (a - b).abs() / (1.0 + b.abs())).fold(0.0, f64::max);
    assert!(worst < 1e-4, "whitening differs from numpy's by {worst:.2e} (relative)");

    // Round trip through the index files.
    let positions: Vec<LatLon> = (0..n).map(|i| LatLon::from_deg(40.1 + i as f64 * 1e-5, -105.1)).collect();
    let mut m = manifest(d, n, 0xBEEF);
    m.whitening = Some(w.info);
    // The manifest must name the whitening it is written with.
    assert!(
        DescriptorIndex::write(&dir, &manifest(d, n, 0xBEEF), 0xBEEF, &vectors, &positions, Some(&w))
            .is_err()
    );
    DescriptorIndex::write(&dir, &m, 0xBEEF, &vectors, &positions, Some(&w)).unwrap();
    let idx = DescriptorIndex::open(&dir).unwrap();
    assert_eq!(idx.whitening(), Some(&w));
    for i in [0usize, 123, n - 1] {
        let p = idx.project(&vectors[i]).unwrap();
        let stored = &idx.vectors()[i * d..][..d];
        assert!(p.iter().zip(stored).all(|(a, b)| (a - b).abs() < 1e-6), "entry {i}: projection ≠ stored");
        assert!((p.iter().map(|x| x * x).sum::<f32>() - 1.0).abs() < 1e-5, "unit length");
        let hits = idx.search(&vectors[i], 5).unwrap();
        assert_eq!(hits[0].id, i);
        assert!((hits[0].similarity - 1.0).abs() < 1e-5);
        assert_eq!(hits, idx.search_projected(&p, 5).unwrap());
    }
    // The whitening spreads the descriptors: the mean similarity of two stored vectors falls.
    let mean_cos = |v: &dyn Fn(usize) -> Vec<f32>| {
        (0..100).map(|i| v(i).iter().zip(v(i + 100)).map(|(a, b)| a * b).sum::<f32>()).sum::<f32>() / 100.0
    };
    let (before, after) =
        (mean_cos(&|i| vectors[i].clone()), mean_cos(&|i| idx.vectors()[i * d..][..d].to_vec()));
    assert!(before > 0.5 && after.abs() < 0.2, "mean cosine {before:.2} raw, {after:.2} whitened");

    // A truncated whitening and a whitening that is not finite are clear errors.
    let vp = dir.join("vectors.bin");
    let good = std::fs::read(&vp).unwrap();
    std::fs::write(&vp, &good[..good.len() - 4]).unwrap();
    let msg = DescriptorIndex::open(&dir).err().unwrap().to_string();
    assert!(msg.contains("vectors.bin") && msg.contains("whitening") && msg.contains("truncated"), "{msg}");
    let mut nan = good.clone();
    let at = good.len() - 8;
    nan[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::write(&vp, &nan).unwrap();
    let msg = DescriptorIndex::open(&dir).err().unwrap().to_string();
    assert!(msg.contains("whitening") && msg.contains("not finite"), "{msg}");
    // An index of the previous format asks to be rebuilt.
    std::fs::write(&vp, &good).unwrap();
    let mp = dir.join("index.json");
    let text = std::fs::read_to_string(&mp).unwrap().replace("\"version\": 2", "\"version\": 1");
    std::fs::write(&mp, text).unwrap();
    let msg = DescriptorIndex::open(&dir).err().unwrap().to_string();
    assert!(msg.contains("version 1") && msg.contains("rebuild"), "{msg}");

    // Bad shrinkage and too few views are errors naming the field and the value.
    for bad in [0.0, -1.0, f64::NAN] {
        let e = Whitening::fit(&vectors, bad).unwrap_err().to_string();
        assert!(e.contains("whitening shrinkage") && e.contains(&format!("{bad}")), "{e}");
    }
    let e = Whitening::fit(&vectors[..d], s).unwrap_err().to_string();
    assert!(e.contains("more reference views than D"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

fn manifest(d: usize, n: usize, fp: u64) -> IndexManifest {
    IndexManifest {
        kind: pilotage::fix::index::INDEX_KIND.into(),
        version: pilotage::fix::index::VERSION,
        dim: d,
        count: n,
        model_fingerprint: format!("{fp:016x}"),
        model: "test".into(),
        model_config: serde_json::Value::Null,
        reference_map: "test".into(),
        grid: serde_json::Value::Null,
        north_aligned: true,
        command: "test".into(),
        build_seconds: 0.0,
        whitening: None,
        reference_offset_m: 0.0,
        mirrored: false,
        graph: None,
    }
}

#[test]
fn reference_descriptors_are_the_mean_of_five_views() {
    // The CLI's index (default options) against descriptors computed here: a node's stored
    // vector is the whitened unit mean of its own view and the views 6 m N, S, E and W of it
    // (those on the map's data), each described with its mirror image (D 2 × 128). Tolerance
    // 1e-4: the same network on batches of another size.
    use pilotage::geo::{Geodetic, LocalFrame, Ned};
    use pilotage::nn::retrieval::reference_view;
    let idx = DescriptorIndex::open(shipped_index()).unwrap();
    assert_eq!(idx.manifest.reference_offset_m, 6.0);
    assert!(idx.manifest.mirrored, "mirrored by default");
    let map = common::wv2();
    let (net, _) = DescriptorNet::load(&model_path(), tch::Device::Cpu).unwrap();
    let w = idx.whitening().expect("whitened by default");
    let d = idx.dim();
    assert_eq!(d, 2 * net.dim());
    let mut checked_edge = false;
    for i in [0, 1, idx.len() / 3, idx.len() / 2, idx.len() - 1] {
        let p = idx.position(i);
        let lf = LocalFrame::new(Geodetic::new(p.lat, p.lon, 0.0));
        let mut views = vec![reference_view(&map, &net.config, p).unwrap()];
        for (n, e) in [(6.0, 0.0), (-6.0, 0.0), (0.0, 6.0), (0.0, -6.0)] {
            if let Ok(v) = reference_view(&map, &net.config, lf.to_geodetic(Ned::new(n, e, 0.0)).latlon()) {
                views.push(v);
            }
        }
        checked_edge |= views.len() < 5;
        let mean = pilotage::fix::retrieval::mean_unit(&net.describe_mirrored(&views, true).unwrap());
        let want = w.apply(&mean).unwrap();
        let got = &idx.vectors()[i * d..(i + 1) * d];
        let err = want.iter().zip(got).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(err < 1e-4, "node {i}: max |difference| {err}");
        // And not the node's own view alone.
        let single = w.apply(&net.describe_mirrored(&views[..1], true).unwrap()[0]).unwrap();
        let diff = single.iter().zip(got).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(diff > 1e-2, "node {i}: the stored vector is the single view's");
    }
    // The first grid node lies at the data's south-west edge: some of its offsets leave it.
    assert!(checked_edge, "no edge node among those checked");
    // Offsets outside [0, spacing] or not finite are refused before anything is rendered.
    for bad in [f64::NAN, -1.0, 16.0] {
        let opts = pilotage::fix::retrieval::IndexOptions { reference_offset_m: bad, ..Default::default() };
        let e = opts.validate().expect_err("accepted a bad offset");
        assert!(e.to_string().contains("reference_offset_m"), "{e}");
    }
}

#[test]
fn truncated_or_foreign_index_files_are_clear_errors() {
    let src = shipped_index();
    let dir = tmp("broken");
    for f in ["index.json", "vectors.bin"] {
        std::fs::copy(src.join(f), dir.join(f)).unwrap();
    }
    // Truncated by 10 bytes.
    let vp = dir.join("vectors.bin");
    let len = std::fs::metadata(&vp).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&vp).unwrap().set_len(len - 10).unwrap();
    let e = DescriptorIndex::open(&dir).err().expect("a truncated index opened");
    let msg = e.to_string();
    assert!(msg.contains("vectors.bin") && msg.contains("truncated"), "{msg}");
    // Not an index at all.
    std::fs::write(&vp, b"hello").unwrap();
    let msg = DescriptorIndex::open(&dir).err().unwrap().to_string();
    assert!(msg.contains("PLTGIDX1"), "{msg}");
    // No manifest.
    std::fs::remove_file(dir.join("index.json")).unwrap();
    let msg = DescriptorIndex::open(&dir).err().unwrap().to_string();
    assert!(msg.contains("index.json"), "{msg}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_index_of_another_model_or_descriptor_size_is_refused() {
    let map = common::wv2();
    let (net, _) = DescriptorNet::load(&model_path(), tch::Device::Cpu).unwrap();
    // Same D, another model (fingerprint).
    let dir = tmp("other-model");
    let v = vec![vec![0.5f32; net.dim()]; 3];
    let p = vec![map.bounds().centre(); 3];
    DescriptorIndex::write(&dir, &manifest(net.dim(), 3, 0x1234), 0x1234, &v, &p, None).unwrap();
    let e = Retrieval::new(net, DescriptorIndex::open(&dir).unwrap(), &map, RetrievalConfig::default())
        .err()
        .expect("accepted another model's index");
    let msg = e.to_string();
    assert!(msg.contains("rebuild") && msg.contains("0000000000001234"), "{msg}");
    // Another D.
    let (net, _) = DescriptorNet::load(&model_path(), tch::Device::Cpu).unwrap();
    let dir64 = tmp("d64");
    let fp = net.fingerprint;
    DescriptorIndex::write(&dir64, &manifest(64, 3, fp), fp, &vec![vec![0.1f32; 64]; 3], &p, None).unwrap();
    let e = Retrieval::new(net, DescriptorIndex::open(&dir64).unwrap(), &map, RetrievalConfig::default())
        .err()
        .expect("accepted an index of D 64");
    assert!(e.to_string().contains("D 64"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
    std::fs::remove_dir_all(&dir64).ok();
}

#[test]
fn mirrored_descriptors_are_a_view_and_its_mirror_image() {
    // describe_mirrored: each row is [d(view), d(mirror image)] / √2, so that the inner product
    // of two rows is the mean of the two looks' similarities; the mirror image of a view's
    // mirror image is the view, so mirroring the input swaps the halves.
    use pilotage::nn::retrieval::reference_view;
    let map = common::wv2();
    let (net, _) = DescriptorNet::load(&model_path(), tch::Device::Cpu).unwrap();
    let n = net.config.input as usize;
    let c = map.bounds().centre();
    let views: Vec<Vec<f32>> = [0.0, 30.0]
        .iter()
        .map(|e| {
            let lf = pilotage::geo::LocalFrame::new(pilotage::geo::Geodetic::new(c.lat, c.lon, 0.0));
            reference_view(&map, &net.config, lf.to_geodetic(pilotage::geo::Ned::new(0.0, *e, 0.0)).latlon())
                .unwrap()
        })
        .collect();
    let mirrors: Vec<Vec<f32>> = views.iter().map(|v| pilotage::nn::descriptor::mirror_view(v, n)).collect();
    let (d, dm) = (net.describe(&views).unwrap(), net.describe(&mirrors).unwrap());
    let both = net.describe_mirrored(&views, true).unwrap();
    let swapped = net.describe_mirrored(&mirrors, true).unwrap();
    let max_diff = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    let k = std::f32::consts::FRAC_1_SQRT_2;
    for i in 0..views.len() {
        let want: Vec<f32> = d[i].iter().chain(&dm[i]).map(|x| x * k).collect();
        assert_eq!(both[i].len(), 2 * net.dim());
        assert!(max_diff(&both[i], &want) < 1e-5, "view {i}: {}", max_diff(&both[i], &want));
        let want_swapped: Vec<f32> = dm[i].iter().chain(&d[i]).map(|x| x * k).collect();
        assert!(max_diff(&swapped[i], &want_swapped) < 1e-5, "mirror {i}");
        let norm = both[i].iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5, "norm {norm}");
        // A view and its mirror image describe differently (the network is not mirror
        // invariant), else the second half would add nothing.
        assert!(max_diff(&d[i], &dm[i]) > 1e-2, "view {i}: its mirror image describes alike");
    }
    assert_eq!(net.describe_mirrored(&views, false).unwrap(), d);
    // An index whose manifest says mirrored needs 2 × the model's D, and a mirrored index
    // makes the fix describe its queries with their mirror images.
    let fp = net.fingerprint;
    let p = vec![c; 3];
    let dir = tmp("mirrored-d");
    let mut m = manifest(net.dim(), 3, fp);
    m.mirrored = true;
    DescriptorIndex::write(&dir, &m, fp, &vec![vec![0.1f32; net.dim()]; 3], &p, None).unwrap();
    let e = Retrieval::new(net, DescriptorIndex::open(&dir).unwrap(), &map, RetrievalConfig::default())
        .err()
        .expect("accepted a mirrored index of the model's own D");
    assert!(e.to_string().contains("mirrored descriptors of D 128") && e.to_string().contains("256"), "{e}");
    let r = shipped_retrieval(&map);
    let frame = vec![128u8; 320 * 240];
    let q = r.describe(&frame, 320, 240, 0.5, 0.3).unwrap();
    assert_eq!(q.len(), 256);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_frame_of_the_wrong_size_is_a_clear_error() {
    let map = common::wv2();
    let r = shipped_retrieval(&map);
    // Too small on the ground: 160×120 px at 0.5 m/px cannot hold the 112 m view disc.
    let small = vec![128u8; 160 * 120];
    let e = r.locate(&small, 160, 120, 0.5, 0.0).expect_err("a 160×120 frame was located");
    assert!(matches!(e, FixError::Nn(_)), "{e:?}");
    let msg = e.to_string();
    assert!(msg.contains("160×120") && msg.contains("view disc"), "{msg}");
    // Bytes that do not match the size.
    let e = r.locate(&small, 320, 240, 0.5, 0.0).expect_err("a short buffer was located");
    assert!(e.to_string().contains("19200 bytes for 320×240"), "{e}");
    // A NaN scale.
    let frame = vec![128u8; 320 * 240];
    assert!(r.locate(&frame, 320, 240, f64::NAN, 0.0).is_err());
    // Settings out of range name their field and value.
    for (cfg, field) in [
        (RetrievalConfig { extend_top_k: 0, ..Default::default() }, "extend_top_k = 0"),
        (RetrievalConfig { extend_below_score: f64::NAN, ..Default::default() }, "extend_below_score = NaN"),
        (RetrievalConfig { top_k: 101, ..Default::default() }, "top_k = 101"),
        (RetrievalConfig { disc_kernel_m: 0.0, ..Default::default() }, "disc_kernel_m = 0"),
        (
            RetrievalConfig { candidate_separation_m: -1.0, ..Default::default() },
            "candidate_separation_m = -1",
        ),
    ] {
        let (net, _) = DescriptorNet::load(&model_path(), tch::Device::Cpu).unwrap();
        let e = Retrieval::new(net, DescriptorIndex::open(shipped_index()).unwrap(), &map, cfg)
            .err()
            .expect("a bad setting was taken")
            .to_string();
        assert!(e.contains(field), "{e}");
    }
    // Noise is no place: it verifies weakly everywhere, so the deeper verification runs
    // (candidates down to extend_top_k), and without it the top_k only.
    let mut state = 12345u32;
    let frame: Vec<u8> = (0..320 * 240)
        .map(|_| {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (state >> 24) as u8
        })
        .collect();
    let o = r.locate(&frame, 320, 240, 0.5, 0.0).unwrap();
    assert_eq!(o.candidates.len(), 20);
    // The candidates are distinct places (candidate_separation_m, 20 m).
    for (i, a) in o.candidates.iter().enumerate() {
        let lf = pilotage::geo::LocalFrame::new(pilotage::geo::Geodetic::new(a.place.lat, a.place.lon, 0.0));
        for b in &o.candidates[i + 1..] {
            assert!(lf.latlon_to_ned(b.place).horizontal_norm() >= 19.99, "two candidates closer than 20 m");
        }
    }
    let (net, _) = DescriptorNet::load(&model_path(), tch::Device::Cpu).unwrap();
    let top10 = RetrievalConfig { extend_top_k: 10, ..Default::default() };
    let r10 = Retrieval::new(net, DescriptorIndex::open(shipped_index()).unwrap(), &map, top10).unwrap();
    assert_eq!(r10.locate(&frame, 320, 240, 0.5, 0.0).unwrap().candidates.len(), 10);
}

#[test]
fn triplet_loss_matches_its_formula() {
    use tch::Tensor;
    // Two anchors, two positives: q0 = r0, q1 ⟂ r1; one valid triplet per anchor.
    let q = Tensor::from_slice(&[1.0f32, 0.0, 0.0, 1.0]).view([2, 2]);
    let r = Tensor::from_slice(&[1.0f32, 0.0, 1.0, 0.0]).view([2, 2]);
    let w = Tensor::from_slice(&[0.0f32, 1.0, 1.0, 0.0]).view([2, 2]);
    let (loss, violated) = pilotage::nn::retrieval::triplet_loss(&q, &r, &w, 10.0);
    // Anchor 0: d_pos 0, d_neg |q0 − r1| = 0. Anchor 1: d_pos √2, d_neg |q1 − r0| = √2.
    // Both differences are 0: ln(1 + e⁰) = ln 2 each, and both count as violated (d_neg ≤ d_pos).
    let l = loss.double_value(&[]);
    assert!((l - 2f64.ln()).abs() < 1e-4, "{l}");
    assert!((violated.double_value(&[]) - 1.0).abs() < 1e-6);
    // Pull q0 away from r1: anchor 0's triplet is now satisfied by a margin of √2.
    let r2 = Tensor::from_slice(&[1.0f32, 0.0, -1.0, 0.0]).view([2, 2]);
    let (loss, _) = pilotage::nn::retrieval::triplet_loss(&q, &r2, &w, 10.0);
    // Anchor 0: d_pos 0, d_neg 2 → ln(1 + e^(−20)); anchor 1: d_pos √2, d_neg √2 → ln 2.
    let want = 0.5 * ((1.0 + (-20f64).exp()).ln() + 2f64.ln());
    assert!((loss.double_value(&[]) - want).abs() < 1e-4);
}

#[test]
fn exact_search_agrees_with_faiss() {
    // The peer: faiss-cpu's exact inner-product index (IndexFlatIP) on the same vectors. The
    // queries are the index's own vectors, mixed pairwise, so that neighbours are close calls.
    let idx = DescriptorIndex::open(shipped_index()).unwrap();
    let (d, n) = (idx.dim(), idx.len());
    let v = idx.vectors();
    let queries: Vec<Vec<f32>> = (0..50)
        .map(|i| {
            let (a, b) = (&v[(i * 71 % n) * d..][..d], &v[(i * 53 % n) * d..][..d]);
            let q: Vec<f32> = a.iter().zip(b).map(|(x, y)| 0.6 * x + 0.4 * y).collect();
            let norm = q.iter().map(|x| x * x).sum::<f32>().sqrt();
            q.iter().map(|x| x / norm).collect()
        })
        .collect();
    let dir = tmp("faiss");
    let qp = dir.join("q.f32");
    std::fs::write(&qp, queries.iter().flatten().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>()).unwrap();
    let script = r#"
import sys, struct, numpy as np, faiss
raw = open(sys.argv[1] + "/vectors.bin", "rb").read()
_, _, d, n, _ = struct.unpack("<8sIIQQ", raw[:32])
db = np.frombuffer(raw, dtype="<f4", count=n * d, offset=32).reshape(n, d).copy()
q = np.fromfile(sys.argv[2], dtype="<f4").reshape(-1, d).copy()
ix = faiss.IndexFlatIP(int(d)); ix.add(db)
_, I = ix.search(q, 5)
print("\n".join(" ".join(map(str, r)) for r in I))
"#;
    let o = std::process::Command::new(common::venv_bin("python"))
        .arg("-c")
        .arg(script)
        .arg(shipped_index())
        .arg(&qp)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let theirs: Vec<Vec<usize>> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| l.split_whitespace().map(|t| t.parse().unwrap()).collect())
        .collect();
    assert_eq!(theirs.len(), queries.len());
    let mut same = 0;
    for (q, t) in queries.iter().zip(&theirs) {
        // The queries are mixtures of stored (whitened) vectors: already in the stored space.
        let ours: Vec<usize> = idx.search_projected(q, 5).unwrap().iter().map(|h| h.id).collect();
        // Ties within float rounding may swap neighbours: compare as sets, and demand that
        // at least 49 of 50 lists are identical in order.
        let a: std::collections::HashSet<_> = ours.iter().collect();
        let b: std::collections::HashSet<_> = t.iter().collect();
        assert!(a.intersection(&b).count() >= 4, "ours {ours:?} faiss {t:?}");
        same += usize::from(&ours == t);
    }
    assert!(same >= 49, "{same} of 50 top-5 lists identical to faiss");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn shipped_model_on_held_out_cross_date_queries() {
    // The camera is the WorldView-3 date, the map the WorldView-2 date; the queries come from
    // the held-out east of the map (never trained on), seed 11: the test set of
    // docs/retrieval.md (seed 7 was the development set the thresholds and the covariance
    // were chosen on). One libtorch thread, as the CLI: the figures are bit-for-bit those of
    // `pilotage eval fixes --queries 500 --seed 11`.
    use pilotage::eval::fixes::{self, FixEvalConfig};
    use pilotage::fix::index::DiscQuery;
    tch::set_num_threads(1);
    let (cam, reference) = (common::wv3(), common::wv2());
    let (net, card) = DescriptorNet::load(&model_path(), tch::Device::Cpu).unwrap();
    let held_out = card.training.pointer("/config/held_out").and_then(|v| v.as_f64()).unwrap();
    let idx = DescriptorIndex::open(shipped_index()).unwrap();
    let (entries, bytes) = (idx.len(), idx.file_bytes());
    let r = Retrieval::new(net, idx, &reference, RetrievalConfig::default()).unwrap();
    let cfg = FixEvalConfig { queries: 500, seed: 11, held_out, ..FixEvalConfig::default() };
    let views = fixes::queries(&cam, &reference, &cfg).unwrap();
    let records: Vec<_> = views.iter().map(|v| fixes::run_query(&r, v).unwrap().0).collect();
    let rep = fixes::report(&records, entries, bytes);
    eprintln!("{rep:#?}");
    // The issue's bounds, measured with the side discs, the reference offsets, the mirror
    // images and the flat field (docs/retrieval.md): median 1.34 m, p95 3.12 m, 0.2%
    // wrong, mean NIS 2.16, re-ranked R@1 96.6%, R@5 98.4%, raw R@1 91.8%, raw R@5 96.4% (482
    // of 500; without the flat field 1.32 m, 3.16 m, 0.4%, 2.13, 95.6 / 97.4%, 91.0 / 95.4%):
    assert!(rep.median_m <= 1.5, "median {:.2} m (issue: ≤ 1.5 m)", rep.median_m);
    assert!(rep.p95_m <= 5.0, "p95 {:.2} m (issue: ≤ 5 m)", rep.p95_m);
    assert!(rep.wrong_accepted <= 0.01, "{:.3} wrong fixes accepted (issue: ≤ 1%)", rep.wrong_accepted);
    assert!((1.5..=2.5).contains(&rep.mean_nis), "mean NIS {:.2} (issue: 2 ± 0.5)", rep.mean_nis);
    assert!(rep.r_at_1 >= 0.80, "raw R@1 {:.3} (issue: ≥ 80%)", rep.r_at_1);
    assert!(
        rep.r_at_1_verified >= 0.80 && rep.r_at_5_verified >= 0.95,
        "R@1 / R@5 after verification {:.3} / {:.3} (issue: 80% / 95%)",
        rep.r_at_1_verified,
        rep.r_at_5_verified
    );
    // The raw R@5 meets the bound by 7 queries of 500 (95.4% without the flat field, 94.8%
    // without the mirror images, 89.6% with the centre disc alone, 82.2% without the
    // whitening, 71.2% before the map-ground fine-tuning). Accepted 80.8% (80.2% without).
    assert!(rep.r_at_5 >= 0.95, "raw R@5 {:.3} (issue: ≥ 95%)", rep.r_at_5);
    assert!(rep.accepted >= 0.75, "accepted {:.3}", rep.accepted);
    // The side discs lift the raw recall further: the same views ranked by the centre disc
    // alone (same index, same separation, flattened frames) measured R@1 83.4%, R@5 93.2%
    // (417 / 466 of 500) against 459 / 482 with them (without the flat field 408 / 463
    // against 455 / 477, where the bound was set); the bound is half those gains (+23 / +7).
    let (mut centre, mut all) = ([0usize; 2], [0usize; 2]);
    for v in &views {
        // As `locate` reads it: flattened (the default `flat_field`).
        let frame = pilotage::camera::flat_fielded(r.config.flat_field, &v.frame, v.width, v.height);
        let discs = r.describe_discs(&frame, v.width, v.height, v.mpp_measured, v.heading_measured).unwrap();
        assert_eq!(discs.len(), 3, "a 320×240 frame at 135–160 m holds both side discs");
        let q: Vec<DiscQuery> = discs.iter().map(|x| x.query()).collect();
        let lf =
            pilotage::geo::LocalFrame::new(pilotage::geo::Geodetic::new(v.position.lat, v.position.lon, 0.0));
        let compass = pilotage::geo::wrap_pi(v.heading_measured - v.heading);
        for (tally, q) in [(&mut centre, &q[..1]), (&mut all, &q[..])] {
            let hits = r.index.search_discs(q, 7.0, 5, None, 20.0).unwrap();
            let rel: Vec<f64> = hits
                .iter()
                .map(|h| {
                    pilotage::nn::retrieval::relevance(
                        compass,
                        lf.latlon_to_ned(r.index.position(h.id)).horizontal_norm(),
                    )
                })
                .collect();
            tally[0] += usize::from(rel[0] >= 0.0);
            tally[1] += usize::from(rel.iter().any(|x| *x >= 0.0));
        }
    }
    eprintln!("raw R@1 / R@5 of 500: side discs {all:?}, centre disc alone {centre:?}");
    assert_eq!(all[0], (rep.r_at_1 * 500.0).round() as usize, "the fix's own ranking");
    assert!(
        all[0] >= centre[0] + 23 && all[1] >= centre[1] + 7,
        "side discs R@1 / R@5 {} / {} of 500, centre disc alone {} / {}",
        all[0],
        all[1],
        centre[0],
        centre[1]
    );
    // Both beat the paper's figures (R@1 21%, R@5 46%) on an easier task: a nadir camera
    // against a map of the same kind, where the paper matched a real boat camera against
    // horizons rendered from elevation data.
    assert!(rep.r_at_1 > 0.21 && rep.r_at_5 > 0.46);
    assert_eq!(rep.index_entries, 3514, "the 15 m grid over the WorldView-2 tiles' data");

    // The CLI prints the same report as JSON.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(["eval", "fixes", "--queries", "5", "--seed", "11", "--json", "--index"])
        .arg(shipped_index())
        .env("PILOTAGE_DATA", common::data())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["queries"], 5);
    for key in [
        "r_at_1",
        "r_at_5",
        "median_m",
        "p95_m",
        "rejected",
        "index_mb",
        "network_ms",
        "search_ms",
        "verify_ms",
    ] {
        assert!(v[key].is_number(), "{key} missing: {v}");
    }
}

/// `RetrievalConfig::flat_field` (on by default; docs/log/retrieval.md, "Vignetting"): `locate`
/// reads the frame with its vignetting taken out (`camera::flatten_vignetting`), descriptors
/// and verification alike, so a hazy, vignetted frame located with it gives exactly what the
/// flattened frame gives without it, and not what the raw frame gives.
#[test]
fn the_flat_field_option_locates_the_flattened_frame() {
    let (cam, reference) = (common::wv3(), common::wv2());
    let b = cam.bounds();
    let p = pilotage::geo::LatLon::new(0.5 * (b.south + b.north), b.west + 0.8 * (b.east - b.west));
    let mut frame = cam.render(&RenderRequest::north_up(p, 320, 240, 0.5).with_rotation(0.4)).unwrap().data;
    pilotage::sim::Photometric { haze: 0.6, vignetting: 0.3, ..pilotage::sim::Photometric::perfect() }
        .apply(&mut frame, 320, 240, 1);
    let mut flat = frame.clone();
    assert!(pilotage::camera::flatten_vignetting(&mut flat, 320, 240) > 10.0, "no vignetting found");
    let (net, _) = DescriptorNet::load(&model_path(), tch::Device::Cpu).unwrap();
    let cfg = RetrievalConfig { flat_field: true, ..Default::default() };
    let with = Retrieval::new(net, DescriptorIndex::open(shipped_index()).unwrap(), &reference, cfg).unwrap();
    assert!(RetrievalConfig::default().flat_field, "the flat field is the default");
    let (net, _) = DescriptorNet::load(&model_path(), tch::Device::Cpu).unwrap();
    let cfg = RetrievalConfig { flat_field: false, ..Default::default() };
    let plain =
        Retrieval::new(net, DescriptorIndex::open(shipped_index()).unwrap(), &reference, cfg).unwrap();
    let places = |o: &pilotage::fix::retrieval::RetrievalOutcome| -> Vec<(usize, f64)> {
        o.candidates.iter().map(|c| (c.hit.id, c.verified.as_ref().map_or(f64::NAN, |m| m.score))).collect()
    };
    let a = with.locate(&frame, 320, 240, 0.5, 0.4).unwrap();
    let b = plain.locate(&flat, 320, 240, 0.5, 0.4).unwrap();
    let c = plain.locate(&frame, 320, 240, 0.5, 0.4).unwrap();
    assert_eq!(format!("{:?}", places(&a)), format!("{:?}", places(&b)));
    assert_ne!(format!("{:?}", places(&a)), format!("{:?}", places(&c)));
}

/// `[camera] dark_share` (`train retrieval --dark-share`): that share of camera views gets the
/// mix's crushing corner (brightness −25…−10, contrast 1.05…1.25) on top of its own draws, for
/// training a descriptor on frames this dark imagery sends to black (docs/regression.md). On
/// the same 24 draws of the camera date (the whole map, 150 m in from its edges): share 0
/// leaves the views as they were (the sampler's random sequence untouched); share 1 darkens
/// them (measured mean grey 61.1 → 38.4, pixels at 0 5.6% → 13.9%, 23 of the 24 darker;
/// bounds: under 0.75× the mean, over twice the black, 20 darker), and a share outside [0, 1]
/// is refused by name.
#[test]
fn the_dark_share_crushes_the_exposure_of_that_share() {
    use pilotage::nn::retrieval::{CameraSampling, ViewSampler};
    let m = common::wv3();
    let area = pilotage::nn::regression::shrink(m.bounds(), 150.0);
    let views = |share: f64| {
        let s =
            ViewSampler::new(&m, CameraSampling { dark_share: share, ..Default::default() }, area).unwrap();
        (0..24u64).map(|i| s.sample(1000 + i, None).unwrap()).collect::<Vec<_>>()
    };
    let plain = ViewSampler::new(&m, CameraSampling::default(), area).unwrap();
    let (none, all) = (views(0.0), views(1.0));
    let stats = |v: &[pilotage::nn::retrieval::CameraView]| {
        let n: usize = v.iter().map(|x| x.frame.len()).sum();
        let mean = v.iter().flat_map(|x| x.frame.iter()).map(|p| *p as f64).sum::<f64>() / n as f64;
        let zero = v.iter().flat_map(|x| x.frame.iter()).filter(|p| **p == 0).count() as f64 / n as f64;
        (mean, zero)
    };
    for (i, v) in none.iter().enumerate() {
        assert_eq!(v.frame, plain.sample(1000 + i as u64, None).unwrap().frame);
    }
    let ((m0, z0), (m1, z1)) = (stats(&none), stats(&all));
    eprintln!("mean grey {m0:.1} -> {m1:.1}, at 0 {z0:.3} -> {z1:.3}");
    let mean = |f: &[u8]| f.iter().map(|p| *p as f64).sum::<f64>() / f.len() as f64;
    let darker = none.iter().zip(&all).filter(|(a, b)| mean(&b.frame) < mean(&a.frame)).count();
    for (a, b) in none.iter().zip(&all) {
        assert_eq!(a.position, b.position);
    }
    assert!(m1 < 0.75 * m0 && z1 > 2.0 * z0 && darker >= 20, "{m0} {m1} {z0} {z1}, {darker} darker");
    for bad in [1.5, -0.1, f64::NAN] {
        let e = ViewSampler::new(&m, CameraSampling { dark_share: bad, ..Default::default() }, area)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("camera.dark_share"), "{e}");
    }
}
