//! The graph index of large descriptor databases (issue 45, item 5): on the shipped index's
//! own vectors it finds the exact top 5 as faiss's HNSW does, `index grow` adds one by size,
//! `index bench` measures it, and damaged or foreign graph files are clear errors.
#![cfg(all(feature = "vision", feature = "nn"))]

use crate::common;
use crate::retrieval::shipped_index;
use pilotage::fix::index::{DescriptorIndex, graph_path};
use std::path::{Path, PathBuf};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pilotage-graph-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn pilotage(args: &[&std::ffi::OsStr]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(args)
        .env("PILOTAGE_DATA", common::data())
        .output()
        .unwrap()
}

/// A copy of the shipped index's two files in `dir`.
fn copy_index(dir: &Path) {
    for f in ["index.json", "vectors.bin"] {
        std::fs::copy(shipped_index().join(f), dir.join(f)).unwrap();
    }
}

/// `n` queries in the index's stored space: its own vectors plus Gaussian noise of σ 0.05 per
/// axis, renormalised. At D 256 that puts a query at cosine 0.78 of its source, about the
/// cosine between grid neighbours 15 m apart (0.76, the median in the shipped index), so the
/// top 5 lie as close together as a real query's.
fn noisy_queries(idx: &DescriptorIndex, n: usize, seed: u64) -> Vec<Vec<f32>> {
    use rand::SeedableRng;
    use rand_distr::Distribution;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let noise = rand_distr::Normal::new(0.0f32, 0.05).unwrap();
    let (d, v) = (idx.dim(), idx.vectors());
    (0..n)
        .map(|i| {
            let src = (i * 7919) % idx.len();
            let q: Vec<f32> = v[src * d..(src + 1) * d].iter().map(|x| x + noise.sample(&mut rng)).collect();
            let norm = q.iter().map(|x| x * x).sum::<f32>().sqrt();
            q.iter().map(|x| x / norm).collect()
        })
        .collect()
}

fn f32_file(path: &Path, rows: &[f32]) {
    std::fs::write(path, rows.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>()).unwrap();
}

#[test]
fn graph_search_finds_the_exact_top_5_as_faiss_hnsw_does() {
    // The shipped index is below the size from which `index build` adds a graph.
    assert!(!DescriptorIndex::open(shipped_index()).unwrap().has_graph());
    let dir = tmp("shipped");
    copy_index(&dir);
    let out = pilotage(&["index".as_ref(), "graph".as_ref(), "--index".as_ref(), dir.as_os_str()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let idx = DescriptorIndex::open(&dir).unwrap();
    assert!(idx.has_graph());
    let queries = noisy_queries(&idx, 300, 5);
    let mut found = 0;
    for q in &queries {
        let exact: Vec<usize> = idx.search_exact_projected(q, 5).unwrap().iter().map(|h| h.id).collect();
        let graph = idx.search_projected(q, 5).unwrap();
        found += graph.iter().filter(|h| exact.contains(&h.id)).count();
        // Similarities are the exact inner products of the entries it returns, best first.
        for w in graph.windows(2) {
            assert!(w[0].similarity >= w[1].similarity);
        }
        let d = idx.dim();
        let s = pilotage::fix::index::dot(&idx.vectors()[graph[0].id * d..(graph[0].id + 1) * d], q);
        assert_eq!(s, graph[0].similarity);
    }
    let ours = found as f64 / (5 * queries.len()) as f64;
    // faiss's HNSW, same links (M 16), same construction and search lists (100, 96), on the
    // same vectors and queries, one thread.
    let (db, qf) = (dir.join("db.f32"), dir.join("q.f32"));
    f32_file(&db, idx.vectors());
    f32_file(&qf, &queries.concat());
    let faiss = common::python_numbers(
        "import sys, numpy as np, faiss\n\
         faiss.omp_set_num_threads(1)\n\
         db = np.fromfile(sys.argv[1], dtype='<f4').reshape(-1, 256)\n\
         q = np.fromfile(sys.argv[2], dtype='<f4').reshape(-1, 256)\n\
         truth = np.argsort(-(q.astype(np.float64) @ db.astype(np.float64).T), axis=1)[:, :5]\n\
         h = faiss.IndexHNSWFlat(256, 16, faiss.METRIC_INNER_PRODUCT)\n\
         h.hnsw.efConstruction = 100\n\
         h.add(db)\n\
         h.hnsw.efSearch = 96\n\
         found = h.search(q, 5)[1]\n\
         print(np.mean([len(set(a) & set(b)) / 5 for a, b in zip(found, truth)]))",
        &[db.as_os_str(), qf.as_os_str()],
    )[0];
    eprintln!("recall@5 against the exact search: pilotage graph {ours:.4}, faiss HNSW {faiss:.4}");
    // Bounds: on the 500 cross-date queries of docs/retrieval.md the graph at ef 96 found the
    // exact top 5 every time (docs/areas.md); faiss's HNSW is the reference implementation,
    // and the graph may trail it by no more than a point.
    assert!(ours >= 0.99, "recall@5 {ours}");
    assert!(ours >= faiss - 0.01, "recall@5 {ours} against faiss's {faiss}");

    // Damaged graphs: each a clear error naming graph.bin, never a panic.
    let good = std::fs::read(graph_path(&dir)).unwrap();
    std::fs::write(graph_path(&dir), &good[..good.len() - 100]).unwrap();
    let e = DescriptorIndex::open(&dir).err().expect("a truncated graph opened").to_string();
    assert!(e.contains("graph.bin") && e.contains("truncated"), "{e}");
    // Every level-0 link pointing past the last node.
    let mut bad = good.clone();
    let links = u32::from_le_bytes(bad[16..20].try_into().unwrap()) as usize * idx.len();
    for w in bad[64..64 + 4 * links].chunks_exact_mut(4) {
        w.copy_from_slice(&0x7fff_fff0u32.to_le_bytes());
    }
    std::fs::write(graph_path(&dir), &bad).unwrap();
    let broken = DescriptorIndex::open(&dir).unwrap();
    let e = broken.search_projected(&queries[0], 5).unwrap_err().to_string();
    assert!(e.contains("graph.bin") && e.contains("past"), "{e}");
    drop(broken);
    // A graph built on other vectors: the first stored value changed.
    std::fs::write(graph_path(&dir), &good).unwrap();
    let mut vectors = std::fs::read(dir.join("vectors.bin")).unwrap();
    vectors[32] ^= 0x40;
    std::fs::write(dir.join("vectors.bin"), &vectors).unwrap();
    let e = DescriptorIndex::open(&dir).err().expect("a foreign graph opened").to_string();
    assert!(e.contains("graph.bin") && e.contains("other vectors"), "{e}");
    // Rebuilding it needs no working graph.
    let out = pilotage(&["index".as_ref(), "graph".as_ref(), "--index".as_ref(), dir.as_os_str()]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(DescriptorIndex::open(&dir).unwrap().has_graph());
    // Settings that cannot build a graph name the field.
    let out = pilotage(&[
        "index".as_ref(),
        "graph".as_ref(),
        "--index".as_ref(),
        dir.as_os_str(),
        "--graph-m".as_ref(),
        "1".as_ref(),
    ]);
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && e.contains("graph m = 1"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_grown_index_gets_a_graph_by_size_and_index_bench_measures_it() {
    let dir = tmp("grown");
    let grown = dir.join("index");
    let out = pilotage(&[
        "index".as_ref(),
        "grow".as_ref(),
        "--index".as_ref(),
        shipped_index().as_os_str(),
        "--to".as_ref(),
        "20000".as_ref(),
        "--out".as_ref(),
        grown.as_os_str(),
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("20000 entries") && stdout.contains("with a graph"), "{stdout}");
    let idx = DescriptorIndex::open(&grown).unwrap();
    assert_eq!((idx.len(), idx.has_graph()), (20_000, true));
    // The copies are other places: east of the shipped map, never on it.
    let n = DescriptorIndex::open(shipped_index()).unwrap().len();
    let east = (0..n).map(|i| idx.position(i).lon_deg()).fold(f64::MIN, f64::max);
    let (first, copy) = (idx.position(0), idx.position(n));
    assert!(
        (first.lat_deg() - copy.lat_deg()).abs() < 1e-9 && copy.lon_deg() > east,
        "{first:?} {copy:?} {east}"
    );
    // Queries in the stored space (`--stored`): the shipped index's vectors, noisy.
    let q = dir.join("q.f32");
    f32_file(&q, &noisy_queries(&DescriptorIndex::open(shipped_index()).unwrap(), 200, 9).concat());
    let out = pilotage(&[
        "index".as_ref(),
        "bench".as_ref(),
        "--index".as_ref(),
        grown.as_os_str(),
        "--queries".as_ref(),
        q.as_os_str(),
        "--repeat".as_ref(),
        "2".as_ref(),
        "--stored".as_ref(),
        "--json".as_ref(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let rows: Vec<serde_json::Value> =
        String::from_utf8_lossy(&out.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(rows.len(), 2, "{rows:?}");
    assert_eq!(rows[0]["recall_at_k"], 1.0);
    let graph = rows[1]["recall_at_k"].as_f64().unwrap();
    // Bound: 0.985 measured at 100 000 entries and ef 96 on the cross-date queries
    // (docs/areas.md); a fifth of the entries does no worse.
    assert!(rows[1]["index"].as_str().unwrap().contains("HNSW") && graph >= 0.98, "{rows:?}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_multi_disc_search_through_the_graph_ranks_as_the_exact_one() {
    use pilotage::fix::index::DiscQuery;
    // The shipped index's stored vectors as a raw index (no whitening), so that noisy copies
    // of them are queries as they stand; once searched exactly, once through a graph.
    let src = DescriptorIndex::open(shipped_index()).unwrap();
    let (n, d) = (src.len(), src.dim());
    let dir = tmp("discs");
    let mut m = src.manifest.clone();
    m.whitening = None;
    let rows: Vec<Vec<f32>> = src.vectors().chunks_exact(d).map(|r| r.to_vec()).collect();
    let places: Vec<pilotage::geo::LatLon> = (0..n).map(|i| src.position(i)).collect();
    DescriptorIndex::write_stored(&dir, &m, src.fingerprint(), &rows, &places, None).unwrap();
    let exact = DescriptorIndex::open(&dir).unwrap();
    DescriptorIndex::add_graph(&dir, &pilotage::fix::hnsw::DEFAULT_GRAPH, |_| {}).unwrap();
    let graph = DescriptorIndex::open(&dir).unwrap();
    assert!(graph.has_graph() && !exact.has_graph());
    // Entries by grid node (15 m), to find the discs 45 m east and west of a place.
    let lf = pilotage::geo::LocalFrame::new(pilotage::geo::Geodetic::new(places[0].lat, places[0].lon, 0.0));
    let node = |i: usize| {
        let p = lf.latlon_to_ned(places[i]);
        ((p.n / 15.0).round() as i64, (p.e / 15.0).round() as i64)
    };
    let at: std::collections::HashMap<(i64, i64), usize> = (0..n).map(|i| (node(i), i)).collect();
    let noisy = noisy_queries(&exact, n, 13);
    let (mut same_best, mut overlap, mut tried) = (0, 0, 0);
    for g in (0..n).step_by(23) {
        let (r, c) = node(g);
        let (Some(&east), Some(&west)) = (at.get(&(r, c + 3)), at.get(&(r, c - 3))) else { continue };
        // noisy_queries(i) is entry (i·7919 mod n) with noise: pick the query of each entry.
        let q = |e: usize| &noisy[(0..n).find(|i| (i * 7919) % n == e).unwrap()];
        let discs = [
            DiscQuery { descriptor: q(g), offset_ne: [0.0, 0.0] },
            DiscQuery { descriptor: q(east), offset_ne: [0.0, 45.0] },
            DiscQuery { descriptor: q(west), offset_ne: [0.0, -45.0] },
        ];
        let a = exact.search_discs(&discs, 7.5, 5, None, 0.0).unwrap();
        let b = graph.search_discs(&discs, 7.5, 5, None, 0.0).unwrap();
        tried += 1;
        same_best += (a[0] == b[0]) as usize;
        overlap += b.iter().filter(|h| a.contains(h)).count();
    }
    let (best, top5) = (same_best as f64 / tried as f64, overlap as f64 / (5 * tried) as f64);
    eprintln!("{tried} multi-disc queries: same best place {best:.3}, top-5 overlap {top5:.3}");
    // Bound: the graph finds each disc's exact top 5 (the first test), and the candidates are
    // each disc's best 20 moved back by its offset; a place the exact search ranks first is
    // missed only when no disc ranks it near the top.
    assert!(tried >= 80 && best >= 0.98 && top5 >= 0.95, "{tried}: {best} {top5}");
    std::fs::remove_dir_all(&dir).ok();
}
