//! `pilotage eval ncc`: the NCC fixes' error, coverage and sharing on a flight of their own.

use pilotage::eval::ncc::{self, NccEvalConfig};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct EvalNccArgs {
    /// The reference map the fixes search (default: $PILOTAGE_DATA/tiles/wv2).
    #[arg(long)]
    map: Option<PathBuf>,
    /// The map the camera sees (default: $PILOTAGE_DATA/tiles/wv3, another date).
    #[arg(long)]
    camera_map: Option<PathBuf>,
    /// A `fly --config` file: its [nav] fix settings, [nav.ncc], [trajectory] and
    /// [photometric] camera are the ones evaluated (default: fly's defaults).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Legs of the random walk, each --leg-m long.
    #[arg(long, default_value_t = NccEvalConfig::default().legs)]
    legs: usize,
    #[arg(long, default_value_t = NccEvalConfig::default().leg_m)]
    leg_m: f64,
    /// A fix on every N-th frame.
    #[arg(long, default_value_t = NccEvalConfig::default().every)]
    every: usize,
    #[arg(long, default_value_t = NccEvalConfig::default().seed)]
    seed: u64,
    /// Write every fix (time, place, error, score, peak ratio, accepted) to this CSV.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Print one JSON object instead of the tables.
    #[arg(long)]
    json: bool,
}

pub fn run(a: EvalNccArgs) -> Result<(), Box<dyn std::error::Error>> {
    use pilotage::camera::{Camera, Intrinsics};
    let data = pilotage::data_dir();
    let reference = pilotage::map::open(&a.map.unwrap_or_else(|| data.join("tiles/wv2")))?;
    let camera_map = pilotage::map::open(&a.camera_map.unwrap_or_else(|| data.join("tiles/wv3")))?;
    let fly = crate::fly::load_fly_config(a.config.as_deref())?;
    let camera = Camera::nadir(Intrinsics::from_hfov(320, 240, 60f64.to_radians())?);
    let cfg =
        NccEvalConfig { legs: a.legs, leg_m: a.leg_m, every: a.every, seed: a.seed, ..Default::default() };
    let r = ncc::evaluate(
        camera_map.as_ref(),
        reference.as_ref(),
        camera,
        fly.photometric,
        &fly.trajectory,
        fly.nav.ncc_fix(),
        &cfg,
    )?;
    if let Some(p) = &a.csv {
        let mut s = String::from("t,north_m,east_m,error_n_m,error_e_m,score,peak_ratio,accepted\n");
        for f in &r.fixes {
            s += &format!(
                "{:.2},{:.2},{:.2},{:.3},{:.3},{:.4},{:.4},{}\n",
                f.t, f.at_ne.0, f.at_ne.1, f.error_ne.0, f.error_ne.1, f.score, f.peak_ratio, f.accepted
            );
        }
        std::fs::write(p, s).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(());
    }
    println!("camera: {}", r.camera);
    println!(
        "random walk of {:.1} km (seed {}), a fix on every {}th frame: {} requested, {} accepted, {} weak, {} ambiguous, {} without a match",
        r.route_m / 1e3,
        r.config.seed,
        r.config.every,
        r.requests,
        r.accepted,
        r.weak,
        r.ambiguous,
        r.no_match
    );
    if let Some(e) = r.error {
        println!(
            "accepted fixes' error: mean {:.2} m, median {:.2}, p95 {:.2}, max {:.2}; mean offset north {:+.2} m, east {:+.2} m",
            e.mean, e.median, e.p95, e.max, r.mean_error_ne.0, r.mean_error_ne.1
        );
    }
    println!(
        "under the fix's σ {:.1} m: z68 {:.2} (1 when calibrated), inside 1σ/2σ/3σ {:.1} / {:.1} / {:.1}% (39.3 / 86.5 / 98.9)",
        r.sigma_m,
        r.z68,
        100.0 * r.coverage[0],
        100.0 * r.coverage[1],
        100.0 * r.coverage[2]
    );
    println!();
    println!("| peak ratio | fixes | median | p95 | per-axis 68% |");
    println!("|---|---|---|---|---|");
    for b in &r.by_ratio {
        println!(
            "| {:.1}–{:.1} | {} | {:.2} m | {:.2} m | {:.2} m |",
            b.from, b.to, b.fixes, b.median_m, b.p95_m, b.axis_q68_m
        );
    }
    let c = &r.correlation;
    println!();
    println!(
        "the errors shared by separation ({} fixes inside the filter's gate, per-axis second moment {:.2} m²)",
        c.fixes, c.variance_m2
    );
    correlation_table(c);
    match (&c.fit, r.share_of_sigma) {
        (Some(f), Some(share)) => println!(
            "fit C(d) = {:.2} m² · exp(−d / {:.0} m) over {} bins (rms residual {:.2} m²): [nav] fix_bias_share = {:.2} (of σ² = {:.1} m²), [nav.filter] fix_bias_std = {:.2}, fix_bias_length = {:.0}",
            f.shared_m2,
            f.length_m,
            f.bins_used,
            f.rms_residual_m2,
            share,
            r.sigma_m.powi(2),
            f.bias_std_m,
            f.length_m
        ),
        _ => println!("no fit: fewer than two bins with enough pairs, or nothing shared"),
    }
    Ok(())
}

/// The correlation bins as a markdown table (those with pairs).
pub(crate) fn correlation_table(c: &pilotage::eval::correlation::ErrorCorrelation) {
    println!("| separation | pairs | mean separation | covariance | correlation |");
    println!("|---|---|---|---|---|");
    for b in c.bins.iter().filter(|b| b.pairs > 0) {
        println!(
            "| {:.0}–{:.0} m | {} | {:.1} m | {:.2} m² | {:.2} |",
            b.from_m, b.to_m, b.pairs, b.mean_separation_m, b.covariance_m2, b.correlation
        );
    }
}
