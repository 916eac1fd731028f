//! `pilotage eval regress`: direct regression fixes on test camera views of the other date,
//! errors, calibration table, reliability plot, loss comparison.

use pilotage::eval::regress::{self, ModelReport, RegressEvalConfig, RegressReport};
use pilotage::fix::regression::RegressionFixConfig;
use pilotage::nn::regression::RegressionNet;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct EvalRegressArgs {
    /// Tiles the test camera views are rendered from (default: $PILOTAGE_DATA/tiles/wv3, the
    /// date the network was not trained on).
    #[arg(long)]
    map: Option<PathBuf>,
    /// The model (default: fixtures/models/regression.safetensors), or a pair's card
    /// (NAME.json, `train regress-pair`): two models read as one.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Other models scored on the same views, for the loss comparison (default: the shipped
    /// regression-mse and regression-euclidean beside the default model, when present).
    #[arg(long, num_args = 1..)]
    compare: Vec<PathBuf>,
    /// Score only --model.
    #[arg(long)]
    no_compare: bool,
    /// How many test views (default 500).
    #[arg(long)]
    views: Option<usize>,
    /// The test views' seed (default 11).
    #[arg(long)]
    seed: Option<u64>,
    /// Score --model's validation views (its card's, rendered with --effects) instead of the
    /// test views: for fitting what goes into a configuration, such as the fix offset's
    /// settings the error-correlation table ends with, on views the test never sees.
    #[arg(long)]
    validation: bool,
    /// Largest calibrated 1σ of a fix, m.
    #[arg(long)]
    max_sigma: Option<f64>,
    /// Where the reliability plot goes.
    #[arg(long, default_value = "out/regress/reliability.png")]
    png: PathBuf,
    #[command(flatten)]
    threads: crate::threads::Threads,
    /// First refit --model's looks' prototypes (on --carried-map), its σ recalibration on its
    /// validation views and its deployed stage, and write them into its files: on a copy of
    /// a shipped card this gives the shipped card again.
    #[arg(long)]
    recalibrate: bool,
    /// With --recalibrate: `quantile` (the shipped cards': the spread's normal of least NLL,
    /// then a quantile map of its ellipses' size) or `spread` (the normal alone).
    #[arg(long, value_enum, default_value_t = pilotage::nn::regression::CalibrationMode::Quantile)]
    calibration_mode: pilotage::nn::regression::CalibrationMode,
    /// With --recalibrate: the deployed camera's photometric effects (default clean, the
    /// simulated flights'), on which the fix source's second stage is fitted: one factor on σ
    /// that gives the fixes it returns a mean squared Mahalanobis distance of 2 inside the
    /// filter's default gate; `none` fits no second stage.
    #[arg(long, default_value = "clean")]
    deployed_effects: String,
    /// The map the head was trained on, the one the vehicle carries (default:
    /// $PILOTAGE_DATA/tiles/wv2): where --recalibrate renders the prototypes of the looks the
    /// card reads (mirror images, quarter turns).
    #[arg(long)]
    carried_map: Option<PathBuf>,
    /// Write --model's per-view records (JSON lines) to this file.
    #[arg(long)]
    dump: Option<PathBuf>,
    /// Photometric effects of the test views (clean, mixed, blur, haze, low-contrast; default:
    /// the model's validation camera, mixed): `clean` stands for a camera like the simulated
    /// flights'.
    #[arg(long)]
    effects: Option<String>,
    /// Print one JSON object instead of the tables.
    #[arg(long)]
    json: bool,
}

pub fn run(a: EvalRegressArgs) -> Result<(), Box<dyn std::error::Error>> {
    if a.validation && (a.views.is_some() || a.seed.is_some()) {
        return Err("--views and --seed pick test views: --validation scores the views the card names".into());
    }
    let (views, seed) = (a.views.unwrap_or(500), a.seed.unwrap_or(11));
    if views < 10 {
        return Err(format!("--views {views}: need at least 10").into());
    }
    a.threads.apply();
    let cam_path = a.map.unwrap_or_else(|| pilotage::data_dir().join("tiles/wv3"));
    let cam = pilotage::map::open(&cam_path)?;
    let default_model = a.model.is_none();
    let model = match a.model {
        Some(m) => m,
        None => crate::assets::model("regression.safetensors")?,
    };
    let mut compare = a.compare;
    if compare.is_empty() && default_model && !a.no_compare {
        let models = crate::assets::dir("models")?;
        compare = ["regression-mse.safetensors", "regression-euclidean.safetensors"]
            .iter()
            .map(|n| models.join(n))
            .filter(|p| p.exists())
            .collect();
    }
    if a.no_compare {
        compare.clear();
    }
    let mut fix = RegressionFixConfig::default();
    if let Some(s) = a.max_sigma {
        fix.max_sigma_m = s;
    }
    let deployed = deployed_fit(&a.deployed_effects, fix.max_sigma_m)?;
    let effects =
        a.effects.as_deref().map(|e| parse_effects(e).map_err(|m| format!("--effects {m}"))).transpose()?;
    let cfg = RegressEvalConfig { views, seed, camera: None, effects, fix };
    let open_carried = || -> Result<Box<dyn pilotage::map::MapSource>, String> {
        let p = a.carried_map.clone().unwrap_or_else(|| pilotage::data_dir().join("tiles/wv2"));
        pilotage::map::open(&p).map_err(|e| format!("--carried-map {}: {e}", p.display()))
    };
    let is_pair = pilotage::nn::regression_pair::is_pair(&model);
    if is_pair && (a.recalibrate || a.dump.is_some()) {
        return Err(format!(
            "{}: a pair's card: --recalibrate and --dump read one network (recalibrate its members, then fit the pair again with train regress-pair)",
            model.display()
        )
        .into());
    }
    if a.recalibrate {
        eprintln!("refitting the σ recalibration of {} on its validation views ...", model.display());
        let carried = open_carried()?;
        let r = pilotage::nn::regression::recalibrate(
            &model,
            cam.as_ref(),
            a.calibration_mode,
            deployed,
            pilotage::nn::regression::Reading::of_card(carried.as_ref()),
        )?;
        let (c, dep) = (r.calibration, r.deployed);
        eprintln!(
            "validation views: mean error {:.1} m, median {:.1} m",
            r.validation_mean_m, r.validation_median_m
        );
        eprintln!(
            "logit scale {:.1} (spread only), temperature {:.3}, exponent {:.2}, familiarity gain {:.0}: validation coverage {:.1}/{:.1}/{:.1}% → {:.1}/{:.1}/{:.1}% ({} views)",
            c.logit_scale,
            c.temperature,
            c.exponent,
            c.familiarity_gain,
            100.0 * c.coverage_before[0],
            100.0 * c.coverage_before[1],
            100.0 * c.coverage_before[2],
            100.0 * c.coverage_after[0],
            100.0 * c.coverage_after[1],
            100.0 * c.coverage_after[2],
            c.views
        );
        if let Some(d) = dep {
            eprintln!(
                "deployed camera ({:?} views): fix σ × {:.3}; {} of {} validation views kept (σ ≤ {:.0} m, inside the {:.0}σ gate; {} more outside it), mean d² {:.2} → {:.2} ({:.2} with those outside the gate), coverage {:.1}/{:.1}/{:.1}%",
                d.effects,
                d.scale,
                d.kept,
                d.views,
                d.max_sigma_m,
                d.gate_sigma,
                d.gated,
                d.mean_d2_before,
                d.mean_d2_after,
                d.mean_d2_returned,
                100.0 * d.coverage_after[0],
                100.0 * d.coverage_after[1],
                100.0 * d.coverage_after[2]
            );
        }
    }
    let (net, pair, card) = if is_pair {
        let p = pilotage::nn::regression_pair::RegressionPair::load(&model)?;
        let card = p.first_card().clone();
        (None, Some(p), card)
    } else {
        let (n, c) = RegressionNet::load(&model, tch::Device::Cpu)?;
        (Some(n), None, c)
    };
    let card_path = model.with_extension("json");
    let part = if a.validation { "validation" } else { "test" };
    let set = if a.validation {
        eprintln!("rendering {}'s validation views of {} ...", model.display(), cam.name());
        pilotage::nn::regression::validation_set(cam.as_ref(), &card, effects)?
    } else {
        eprintln!("rendering {views} test views of {} ...", cam.name());
        regress::test_set(cam.as_ref(), &card, &cfg).map_err(|e| format!("{}: {e}", card_path.display()))?
    };
    let test_region = pilotage::nn::regression::Regions::of(
        &card.roi,
        card.training_state().map_err(|e| format!("{}: {e}", card_path.display()))?.config.held_out,
        card.config.view_m,
    )
    .held_out;
    let mut report = RegressReport {
        camera_map: cam.name(),
        part: part.into(),
        views: set.views.len(),
        seed,
        test_region,
        roi_width_m: card.roi.width_m,
        roi_height_m: card.roi.height_m,
        view_m: card.config.view_m,
        mean_footprint_m: regress::mean_footprint(&set),
        models: Vec::new(),
    };
    if let (Some(d), Some(net)) = (&a.dump, &net) {
        let scored = pilotage::nn::regression::score(net, &set)?;
        std::fs::write(d, regress::dump_lines(&scored, &net.roi))
            .map_err(|e| format!("{}: {e}", d.display()))?;
    }
    let name =
        |p: &PathBuf| p.file_stem().map_or_else(|| p.display().to_string(), |s| s.to_string_lossy().into());
    report.models.push(match (net, pair) {
        (Some(net), _) => regress::evaluate_model(&name(&model), net, card.clone(), &set, &cfg)?,
        (None, Some(p)) => regress::evaluate_pair(&name(&model), p, &set, &cfg)?,
        (None, None) => unreachable!("a model or a pair is loaded"),
    });
    for p in &compare {
        let (mut n, mut c) = RegressionNet::load(p, tch::Device::Cpu)?;
        // The other losses' heads read the views as --model does (its side discs or its
        // centre disc, its mirror images or not), so that the comparison is of the losses alone.
        n.config.side_discs = card.config.side_discs;
        c.config.side_discs = card.config.side_discs;
        // The same frames too: flattened when --model's are, through its (first member's) tone.
        n.config.flat_field = card.config.flat_field;
        c.config.flat_field = card.config.flat_field;
        n.config.tone = card.config.tone;
        c.config.tone = card.config.tone;
        // And its point estimate: refined about the most likely anchor when --model's is.
        n.config.refine_scale = card.config.refine_scale;
        n.config.refine_radius_m = card.config.refine_radius_m;
        c.config.refine_scale = card.config.refine_scale;
        c.config.refine_radius_m = card.config.refine_radius_m;
        // And with its mirror images' look, fitted here on the carried map as --model's was.
        let w = card.config.mirror_weight;
        if w > 0.0 && n.config.mirror_weight != w {
            n.fit_mirror_prototypes(open_carried()?.as_ref(), w)
                .map_err(|e| format!("{}: {e}", p.display()))?;
            c.config.mirror_weight = w;
        }
        // And its quarter turns' looks likewise.
        let w = card.config.turn_weight;
        if w > 0.0 && n.config.turn_weight != w {
            n.fit_turn_prototypes(open_carried()?.as_ref(), w)
                .map_err(|e| format!("{}: {e}", p.display()))?;
            c.config.turn_weight = w;
        }
        if c.roi != card.roi || c.config.view_m != card.config.view_m {
            return Err(format!(
                "{}: another area or view than {}; the test views would differ",
                p.display(),
                model.display()
            )
            .into());
        }
        report.models.push(regress::evaluate_model(&name(p), n, c, &set, &cfg)?);
    }
    let main = &report.models[0];
    let mut curves = vec![(format!("{} raw", main.model), main.reliability_raw.clone())];
    if let (Some(c), Some(k)) = (&main.reliability_calibrated, main.calibration) {
        curves.push((
            format!(
                "{} calibrated (logit ×{:.1}, T {:.2}, exponent {:.2}, gain {:.0}{})",
                main.model,
                k.logit_scale,
                k.temperature,
                k.exponent,
                k.familiarity_gain,
                if k.radial.is_some() { ", quantile map" } else { "" }
            ),
            c.clone(),
        ));
    }
    if let Some(dir) = a.png.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    pilotage::plot::reliability_png(
        &a.png,
        &format!("Reliability, {} {part} views of the other date", report.views),
        &curves,
        800,
        640,
    )?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(());
    }
    print_report(&report);
    println!("reliability plot: {}", a.png.display());
    Ok(())
}

fn pct(v: f64) -> String {
    format!("{:.1}%", 100.0 * v)
}

fn cov3(c: &[f64; 3]) -> String {
    format!("{} / {} / {}", pct(c[0]), pct(c[1]), pct(c[2]))
}

fn print_report(r: &RegressReport) {
    println!(
        "direct regression fixes: {} {} views of {} ({} squares of the held-out east), area {:.0}×{:.0} m, view disc {:.0} m, mean footprint {:.0} m wide",
        r.views, r.part, r.camera_map, r.part, r.roi_width_m, r.roi_height_m, r.view_m, r.mean_footprint_m
    );
    println!();
    println!(
        "| model | loss | head | epochs | train s | mean | median | p95 | mean/footprint | mean/view | mean/area |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    for m in &r.models {
        let e = &m.errors;
        println!(
            "| {} | {} | {} | {} | {:.0} | {:.1} m | {:.1} m | {:.1} m | {} | {} | {:.4} |",
            m.model,
            m.loss,
            m.head,
            m.epochs,
            m.train_seconds,
            e.mean_m,
            e.median_m,
            e.p95_m,
            pct(e.mean_of_footprint),
            pct(e.mean_of_view),
            e.mean_of_roi
        );
    }
    println!();
    let n = regress::nominal();
    println!("calibration (coverage of the 1σ / 2σ / 3σ ellipses; nominal {})", cov3(&n));
    println!(
        "| model | raw | calibrated | logit scale, temperature, exponent, familiarity gain | NLL raw | NLL calibrated | calibrated mean / median / p95 |"
    );
    println!("|---|---|---|---|---|---|---|");
    for m in r.models.iter().filter(|m| m.loss == "nll") {
        println!(
            "| {} | {} | {} | {} | {:.2} | {} | {} |",
            m.model,
            cov3(&m.coverage_raw),
            m.coverage_calibrated.as_ref().map_or("-".into(), cov3),
            m.calibration.map_or("-".into(), |k| format!(
                "{:.1}, {:.3}, {:.2}, {:.0}{}",
                k.logit_scale,
                k.temperature,
                k.exponent,
                k.familiarity_gain,
                if k.radial.is_some() {
                    format!(
                        "; quantile map: 1σ/2σ/3σ at radius {:.2}/{:.2}/{:.2}",
                        k.ellipse_radius(1.0),
                        k.ellipse_radius(2.0),
                        k.ellipse_radius(3.0)
                    )
                } else {
                    String::new()
                }
            )),
            m.nll_raw,
            m.nll_calibrated.map_or("-".into(), |v| format!("{v:.2}")),
            m.errors_calibrated
                .as_ref()
                .map_or("-".into(), |e| format!("{:.1} / {:.1} / {:.1} m", e.mean_m, e.median_m, e.p95_m))
        );
    }
    println!();
    for m in r.models.iter().filter(|m: &&ModelReport| m.loss == "nll") {
        println!(
            "fix source ({}, σ × {:.3}{}): {} returned as fixes, {} too uncertain, {} outside the area; accepted: {}; {:.2} ms per fix on one thread (the first {} views end to end, agreeing with the evaluation's predictions to {:.1e})",
            m.model,
            m.fix_sigma_scale,
            m.deployed.map_or(String::new(), |d| format!(", the {:?} camera's stage", d.effects).to_lowercase()),
            pct(m.accepted),
            m.rejected_too_uncertain,
            m.rejected_outside,
            m.accepted_errors.as_ref().map_or("-".into(), |e| format!(
                "mean {:.1} m, median {:.1} m, p95 {:.1} m, coverage {}, mean d² {} inside the filter's gate ({} outside; {} with them)",
                e.mean_m,
                e.median_m,
                e.p95_m,
                m.accepted_coverage.as_ref().map_or("-".into(), cov3),
                m.accepted_mean_d2_gated.map_or("-".into(), |v| format!("{v:.2}")),
                m.accepted_outside_gate,
                m.accepted_mean_d2.map_or("-".into(), |v| format!("{v:.2}"))
            )),
            m.latency_ms,
            r.views.min(regress::FIX_TIMED_VIEWS),
            m.fix_agreement
        );
    }
    for m in &r.models {
        let (Some(k), Some(e)) = (m.picked, m.member_mean_m) else { continue };
        println!(
            "pair {}: the first member picked for {} views, the second for {}; each alone, calibrated: mean {:.1} m and {:.1} m",
            m.model, k[0], k[1], e[0], e[1]
        );
    }
    for m in &r.models {
        let Some(c) = &m.error_correlation else { continue };
        println!();
        println!(
            "{}: the fused fixes' errors shared by separation ({} fixes returned and inside the filter's gate, per-axis variance {:.1} m²)",
            m.model, c.fixes, c.variance_m2
        );
        crate::eval_ncc::correlation_table(c);
        match &c.fit {
            Some(f) => println!(
                "fit C(d) = {:.1} m² · exp(−d / {:.0} m) over {} bins (rms residual {:.1} m²): [nav] fix_bias_share = {:.2}, [nav.filter] fix_bias_std = {:.1}, fix_bias_length = {:.0}",
                f.shared_m2, f.length_m, f.bins_used, f.rms_residual_m2, f.share, f.bias_std_m, f.length_m
            ),
            None => println!(
                "no fit: fewer than two bins with {} pairs, or nothing shared",
                pilotage::eval::correlation::CORRELATION_MIN_PAIRS
            ),
        }
    }
}

/// A photometric effects name (`clean`, `mixed`, `blur`, `haze`, `low-contrast`), or the
/// message naming what was given.
pub(crate) fn parse_effects(e: &str) -> Result<pilotage::nn::pairs::Effects, String> {
    serde_json::from_value(serde_json::Value::String(e.into()))
        .map_err(|_| format!("{e:?}: not one of clean, mixed, blur, haze, low-contrast"))
}

/// The deployed camera's stage a `--deployed-effects` value asks for (`none`: no stage), its
/// fixes' largest 1σ `max_sigma_m`; shared by `eval regress` and `train regress-pair`.
pub(crate) fn deployed_fit(
    value: &str,
    max_sigma_m: f64,
) -> Result<Option<pilotage::nn::regression::DeployedFit>, String> {
    if value == "none" {
        return Ok(None);
    }
    let effects = parse_effects(value).map_err(|m| format!("--deployed-effects {m} (or none)"))?;
    Ok(Some(pilotage::nn::regression::DeployedFit { effects, max_sigma_m, ..Default::default() }))
}
