#!/usr/bin/env python3
"""kNN libraries side by side on the vectors of a pilotage retrieval index.

Reads INDEX/vectors.bin memory-mapped (the header of src/fix/index.rs, then count x D float32,
the positions and, for a whitened index, the whitening's mean and matrix) and a file of query
descriptors (N x D float32, from `pilotage eval fixes --dump-descriptors`), whitens the queries
as the index does, and measures annoy (the USVLoc paper's library), faiss-cpu (exact and HNSW)
and usearch (HNSW, the library behind the `usearch` crate; f32 and int8) on them, one query at
a time on one thread, the way a fix searches: recall@k against the exact ranking (float64 on
the float32 exact top k + 16, as `pilotage index bench` does), with --truth the share of
queries with a hit within 20 m of the camera (R@k), mean and p95 latency per query, build
time, and the memory of the index (its serialised size). `pilotage index bench` gives the same
figures for pilotage's own exact search and graph; docs/retrieval.md and docs/areas.md put them
in one table.

    .venv/bin/python scripts/knn_compare.py --index DIR --queries FILE [--truth RECORDS] [--k 5]

A large database comes from `pilotage index grow` (the index's vectors and signed
permutations of them); --only selects libraries (annoy, faiss, usearch) for it.
"""
import argparse
import json
import math
import os
import struct
import tempfile
import time

import numpy as np


def read_index(d):
    """The stored vectors [count, D] (mapped), their places and a function that projects
    query descriptors like them."""
    raw = np.memmap(os.path.join(d, "vectors.bin"), dtype=np.uint8, mode="r")
    magic, version, dim, count, _fp = struct.unpack("<8sIIQQ", bytes(raw[:32]))
    assert magic == b"PLTGIDX1", "not a pilotage index"
    assert version == 2, f"index format {version}; this script reads 2 (rebuild the index)"
    v = np.ndarray((count, dim), dtype="<f4", buffer=raw, offset=32)
    places = np.ndarray((count, 2), dtype="<f8", buffer=raw, offset=32 + 4 * count * dim)
    manifest = json.load(open(os.path.join(d, "index.json")))
    project = lambda q: q
    if manifest.get("whitening"):
        o = 32 + count * (4 * dim + 16)
        w = np.ndarray((dim * (dim + 1),), dtype="<f4", buffer=raw, offset=o)
        mean, mat = w[:dim].astype(np.float64), w[dim:].reshape(dim, dim).astype(np.float64)

        def project(q):
            y = (q.astype(np.float64) - mean) @ mat.T
            return (y / np.linalg.norm(y, axis=1, keepdims=True)).astype(np.float32)

    return v, places, project


def exact_topk(db, q, k):
    """The exact top k of each query: float32 scan in blocks, its top k + 16 re-ranked in float64."""
    out = []
    for s in range(0, len(q), 64):
        qb = q[s : s + 64]
        sims = np.zeros((len(qb), 0), dtype=np.float32)
        ids = np.zeros((len(qb), 0), dtype=np.int64)
        for b in range(0, len(db), 200_000):
            blk = np.asarray(db[b : b + 200_000])
            x = qb @ blk.T
            top = np.argpartition(-x, min(k + 16, x.shape[1] - 1), axis=1)[:, : k + 16]
            sims = np.concatenate([sims, np.take_along_axis(x, top, 1)], 1)
            ids = np.concatenate([ids, top + b], 1)
        for i in range(len(qb)):
            c = ids[i][np.argsort(-sims[i])[: k + 16]]
            s64 = np.asarray(db[c]).astype(np.float64) @ qb[i].astype(np.float64)
            out.append(c[np.argsort(-s64, kind="stable")[:k]])
    return np.array(out)


def timed(search, queries, repeat):
    out, times = [], []
    for q in queries:
        t = time.perf_counter()
        for _ in range(repeat):
            r = search(q)
        times.append((time.perf_counter() - t) / repeat * 1e6)
        out.append(r)
    return out, np.array(times)


def recall(found, truth, k):
    return float(np.mean([len(set(map(int, f[:k])) & set(map(int, t))) / k for f, t in zip(found, truth)]))


def haversine(a, b):
    (la1, lo1), (la2, lo2) = np.radians(a), np.radians(b)
    h = math.sin((la2 - la1) / 2) ** 2 + math.cos(la1) * math.cos(la2) * math.sin((lo2 - lo1) / 2) ** 2
    return 2 * 6371008.8 * math.asin(math.sqrt(h))


def run(db, places, queries, truth_places, k, repeat, only, ms):
    truth = exact_topk(db, queries, k)
    n, d = db.shape
    rows = []

    def add(name, found, times, mem, build_s):
        row = {
            "index": name,
            "entries": n,
            "recall_at_k": round(recall(found, truth, k), 4),
            "mean_us": round(float(times.mean()), 1),
            "p95_us": round(float(np.percentile(times, 95)), 1),
            "memory_mb": round(mem / 1e6, 2),
            "build_s": round(build_s, 1),
        }
        if truth_places is not None:
            row["place_r_at_k"] = float(
                np.mean([any(haversine(places[int(h)], t) <= 20.0 for h in f[:k]) for f, t in zip(found, truth_places)])
            )
        rows.append(row)

    with tempfile.TemporaryDirectory() as tmp:
        if "annoy" in only:
            import annoy

            for trees in (10, 50):
                a = annoy.AnnoyIndex(d, "angular")
                t = time.perf_counter()
                for i, v in enumerate(db):
                    a.add_item(i, v)
                a.build(trees, n_jobs=1)
                bs = time.perf_counter() - t
                path = os.path.join(tmp, f"a{trees}.ann")
                a.save(path)
                mem = os.path.getsize(path)
                for search_k in (-1, 10 * trees * k):
                    found, times = timed(lambda q: a.get_nns_by_vector(q, k, search_k=search_k), queries, repeat)
                    add(f"annoy {trees} trees, search_k {search_k if search_k > 0 else 'default'}", found, times, mem, bs)
                del a
        if "faiss" in only:
            import faiss

            faiss.omp_set_num_threads(1)

            def faiss_mem(index):
                return faiss.serialize_index(index).nbytes

            flat = faiss.IndexFlatIP(d)
            flat.add(np.ascontiguousarray(db))
            found, times = timed(lambda q: flat.search(q[None, :], k)[1][0], queries, max(1, repeat * 4096 // n))
            add("faiss IndexFlatIP (exact)", found, times, faiss_mem(flat), 0.0)
            del flat
            for m in ms:
                h = faiss.IndexHNSWFlat(d, m, faiss.METRIC_INNER_PRODUCT)
                h.hnsw.efConstruction = 100
                t = time.perf_counter()
                h.add(np.ascontiguousarray(db))
                bs = time.perf_counter() - t
                mem = faiss_mem(h)
                for ef in (32, 64, 96, 128):
                    h.hnsw.efSearch = ef
                    found, times = timed(lambda q: h.search(q[None, :], k)[1][0], queries, repeat)
                    add(f"faiss HNSW M {m}, efSearch {ef}", found, times, mem, bs)
                del h
        if "usearch" in only:
            from usearch.index import Index

            for dtype in ("f32", "i8"):
                u = Index(ndim=d, metric="ip", dtype=dtype, connectivity=16, expansion_add=100, expansion_search=64)
                t = time.perf_counter()
                u.add(np.arange(n, dtype=np.uint64), np.ascontiguousarray(db), threads=1)
                bs = time.perf_counter() - t
                path = os.path.join(tmp, f"u{dtype}.usearch")
                u.save(path)
                mem = os.path.getsize(path)
                for ef in (32, 64, 96, 128):
                    u.expansion_search = ef
                    found, times = timed(lambda q: u.search(q, k, threads=1).keys, queries, repeat)
                    add(f"usearch {dtype} M 16, ef {ef}", found, times, mem, bs)
                del u
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--index", required=True)
    ap.add_argument("--queries", required=True)
    ap.add_argument("--truth", help="the queries' records (eval fixes --dump): adds R@k")
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--only", default="annoy,faiss,usearch")
    ap.add_argument("--hnsw-m", default="16,32", help="faiss HNSW links per node to build")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    db, places, project = read_index(a.index)
    q = project(np.fromfile(a.queries, dtype="<f4").reshape(-1, db.shape[1]).astype(np.float32))
    truth_places = None
    if a.truth:
        truth_places = [json.loads(line)["truth"] for line in open(a.truth) if line.strip()]
        assert len(truth_places) == len(q), f"{len(truth_places)} records for {len(q)} queries"
    rows = run(db, places, q, truth_places, a.k, a.repeat, a.only.split(","), [int(m) for m in a.hnsw_m.split(",")])
    if a.json:
        print(json.dumps(rows, indent=1))
    else:
        print(
            f"{'index':36} {'entries':>8} {'recall@' + str(a.k):>9} {'R@' + str(a.k):>6} {'mean µs':>8} {'p95 µs':>8} {'MB':>8} {'build s':>8}"
        )
        for r in rows:
            print(
                f"{r['index']:36} {r['entries']:8d} {r['recall_at_k']:9.3f} {r.get('place_r_at_k', float('nan')):6.3f} {r['mean_us']:8.1f} {r['p95_us']:8.1f} {r['memory_mb']:8.2f} {r['build_s']:8.1f}"
            )


if __name__ == "__main__":
    main()
