//! `pilotage eval fixes`: retrieval fixes of held-out camera views (one date) on the reference
//! map (the other date), with no prior.

use pilotage::eval::fixes::{self, FixEvalConfig};
use pilotage::fix::index::DescriptorIndex;
use pilotage::fix::retrieval::{Retrieval, RetrievalConfig};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct EvalFixesArgs {
    /// The reference map the index was built on (default: $PILOTAGE_DATA/tiles/wv2).
    #[arg(long)]
    map: Option<PathBuf>,
    /// The map the camera sees (default: $PILOTAGE_DATA/tiles/wv3, another date).
    #[arg(long)]
    camera_map: Option<PathBuf>,
    /// The index folder (`pilotage index build`).
    #[arg(long)]
    index: PathBuf,
    /// The descriptor model (default: the one the index names).
    #[arg(long)]
    model: Option<PathBuf>,
    #[arg(long, default_value_t = 200)]
    queries: usize,
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Candidates verified per query.
    #[arg(long)]
    top_k: Option<usize>,
    /// Verify down to this rank when none of the top-k scores `extend_below_score` (default
    /// 20; the --top-k value or less turns it off).
    #[arg(long)]
    extend_top_k: Option<usize>,
    /// Describe the centre view disc only (no side discs).
    #[arg(long)]
    no_side_discs: bool,
    /// Take the vignetting out of each query frame first (`RetrievalConfig::flat_field`,
    /// default true).
    #[arg(long)]
    flat_field: Option<bool>,
    /// Least distance between two candidates, m (default 20; 0 keeps every entry in score
    /// order).
    #[arg(long)]
    candidate_separation: Option<f64>,
    /// Fit the covariance model on these queries and print it.
    #[arg(long)]
    calibrate: bool,
    /// Draw the queries from the training region instead of the held-out east (the figures
    /// then describe places the network was trained on).
    #[arg(long)]
    training_region: bool,
    #[command(flatten)]
    threads: crate::threads::Threads,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
    /// Write every query's record (JSON lines) to this file.
    #[arg(long)]
    dump: Option<PathBuf>,
    /// Write the query descriptors (queries × D little-endian f32) to this file, for
    /// `pilotage index bench` and scripts/knn_compare.py.
    #[arg(long)]
    dump_descriptors: Option<PathBuf>,
}

pub fn run(a: EvalFixesArgs) -> Result<(), Box<dyn std::error::Error>> {
    if a.queries == 0 {
        return Err("--queries 0: need at least one query".into());
    }
    a.threads.apply();
    let data = pilotage::data_dir();
    let reference = pilotage::map::open(&a.map.unwrap_or_else(|| data.join("tiles/wv2")))?;
    let camera = pilotage::map::open(&a.camera_map.unwrap_or_else(|| data.join("tiles/wv3")))?;
    let index = DescriptorIndex::open(&a.index)?;
    let model = a.model.unwrap_or_else(|| PathBuf::from(&index.manifest.model));
    let (net, card) = pilotage::nn::DescriptorNet::load(&model, tch::Device::Cpu)?;
    let mut cfg = RetrievalConfig::default();
    if let Some(k) = a.extend_top_k {
        cfg.extend_top_k = k;
    }
    if let Some(b) = a.flat_field {
        cfg.flat_field = b;
    }
    if let Some(k) = a.top_k {
        cfg.top_k = k;
    }
    cfg.side_discs = !a.no_side_discs;
    if let Some(m) = a.candidate_separation {
        cfg.candidate_separation_m = m;
    }
    let held_out = card.training.pointer("/config/held_out").and_then(|v| v.as_f64()).unwrap_or(0.35);
    let ecfg = FixEvalConfig {
        queries: a.queries,
        seed: a.seed,
        held_out,
        training_region: a.training_region,
        ..FixEvalConfig::default()
    };
    let (entries, bytes) = (index.len(), index.file_bytes());
    let r = Retrieval::new(net, index, reference.as_ref(), cfg)?;
    let views = fixes::queries(camera.as_ref(), reference.as_ref(), &ecfg)?;
    let bar = indicatif::ProgressBar::new(views.len() as u64);
    let mut records = Vec::with_capacity(views.len());
    let mut descriptors: Vec<u8> = Vec::new();
    for v in &views {
        records.push(fixes::run_query(&r, v)?.0);
        if a.dump_descriptors.is_some() {
            for x in r.describe(&v.frame, v.width, v.height, v.mpp_measured, v.heading_measured)? {
                descriptors.extend_from_slice(&x.to_le_bytes());
            }
        }
        bar.inc(1);
    }
    if let Some(p) = &a.dump_descriptors {
        std::fs::write(p, &descriptors).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    bar.finish_and_clear();
    if let Some(p) = &a.dump {
        let text: String =
            records.iter().map(|r| serde_json::to_string(r).expect("a record serialises") + "\n").collect();
        std::fs::write(p, text).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    let rep = fixes::report(&records, entries, bytes);
    let cal = a.calibrate.then(|| fixes::calibrate_covariance(&records)).flatten();
    if a.json {
        let mut v = serde_json::to_value(&rep)?;
        if let Some((m, nis)) = cal {
            v["calibrated"] = serde_json::json!({"floor_north_m": m.floor_north_m, "floor_east_m": m.floor_east_m, "distinct": m.distinct, "mean_nis": nis});
        }
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    let region = if a.training_region { "training region" } else { "held-out east" };
    println!(
        "retrieval fixes: {} queries of {} ({region}) on {}, index {} ({} views, {:.2} MB), top {}",
        rep.queries,
        camera.name(),
        reference.name(),
        a.index.display(),
        rep.index_entries,
        rep.index_mb,
        r.config.top_k
    );
    println!(
        "recall at rel ≥ 0        R@1 {:.1}%  R@5 {:.1}%   (USVLoc paper: 21% / 46%, real camera against rendered horizons)",
        100.0 * rep.r_at_1,
        100.0 * rep.r_at_5
    );
    println!(
        "  re-ranked by NCC        R@1 {:.1}%  R@5 {:.1}%   (the top {} verified{}, best score first)",
        100.0 * rep.r_at_1_verified,
        100.0 * rep.r_at_5_verified,
        r.config.top_k,
        if r.config.extend_top_k > r.config.top_k {
            format!(", the top {} when none scores {:.2}", r.config.extend_top_k, r.config.extend_below_score)
        } else {
            String::new()
        }
    );
    println!(
        "accepted fixes           {:.1}%: median {:.2} m, p90 {:.2} m, p95 {:.2} m, max {:.1} m",
        100.0 * rep.accepted,
        rep.median_m,
        rep.p90_m,
        rep.p95_m,
        rep.max_m
    );
    println!(
        "rejected                 {:.1}% (ambiguous {:.1}%, indistinct {:.1}%, weak {:.1}%, no candidate {:.1}%)",
        100.0 * rep.rejected,
        100.0 * rep.rejected_ambiguous,
        100.0 * rep.rejected_indistinct,
        100.0 * rep.rejected_weak,
        100.0 * rep.rejected_no_candidate
    );
    println!(
        "wrong (> 20 m) accepted  {:.1}%; rescued by verification (top-1 wrong, fix right) {:.1}%",
        100.0 * rep.wrong_accepted,
        100.0 * rep.rescued_by_verification
    );
    println!(
        "covariance               mean NIS {:.2} (fixes ≤ 20 m; 2 if honest), {:.2} over all accepted",
        rep.mean_nis, rep.mean_nis_all
    );
    println!(
        "heading                  compass median {:.2}°, refined median {:.2}°",
        rep.median_compass_deg, rep.median_heading_deg
    );
    println!(
        "latency (one thread)     network {:.1} ms + search {:.3} ms + verification {:.1} ms = {:.1} ms (p95 {:.1} ms)",
        rep.network_ms, rep.search_ms, rep.verify_ms, rep.total_ms, rep.total_p95_ms
    );
    if let Some((m, nis)) = cal {
        println!(
            "calibrated covariance    floor_north_m = {:.3}, floor_east_m = {:.3}, distinct = {:.4} (mean NIS {:.2} on these queries)",
            m.floor_north_m, m.floor_east_m, m.distinct, nis
        );
    }
    Ok(())
}
