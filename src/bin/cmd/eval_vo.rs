//! `pilotage eval vo`: FeatureOdometry, Siamese and Hybrid side by side on held-out pairs.

use pilotage::eval::vo;
use pilotage::nn::PairConfig;
use pilotage::vo::hybrid::HybridOdometry;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct EvalVoArgs {
    /// Tiles the pairs are rendered from (default: the WorldView-3 camera date); pairs come
    /// from its held-out eastern 25%.
    #[arg(long)]
    map: Option<PathBuf>,
    /// The Siamese model (default: the shipped fixtures/models/siamese.safetensors).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Pairs per set.
    #[arg(long, default_value_t = 200)]
    pairs: usize,
    #[arg(long, default_value_t = 7)]
    seed: u64,
    /// Only these sets (comma-separated: clean, mixed, blur, haze, low-texture, large).
    #[arg(long)]
    sets: Option<String>,
    #[command(flatten)]
    threads: crate::threads::Threads,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    json: bool,
}

pub fn default_model() -> Result<PathBuf, String> {
    crate::assets::model("siamese.safetensors")
}

pub fn run(a: EvalVoArgs) -> Result<(), Box<dyn std::error::Error>> {
    if a.pairs == 0 {
        return Err("--pairs 0: need at least one pair per set".into());
    }
    a.threads.apply();
    let map_path = a.map.unwrap_or_else(|| pilotage::data_dir().join("tiles/wv3"));
    let map = pilotage::map::open(&map_path)?;
    let model = match a.model {
        Some(m) => m,
        None => default_model()?,
    };
    let base = PairConfig::default();
    let hybrid = HybridOdometry::load(&model, base.camera()?)?;
    let mut sets = vo::standard_sets();
    if let Some(only) = &a.sets {
        let want: Vec<&str> = only.split(',').map(str::trim).collect();
        if let Some(bad) = want.iter().find(|w| !sets.iter().any(|s| s.name == **w)) {
            return Err(
                format!("--sets: no set {bad:?} (clean, mixed, blur, haze, low-texture, large)").into()
            );
        }
        sets.retain(|s| want.contains(&s.name));
    }
    let pb = indicatif::ProgressBar::new(sets.len() as u64);
    let mut reports = Vec::new();
    for s in &sets {
        pb.set_message(s.name);
        let pairs = vo::set_pairs(map.as_ref(), base, s, a.pairs, a.seed)?;
        reports.push(vo::evaluate_set(&hybrid, s, &pairs)?);
        pb.inc(1);
    }
    pb.finish_and_clear();
    if a.json {
        let v = serde_json::json!({
            "map": map.name(),
            "model": model.display().to_string(),
            "pairs_per_set": a.pairs,
            "seed": a.seed,
            "libtorch_threads": a.threads.threads,
            "sets": reports,
        });
        println!("{}", serde_json::to_string(&v)?);
    } else {
        println!(
            "pilotage eval vo: {} pairs per set from the held-out east of {} (model {})",
            a.pairs,
            map.name(),
            model.display()
        );
        print!("{}", vo::table(&reports));
    }
    Ok(())
}
