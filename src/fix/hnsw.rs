//! A graph index for maximum-inner-product search over an index's unit descriptors: a
//! hierarchical navigable small world (HNSW; Malkov & Yashunin, "Efficient and robust
//! approximate nearest neighbor search using Hierarchical Navigable Small World graphs",
//! IEEE TPAMI 2020), built in memory and stored beside `vectors.bin` as `graph.bin`, which is
//! memory-mapped and searched in place.
//!
//! Each node gets a level drawn from ⌊−ln U · 1/ln m⌋. A query descends the upper levels
//! greedily from the entry node and then runs a best-first search with a candidate list of
//! `ef` on level 0, on 8-bit codes of the vectors; its best [`RERANK`]·k are ranked by the
//! inner product of the stored f32 vectors. The graph is built on the f32 vectors. Links are
//! chosen by the paper's neighbour heuristic (its algorithm 4, without keeping pruned links):
//! a candidate is kept only if it is more similar to the node than to every link kept so far.
//! Level 0 keeps up to 2·m links per node, the upper levels m.
//!
//! `graph.bin` (little-endian): a 64-byte header (magic `PLTGHNSW`, format u32, m u32, m0 u32,
//! D u32, count u64, entry u32, top level u32, upper-level nodes u64, upper-level rows u64,
//! vectors check u64); level 0 as count × m0 u32 links (`u32::MAX` pads); each node's level as
//! count bytes, padded to 4; each vector's 8-bit code ([`quantize`]): count f32 scales, then
//! count × D i8, padded to 4; the upper-level nodes' ids (ascending u32), their first rows
//! (u32, one more than the nodes), and the rows (m u32 links each; a node of level l owns l
//! rows, for levels 1..=l). The vectors check is a hash of a sample of the vectors the graph
//! was built on, so a graph is never searched over other vectors.

use super::index::{Hit, dot};

pub const GRAPH_MAGIC: &[u8; 8] = b"PLTGHNSW";
pub const GRAPH_VERSION: u32 = 1;
const HEADER: usize = 64;
const NONE: u32 = u32::MAX;
const MAX_LEVEL: usize = 24;
/// A graph query ranks this many times k of the best candidates its codes found by the f32
/// vectors.
pub const RERANK: usize = 4;

/// How a graph is built and searched (recorded in the index manifest).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraphParams {
    /// Links per node on the upper levels; level 0 keeps 2·m.
    pub m: usize,
    /// Candidate list while inserting a node.
    pub ef_construction: usize,
    /// Candidate list of a query (at least its k).
    pub ef_search: usize,
    /// Seed of the level draw.
    pub seed: u64,
}

/// The shipped graph settings, measured on the grown databases of docs/areas.md: at 100 000
/// entries ef 96 finds 98.5% of the exact top 5 and the exact search's R@5; at a million,
/// 87% (R@5 85.4% against 90.8%).
pub const DEFAULT_GRAPH: GraphParams = GraphParams { m: 16, ef_construction: 100, ef_search: 96, seed: 1 };

impl GraphParams {
    /// Whether the settings can build a graph: m in 2..=128, ef_construction ≥ m,
    /// ef_search ≥ 1. The error names the field and the value.
    pub fn check(&self) -> Result<(), (&'static str, String, &'static str)> {
        if !(2..=128).contains(&self.m) {
            return Err(("graph m", self.m.to_string(), "must be 2 to 128 links"));
        }
        if self.ef_construction < self.m {
            return Err(("graph ef_construction", self.ef_construction.to_string(), "must be at least m"));
        }
        if self.ef_search == 0 {
            return Err(("graph ef_search", "0".into(), "must be at least 1"));
        }
        Ok(())
    }
}

/// Why a graph cannot be built, opened or searched.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GraphError {
    #[error("{0}")]
    Bad(String),
}

fn bad(reason: impl Into<String>) -> GraphError {
    GraphError::Bad(reason.into())
}

/// A hash of a sample of the vectors (about 1 024 rows, their first 16 values), with their
/// count and D: what ties a graph to the vectors it was built on, cheap to recompute at open.
pub fn vectors_check(vectors: &[f32], dim: usize) -> u64 {
    let n = vectors.len() / dim.max(1);
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |x: u64| {
        for b in x.to_le_bytes() {
            h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    };
    eat(n as u64);
    eat(dim as u64);
    let stride = (n / 1024).max(1);
    for row in (0..n).step_by(stride).chain(n.checked_sub(1)) {
        for x in &vectors[row * dim..row * dim + dim.min(16)] {
            eat(x.to_bits() as u64);
        }
    }
    h
}

/// A similarity and a node, ordered by similarity (then id, for determinism).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Scored(f32, u32);
impl Eq for Scored {}
impl PartialOrd for Scored {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Scored {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&o.0).then(o.1.cmp(&self.1))
    }
}

/// The links of a node on a level, copied into `out`.
trait Links {
    fn links(&self, node: u32, level: usize, out: &mut Vec<u32>) -> Result<(), GraphError>;
}

/// The set of nodes a search has visited.
trait Visited {
    /// True if `id` was not in the set (and now is).
    fn insert(&mut self, id: u32) -> bool;
}

/// Epoch marks over every node: the builder's, reused for each insertion.
struct Marks {
    mark: Vec<u32>,
    epoch: u32,
}
impl Marks {
    fn next(&mut self) {
        self.epoch = self.epoch.wrapping_add(1);
        if self.epoch == 0 {
            self.mark.fill(0);
            self.epoch = 1;
        }
    }
}
impl Visited for Marks {
    fn insert(&mut self, id: u32) -> bool {
        let m = &mut self.mark[id as usize];
        let new = *m != self.epoch;
        *m = self.epoch;
        new
    }
}

/// An open-addressing set sized to what one query visits (a few thousand nodes), so a query
/// on a million-node graph clears kilobytes, not megabytes.
struct SmallSet {
    slots: Vec<u32>,
    len: usize,
}
impl SmallSet {
    fn new() -> Self {
        Self { slots: vec![NONE; 4096], len: 0 }
    }
    fn place(slots: &mut [u32], id: u32) -> bool {
        let mask = slots.len() - 1;
        let mut i = (id.wrapping_mul(0x9E37_79B1) as usize) & mask;
        loop {
            if slots[i] == id {
                return false;
            }
            if slots[i] == NONE {
                slots[i] = id;
                return true;
            }
            i = (i + 1) & mask;
        }
    }
}
impl Visited for SmallSet {
    fn insert(&mut self, id: u32) -> bool {
        if 2 * (self.len + 1) > self.slots.len() {
            let mut grown = vec![NONE; 2 * self.slots.len()];
            for &s in self.slots.iter().filter(|&&s| s != NONE) {
                Self::place(&mut grown, s);
            }
            self.slots = grown;
        }
        let new = Self::place(&mut self.slots, id);
        self.len += new as usize;
        new
    }
}

/// Best-first search of one level from `entries`, keeping the `ef` most similar nodes; the
/// result is best first.
fn search_layer(
    graph: &impl Links,
    sim: &impl Similarity,
    entries: &[Scored],
    ef: usize,
    level: usize,
    visited: &mut impl Visited,
) -> Result<Vec<Scored>, GraphError> {
    use std::cmp::Reverse;
    use std::collections::BinaryHeap;
    let mut candidates: BinaryHeap<Scored> = BinaryHeap::with_capacity(4 * ef);
    let mut best: BinaryHeap<Reverse<Scored>> = BinaryHeap::with_capacity(ef + 1);
    for &e in entries {
        if visited.insert(e.1) {
            candidates.push(e);
            best.push(Reverse(e));
            if best.len() > ef {
                best.pop();
            }
        }
    }
    let mut links = Vec::with_capacity(64);
    while let Some(c) = candidates.pop() {
        let worst = best.peek().map_or(f32::NEG_INFINITY, |w| w.0.0);
        if best.len() >= ef && c.0 < worst {
            break;
        }
        graph.links(c.1, level, &mut links)?;
        // The unvisited links first, their vectors asked of memory before any is read: a
        // query on a large index waits on memory more than it computes.
        links.retain(|&n| visited.insert(n));
        for &n in &links {
            sim.prefetch(n);
        }
        for &n in &links {
            let s = Scored(sim.of(n)?, n);
            let worst = best.peek().map_or(f32::NEG_INFINITY, |w| w.0.0);
            if best.len() < ef || s.0 > worst {
                candidates.push(s);
                best.push(Reverse(s));
                if best.len() > ef {
                    best.pop();
                }
            }
        }
    }
    let mut out: Vec<Scored> = best.into_iter().map(|r| r.0).collect();
    out.sort_by(|a, b| b.cmp(a));
    Ok(out)
}

/// Asks the cache for the bytes of `v` (a hint: no effect on the result).
#[inline(always)]
fn prefetch<T>(v: &[T]) {
    #[cfg(target_arch = "x86_64")]
    {
        let bytes = std::mem::size_of_val(v);
        for line in (0..bytes).step_by(64) {
            // SAFETY: a prefetch of an address inside the slice; it reads nothing into the
            // program.
            unsafe {
                std::arch::x86_64::_mm_prefetch(
                    (v.as_ptr() as *const i8).add(line),
                    std::arch::x86_64::_MM_HINT_T0,
                )
            };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = v;
}

/// How similar each node is to the query being searched.
trait Similarity {
    fn of(&self, node: u32) -> Result<f32, GraphError>;
    fn prefetch(&self, _node: u32) {}
}

/// The inner product of the stored f32 vectors with the query.
struct Exact<'a> {
    vectors: &'a [f32],
    dim: usize,
    query: &'a [f32],
}
impl Exact<'_> {
    fn row(&self, n: u32) -> Result<&[f32], GraphError> {
        self.vectors.get(n as usize * self.dim..(n as usize + 1) * self.dim).ok_or_else(|| {
            bad(format!("links to node {n}, past its {} vectors", self.vectors.len() / self.dim))
        })
    }
}
impl Similarity for Exact<'_> {
    #[inline]
    fn of(&self, n: u32) -> Result<f32, GraphError> {
        Ok(dot(self.row(n)?, self.query))
    }
    #[inline]
    fn prefetch(&self, n: u32) {
        if let Ok(r) = self.row(n) {
            prefetch(r);
        }
    }
}

/// The inner product of the 8-bit codes ([`quantize`]) with the query's, times the stored
/// vector's scale: the exact product up to the query's scale (the same for every node) and
/// the rounding of the codes.
struct Coded<'a> {
    codes: &'a [i8],
    scales: &'a [f32],
    dim: usize,
    query: Vec<i8>,
}
impl Coded<'_> {
    fn code(&self, n: u32) -> Result<&[i8], GraphError> {
        self.codes
            .get(n as usize * self.dim..(n as usize + 1) * self.dim)
            .ok_or_else(|| bad(format!("links to node {n}, past its {} codes", self.scales.len())))
    }
}
impl Similarity for Coded<'_> {
    #[inline]
    fn of(&self, n: u32) -> Result<f32, GraphError> {
        let code = self.code(n)?;
        Ok(self.scales[n as usize] * dot_i8(code, &self.query) as f32)
    }
    #[inline]
    fn prefetch(&self, n: u32) {
        if let Ok(c) = self.code(n) {
            prefetch(c);
        }
    }
}

/// A vector's 8-bit code: its values over its scale (the largest magnitude / 127), rounded.
pub fn quantize(x: &[f32]) -> (f32, Vec<i8>) {
    let top = x.iter().fold(0f32, |m, v| m.max(v.abs()));
    if !(top > 0.0 && top.is_finite()) {
        return (0.0, vec![0; x.len()]);
    }
    let scale = top / 127.0;
    (scale, x.iter().map(|v| (v / scale).round().clamp(-127.0, 127.0) as i8).collect())
}

/// The inner product of two equally long codes: AVX2 where the CPU has it, else scalar.
#[inline]
pub fn dot_i8(a: &[i8], b: &[i8]) -> i32 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports the feature the function is compiled for.
            return unsafe { dot_i8_avx2(a, b) };
        }
    }
    dot_i8_portable(a, b)
}

pub fn dot_i8_portable(a: &[i8], b: &[i8]) -> i32 {
    a.iter().zip(b).map(|(x, y)| *x as i32 * *y as i32).sum()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn dot_i8_avx2(a: &[i8], b: &[i8]) -> i32 {
    use std::arch::x86_64::*;
    let n = a.len().min(b.len());
    let mut acc = _mm256_setzero_si256();
    let ones = _mm256_set1_epi16(1);
    let mut i = 0;
    // |a| (unsigned) times b with a's sign, in pairs to i16: at most 2·127·127 < 2^15, so
    // the pairwise sums never saturate (codes are within ±127).
    while i + 32 <= n {
        // SAFETY: i + 32 ≤ n keeps both unaligned loads in bounds.
        let (x, y) = unsafe {
            (
                _mm256_loadu_si256(a.as_ptr().add(i) as *const __m256i),
                _mm256_loadu_si256(b.as_ptr().add(i) as *const __m256i),
            )
        };
        let pairs = _mm256_maddubs_epi16(_mm256_sign_epi8(x, x), _mm256_sign_epi8(y, x));
        acc = _mm256_add_epi32(acc, _mm256_madd_epi16(pairs, ones));
        i += 32;
    }
    let mut lanes = [0i32; 8];
    // SAFETY: `lanes` holds 8 i32.
    unsafe { _mm256_storeu_si256(lanes.as_mut_ptr() as *mut __m256i, acc) };
    let mut s: i32 = lanes.iter().sum();
    while i < n {
        s += a[i] as i32 * b[i] as i32;
        i += 1;
    }
    s
}

/// Greedy descent from `entry` through levels `top` down to `bottom` + 1.
fn descend(
    graph: &impl Links,
    sim: &impl Similarity,
    mut entry: Scored,
    top: usize,
    bottom: usize,
) -> Result<Scored, GraphError> {
    let mut links = Vec::with_capacity(64);
    for level in (bottom + 1..=top).rev() {
        loop {
            let mut moved = false;
            graph.links(entry.1, level, &mut links)?;
            for &n in &links {
                let s = Scored(sim.of(n)?, n);
                if s > entry {
                    entry = s;
                    moved = true;
                }
            }
            if !moved {
                break;
            }
        }
    }
    Ok(entry)
}

/// A graph being built over `count` row-major vectors of `dim`.
struct Builder<'a> {
    vectors: &'a [f32],
    dim: usize,
    m: usize,
    m0: usize,
    level0: Vec<u32>,
    degree0: Vec<u16>,
    levels: Vec<u8>,
    /// Links of levels 1..=l of each node of level l ≥ 1 (empty for the others).
    upper: Vec<Vec<Vec<u32>>>,
}

impl Links for Builder<'_> {
    fn links(&self, node: u32, level: usize, out: &mut Vec<u32>) -> Result<(), GraphError> {
        out.clear();
        let n = node as usize;
        if level == 0 {
            out.extend_from_slice(&self.level0[n * self.m0..n * self.m0 + self.degree0[n] as usize]);
        } else {
            out.extend_from_slice(&self.upper[n][level - 1]);
        }
        Ok(())
    }
}

impl Builder<'_> {
    fn row(&self, i: u32) -> &[f32] {
        &self.vectors[i as usize * self.dim..(i as usize + 1) * self.dim]
    }

    /// The neighbour heuristic: from `candidates` (best first, similarities to the node),
    /// keep at most `m`, each more similar to the node than to any kept before it.
    fn select(&self, candidates: &[Scored], m: usize) -> Vec<u32> {
        let mut kept: Vec<u32> = Vec::with_capacity(m);
        for c in candidates {
            if kept.len() == m {
                break;
            }
            let v = self.row(c.1);
            if kept.iter().all(|&r| dot(v, self.row(r)) < c.0) {
                kept.push(c.1);
            }
        }
        kept
    }

    fn set_links(&mut self, node: u32, level: usize, links: &[u32]) {
        let n = node as usize;
        if level == 0 {
            self.level0[n * self.m0..n * self.m0 + links.len()].copy_from_slice(links);
            self.degree0[n] = links.len() as u16;
        } else {
            self.upper[n][level - 1] = links.to_vec();
        }
    }

    /// Adds the link `to` to `node` on `level`, re-selecting the node's links when full.
    fn link(&mut self, node: u32, to: u32, level: usize) {
        let cap = if level == 0 { self.m0 } else { self.m };
        let mut current = Vec::new();
        self.links(node, level, &mut current).expect("the builder's links are in memory");
        if current.len() < cap {
            current.push(to);
            self.set_links(node, level, &current);
            return;
        }
        let v = self.row(node);
        let mut scored: Vec<Scored> =
            current.iter().chain([&to]).map(|&c| Scored(dot(v, self.row(c)), c)).collect();
        scored.sort_by(|a, b| b.cmp(a));
        let kept = self.select(&scored, cap);
        self.set_links(node, level, &kept);
    }
}

/// A built graph, ready to be written.
pub struct Graph {
    m: usize,
    m0: usize,
    dim: usize,
    count: usize,
    entry: u32,
    top: usize,
    level0: Vec<u32>,
    levels: Vec<u8>,
    upper: Vec<Vec<Vec<u32>>>,
    scales: Vec<f32>,
    codes: Vec<i8>,
    check: u64,
}

/// Builds the graph of `vectors` (row-major, `dim` each, unit length) with `params`, calling
/// `progress(done)` every 1 024 nodes.
pub fn build(
    vectors: &[f32],
    dim: usize,
    params: &GraphParams,
    mut progress: impl FnMut(usize),
) -> Result<Graph, GraphError> {
    params.check().map_err(|(f, v, r)| bad(format!("{f} = {v}: {r}")))?;
    if dim == 0 || !vectors.len().is_multiple_of(dim) {
        return Err(bad(format!("{} values are not whole vectors of D {dim}", vectors.len())));
    }
    let count = vectors.len() / dim;
    if count == 0 || count >= NONE as usize {
        return Err(bad(format!("a graph holds 1 to {} vectors, not {count}", NONE - 1)));
    }
    if vectors.iter().any(|x| !x.is_finite()) {
        return Err(bad("the vectors are not all finite"));
    }
    let (m, m0) = (params.m, 2 * params.m);
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(params.seed);
    let ml = 1.0 / (m as f64).ln();
    let levels: Vec<u8> = (0..count)
        .map(|_| {
            let u: f64 = rng.random_range(f64::MIN_POSITIVE..1.0);
            ((-u.ln() * ml).floor() as usize).min(MAX_LEVEL) as u8
        })
        .collect();
    let upper = levels.iter().map(|&l| vec![Vec::new(); l as usize]).collect();
    let mut b = Builder {
        vectors,
        dim,
        m,
        m0,
        level0: vec![NONE; count * m0],
        degree0: vec![0; count],
        levels,
        upper,
    };
    let mut marks = Marks { mark: vec![0; count], epoch: 0 };
    let (mut entry, mut top) = (0u32, b.levels[0] as usize);
    let row = |i: u32| -> &[f32] { &vectors[i as usize * dim..(i as usize + 1) * dim] };
    for x in 1..count as u32 {
        let q = row(x);
        let level = b.levels[x as usize] as usize;
        let e = Scored(dot(row(entry), q), entry);
        let sim = Exact { vectors, dim, query: q };
        let e = descend(&b, &sim, e, top, level.min(top)).expect("in memory");
        let mut eps = vec![e];
        for lc in (0..=level.min(top)).rev() {
            marks.next();
            let w = search_layer(&b, &sim, &eps, params.ef_construction, lc, &mut marks).expect("in memory");
            let chosen = b.select(&w, m);
            b.set_links(x, lc, &chosen);
            for &c in &chosen {
                b.link(c, x, lc);
            }
            eps = w;
        }
        if level > top {
            (entry, top) = (x, level);
        }
        if x % 1024 == 0 {
            progress(x as usize);
        }
    }
    progress(count);
    let (mut scales, mut codes) = (Vec::with_capacity(count), Vec::with_capacity(count * dim));
    for row in vectors.chunks_exact(dim) {
        let (s, c) = quantize(row);
        scales.push(s);
        codes.extend(c);
    }
    Ok(Graph {
        m,
        m0,
        dim,
        count,
        entry,
        top,
        level0: b.level0,
        levels: b.levels,
        upper: b.upper,
        scales,
        codes,
        check: vectors_check(vectors, dim),
    })
}

impl Graph {
    /// The `graph.bin` bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let ids: Vec<u32> = (0..self.count as u32).filter(|&i| self.levels[i as usize] > 0).collect();
        let rows: usize = ids.iter().map(|&i| self.levels[i as usize] as usize).sum();
        let mut b = Vec::with_capacity(HEADER + 4 * self.count * self.m0 + self.count + 8 * ids.len());
        b.extend_from_slice(GRAPH_MAGIC);
        for x in [GRAPH_VERSION, self.m as u32, self.m0 as u32, self.dim as u32] {
            b.extend_from_slice(&x.to_le_bytes());
        }
        b.extend_from_slice(&(self.count as u64).to_le_bytes());
        b.extend_from_slice(&self.entry.to_le_bytes());
        b.extend_from_slice(&(self.top as u32).to_le_bytes());
        for x in [ids.len() as u64, rows as u64, self.check] {
            b.extend_from_slice(&x.to_le_bytes());
        }
        debug_assert_eq!(b.len(), HEADER);
        for x in &self.level0 {
            b.extend_from_slice(&x.to_le_bytes());
        }
        b.extend_from_slice(&self.levels);
        b.resize(b.len().next_multiple_of(4), 0);
        for x in &self.scales {
            b.extend_from_slice(&x.to_le_bytes());
        }
        b.extend(self.codes.iter().map(|&c| c as u8));
        b.resize(b.len().next_multiple_of(4), 0);
        for x in &ids {
            b.extend_from_slice(&x.to_le_bytes());
        }
        let mut first = 0u32;
        for &i in &ids {
            b.extend_from_slice(&first.to_le_bytes());
            first += self.levels[i as usize] as u32;
        }
        b.extend_from_slice(&first.to_le_bytes());
        for &i in &ids {
            for row in &self.upper[i as usize] {
                for j in 0..self.m {
                    b.extend_from_slice(&row.get(j).copied().unwrap_or(NONE).to_le_bytes());
                }
            }
        }
        b
    }
}

/// A `graph.bin` opened over its mapped bytes.
pub struct MappedGraph {
    map: memmap2::Mmap,
    pub m: usize,
    m0: usize,
    count: usize,
    entry: u32,
    top: usize,
    dim: usize,
    level0_at: usize,
    levels_at: usize,
    scales_at: usize,
    codes_at: usize,
    ids_at: usize,
    firsts_at: usize,
    rows_at: usize,
    upper_nodes: usize,
}

impl MappedGraph {
    /// Maps `file` and checks its header, its length and its upper levels against `dim`,
    /// `count` and the vectors check of the vectors it will search.
    pub fn open(file: &std::fs::File, dim: usize, count: usize, check: u64) -> Result<Self, GraphError> {
        // SAFETY: read-only map, never handed out mutably; a file changed under a running
        // process is outside what this reader guards against.
        let map = unsafe { memmap2::Mmap::map(file) }.map_err(|e| bad(format!("cannot map: {e}")))?;
        if map.len() < HEADER || &map[..8] != GRAPH_MAGIC {
            return Err(bad("not a graph file (no PLTGHNSW header)"));
        }
        if !(map.as_ptr() as usize).is_multiple_of(4) {
            return Err(bad("the mapped graph is not 4-byte aligned"));
        }
        let u32_at = |o: usize| u32::from_le_bytes(map[o..o + 4].try_into().expect("4 bytes"));
        let u64_at = |o: usize| u64::from_le_bytes(map[o..o + 8].try_into().expect("8 bytes"));
        let (version, m, m0, d) = (u32_at(8), u32_at(12) as usize, u32_at(16) as usize, u32_at(20) as usize);
        if version != GRAPH_VERSION {
            return Err(bad(format!("graph format {version}, this build reads {GRAPH_VERSION}")));
        }
        let (n, entry, top) = (u64_at(24) as usize, u32_at(32), u32_at(36) as usize);
        let (upper_nodes, rows, file_check) = (u64_at(40) as usize, u64_at(48) as usize, u64_at(56));
        if d != dim || n != count {
            return Err(bad(format!("built on {n} × D {d}, the vectors are {count} × D {dim}")));
        }
        if file_check != check {
            return Err(bad("built on other vectors (its vectors check differs): rebuild it"));
        }
        if !(2..=128).contains(&m) || m0 < m || m0 > 256 || entry as usize >= n || top > MAX_LEVEL {
            return Err(bad(format!("header m {m}, m0 {m0}, entry {entry}, top level {top} is not usable")));
        }
        let level0_at = HEADER;
        let levels_at = level0_at + 4 * n * m0;
        let scales_at = levels_at + n.next_multiple_of(4);
        let codes_at = scales_at + 4 * n;
        let ids_at = codes_at + (n * dim).next_multiple_of(4);
        let firsts_at = ids_at + 4 * upper_nodes;
        let rows_at = firsts_at + 4 * (upper_nodes + 1);
        let want = rows.checked_mul(4 * m).and_then(|r| r.checked_add(rows_at));
        if upper_nodes > n || want != Some(map.len()) {
            return Err(bad(format!(
                "is {} bytes; its header needs {} (truncated or padded)",
                map.len(),
                want.map_or("more than fits".into(), |w| w.to_string())
            )));
        }
        let g = Self {
            map,
            m,
            m0,
            count: n,
            entry,
            top,
            dim,
            level0_at,
            levels_at,
            scales_at,
            codes_at,
            ids_at,
            firsts_at,
            rows_at,
            upper_nodes,
        };
        if g.scales().iter().any(|s| !(s.is_finite() && *s >= 0.0)) {
            return Err(bad("a code's scale is not a finite number ≥ 0"));
        }
        // The upper levels are small (about count / m nodes): check them all here.
        let mut last = None;
        for k in 0..upper_nodes {
            let id = g.u32_at(ids_at + 4 * k);
            let (f0, f1) = (g.u32_at(firsts_at + 4 * k) as usize, g.u32_at(firsts_at + 4 * k + 4) as usize);
            if id as usize >= n || last.is_some_and(|l| l >= id) || f1 < f0 || f1 > rows {
                return Err(bad(format!("upper-level node {k} (id {id}) is out of order or range")));
            }
            if f1 - f0 != g.levels()[id as usize] as usize {
                return Err(bad(format!("node {id}: its level and its upper rows disagree")));
            }
            last = Some(id);
        }
        if g.levels()[entry as usize] as usize != top {
            return Err(bad(format!("entry node {entry} is not on the top level {top}")));
        }
        Ok(g)
    }

    fn u32_at(&self, o: usize) -> u32 {
        u32::from_le_bytes(self.map[o..o + 4].try_into().expect("4 bytes"))
    }
    fn scales(&self) -> &[f32] {
        let bytes = &self.map[self.scales_at..self.scales_at + 4 * self.count];
        // SAFETY: 4-byte aligned (the map is, and the section starts at a multiple of 4); any
        // bit pattern is a valid f32; the slice lies inside the map.
        unsafe { std::slice::from_raw_parts(bytes.as_ptr() as *const f32, self.count) }
    }
    fn codes(&self) -> &[i8] {
        let bytes = &self.map[self.codes_at..self.codes_at + self.count * self.dim];
        // SAFETY: i8 has no alignment and every bit pattern is valid; inside the map.
        unsafe { std::slice::from_raw_parts(bytes.as_ptr() as *const i8, bytes.len()) }
    }
    fn levels(&self) -> &[u8] {
        &self.map[self.levels_at..self.levels_at + self.count]
    }
    fn words(&self, at: usize, len: usize) -> &[u32] {
        let bytes = &self.map[at..at + 4 * len];
        // SAFETY: the map is 4-byte aligned (checked at open) and every section starts at a
        // multiple of 4; any bit pattern is a valid u32; the slice lies inside the map.
        unsafe { std::slice::from_raw_parts(bytes.as_ptr() as *const u32, len) }
    }

    /// Size of graph.bin, bytes.
    pub fn file_bytes(&self) -> usize {
        self.map.len()
    }

    /// The `k` stored vectors most similar to `query` (already in the stored space), best
    /// first: the graph walked on the 8-bit codes with a candidate list of `ef` (at least k),
    /// then its best `RERANK`·k (at least k) ranked by the f32 `vectors` (the index's).
    pub fn search(
        &self,
        vectors: &[f32],
        dim: usize,
        query: &[f32],
        k: usize,
        ef: usize,
    ) -> Result<Vec<Hit>, GraphError> {
        let k = k.min(self.count);
        if k == 0 {
            return Ok(Vec::new());
        }
        if query.len() != dim || dim != self.dim || vectors.len() != self.count * dim {
            return Err(bad(format!(
                "a query of D {} on a graph of {} × D {}",
                query.len(),
                self.count,
                self.dim
            )));
        }
        let coded = Coded { codes: self.codes(), scales: self.scales(), dim, query: quantize(query).1 };
        let e = Scored(coded.of(self.entry)?, self.entry);
        let e = descend(self, &coded, e, self.top, 0)?;
        let mut visited = SmallSet::new();
        let found = search_layer(self, &coded, &[e], ef.max(k), 0, &mut visited)?;
        let exact = Exact { vectors, dim, query };
        let mut hits: Vec<Hit> = found
            .iter()
            .take((RERANK * k).max(k))
            .map(|s| Ok(Hit { id: s.1 as usize, similarity: exact.of(s.1)? }))
            .collect::<Result<_, GraphError>>()?;
        hits.sort_by(|a, b| b.similarity.total_cmp(&a.similarity).then(a.id.cmp(&b.id)));
        hits.truncate(k);
        Ok(hits)
    }
}

impl Links for MappedGraph {
    fn links(&self, node: u32, level: usize, out: &mut Vec<u32>) -> Result<(), GraphError> {
        out.clear();
        let n = node as usize;
        if n >= self.count {
            return Err(bad(format!("links to node {node}, past its {} nodes", self.count)));
        }
        let row = if level == 0 {
            self.words(self.level0_at + 4 * n * self.m0, self.m0)
        } else {
            let ids = self.words(self.ids_at, self.upper_nodes);
            let k = ids.binary_search(&node).map_err(|_| bad(format!("node {node} has no level {level}")))?;
            let first = self.words(self.firsts_at, self.upper_nodes + 1)[k] as usize;
            if level > self.levels()[n] as usize {
                return Err(bad(format!("node {node} has no level {level}")));
            }
            self.words(self.rows_at + 4 * (first + level - 1) * self.m, self.m)
        };
        out.extend(row.iter().copied().take_while(|&l| l != NONE));
        Ok(())
    }
}
