//! The descriptor index of a reference map: unit descriptors of reference views on a grid,
//! stored on disk and loaded memory-mapped, searched exactly or through a graph.
//!
//! **Exact search** (inner product over every vector, 8-lane accumulators that the compiler
//! vectorises): the database of a map is small (a 1 km² map on a 15 m grid is about 3 800
//! vectors, 2 MB at D = 128), where a brute-force scan is both exact and fast. From
//! [`GRAPH_MIN_ENTRIES`] entries on, `pilotage index build` adds a graph ([`super::hnsw`],
//! `graph.bin`), and [`DescriptorIndex::search`] walks it instead. docs/retrieval.md and
//! docs/areas.md hold the measurements against annoy, faiss and usearch on the same vectors.
//!
//! A folder holds two files, and a third with a graph:
//! - `index.json`, the manifest: the descriptor model's fingerprint and configuration, the
//!   grid, the reference map, how it was built;
//! - `vectors.bin`: a 32-byte header (magic `PLTGIDX1`, format version u32, D u32, count u64,
//!   model fingerprint u64, all little-endian), `count`×D f32 descriptors, then `count`
//!   positions (latitude, longitude in degrees, f64), then, when the manifest names a
//!   whitening, its mean (D f32) and matrix (D×D f32, row-major);
//! - `graph.bin` when the manifest names a graph (format in [`super::hnsw`]).
//!
//! **Whitening** ([`Whitening`]): the descriptors of one map are not spread evenly over the unit
//! sphere: a few directions carry most of their variance (what every view of this ground shares)
//! and the fine directions that tell places apart are small. A PCA whitening fitted on the
//! index's own reference views (the map's statistics: no query and no training data) evens them
//! out; the stored descriptors are whitened and every query is whitened the same way before the
//! search. On the held-out development queries (docs/retrieval.md) it raised the cross-date
//! R@1 from 64.0% to 72.8% and R@5 from 84.0% to 89.2%.
//!
//! Opening checks the header against the manifest and the exact file length, so a truncated
//! file, a file of another model or another D is an error naming the file.

use super::FixError;
use super::hnsw::{GraphParams, MappedGraph};
use crate::geo::LatLon;
use std::path::{Path, PathBuf};

const MAGIC: &[u8; 8] = b"PLTGIDX1";
/// Format 2 added the whitening; format 1 indexes must be rebuilt (`pilotage index build`).
pub const VERSION: u32 = 2;
const HEADER: usize = 32;
/// The manifest's `kind`.
pub const INDEX_KIND: &str = "pilotage.retrieval-index";

/// What `index.json` holds.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IndexManifest {
    pub kind: String,
    pub version: u32,
    pub dim: usize,
    pub count: usize,
    /// FNV-1a 64 of the descriptor model's weights file, hex.
    pub model_fingerprint: String,
    /// The model file it was built with (as given), and its architecture and view geometry.
    pub model: String,
    pub model_config: serde_json::Value,
    /// The reference map (name) and the grid of reference views (spacing, origin, shape).
    pub reference_map: String,
    pub grid: serde_json::Value,
    /// Reference views are north-up: a query is turned north-up by its compass heading.
    pub north_aligned: bool,
    pub command: String,
    pub build_seconds: f64,
    /// The whitening the stored descriptors went through (None: raw descriptors).
    pub whitening: Option<WhiteningInfo>,
    /// Offset of the four extra views averaged into each descriptor, m (0, or absent from the
    /// manifest: one view per node).
    #[serde(default)]
    pub reference_offset_m: f64,
    /// Each stored vector is a view's descriptor followed by its mirror image's
    /// (`nn::DescriptorNet::describe_mirrored`), so `dim` is twice the model's D and a query
    /// is described the same way (false, or absent from the manifest: the model's descriptors
    /// alone).
    #[serde(default)]
    pub mirrored: bool,
    /// The graph index in `graph.bin` that [`DescriptorIndex::search`] walks instead of the
    /// exact scan (None, or absent from the manifest: exact search only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub graph: Option<GraphInfo>,
}

/// How an index's graph was built ([`super::hnsw`]).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraphInfo {
    pub params: GraphParams,
    pub build_seconds: f64,
}

/// The size from which `pilotage index build` adds a graph by default: there the exact scan
/// costs about 0.5 ms a query (docs/areas.md: 170 µs at 10 000 entries, 3.9 ms at 100 000)
/// and the graph finds the exact top 5 (recall@5 1.000 at 10 000 entries).
pub const GRAPH_MIN_ENTRIES: usize = 20_000;

/// A multi-disc search through the graph takes this many times k of each disc's best hits.
pub const DISC_CANDIDATES: usize = 4;

/// How an index's whitening was fitted (its numbers live in `vectors.bin`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WhiteningInfo {
    /// Shrinkage s: the covariance's eigenvalues λ are whitened as (λ + s·mean λ)^(−1/2).
    pub shrinkage: f64,
    /// Reference views it was fitted on.
    pub fitted_on: usize,
}

/// A PCA whitening of the index's descriptors ([`crate::whiten`]): x ↦ W (x − μ), scaled to
/// unit length, fitted on the reference descriptors.
#[derive(Debug, Clone, PartialEq)]
pub struct Whitening {
    pub dim: usize,
    pub mean: Vec<f32>,
    /// Row-major D×D.
    pub matrix: Vec<f32>,
    pub info: WhiteningInfo,
}

/// Shrinkage of the shipped indexes, chosen on the development queries (docs/retrieval.md).
pub const DEFAULT_SHRINKAGE: f64 = 0.04;

impl Whitening {
    /// A shrinkage a whitening can be fitted with: finite and positive.
    pub fn check_shrinkage(shrinkage: f64) -> Result<(), FixError> {
        crate::whiten::check_shrinkage(shrinkage).map_err(|e| Self::error(shrinkage, e))
    }

    /// Fits the whitening of `vectors` (equal lengths, finite) with shrinkage `shrinkage`
    /// ([`crate::whiten::fit`]).
    pub fn fit(vectors: &[Vec<f32>], shrinkage: f64) -> Result<Self, FixError> {
        let d = vectors.first().map_or(0, |v| v.len());
        if vectors.iter().any(|v| v.len() != d) {
            return Err(Self::error(shrinkage, crate::whiten::WhitenError::BadRows));
        }
        let f = crate::whiten::fit(&vectors.concat(), d, shrinkage).map_err(|e| Self::error(shrinkage, e))?;
        Ok(Self {
            dim: f.dim,
            mean: f.mean,
            matrix: f.matrix,
            info: WhiteningInfo { shrinkage, fitted_on: vectors.len() },
        })
    }

    /// The index's error for a whitening that cannot be fitted: the field, the value, the reason.
    fn error(shrinkage: f64, e: crate::whiten::WhitenError) -> FixError {
        use crate::whiten::WhitenError as W;
        let (value, reason) = match e {
            W::Shrinkage => {
                (format!("{shrinkage}"), "must be a positive number (0 would blow up the empty directions)")
            }
            W::TooFewRows { rows, dim } => (
                format!("{shrinkage} with {rows} reference views of D {dim}"),
                "a whitening needs more reference views than D (build without whitening)",
            ),
            W::BadRows => (format!("{shrinkage}"), "the descriptors are not all finite and of one D"),
            W::NoVariance => (format!("{shrinkage}"), "the reference descriptors do not vary"),
        };
        FixError::BadConfig { field: "whitening shrinkage", value, reason }
    }

    /// The whitened unit descriptor of `x` (length D, finite); None if it whitens to nothing.
    pub fn apply(&self, x: &[f32]) -> Option<Vec<f32>> {
        let c: Vec<f32> = x.iter().zip(&self.mean).map(|(a, m)| a - m).collect();
        let y: Vec<f32> = self.matrix.chunks_exact(self.dim).map(|row| dot_portable(row, &c)).collect();
        let norm = y.iter().map(|v| v * v).sum::<f32>().sqrt();
        (norm.is_finite() && norm > 0.0).then(|| y.iter().map(|v| v / norm).collect())
    }
}

/// An opened index.
pub struct DescriptorIndex {
    pub manifest: IndexManifest,
    pub dir: PathBuf,
    map: memmap2::Mmap,
    dim: usize,
    count: usize,
    fingerprint: u64,
    whitening: Option<Whitening>,
    /// Each entry's grid node, when the entries lie on the manifest's grid (every index that
    /// `build_index` writes): what a multi-disc search interpolates on.
    lattice: Option<Lattice>,
    graph: Option<MappedGraph>,
    ef_search: usize,
}

/// Where the entries lie on the index's grid.
#[derive(Debug, Clone)]
struct Lattice {
    frame: crate::geo::LocalFrame,
    north0: f64,
    east0: f64,
    spacing_m: f64,
    rows: usize,
    cols: usize,
    /// Entry at node `r·cols + c`, or `u32::MAX`.
    entry_at: Vec<u32>,
    /// Node (row, col) of each entry.
    node_of: Vec<(u32, u32)>,
}

impl Lattice {
    /// The entry at node (r, c), if the node is on the grid and holds one.
    fn entry(&self, r: i64, c: i64) -> Option<usize> {
        if r < 0 || c < 0 || r as usize >= self.rows || c as usize >= self.cols {
            return None;
        }
        let e = self.entry_at[r as usize * self.cols + c as usize];
        (e != u32::MAX).then_some(e as usize)
    }

    /// The entries on the nodes of the box around `centre` that holds every point within
    /// `radius_m` of it (with two nodes and 1% to spare for the two frames' difference).
    fn near(&self, centre: LatLon, radius_m: f64) -> Vec<usize> {
        let p = self.frame.latlon_to_ned(centre);
        let reach = (radius_m * 1.01) / self.spacing_m + 2.0;
        let (fr, fc) = ((p.n - self.north0) / self.spacing_m, (p.e - self.east0) / self.spacing_m);
        let span = |f: f64, len: usize| {
            let lo = (f - reach).floor().max(0.0);
            let hi = (f + reach).ceil().min(len as f64 - 1.0);
            (lo as i64, hi as i64)
        };
        let ((r0, r1), (c0, c1)) = (span(fr, self.rows), span(fc, self.cols));
        (r0..=r1).flat_map(|r| (c0..=c1).filter_map(move |c| self.entry(r, c))).collect()
    }

    fn of(grid: &serde_json::Value, count: usize, position: impl Fn(usize) -> LatLon) -> Option<Self> {
        let g: crate::map::ReferenceGrid = serde_json::from_value(grid.clone()).ok()?;
        if g.spacing_m.is_nan()
            || g.spacing_m <= 0.0
            || g.rows == 0
            || g.cols == 0
            || g.rows.checked_mul(g.cols)? > 1 << 26
        {
            return None;
        }
        let frame = g.frame();
        let mut entry_at = vec![u32::MAX; g.rows * g.cols];
        let mut node_of = Vec::with_capacity(count);
        for i in 0..count {
            let p = frame.latlon_to_ned(position(i));
            let (fr, fc) = ((p.n - g.north0) / g.spacing_m, (p.e - g.east0) / g.spacing_m);
            let (r, c) = (fr.round(), fc.round());
            // An entry off its node (by more than 1% of the spacing) or outside the grid: this
            // index was not written on its grid, and a multi-disc search is refused.
            if !((fr - r).abs() < 0.01 && (fc - c).abs() < 0.01 && r >= 0.0 && c >= 0.0) {
                return None;
            }
            let (r, c) = (r as usize, c as usize);
            if r >= g.rows || c >= g.cols || entry_at[r * g.cols + c] != u32::MAX {
                return None;
            }
            entry_at[r * g.cols + c] = i as u32;
            node_of.push((r as u32, c as u32));
        }
        Some(Self {
            frame,
            north0: g.north0,
            east0: g.east0,
            spacing_m: g.spacing_m,
            rows: g.rows,
            cols: g.cols,
            entry_at,
            node_of,
        })
    }
}

/// One disc of a multi-disc query ([`DescriptorIndex::search_discs`]): its descriptor (as
/// the model gives it; the index whitens it) and where its ground centre lies from the
/// camera's, m north and m east.
#[derive(Debug, Clone, Copy)]
pub struct DiscQuery<'a> {
    pub descriptor: &'a [f32],
    pub offset_ne: [f64; 2],
}

/// One search hit: the entry and its inner product with the query in the stored space (the
/// cosine similarity of the whitened descriptors when the index is whitened).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    pub id: usize,
    pub similarity: f32,
}

pub fn manifest_path(dir: &Path) -> PathBuf {
    dir.join("index.json")
}
pub fn vectors_path(dir: &Path) -> PathBuf {
    dir.join("vectors.bin")
}
pub fn graph_path(dir: &Path) -> PathBuf {
    dir.join("graph.bin")
}

fn bad(path: &Path, reason: impl Into<String>) -> FixError {
    FixError::BadIndex { path: path.to_path_buf(), reason: reason.into() }
}

impl DescriptorIndex {
    /// Writes an index folder (each file through a temporary name, then renamed): the
    /// descriptors `vectors` as they are, or whitened by `whitening` (which the manifest must
    /// name), with their places.
    pub fn write(
        dir: &Path,
        manifest: &IndexManifest,
        fingerprint: u64,
        vectors: &[Vec<f32>],
        positions: &[LatLon],
        whitening: Option<&Whitening>,
    ) -> Result<(), FixError> {
        if vectors.iter().any(|v| v.len() != manifest.dim) {
            return Err(bad(dir, "vectors, positions and the manifest disagree on count or D"));
        }
        let stored: Vec<Vec<f32>> = match whitening {
            Some(w) => vectors
                .iter()
                .map(|v| w.apply(v).ok_or_else(|| bad(dir, "a reference descriptor whitens to nothing")))
                .collect::<Result<_, _>>()?,
            None => vectors.to_vec(),
        };
        Self::write_stored(dir, manifest, fingerprint, &stored, positions, whitening)
    }

    /// As [`write`](Self::write), for vectors already in the stored space (whitened by
    /// `whitening` when there is one). A graph the folder held is removed; add one with
    /// [`add_graph`](Self::add_graph).
    pub fn write_stored(
        dir: &Path,
        manifest: &IndexManifest,
        fingerprint: u64,
        vectors: &[Vec<f32>],
        positions: &[LatLon],
        whitening: Option<&Whitening>,
    ) -> Result<(), FixError> {
        let d = manifest.dim;
        if vectors.len() != positions.len()
            || vectors.len() != manifest.count
            || vectors.iter().any(|v| v.len() != d)
        {
            return Err(bad(dir, "vectors, positions and the manifest disagree on count or D"));
        }
        if manifest.whitening != whitening.map(|w| w.info) || whitening.is_some_and(|w| w.dim != d) {
            return Err(bad(dir, "the whitening and the manifest's record of it disagree"));
        }
        if manifest.graph.is_some() {
            return Err(bad(
                dir,
                "a manifest written with new vectors cannot name a graph yet (add_graph builds it)",
            ));
        }
        match std::fs::remove_file(graph_path(dir)) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                return Err(bad(&graph_path(dir), e.to_string()));
            }
            _ => {}
        }
        std::fs::create_dir_all(dir).map_err(|e| bad(dir, e.to_string()))?;
        let mut bytes = Vec::with_capacity(HEADER + vectors.len() * (4 * d + 16));
        bytes.extend_from_slice(MAGIC);
        bytes.extend_from_slice(&VERSION.to_le_bytes());
        bytes.extend_from_slice(&(d as u32).to_le_bytes());
        bytes.extend_from_slice(&(vectors.len() as u64).to_le_bytes());
        bytes.extend_from_slice(&fingerprint.to_le_bytes());
        for v in vectors {
            for x in v {
                bytes.extend_from_slice(&x.to_le_bytes());
            }
        }
        for p in positions {
            bytes.extend_from_slice(&p.lat_deg().to_le_bytes());
            bytes.extend_from_slice(&p.lon_deg().to_le_bytes());
        }
        if let Some(w) = whitening {
            for x in w.mean.iter().chain(&w.matrix) {
                bytes.extend_from_slice(&x.to_le_bytes());
            }
        }
        write_file(vectors_path(dir), &bytes)?;
        let text = serde_json::to_string_pretty(manifest).expect("a manifest serialises") + "\n";
        write_file(manifest_path(dir), text.as_bytes())
    }

    /// Builds the graph of the index in `dir` with `params` (progress: nodes inserted) and
    /// writes it as `graph.bin`, then the manifest naming it; each through a temporary name,
    /// so an interrupted build leaves the index as it was. Returns the build's seconds.
    pub fn add_graph(dir: &Path, params: &GraphParams, progress: impl FnMut(usize)) -> Result<f64, FixError> {
        // The graph it has (if any) is replaced, so it is not opened: it may be the reason.
        let index = Self::open_with(dir, false)?;
        let t = std::time::Instant::now();
        let graph = super::hnsw::build(index.vectors(), index.dim, params, progress)
            .map_err(|e| bad(&graph_path(dir), e.to_string()))?;
        let seconds = t.elapsed().as_secs_f64();
        write_file(graph_path(dir), &graph.to_bytes())?;
        let mut manifest = index.manifest.clone();
        manifest.graph = Some(GraphInfo { params: *params, build_seconds: seconds });
        drop(index);
        let text = serde_json::to_string_pretty(&manifest).expect("a manifest serialises") + "\n";
        write_file(manifest_path(dir), text.as_bytes())?;
        Ok(seconds)
    }

    /// Opens an index folder, memory-mapping its vectors (and its graph when the manifest
    /// names one).
    pub fn open(dir: &Path) -> Result<Self, FixError> {
        Self::open_with(dir, true)
    }

    /// As [`open`](Self::open), without the graph: every search is exact (what rebuilding a
    /// graph that is stale or damaged starts from).
    pub fn open_without_graph(dir: &Path) -> Result<Self, FixError> {
        Self::open_with(dir, false)
    }

    fn open_with(dir: &Path, with_graph: bool) -> Result<Self, FixError> {
        if cfg!(target_endian = "big") {
            return Err(bad(dir, "index files are little-endian; this machine is big-endian"));
        }
        let mp = manifest_path(dir);
        let text =
            std::fs::read_to_string(&mp).map_err(|e| bad(&mp, format!("cannot read the manifest: {e}")))?;
        let manifest: IndexManifest = serde_json::from_str(&text).map_err(|e| bad(&mp, e.to_string()))?;
        if manifest.kind == INDEX_KIND && manifest.version != VERSION {
            return Err(bad(
                &mp,
                format!(
                    "index format version {}, this build reads version {VERSION}: rebuild it (`pilotage index build`)",
                    manifest.version
                ),
            ));
        }
        if manifest.kind != INDEX_KIND {
            return Err(bad(
                &mp,
                format!(
                    "kind {:?} version {}: not a pilotage retrieval index ({INDEX_KIND:?} version {VERSION})",
                    manifest.kind, manifest.version
                ),
            ));
        }
        let vp = vectors_path(dir);
        let file = std::fs::File::open(&vp).map_err(|e| bad(&vp, e.to_string()))?;
        // SAFETY: the file is opened read-only and the map is never handed out mutably; a file
        // changed under a running process is outside what this reader guards against.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| bad(&vp, format!("cannot map: {e}")))?;
        if map.len() < HEADER || &map[..8] != MAGIC {
            return Err(bad(&vp, "not an index vectors file (no PLTGIDX1 header)"));
        }
        let u32_at = |o: usize| u32::from_le_bytes(map[o..o + 4].try_into().expect("4 bytes"));
        let u64_at = |o: usize| u64::from_le_bytes(map[o..o + 8].try_into().expect("8 bytes"));
        let (version, dim, count, fingerprint) =
            (u32_at(8), u32_at(12) as usize, u64_at(16) as usize, u64_at(24));
        if version != VERSION {
            return Err(bad(&vp, format!("format version {version}, this build reads {VERSION}")));
        }
        if dim != manifest.dim || count != manifest.count {
            return Err(bad(
                &vp,
                format!("holds {count} × D {dim}, the manifest says {} × D {}", manifest.count, manifest.dim),
            ));
        }
        if format!("{fingerprint:016x}") != manifest.model_fingerprint {
            return Err(bad(&vp, "its model fingerprint differs from the manifest's"));
        }
        let extra = if manifest.whitening.is_some() { 4 * dim * (dim + 1) } else { 0 };
        let want = count.checked_mul(4 * dim + 16).and_then(|b| b.checked_add(HEADER + extra));
        if want != Some(map.len()) {
            return Err(bad(
                &vp,
                format!(
                    "is {} bytes, {count} × D {dim}{} needs {} (truncated or padded)",
                    map.len(),
                    if extra > 0 { " and its whitening" } else { "" },
                    want.map_or("more than fits in memory".to_string(), |w| w.to_string())
                ),
            ));
        }
        if !(map.as_ptr() as usize + HEADER).is_multiple_of(std::mem::align_of::<f32>()) {
            return Err(bad(&vp, "the mapped vectors are not 4-byte aligned"));
        }
        let whitening = match manifest.whitening {
            None => None,
            Some(info) => {
                let o = HEADER + count * (4 * dim + 16);
                let f: Vec<f32> = map[o..o + extra]
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
                    .collect();
                if f.iter().any(|x| !x.is_finite()) {
                    return Err(bad(&vp, "its whitening holds a value that is not finite"));
                }
                let (mean, matrix) = f.split_at(dim);
                Some(Whitening { dim, mean: mean.to_vec(), matrix: matrix.to_vec(), info })
            }
        };
        let mut index = Self {
            manifest,
            dir: dir.to_path_buf(),
            map,
            dim,
            count,
            fingerprint,
            whitening,
            lattice: None,
            graph: None,
            ef_search: 0,
        };
        index.lattice = Lattice::of(&index.manifest.grid, count, |i| index.position(i));
        if let Some(info) = index.manifest.graph.filter(|_| with_graph) {
            let gp = graph_path(dir);
            info.params.check().map_err(|(f, v, r)| bad(&mp, format!("{f} = {v}: {r}")))?;
            let file = std::fs::File::open(&gp)
                .map_err(|e| bad(&gp, format!("the manifest names a graph, but it cannot be opened: {e}")))?;
            let check = super::hnsw::vectors_check(index.vectors(), dim);
            index.graph =
                Some(MappedGraph::open(&file, dim, count, check).map_err(|e| bad(&gp, e.to_string()))?);
            index.ef_search = info.params.ef_search;
        }
        Ok(index)
    }

    /// The whitening queries go through before the search (None: raw descriptors).
    pub fn whitening(&self) -> Option<&Whitening> {
        self.whitening.as_ref()
    }

    /// A query descriptor as the index stores its own: whitened when the index is.
    pub fn project(&self, query: &[f32]) -> Result<Vec<f32>, FixError> {
        self.check_query(query)?;
        match &self.whitening {
            None => Ok(query.to_vec()),
            Some(w) => {
                w.apply(query).ok_or_else(|| bad(&self.dir, "the query descriptor whitens to nothing"))
            }
        }
    }

    pub fn dim(&self) -> usize {
        self.dim
    }
    pub fn len(&self) -> usize {
        self.count
    }
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }
    pub fn fingerprint(&self) -> u64 {
        self.fingerprint
    }
    /// Size of the vectors file, bytes (what the search touches, positions and whitening included).
    pub fn file_bytes(&self) -> usize {
        self.map.len()
    }

    /// All stored descriptors (whitened when the index is), row-major `len() × dim()`.
    pub fn vectors(&self) -> &[f32] {
        let bytes = &self.map[HEADER..HEADER + 4 * self.dim * self.count];
        // SAFETY: alignment checked at open; any bit pattern is a valid f32; the length is
        // exactly count·dim floats (checked at open).
        unsafe { std::slice::from_raw_parts(bytes.as_ptr() as *const f32, self.dim * self.count) }
    }

    /// Entry `i`'s place.
    pub fn position(&self, i: usize) -> LatLon {
        let o = HEADER + 4 * self.dim * self.count + 16 * i;
        let f = |o: usize| f64::from_le_bytes(self.map[o..o + 8].try_into().expect("8 bytes"));
        LatLon::from_deg(f(o), f(o + 8))
    }

    /// The `k` entries most similar to the descriptor `query` (largest inner product after
    /// [`project`](Self::project)), best first: through the graph when the index has one
    /// (approximate), else exact.
    pub fn search(&self, query: &[f32], k: usize) -> Result<Vec<Hit>, FixError> {
        let q = self.project(query)?;
        self.search_stored(&q, k)
    }

    /// As [`search`](Self::search) for a query already in the stored space ([`project`](Self::project)ed).
    pub fn search_projected(&self, query: &[f32], k: usize) -> Result<Vec<Hit>, FixError> {
        self.check_query(query)?;
        self.search_stored(query, k)
    }

    /// As [`search_projected`](Self::search_projected), always by the exact scan.
    pub fn search_exact_projected(&self, query: &[f32], k: usize) -> Result<Vec<Hit>, FixError> {
        self.check_query(query)?;
        Ok(search_exact(self.vectors(), self.dim, query, k))
    }

    fn search_stored(&self, query: &[f32], k: usize) -> Result<Vec<Hit>, FixError> {
        match &self.graph {
            Some(g) => g
                .search(self.vectors(), self.dim, query, k, self.ef_search)
                .map_err(|e| bad(&graph_path(&self.dir), e.to_string())),
            None => Ok(search_exact(self.vectors(), self.dim, query, k)),
        }
    }

    /// Whether searches walk a graph.
    pub fn has_graph(&self) -> bool {
        self.graph.is_some()
    }

    /// Size of graph.bin, bytes (0 without a graph).
    pub fn graph_bytes(&self) -> usize {
        self.graph.as_ref().map_or(0, |g| g.file_bytes())
    }

    /// The candidate list of graph searches (the manifest's `ef_search` at open).
    pub fn set_ef_search(&mut self, ef: usize) -> Result<(), FixError> {
        if ef == 0 {
            return Err(FixError::BadConfig {
                field: "graph ef_search",
                value: "0".into(),
                reason: "must be at least 1",
            });
        }
        self.ef_search = ef;
        Ok(())
    }

    /// As [`search`](Self::search), among the entries whose place lies within `radius_m` of
    /// `centre` (the navigator's estimate and its uncertainty).
    pub fn search_near(
        &self,
        query: &[f32],
        k: usize,
        centre: LatLon,
        radius_m: f64,
    ) -> Result<Vec<Hit>, FixError> {
        let query = &self.project(query)?[..];
        let keep = self.within(centre, radius_m)?;
        match &self.lattice {
            // On a grid: only the nodes around the centre are looked at.
            Some(lat) => {
                let (v, d) = (self.vectors(), self.dim);
                let mut hits: Vec<Hit> = lat
                    .near(centre, radius_m)
                    .into_iter()
                    .filter(|&i| keep(i))
                    .map(|i| Hit { id: i, similarity: dot(&v[i * d..(i + 1) * d], query) })
                    .collect();
                hits.sort_by(|a, b| b.similarity.total_cmp(&a.similarity).then(a.id.cmp(&b.id)));
                hits.truncate(k);
                Ok(hits)
            }
            None => Ok(scan_where(self.vectors(), self.dim, query, k, keep)),
        }
    }

    /// Whether entry i lies within `radius_m` of `centre` (a search area), checked usable.
    fn within(&self, centre: LatLon, radius_m: f64) -> Result<impl Fn(usize) -> bool + '_, FixError> {
        if radius_m.is_nan() || radius_m < 0.0 || centre.lat.is_nan() || centre.lon.is_nan() {
            return Err(bad(
                &self.dir,
                format!("search radius {radius_m} m around {centre:?} is not usable"),
            ));
        }
        let lf = crate::geo::LocalFrame::new(crate::geo::Geodetic::new(centre.lat, centre.lon, 0.0));
        Ok(move |i: usize| lf.latlon_to_ned(self.position(i)).horizontal_norm() <= radius_m)
    }

    /// The `k` entries that best explain a multi-disc query, best first: several view discs of
    /// one camera frame (the centre disc and discs shifted along the frame,
    /// `nn::descriptor::north_up_view_shifted`), each at a known ground offset from the camera.
    /// Entry g (a camera place hypothesis) scores the mean over the discs of each disc's
    /// similarity at g + its offset, read off the grid by a Gaussian kernel of `kernel_m`
    /// (cut at 3σ; an offset of zero reads g itself); a disc whose point falls off the
    /// indexed ground does not count. `area` keeps only entries within (centre, radius m).
    /// Hit similarities are these mean scores. With one disc at offset zero this is
    /// [`search`](Self::search) (or [`search_near`](Self::search_near)). An index with a graph
    /// searched without an area scores only the places its discs' graph hits point to
    /// ([`DISC_CANDIDATES`]), with the same exact scores.
    pub fn search_discs(
        &self,
        discs: &[DiscQuery],
        kernel_m: f64,
        k: usize,
        area: Option<(LatLon, f64)>,
        separation_m: f64,
    ) -> Result<Vec<Hit>, FixError> {
        if discs.is_empty() {
            return Err(bad(&self.dir, "a multi-disc search needs at least one disc"));
        }
        if !(separation_m.is_finite() && separation_m >= 0.0) {
            return Err(bad(&self.dir, format!("hit separation {separation_m} m: must be finite and ≥ 0")));
        }
        if let [only] = discs
            && only.offset_ne == [0.0, 0.0]
            && separation_m == 0.0
        {
            return match area {
                Some((c, r)) => self.search_near(only.descriptor, k, c, r),
                None => self.search(only.descriptor, k),
            };
        }
        if !(kernel_m.is_finite() && kernel_m > 0.0) {
            return Err(bad(&self.dir, format!("multi-disc kernel {kernel_m} m: must be a finite σ > 0")));
        }
        if discs.iter().any(|d| !(d.offset_ne[0].is_finite() && d.offset_ne[1].is_finite())) {
            return Err(bad(&self.dir, "a disc's ground offset is not finite"));
        }
        let Some(lat) = &self.lattice else {
            return Err(bad(
                &self.dir,
                "its entries do not lie on its manifest's grid, so a multi-disc query cannot be interpolated: rebuild it with `pilotage index build`",
            ));
        };
        let vectors = self.vectors();
        let (n, dim) = (self.count, self.dim);
        let projected: Vec<Vec<f32>> =
            discs.iter().map(|d| self.project(d.descriptor)).collect::<Result<_, _>>()?;
        // Per disc, its offset in grid steps and one stencil of node offsets and weights: every
        // entry sits on a node, so the stencil serves them all.
        let stencils: Vec<Vec<(i64, i64, f64)>> = discs
            .iter()
            .map(|d| {
                let (fr, fc) = (d.offset_ne[0] / lat.spacing_m, d.offset_ne[1] / lat.spacing_m);
                if d.offset_ne == [0.0, 0.0] {
                    return vec![(0, 0, 1.0)];
                }
                let reach = (3.0 * kernel_m / lat.spacing_m).ceil() as i64 + 1;
                let (br, bc) = (fr.round() as i64, fc.round() as i64);
                let mut st = Vec::new();
                for dr in br - reach..=br + reach {
                    for dc in bc - reach..=bc + reach {
                        let dist = lat.spacing_m * (dr as f64 - fr).hypot(dc as f64 - fc);
                        if dist <= 3.0 * kernel_m {
                            st.push((dr, dc, (-0.5 * (dist / kernel_m).powi(2)).exp()));
                        }
                    }
                }
                st
            })
            .collect();
        // The places scored: those in the search area (found on the grid around its centre),
        // or, with a graph and no area, those that some disc's best graph hits point back to
        // (approximate), or every entry.
        let candidates: Option<Vec<usize>> = match (area, &self.graph) {
            (Some((centre, radius_m)), _) => {
                let keep = self.within(centre, radius_m)?;
                Some(lat.near(centre, radius_m).into_iter().filter(|&g| keep(g)).collect())
            }
            (None, Some(_)) => Some(self.disc_candidates(lat, discs, &projected, k)?),
            (None, None) => None,
        };
        // Every similarity at once when most places are scored (each entry serves the stencils
        // of several places), else each where a stencil needs it.
        let full: Vec<Vec<f32>> = match &candidates {
            Some(c) if 4 * c.len() < n => Vec::new(),
            _ => projected.iter().map(|q| vectors.chunks_exact(dim).map(|v| dot(v, q)).collect()).collect(),
        };
        let sim = |d: usize, e: usize| match full.get(d) {
            Some(all) => all[e],
            None => dot(&vectors[e * dim..(e + 1) * dim], &projected[d]),
        };
        let score = |g: usize| -> Option<f64> {
            let (r, c) = lat.node_of[g];
            let (mut sum, mut counted) = (0.0, 0u32);
            for (d, stencil) in stencils.iter().enumerate() {
                let (mut ws, mut s) = (0.0, 0.0);
                for &(dr, dc, w) in stencil {
                    if let Some(e) = lat.entry(r as i64 + dr, c as i64 + dc) {
                        ws += w;
                        s += w * sim(d, e) as f64;
                    }
                }
                if ws > 1e-9 {
                    sum += s / ws;
                    counted += 1;
                }
            }
            (counted > 0).then(|| sum / counted as f64)
        };
        let places: Box<dyn Iterator<Item = usize>> = match &candidates {
            Some(c) => Box::new(c.iter().copied()),
            None => Box::new(0..n),
        };
        let mut hits: Vec<Hit> =
            places.filter_map(|g| score(g).map(|s| Hit { id: g, similarity: s as f32 })).collect();
        let order = |a: &Hit, b: &Hit| b.similarity.total_cmp(&a.similarity).then(a.id.cmp(&b.id));
        if separation_m > 0.0 {
            // Greedy: best first, each hit at least `separation_m` from those taken.
            hits.sort_by(order);
            let min2 = (separation_m / lat.spacing_m).powi(2);
            let mut taken: Vec<Hit> = Vec::with_capacity(k);
            for h in hits {
                if taken.len() == k {
                    break;
                }
                let (r, c) = lat.node_of[h.id];
                let far = taken.iter().all(|t| {
                    let (tr, tc) = lat.node_of[t.id];
                    (r as f64 - tr as f64).powi(2) + (c as f64 - tc as f64).powi(2) >= min2
                });
                if far {
                    taken.push(h);
                }
            }
            return Ok(taken);
        }
        let k = k.min(hits.len());
        if k == 0 {
            return Ok(Vec::new());
        }
        hits.select_nth_unstable_by(k - 1, order);
        hits.truncate(k);
        hits.sort_by(order);
        Ok(hits)
    }

    /// The places a multi-disc search scores when it walks the graph: for each disc, its
    /// `DISC_CANDIDATES`·k best graph hits, each moved back by the disc's offset to the node
    /// the camera would stand on, with that node's eight neighbours.
    fn disc_candidates(
        &self,
        lat: &Lattice,
        discs: &[DiscQuery],
        projected: &[Vec<f32>],
        k: usize,
    ) -> Result<Vec<usize>, FixError> {
        let mut out = std::collections::BTreeSet::new();
        for (d, q) in discs.iter().zip(projected) {
            let (fr, fc) = (d.offset_ne[0] / lat.spacing_m, d.offset_ne[1] / lat.spacing_m);
            for h in self.search_stored(q, DISC_CANDIDATES * k.max(1))? {
                let (r, c) = lat.node_of[h.id];
                let (r0, c0) = ((r as f64 - fr).round() as i64, (c as f64 - fc).round() as i64);
                for dr in -1..=1 {
                    for dc in -1..=1 {
                        out.extend(lat.entry(r0 + dr, c0 + dc));
                    }
                }
            }
        }
        Ok(out.into_iter().collect())
    }

    fn check_query(&self, query: &[f32]) -> Result<(), FixError> {
        if query.len() != self.dim {
            return Err(bad(
                &self.dir,
                format!("a query of D {} cannot search an index of D {}", query.len(), self.dim),
            ));
        }
        if query.iter().any(|x| !x.is_finite()) {
            return Err(bad(&self.dir, "the query descriptor is not finite"));
        }
        Ok(())
    }
}

/// Writes `data` to `path` through a temporary name, then renames it.
fn write_file(path: PathBuf, data: &[u8]) -> Result<(), FixError> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, data).map_err(|e| bad(&tmp, e.to_string()))?;
    std::fs::rename(&tmp, &path).map_err(|e| bad(&path, e.to_string()))
}

/// Inner product of two equally long slices: AVX2 + FMA where the CPU has them (checked at
/// run time), otherwise 8 independent lanes that the compiler vectorises.
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports the features the function is compiled for.
            return unsafe { dot_avx2(a, b) };
        }
    }
    dot_portable(a, b)
}

/// The portable inner product (8 lanes).
pub fn dot_portable(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn dot_avx2(a: &[f32], b: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let n = a.len().min(b.len());
    let (mut acc0, mut acc1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
    let mut i = 0;
    // SAFETY (loads): i + 16 ≤ n, and then i + 8 ≤ n, keep every unaligned load in bounds.
    while i + 16 <= n {
        unsafe {
            acc0 =
                _mm256_fmadd_ps(_mm256_loadu_ps(a.as_ptr().add(i)), _mm256_loadu_ps(b.as_ptr().add(i)), acc0);
            acc1 = _mm256_fmadd_ps(
                _mm256_loadu_ps(a.as_ptr().add(i + 8)),
                _mm256_loadu_ps(b.as_ptr().add(i + 8)),
                acc1,
            );
        }
        i += 16;
    }
    if i + 8 <= n {
        unsafe {
            acc0 =
                _mm256_fmadd_ps(_mm256_loadu_ps(a.as_ptr().add(i)), _mm256_loadu_ps(b.as_ptr().add(i)), acc0);
        }
        i += 8;
    }
    let acc = _mm256_add_ps(acc0, acc1);
    let mut lanes = [0f32; 8];
    // SAFETY: `lanes` holds 8 floats.
    unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), acc) };
    let mut s: f32 = lanes.iter().sum();
    while i < n {
        s += a[i] * b[i];
        i += 1;
    }
    s
}

/// Exact top-k by inner product over row-major `vectors` of `dim`.
pub fn search_exact(vectors: &[f32], dim: usize, query: &[f32], k: usize) -> Vec<Hit> {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports the features the function is compiled for.
            return unsafe { search_avx2(vectors, dim, query, k) };
        }
    }
    scan(vectors, dim, query, k, dot_portable, |_| true)
}

/// Exact top-k by inner product among the rows `i` for which `keep(i)` holds.
pub fn scan_where(
    vectors: &[f32],
    dim: usize,
    query: &[f32],
    k: usize,
    keep: impl Fn(usize) -> bool,
) -> Vec<Hit> {
    scan(vectors, dim, query, k, dot, keep)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn search_avx2(vectors: &[f32], dim: usize, query: &[f32], k: usize) -> Vec<Hit> {
    // SAFETY: this function only runs where AVX2 and FMA were detected.
    scan(vectors, dim, query, k, |a, b| unsafe { dot_avx2(a, b) }, |_| true)
}

#[inline(always)]
fn scan(
    vectors: &[f32],
    dim: usize,
    query: &[f32],
    k: usize,
    dot: impl Fn(&[f32], &[f32]) -> f32,
    keep: impl Fn(usize) -> bool,
) -> Vec<Hit> {
    let n = vectors.len() / dim.max(1);
    let k = k.min(n);
    if k == 0 {
        return Vec::new();
    }
    // Keep the k best in a small sorted buffer: k is 5–10, n a few thousand.
    let mut best: Vec<Hit> = Vec::with_capacity(k + 1);
    for (id, v) in vectors.chunks_exact(dim).enumerate() {
        if !keep(id) {
            continue;
        }
        let s = dot(v, query);
        if best.len() == k && s <= best[k - 1].similarity {
            continue;
        }
        let at = best.partition_point(|h| h.similarity >= s);
        best.insert(at, Hit { id, similarity: s });
        best.truncate(k);
    }
    best
}
