//! `pilotage index build`: the descriptor index of a reference map for retrieval fixes.

use std::path::PathBuf;

#[derive(clap::Subcommand)]
pub enum IndexCmd {
    /// Describe north-up reference views on a grid over the map and write the index folder.
    Build(BuildArgs),
    /// Time the index's exact search on query descriptors (`eval fixes --dump-descriptors`):
    /// recall@k against an f64 brute force, latency per query on one thread, memory.
    Bench(BenchArgs),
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
    /// Times each query is searched (the latency is the mean).
    #[arg(long, default_value_t = 200)]
    repeat: usize,
    #[arg(long)]
    json: bool,
}

fn bench(a: BenchArgs) -> Result<(), Box<dyn std::error::Error>> {
    use pilotage::fix::index::DescriptorIndex;
    let idx = DescriptorIndex::open(&a.index)?;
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
    let q: Vec<f32> =
        bytes.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))).collect();
    let n = q.len() / d;
    let v = idx.vectors();
    let mut hits_ok = 0usize;
    for qi in q.chunks_exact(d) {
        // The truth in the stored space: the query whitened as the search whitens it.
        let pq = idx.project(qi)?;
        let mut exact: Vec<(f64, usize)> = v
            .chunks_exact(d)
            .enumerate()
            .map(|(i, r)| (r.iter().zip(&pq).map(|(x, y)| *x as f64 * *y as f64).sum::<f64>(), i))
            .collect();
        exact.sort_by(|x, y| y.0.total_cmp(&x.0));
        let truth: std::collections::HashSet<usize> = exact.iter().take(a.k).map(|e| e.1).collect();
        hits_ok += idx.search(qi, a.k)?.iter().filter(|h| truth.contains(&h.id)).count();
    }
    let recall = hits_ok as f64 / (n * a.k.min(idx.len())) as f64;
    let mut times = Vec::with_capacity(n);
    let mut sink = 0usize;
    for qi in q.chunks_exact(d) {
        let t = std::time::Instant::now();
        for _ in 0..a.repeat {
            sink = sink.wrapping_add(idx.search(std::hint::black_box(qi), a.k)?[0].id);
        }
        times.push(t.elapsed().as_secs_f64() / a.repeat as f64 * 1e6);
    }
    std::hint::black_box(sink);
    times.sort_by(f64::total_cmp);
    let mean = times.iter().sum::<f64>() / n as f64;
    let p = |f: f64| times[((n - 1) as f64 * f).round() as usize];
    let mb = idx.file_bytes() as f64 / 1e6;
    if a.json {
        println!(
            "{}",
            serde_json::json!({"index": "pilotage exact", "entries": idx.len(), "dim": d, "queries": n, "k": a.k,
                "recall_at_k": recall, "mean_us": mean, "p50_us": p(0.5), "p95_us": p(0.95), "memory_mb": mb})
        );
    } else {
        println!(
            "pilotage exact search: {} entries × D {d}, {n} queries, recall@{} {:.3}, {:.1} µs mean ({:.1} p50, {:.1} p95) per query on one thread, {:.2} MB mapped",
            idx.len(),
            a.k,
            recall,
            mean,
            p(0.5),
            p(0.95),
            mb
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
        "wrote {}: {} reference views of {} every {} m{}, D {}{}, {:.2} MB, {:.1} s",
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
        idx.file_bytes() as f64 / 1e6,
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
