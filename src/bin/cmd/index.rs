//! `pilotage index build`: the descriptor index of a reference map for retrieval fixes.

use std::path::PathBuf;

#[derive(clap::Subcommand)]
pub enum IndexCmd {
    /// Describe north-up reference views on a grid over the map and write the index folder.
    Build(BuildArgs),
    /// Time the index's searches on query descriptors (`eval fixes --dump-descriptors`): the
    /// exact scan and, when the index has a graph, the graph at each `--ef`: recall@k against
    /// an f64 ranking of the exact scan, latency per query on one thread, memory.
    Bench(BenchArgs),
    /// Build (or rebuild) the graph of an index (graph.bin), so that searches walk it instead
    /// of scanning every entry.
    Graph(GraphArgs),
    /// Grow an index to a benchmark database: its entries, then copies of them turned by a
    /// random signed permutation of the D axes (each copy a stand-in for another map of the
    /// same statistics, placed east of the last), up to `--to` entries.
    Grow(GrowArgs),
}

/// The graph settings of `index build` and `index graph`.
#[derive(clap::Args, Clone, Copy)]
pub struct GraphSettings {
    /// Links per node on the upper levels (level 0 keeps twice as many).
    #[arg(long = "graph-m", default_value_t = pilotage::fix::hnsw::DEFAULT_GRAPH.m)]
    graph_m: usize,
    /// Candidate list while inserting.
    #[arg(long = "graph-ef-construction", default_value_t = pilotage::fix::hnsw::DEFAULT_GRAPH.ef_construction)]
    graph_ef_construction: usize,
    /// Candidate list of a query, recorded in the manifest.
    #[arg(long = "graph-ef-search", default_value_t = pilotage::fix::hnsw::DEFAULT_GRAPH.ef_search)]
    graph_ef_search: usize,
    /// Seed of the levels.
    #[arg(long = "graph-seed", default_value_t = pilotage::fix::hnsw::DEFAULT_GRAPH.seed)]
    graph_seed: u64,
}

impl GraphSettings {
    fn params(self) -> pilotage::fix::hnsw::GraphParams {
        pilotage::fix::hnsw::GraphParams {
            m: self.graph_m,
            ef_construction: self.graph_ef_construction,
            ef_search: self.graph_ef_search,
            seed: self.graph_seed,
        }
    }
}

/// When `index build` adds a graph.
#[derive(clap::ValueEnum, Clone, Copy, PartialEq, Debug)]
pub enum GraphWhen {
    /// From `pilotage::fix::index::GRAPH_MIN_ENTRIES` entries on.
    Auto,
    Always,
    Never,
}

impl GraphWhen {
    /// The least entries an index gets a graph from.
    fn min_entries(self) -> usize {
        match self {
            GraphWhen::Auto => pilotage::fix::index::GRAPH_MIN_ENTRIES,
            GraphWhen::Always => 0,
            GraphWhen::Never => usize::MAX,
        }
    }
    fn adds(self, entries: usize) -> bool {
        entries >= self.min_entries()
    }
}

#[derive(clap::Args)]
pub struct GraphArgs {
    #[arg(long)]
    index: PathBuf,
    #[command(flatten)]
    graph: GraphSettings,
}

#[derive(clap::Args)]
pub struct GrowArgs {
    #[arg(long)]
    index: PathBuf,
    /// Entries of the grown index (at least the index's own).
    #[arg(long)]
    to: usize,
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Add a graph: from 20 000 entries on (auto), always, or never.
    #[arg(long, value_enum, default_value_t = GraphWhen::Auto)]
    graph: GraphWhen,
    #[command(flatten)]
    graph_settings: GraphSettings,
}

fn progress_bar(len: usize, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{what} [{{bar:30}}] {{pos}}/{{len}} ({{elapsed}}, eta {{eta}})"
        ))
        .expect("a valid template")
        .progress_chars("=> "),
    );
    bar
}

fn graph(a: GraphArgs) -> Result<(), Box<dyn std::error::Error>> {
    use pilotage::fix::index::DescriptorIndex;
    let n = DescriptorIndex::open_without_graph(&a.index)?.len();
    let bar = progress_bar(n, "linking");
    let params = a.graph.params();
    let s = DescriptorIndex::add_graph(&a.index, &params, |d| bar.set_position(d as u64))?;
    bar.finish_and_clear();
    let idx = DescriptorIndex::open(&a.index)?;
    println!(
        "wrote {}: a graph of {n} entries (m {}, ef_construction {}, ef_search {}), {:.2} MB, {s:.1} s",
        pilotage::fix::index::graph_path(&a.index).display(),
        params.m,
        params.ef_construction,
        params.ef_search,
        idx.graph_bytes() as f64 / 1e6
    );
    Ok(())
}

fn grow(a: GrowArgs) -> Result<(), Box<dyn std::error::Error>> {
    use pilotage::fix::index::DescriptorIndex;
    use rand::{SeedableRng, seq::SliceRandom};
    let t0 = std::time::Instant::now();
    let src = DescriptorIndex::open(&a.index)?;
    let (n, d) = (src.len(), src.dim());
    if a.to < n {
        return Err(format!("--to {}: the index already holds {n} entries", a.to).into());
    }
    if a.out == a.index {
        return Err("--out must not be the --index it grows".into());
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(a.seed);
    let v = src.vectors();
    // Each copy sits east of the last by the source's east-west extent and one step.
    let (mut west, mut east) = (f64::INFINITY, f64::NEG_INFINITY);
    for i in 0..n {
        let lon = src.position(i).lon_deg();
        (west, east) = (west.min(lon), east.max(lon));
    }
    let step = (east - west) * (1.0 + 1.0 / (n as f64).sqrt());
    let (mut vectors, mut positions) = (Vec::with_capacity(a.to), Vec::with_capacity(a.to));
    let mut copy = 0usize;
    while vectors.len() < a.to {
        let mut axes: Vec<usize> = (0..d).collect();
        let signs: Vec<f32> =
            (0..d).map(|_| if rand::Rng::random_bool(&mut rng, 0.5) { 1.0 } else { -1.0 }).collect();
        if copy > 0 {
            axes.shuffle(&mut rng);
        }
        for i in 0..n.min(a.to - vectors.len()) {
            let row = &v[i * d..(i + 1) * d];
            vectors.push(if copy == 0 {
                row.to_vec()
            } else {
                axes.iter().zip(&signs).map(|(&j, s)| s * row[j]).collect()
            });
            let p = src.position(i);
            positions.push(pilotage::geo::LatLon::from_deg(p.lat_deg(), p.lon_deg() + copy as f64 * step));
        }
        copy += 1;
    }
    let mut manifest = src.manifest.clone();
    manifest.count = vectors.len();
    manifest.reference_map =
        format!("{} grown to {} entries ({copy} copies)", manifest.reference_map, vectors.len());
    manifest.grid =
        serde_json::json!({"grown_from": a.index.display().to_string(), "copies": copy, "seed": a.seed});
    manifest.command = std::env::args().collect::<Vec<_>>().join(" ");
    manifest.build_seconds = t0.elapsed().as_secs_f64();
    manifest.graph = None;
    DescriptorIndex::write_stored(
        &a.out,
        &manifest,
        src.fingerprint(),
        &vectors,
        &positions,
        src.whitening(),
    )?;
    drop(vectors);
    if a.graph.adds(manifest.count) {
        let bar = progress_bar(manifest.count, "linking");
        DescriptorIndex::add_graph(&a.out, &a.graph_settings.params(), |d| bar.set_position(d as u64))?;
        bar.finish_and_clear();
    }
    let out = DescriptorIndex::open(&a.out)?;
    println!(
        "wrote {}: {} entries × D {d} ({copy} copies of {n}){}, {:.1} MB",
        a.out.display(),
        out.len(),
        if out.has_graph() { ", with a graph" } else { "" },
        (out.file_bytes() + out.graph_bytes()) as f64 / 1e6
    );
    Ok(())
}

#[derive(clap::Args)]
pub struct BenchArgs {
    #[arg(long)]
    index: PathBuf,
    /// Query descriptors: N × D little-endian f32.
    #[arg(long)]
    queries: PathBuf,
    #[arg(long, default_value_t = 5)]
    k: usize,
    /// Times each query is searched (the latency is the mean); the exact scan of an index
    /// larger than 4 096 entries repeats proportionally fewer times, at least once.
    #[arg(long, default_value_t = 200)]
    repeat: usize,
    /// Candidate lists at which the graph is timed (default: the manifest's ef_search).
    #[arg(long, value_delimiter = ',')]
    ef: Vec<usize>,
    /// The queries' records (`eval fixes --dump`, one JSON line per query, with its `truth`):
    /// adds R@k, the share of queries with a hit within 20 m of where the camera was.
    #[arg(long)]
    truth: Option<PathBuf>,
    /// The queries are already in the index's stored space (whitened as its vectors are).
    #[arg(long)]
    stored: bool,
    #[arg(long)]
    json: bool,
}

/// One way of searching an index, timed by `index bench`.
type Search<'a> = dyn Fn(&[f32]) -> Result<Vec<pilotage::fix::index::Hit>, pilotage::fix::FixError> + 'a;

fn bench(a: BenchArgs) -> Result<(), Box<dyn std::error::Error>> {
    use pilotage::fix::index::DescriptorIndex;
    let t = std::time::Instant::now();
    let mut idx = DescriptorIndex::open(&a.index)?;
    let open_ms = t.elapsed().as_secs_f64() * 1e3;
    let bytes = std::fs::read(&a.queries).map_err(|e| format!("{}: {e}", a.queries.display()))?;
    let d = idx.dim();
    if bytes.is_empty() || bytes.len() % (4 * d) != 0 {
        return Err(format!(
            "{}: {} bytes is not a whole number of D {d} f32 descriptors",
            a.queries.display(),
            bytes.len()
        )
        .into());
    }
    if a.k == 0 || a.repeat == 0 {
        return Err("--k and --repeat must be at least 1".into());
    }
    let q: Vec<f32> =
        bytes.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))).collect();
    // The queries in the stored space: whitened as the search whitens them.
    let pq: Vec<Vec<f32>> = if a.stored {
        q.chunks_exact(d).map(|x| x.to_vec()).collect()
    } else {
        q.chunks_exact(d).map(|x| idx.project(x)).collect::<Result<_, _>>()?
    };
    let n = pq.len();
    let k = a.k.min(idx.len());
    let places: Option<Vec<pilotage::geo::LatLon>> = match &a.truth {
        None => None,
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
            let mut out = Vec::new();
            for (i, line) in text.lines().enumerate() {
                let v: serde_json::Value =
                    serde_json::from_str(line).map_err(|e| format!("{} line {}: {e}", p.display(), i + 1))?;
                match v["truth"]
                    .as_array()
                    .map(|t| (t.first().and_then(|x| x.as_f64()), t.get(1).and_then(|x| x.as_f64())))
                {
                    Some((Some(lat), Some(lon))) => out.push(pilotage::geo::LatLon::from_deg(lat, lon)),
                    _ => {
                        return Err(
                            format!("{} line {}: no \"truth\": [lat, lon]", p.display(), i + 1).into()
                        );
                    }
                }
            }
            if out.len() != n {
                return Err(format!("{}: {} records for {n} queries", p.display(), out.len()).into());
            }
            Some(out)
        }
    };
    // Places of the hits, read through a second map of the same files.
    let view = DescriptorIndex::open_without_graph(&a.index)?;
    // The truth: the exact scan's best k + 16, ranked again in f64.
    let v = idx.vectors();
    let truth: Vec<std::collections::HashSet<usize>> = pq
        .iter()
        .map(|p| {
            let mut c: Vec<(f64, usize)> = idx
                .search_exact_projected(p, k + 16)?
                .iter()
                .map(|h| {
                    (
                        v[h.id * d..(h.id + 1) * d].iter().zip(p).map(|(x, y)| *x as f64 * *y as f64).sum(),
                        h.id,
                    )
                })
                .collect();
            c.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));
            Ok(c.iter().take(k).map(|e| e.1).collect())
        })
        .collect::<Result<_, pilotage::fix::FixError>>()?;
    let entries = idx.len();
    let measure = |name: String,
                   search: &Search,
                   repeat: usize,
                   mb: f64|
     -> Result<serde_json::Value, Box<dyn std::error::Error>> {
        let (mut found, mut placed) = (0usize, 0usize);
        for (i, (p, t)) in pq.iter().zip(&truth).enumerate() {
            let hits = search(p)?;
            found += hits.iter().filter(|h| t.contains(&h.id)).count();
            if let Some(pl) = &places {
                placed += hits
                    .iter()
                    .any(|h| pilotage::geo::sphere::haversine_distance(view.position(h.id), pl[i]) <= 20.0)
                    as usize;
            }
        }
        let mut times = Vec::with_capacity(n);
        let mut sink = 0usize;
        for p in &pq {
            let t = std::time::Instant::now();
            for _ in 0..repeat {
                sink = sink.wrapping_add(search(std::hint::black_box(p))?.first().map_or(0, |h| h.id));
            }
            times.push(t.elapsed().as_secs_f64() / repeat as f64 * 1e6);
        }
        std::hint::black_box(sink);
        times.sort_by(f64::total_cmp);
        let at = |f: f64| times[((n - 1) as f64 * f).round() as usize];
        Ok(serde_json::json!({"index": name, "entries": entries, "dim": d, "queries": n, "k": k,
            "recall_at_k": found as f64 / (n * k) as f64, "mean_us": times.iter().sum::<f64>() / n as f64,
            "p50_us": at(0.5), "p95_us": at(0.95), "memory_mb": mb, "repeat": repeat,
            "place_r_at_k": places.as_ref().map(|_| placed as f64 / n as f64)}))
    };
    let vectors_mb = idx.file_bytes() as f64 / 1e6;
    let exact_repeat = (a.repeat * 4096 / idx.len().max(1)).clamp(1, a.repeat);
    let mut rows = vec![measure(
        "pilotage exact (AVX2/FMA, mmap)".into(),
        &|p| idx.search_exact_projected(p, k),
        exact_repeat,
        vectors_mb,
    )?];
    if let Some(info) = idx.manifest.graph {
        let efs = if a.ef.is_empty() { vec![info.params.ef_search] } else { a.ef.clone() };
        let mb = vectors_mb + idx.graph_bytes() as f64 / 1e6;
        for ef in efs {
            idx.set_ef_search(ef)?;
            let idx = &idx;
            let mut row = measure(
                format!("pilotage HNSW m {}, ef {ef}", info.params.m),
                &|p| idx.search_projected(p, k),
                a.repeat,
                mb,
            )?;
            row["build_s"] = info.build_seconds.into();
            rows.push(row);
        }
    }
    if a.json {
        for r in &rows {
            println!("{r}");
        }
        return Ok(());
    }
    println!(
        "{} entries × D {d}, {n} queries, opened (mapped) in {open_ms:.1} ms; recall@{k} against the exact ranking, one thread",
        idx.len()
    );
    println!(
        "{:40} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "index",
        format!("recall@{k}"),
        format!("R@{k}"),
        "mean µs",
        "p50 µs",
        "p95 µs",
        "MB"
    );
    for r in &rows {
        println!(
            "{:40} {:9.4} {:9.4} {:9.1} {:9.1} {:9.1} {:9.1}",
            r["index"].as_str().unwrap_or_default(),
            r["recall_at_k"].as_f64().unwrap_or(f64::NAN),
            r["place_r_at_k"].as_f64().unwrap_or(f64::NAN),
            r["mean_us"].as_f64().unwrap_or(f64::NAN),
            r["p50_us"].as_f64().unwrap_or(f64::NAN),
            r["p95_us"].as_f64().unwrap_or(f64::NAN),
            r["memory_mb"].as_f64().unwrap_or(f64::NAN),
        );
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct BuildArgs {
    /// The reference map (default: $PILOTAGE_DATA/tiles/wv2, the WorldView-2 date).
    #[arg(long)]
    map: Option<PathBuf>,
    /// The descriptor model (default: fixtures/models/retrieval.safetensors).
    #[arg(long)]
    model: Option<PathBuf>,
    /// The index folder to write (index.json + vectors.bin).
    #[arg(long)]
    out: PathBuf,
    /// Grid spacing, m (default 15, the USVLoc paper's).
    #[arg(long, default_value_t = 15.0)]
    spacing: f64,
    /// Shrinkage of the whitening fitted on the reference views (docs/retrieval.md).
    #[arg(long, default_value_t = pilotage::fix::index::DEFAULT_SHRINKAGE)]
    whitening_shrinkage: f64,
    /// Store the raw descriptors (no whitening).
    #[arg(long)]
    no_whitening: bool,
    #[command(flatten)]
    threads: crate::threads::Threads,
    /// Average each node's descriptor with those of four views this many metres north, south,
    /// east and west of it (0: the node's view alone; docs/retrieval.md).
    #[arg(long, default_value_t = pilotage::fix::retrieval::DEFAULT_REFERENCE_OFFSET_M)]
    reference_offset: f64,
    /// Store the views' descriptors alone, without their mirror images' (docs/retrieval.md).
    #[arg(long)]
    no_mirror: bool,
    /// Add a graph for searches: from 20 000 entries on (auto), always, or never.
    #[arg(long, value_enum, default_value_t = GraphWhen::Auto)]
    graph: GraphWhen,
    #[command(flatten)]
    graph_settings: GraphSettings,
}

pub fn default_model() -> Result<PathBuf, String> {
    crate::assets::model("retrieval.safetensors")
}

/// The retrieval fix source of `pilotage fly --fixes retrieval`: `model` (default: the shipped
/// one) with the index in `index` or, when none is named, the one kept for this map and model
/// in `$PILOTAGE_DATA/index/<map>-<model fingerprint>-v<index format>-o<reference offset>-m` (-m: mirrored), built there the first
/// time with the default options.
pub fn retrieval_source<'a>(
    map: &'a dyn pilotage::map::MapSource,
    map_path: &std::path::Path,
    model: Option<&std::path::Path>,
    index: Option<&std::path::Path>,
    quiet: bool,
) -> Result<pilotage::fix::retrieval::Retrieval<'a>, Box<dyn std::error::Error>> {
    let model = match model {
        Some(m) => PathBuf::from(m),
        None => default_model()?,
    };
    let (net, _) = pilotage::nn::DescriptorNet::load(&model, tch::Device::Cpu)
        .map_err(|e| format!("--retrieval-model {}: {e}", model.display()))?;
    let dir = match index {
        Some(d) => d.to_path_buf(),
        None => {
            let stem = map_path.file_name().map_or("map".into(), |s| s.to_string_lossy().into_owned());
            let d = pilotage::data_dir().join("index").join(format!(
                "{stem}-{:016x}-v{}-o{}{}",
                net.fingerprint,
                pilotage::fix::index::VERSION,
                pilotage::fix::retrieval::DEFAULT_REFERENCE_OFFSET_M,
                if pilotage::fix::retrieval::IndexOptions::default().mirrored { "-m" } else { "" }
            ));
            if !pilotage::fix::index::manifest_path(&d).is_file() {
                if !quiet {
                    eprintln!("building the retrieval index of {} in {} (once)", map.name(), d.display());
                }
                let command =
                    format!("pilotage fly (index of {} for {})", map_path.display(), model.display());
                // Built beside and renamed into place: two flights starting at once, or one
                // stopped halfway, never leave a half-written index there.
                let tmp = d.with_extension(format!("partial-{}", std::process::id()));
                pilotage::fix::retrieval::build_index(
                    &net,
                    &model,
                    map,
                    Default::default(),
                    &tmp,
                    &command,
                    &mut |_, _| {},
                )?;
                if std::fs::rename(&tmp, &d).is_err() {
                    // Another flight finished first: use its index.
                    std::fs::remove_dir_all(&tmp).ok();
                }
            }
            d
        }
    };
    let idx = pilotage::fix::index::DescriptorIndex::open(&dir)?;
    Ok(pilotage::fix::retrieval::Retrieval::new(net, idx, map, Default::default())?)
}

pub fn run(cmd: IndexCmd) -> Result<(), Box<dyn std::error::Error>> {
    let a = match cmd {
        IndexCmd::Build(a) => a,
        IndexCmd::Bench(b) => return bench(b),
        IndexCmd::Graph(g) => return graph(g),
        IndexCmd::Grow(g) => return grow(g),
    };
    a.threads.apply();
    let model = match a.model {
        Some(m) => m,
        None => default_model()?,
    };
    let (net, _) = pilotage::nn::DescriptorNet::load(&model, tch::Device::Cpu)?;
    let map = pilotage::map::open(&a.map.unwrap_or_else(|| pilotage::data_dir().join("tiles/wv2")))?;
    let bar = indicatif::ProgressBar::new(0);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "describing [{bar:30}] {pos}/{len} grid places ({elapsed}, eta {eta})",
        )
        .expect("a valid template")
        .progress_chars("=> "),
    );
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let t0 = std::time::Instant::now();
    let idx = pilotage::fix::retrieval::build_index(
        &net,
        &model,
        map.as_ref(),
        pilotage::fix::retrieval::IndexOptions {
            spacing_m: a.spacing,
            whitening: (!a.no_whitening).then_some(a.whitening_shrinkage),
            reference_offset_m: a.reference_offset,
            mirrored: !a.no_mirror,
            graph: a.graph_settings.params(),
            graph_min_entries: a.graph.min_entries(),
        },
        &a.out,
        &command,
        &mut |d, t| {
            bar.set_length(t as u64);
            bar.set_position(d as u64);
        },
    )?;
    bar.finish_and_clear();
    println!(
        "wrote {}: {} reference views of {} every {} m{}, D {}{}{}, {:.2} MB, {:.1} s",
        a.out.display(),
        idx.len(),
        map.name(),
        a.spacing,
        if a.reference_offset > 0.0 {
            format!(" (each the mean of 5 views {} m apart)", a.reference_offset)
        } else {
            String::new()
        },
        if idx.manifest.mirrored {
            format!("{} (each view's {} and its mirror image's)", idx.dim(), idx.dim() / 2)
        } else {
            idx.dim().to_string()
        },
        idx.whitening().map_or(", raw descriptors".to_string(), |w| format!(
            ", whitened (shrinkage {})",
            w.info.shrinkage
        )),
        if idx.has_graph() { ", with a graph" } else { "" },
        (idx.file_bytes() + idx.graph_bytes()) as f64 / 1e6,
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
