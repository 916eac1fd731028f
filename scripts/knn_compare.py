#!/usr/bin/env python3
"""kNN libraries side by side on the vectors of a pilotage retrieval index.

Reads INDEX/vectors.bin (the header of src/fix/index.rs, then count x D float32, the positions
and, for a whitened index, the whitening's mean and matrix) and a file of query descriptors
(N x D float32, from `pilotage eval fixes --dump-descriptors`), whitens the queries as the index
does, and measures
annoy (the USVLoc paper's library) and faiss-cpu on them, one query at a time on one thread,
the way a fix searches: recall@k against an exact float64 brute force, mean and p95 latency
per query, and the memory of the index (its serialised size). `pilotage index bench` gives the
same figures for pilotage's own exact search; docs/retrieval.md puts them in one table.

    .venv/bin/python scripts/knn_compare.py --index DIR --queries FILE [--k 5] [--scale N]

--scale N also runs every library on a database grown to N vectors (the index's vectors plus
Gaussian perturbations of them, renormalised), to show where an approximate index starts to
pay off.
"""
import argparse
import json
import os
import struct
import tempfile
import time

import numpy as np


def read_index(d):
    """The stored vectors [count, D] and a function that projects query descriptors like them."""
    raw = open(os.path.join(d, "vectors.bin"), "rb").read()
    magic, version, dim, count, _fp = struct.unpack("<8sIIQQ", raw[:32])
    assert magic == b"PLTGIDX1", "not a pilotage index"
    assert version == 2, f"index format {version}; this script reads 2 (rebuild the index)"
    v = np.frombuffer(raw, dtype="<f4", count=count * dim, offset=32).reshape(count, dim)
    manifest = json.load(open(os.path.join(d, "index.json")))
    project = lambda q: q
    if manifest.get("whitening"):
        o = 32 + count * (4 * dim + 16)
        w = np.frombuffer(raw, dtype="<f4", count=dim * (dim + 1), offset=o)
        mean, mat = w[:dim].astype(np.float64), w[dim:].reshape(dim, dim).astype(np.float64)

        def project(q):
            y = (q.astype(np.float64) - mean) @ mat.T
            return (y / np.linalg.norm(y, axis=1, keepdims=True)).astype(np.float32)

    return np.ascontiguousarray(v, dtype=np.float32), project


def exact_topk(db, q, k):
    s = q.astype(np.float64) @ db.astype(np.float64).T
    return np.argsort(-s, axis=1)[:, :k]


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


def run(db, queries, k, repeat):
    import annoy
    import faiss

    faiss.omp_set_num_threads(1)
    truth = exact_topk(db, queries, k)
    n, d = db.shape
    rows = []

    def add(name, found, times, mem):
        rows.append(
            {
                "index": name,
                "entries": n,
                "recall_at_k": round(recall(found, truth, k), 4),
                "mean_us": round(float(times.mean()), 1),
                "p95_us": round(float(np.percentile(times, 95)), 1),
                "memory_mb": round(mem / 1e6, 2),
            }
        )

    with tempfile.TemporaryDirectory() as tmp:
        for trees in (10, 50):
            a = annoy.AnnoyIndex(d, "angular")
            for i, v in enumerate(db):
                a.add_item(i, v)
            a.build(trees, n_jobs=1)
            path = os.path.join(tmp, f"a{trees}.ann")
            a.save(path)
            mem = os.path.getsize(path)
            for search_k in (-1, 10 * trees * k):
                found, times = timed(lambda q: a.get_nns_by_vector(q, k, search_k=search_k), queries, repeat)
                add(f"annoy {trees} trees, search_k {search_k if search_k > 0 else 'default'}", found, times, mem)

        def faiss_mem(index):
            return faiss.serialize_index(index).nbytes

        flat = faiss.IndexFlatIP(d)
        flat.add(db)
        found, times = timed(lambda q: flat.search(q[None, :], k)[1][0], queries, repeat)
        add("faiss IndexFlatIP (exact)", found, times, faiss_mem(flat))
        for m, ef in ((16, 16), (16, 64), (32, 64)):
            h = faiss.IndexHNSWFlat(d, m, faiss.METRIC_INNER_PRODUCT)
            h.hnsw.efConstruction = 80
            h.add(db)
            h.hnsw.efSearch = ef
            found, times = timed(lambda q: h.search(q[None, :], k)[1][0], queries, repeat)
            add(f"faiss HNSW M {m}, efSearch {ef}", found, times, faiss_mem(h))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--index", required=True)
    ap.add_argument("--queries", required=True)
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--scale", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    db, project = read_index(a.index)
    q = project(np.fromfile(a.queries, dtype="<f4").reshape(-1, db.shape[1]).astype(np.float32))
    rows = run(db, q, a.k, a.repeat)
    if a.scale > db.shape[0]:
        rng = np.random.default_rng(1)
        extra = db[rng.integers(0, db.shape[0], a.scale - db.shape[0])]
        extra = extra + rng.normal(0, 0.05, extra.shape).astype(np.float32)
        extra /= np.linalg.norm(extra, axis=1, keepdims=True)
        rows += run(np.concatenate([db, extra]).astype(np.float32), q, a.k, max(1, a.repeat // 4))
    if a.json:
        print(json.dumps(rows, indent=1))
    else:
        print(f"{'index':44} {'entries':>8} {'recall@' + str(a.k):>9} {'mean µs':>8} {'p95 µs':>8} {'MB':>6}")
        for r in rows:
            print(
                f"{r['index']:44} {r['entries']:8d} {r['recall_at_k']:9.3f} {r['mean_us']:8.1f} {r['p95_us']:8.1f} {r['memory_mb']:6.2f}"
            )


if __name__ == "__main__":
    main()
