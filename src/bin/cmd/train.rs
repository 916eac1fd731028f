//! `pilotage train siamese`: trains the Siamese displacement network on pairs rendered from a
//! map's training region and validates it on the held-out region after every epoch.
//! `pilotage train retrieval`: trains the place descriptor network on camera views of one date
//! and references of the other, validated by held-out R@1/R@5 after every epoch.

use pilotage::nn::regression::{self, RegressionEpoch, RegressionProgress, RegressionTrainConfig};
use pilotage::nn::retrieval::{self, RetrievalEpoch, RetrievalProgress, RetrievalTrainConfig};
use pilotage::nn::train::{self, EpochRecord, Progress, TrainConfig};
use std::path::PathBuf;

#[derive(clap::Subcommand)]
pub enum TrainCmd {
    /// The Siamese VO network (issue 5): (dx, dy, dθ) and their σ from two frames.
    Siamese(SiameseArgs),
    /// The place descriptor network (issue 6): retrieval fixes, camera date against map date.
    Retrieval(RetrievalArgs),
    /// The position regression network (issue 7): a position and its Gaussian from one view.
    Regress(RegressArgs),
    /// Two trained regression models read as one (issue 7, `nn::regression_pair`): per view
    /// the prediction of smaller calibrated covariance, calibrated again as a pair on the
    /// first model's validation views. Trains nothing: fits the pair's card.
    RegressPair(RegressPairArgs),
}

#[derive(clap::Args)]
pub struct RegressPairArgs {
    /// The first member (NAME.safetensors with its card, calibrated): its training record
    /// names the validation views, which the second's must match.
    #[arg(long)]
    first: PathBuf,
    /// The second member.
    #[arg(long)]
    second: PathBuf,
    /// The pair's card to write (NAME.json; the members are named relative to its folder).
    #[arg(long)]
    out: PathBuf,
    /// Tiles of the other date the validation views are rendered from (default: the
    /// WorldView-3 date).
    #[arg(long)]
    camera_map: Option<PathBuf>,
    /// The deployed camera's photometric effects for the fix source's stage (default clean);
    /// `none` fits no stage.
    #[arg(long, default_value = "clean")]
    deployed_effects: String,
    /// Validation draws the pair's calibration is fitted on; the card's views are the first
    /// of them. Default: the shipped card's 1200.
    #[arg(long)]
    views: Option<usize>,
    /// How much of the members' disagreement joins their average covariance (Σ + c·ΔΔᵀ, Δ
    /// the difference of their means; 0: none). Default: the shipped card's 1.
    #[arg(long)]
    disagreement: Option<f64>,
    /// Where both members' means lie within this many metres of each other, the fix's mean is
    /// their precision-weighted mean instead of the picked one (0: the picked mean always).
    /// Default: the shipped card's 40.
    #[arg(long)]
    fuse_within: Option<f64>,
    /// The pair's calibration's familiarity gain held at this value (0–32), or `fit` to fit
    /// it on the grid. Default: the shipped card's 0.
    #[arg(long, value_parser = parse_gain)]
    familiarity_gain: Option<Gain>,
    /// The tone curve each member reads the camera frames through, FIRST[,SECOND] (one for
    /// both), each `none` or `lift:M` (a frame darker than mean grey M is lifted to it by a
    /// gamma; docs/regression.md). Default: the shipped card's `lift:80,none`.
    #[arg(long, value_parser = parse_tones)]
    tone: Option<[pilotage::nn::regression::FrameTone; 2]>,
    #[command(flatten)]
    threads: crate::threads::Threads,
}

fn run_regress_pair(a: RegressPairArgs) -> Result<(), Box<dyn std::error::Error>> {
    a.threads.apply();
    let deployed = crate::eval_regress::deployed_fit(
        &a.deployed_effects,
        pilotage::nn::regression::DeployedFit::default().max_sigma_m,
    )?;
    let cam_path = a.camera_map.unwrap_or_else(|| pilotage::data_dir().join("tiles/wv3"));
    let cam = pilotage::map::open(&cam_path)?;
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let t0 = std::time::Instant::now();
    let card = pilotage::nn::regression_pair::fit_pair(
        &a.first,
        &a.second,
        &a.out,
        cam.as_ref(),
        deployed,
        {
            let d = pilotage::nn::regression_pair::PairOptions::SHIPPED;
            pilotage::nn::regression_pair::PairOptions {
                views: a.views.or(d.views),
                disagreement: a.disagreement.unwrap_or(d.disagreement),
                fuse_within_m: a.fuse_within.unwrap_or(d.fuse_within_m),
                familiarity_gain: a.familiarity_gain.map_or(d.familiarity_gain, |g| g.0),
                tone: a.tone.unwrap_or(d.tone),
            }
        },
        &command,
    )?;
    let s = t0.elapsed().as_secs_f64();
    if let Some(f) = card.fit {
        println!(
            "validation views: {} ({} picked from {}, {} from {}): mean {:.2} m, median {:.2} m (the members alone: {:.2} and {:.2} m)",
            f.views,
            f.picked[0],
            a.first.display(),
            f.picked[1],
            a.second.display(),
            f.mean_m,
            f.median_m,
            f.member_mean_m[0],
            f.member_mean_m[1]
        );
    }
    if let Some(c) = card.calibration {
        println!(
            "pair calibration: temperature {:.3}, exponent {:.2}, familiarity gain {:.0}, quantile map: coverage {:.1}/{:.1}/{:.1}% -> {:.1}/{:.1}/{:.1}%",
            c.temperature,
            c.exponent,
            c.familiarity_gain,
            100.0 * c.coverage_before[0],
            100.0 * c.coverage_before[1],
            100.0 * c.coverage_before[2],
            100.0 * c.coverage_after[0],
            100.0 * c.coverage_after[1],
            100.0 * c.coverage_after[2]
        );
    }
    if let Some(d) = card.deployed {
        println!(
            "deployed camera ({:?}): fix σ × {:.3}; {} of {} kept, mean d² {:.2} -> {:.2}",
            d.effects, d.scale, d.kept, d.views, d.mean_d2_before, d.mean_d2_after
        );
    }
    println!("wrote {} ({s:.0} s)", a.out.display());
    Ok(())
}

#[derive(clap::Args)]
pub struct RegressArgs {
    /// Tiles the training views are rendered from: the map the vehicle carries (default: the
    /// WorldView-2 date).
    #[arg(long)]
    map: Option<PathBuf>,
    /// Tiles of the other date the validation camera views are rendered from (default: the
    /// WorldView-3 date).
    #[arg(long)]
    camera_map: Option<PathBuf>,
    /// The model to write (NAME.safetensors + NAME.json); the checkpoint goes beside it.
    #[arg(long)]
    out: PathBuf,
    /// A TOML file of training settings (`[net]`, `[camera]` and the fields below); flags win.
    #[arg(long)]
    config: Option<PathBuf>,
    /// nll (Gaussian negative log-likelihood), mse or euclidean.
    #[arg(long, value_enum)]
    loss: Option<pilotage::nn::regression::Loss>,
    /// Share of each batch drawn from the camera date west of the held-out part.
    #[arg(long)]
    camera_share: Option<f64>,
    /// The place descriptor model the head reads, frozen (default
    /// fixtures/models/retrieval.safetensors).
    #[arg(long)]
    init_backbone: Option<PathBuf>,
    /// Shrinkage of the descriptor's whitening, learnt from the matched pairs (or, with
    /// --matched-pairs 0, fitted on the bank's views of the carried map); default 0.01, the
    /// shipped heads'; 0 = none.
    #[arg(long)]
    whitening: Option<f64>,
    /// Matching pairs (camera views west of the held-out part and the carried map at the same
    /// places) the whitening is learnt from instead of the bank's PCA (0 = the PCA).
    #[arg(long)]
    matched_pairs: Option<usize>,
    /// Flatten the camera frames' vignetting before the head reads them (true, the default, or
    /// false).
    #[arg(long)]
    flat_field: Option<bool>,
    /// Sub-anchor refinement of the predicted position: scale on the logits (default 0.1, the
    /// shipped heads'; 0 = none), set on the kept head at the end of the training.
    #[arg(long)]
    refine_scale: Option<f64>,
    /// The refinement's radius about the most likely anchor, m (default 50).
    #[arg(long)]
    refine_radius: Option<f64>,
    /// Network input, px (a multiple of 16).
    #[arg(long)]
    input: Option<u32>,
    /// Ground diameter of the view disc, m.
    #[arg(long)]
    view_m: Option<f64>,
    #[arg(long)]
    epochs: Option<usize>,
    #[arg(long)]
    val_views: Option<usize>,
    /// Training views rendered once for the head.
    #[arg(long)]
    bank_views: Option<usize>,
    #[arg(long)]
    batch: Option<usize>,
    #[arg(long)]
    lr: Option<f64>,
    #[arg(long)]
    seed: Option<u64>,
    /// cpu, cuda, cuda:N or auto.
    #[arg(long, default_value = "cpu")]
    device: String,
    #[command(flatten)]
    threads: crate::threads::Threads,
    /// Continue from the checkpoint beside --out (same network, loss and seed).
    #[arg(long)]
    resume: bool,
    /// Print the effective training configuration as TOML and stop.
    #[arg(long)]
    print_config: bool,
}

impl RegressionProgress for Bars {
    fn regression_epoch_end(&mut self, r: &RegressionEpoch) {
        let v = &r.val;
        let line = format!(
            "epoch {:>3}: train loss {:.4}, lr {:.1e}, {:.0} s | other date: mean {:.1} m, median {:.1} m, p95 {:.1} m, raw coverage 1σ/2σ/3σ {:.0}/{:.0}/{:.0}%, nll {:.2} | same date: mean {:.1} m, median {:.1} m",
            r.epoch,
            r.train_loss,
            r.lr,
            r.seconds,
            v.mean_m,
            v.median_m,
            v.p95_m,
            100.0 * v.coverage[0],
            100.0 * v.coverage[1],
            100.0 * v.coverage[2],
            v.nll,
            r.val_same_date.mean_m,
            r.val_same_date.median_m
        );
        if self.bar.is_hidden() { eprintln!("{line}") } else { self.bar.println(line) }
    }
}

/// `--familiarity-gain`: a gain held at that value, or `fit` (None).
#[derive(Clone, Copy, Debug)]
struct Gain(Option<f64>);

fn parse_gain(s: &str) -> Result<Gain, String> {
    if s == "fit" {
        return Ok(Gain(None));
    }
    s.parse::<f64>().map(|g| Gain(Some(g))).map_err(|_| format!("{s:?}: a gain (0–32) or `fit`"))
}

/// `--tone FIRST[,SECOND]`: one curve for both members, or one each.
fn parse_tones(s: &str) -> Result<[pilotage::nn::regression::FrameTone; 2], String> {
    let t: Vec<pilotage::nn::regression::FrameTone> =
        s.split(',').map(str::parse).collect::<Result<_, _>>().map_err(|e| format!("--tone {e}"))?;
    match t[..] {
        [a] => Ok([a, a]),
        [a, b] => Ok([a, b]),
        _ => Err(format!("--tone {s:?}: one curve, or two (the first member's, the second's)")),
    }
}

fn run_regress(a: RegressArgs) -> Result<(), Box<dyn std::error::Error>> {
    let mut cfg: RegressionTrainConfig = read_config(a.config.as_deref())?;
    macro_rules! set {
        ($($f:ident => $dst:expr),*) => { $(if let Some(v) = a.$f { $dst = v; })* };
    }
    set!(epochs => cfg.epochs, val_views => cfg.val_views,
         bank_views => cfg.bank_views,
         batch => cfg.batch, lr => cfg.lr, seed => cfg.seed, loss => cfg.loss,
         input => cfg.net.input, view_m => cfg.net.view_m,
         camera_share => cfg.camera_share, matched_pairs => cfg.matched_pairs,
         flat_field => cfg.net.flat_field, refine_scale => cfg.net.refine_scale,
         refine_radius => cfg.net.refine_radius_m);
    if let Some(p) = a.init_backbone {
        cfg.init_backbone = Some(p);
    }
    if let Some(w) = a.whitening {
        cfg.net.whitening = w;
    }
    if cfg.init_backbone.is_none() {
        cfg.init_backbone = Some(crate::assets::model("retrieval.safetensors")?);
    }
    cfg.validate()?;
    if a.print_config {
        print!("{}", toml::to_string(&cfg)?);
        return Ok(());
    }
    a.threads.apply();
    let device = pilotage::nn::parse_device(&a.device)?;
    let data = pilotage::data_dir();
    let map = pilotage::map::open(&a.map.unwrap_or_else(|| data.join("tiles/wv2")))?;
    let cam = pilotage::map::open(&a.camera_map.unwrap_or_else(|| data.join("tiles/wv3")))?;
    create_parent(&a.out)?;
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    eprintln!(
        "training on {} views, validating on {} camera views; loss {}, {} passes over {} views in batches of {}, device {:?}, {} libtorch threads",
        map.name(),
        cam.name(),
        cfg.loss.name(),
        cfg.epochs,
        cfg.bank_views,
        cfg.batch,
        device,
        tch::get_num_threads()
    );
    let t0 = std::time::Instant::now();
    let mut bars = Bars::new(cfg.epochs, "loss");
    let st =
        regression::train(map.as_ref(), cam.as_ref(), &cfg, device, &a.out, a.resume, &command, &mut bars)?;
    bars.bar.finish_and_clear();
    let best = &st.history.iter().find(|r| r.epoch == st.best_epoch).ok_or("no epoch was trained")?.val;
    println!(
        "wrote {} (epoch {} of {}, {:.0} s this run): other-date validation mean {:.1} m, median {:.1} m, p95 {:.1} m",
        a.out.display(),
        st.best_epoch,
        st.epoch,
        t0.elapsed().as_secs_f64(),
        best.mean_m,
        best.median_m,
        best.p95_m
    );
    Ok(())
}

#[derive(clap::Args)]
pub struct RetrievalArgs {
    /// Tiles the camera views are rendered from (default: the WorldView-3 date).
    #[arg(long)]
    camera_map: Option<PathBuf>,
    /// Tiles the references are rendered from (default: the WorldView-2 date).
    #[arg(long)]
    map: Option<PathBuf>,
    /// The model to write (NAME.safetensors + NAME.json); the checkpoint goes beside it.
    #[arg(long)]
    out: PathBuf,
    /// A TOML file of training settings (`[net]`, `[camera]` and the fields below); flags win.
    #[arg(long)]
    config: Option<PathBuf>,
    #[arg(long)]
    epochs: Option<usize>,
    #[arg(long)]
    batches_per_epoch: Option<usize>,
    #[arg(long)]
    val_queries: Option<usize>,
    #[arg(long)]
    batch: Option<usize>,
    #[arg(long)]
    lr: Option<f64>,
    #[arg(long)]
    seed: Option<u64>,
    /// Descriptor size D: 64, 128, 256, 512, or 0 for no FC layer.
    #[arg(long)]
    dim: Option<u32>,
    /// Turn each batch as a whole by a random multiple of 90° (after the flip).
    #[arg(long)]
    batch_rotations: bool,
    /// Share of batches whose camera views are rendered from the reference map anywhere in
    /// the area, held-out ground included (the map is carried; its camera date stays unseen).
    #[arg(long)]
    map_ground: Option<f64>,
    /// Share of camera views (training and validation queries) whose exposure is crushed on
    /// top of the mix (`[camera] dark_share`; docs/regression.md).
    #[arg(long)]
    dark_share: Option<f64>,
    /// Start from this trained model (same network settings) instead of fresh weights.
    #[arg(long)]
    init: Option<PathBuf>,
    /// cpu, cuda, cuda:N or auto.
    #[arg(long, default_value = "cpu")]
    device: String,
    #[command(flatten)]
    threads: crate::threads::Threads,
    /// Continue from the checkpoint beside --out (same network, camera and seed).
    #[arg(long)]
    resume: bool,
    /// Print the effective training configuration as TOML and stop.
    #[arg(long)]
    print_config: bool,
}

impl RetrievalProgress for Bars {
    fn retrieval_epoch_end(&mut self, r: &RetrievalEpoch) {
        let line = format!(
            "epoch {:>3}: train loss {:.3}, violated {:.1}%, lr {:.1e}, GeM p {:.2}, {:.0} s | held-out: R@1 {:.1}%, R@5 {:.1}%, R@10 {:.1}%, top-1 median {:.1} m",
            r.epoch,
            r.train_loss,
            100.0 * r.train_violated,
            r.lr,
            r.gem_p,
            r.seconds,
            100.0 * r.val.r_at_1,
            100.0 * r.val.r_at_5,
            100.0 * r.val.r_at_10,
            r.val.median_top1_m
        );
        if self.bar.is_hidden() { eprintln!("{line}") } else { self.bar.println(line) }
    }
}

fn run_retrieval(a: RetrievalArgs) -> Result<(), Box<dyn std::error::Error>> {
    let mut cfg: RetrievalTrainConfig = read_config(a.config.as_deref())?;
    macro_rules! set {
        ($($f:ident => $dst:expr),*) => { $(if let Some(v) = a.$f { $dst = v; })* };
    }
    set!(epochs => cfg.epochs, batches_per_epoch => cfg.batches_per_epoch, val_queries => cfg.val_queries,
         batch => cfg.batch, lr => cfg.lr, seed => cfg.seed, dim => cfg.net.fc_dim);
    cfg.batch_rotations |= a.batch_rotations;
    set!(map_ground => cfg.map_ground, dark_share => cfg.camera.dark_share);
    if let Some(p) = a.init {
        cfg.init = Some(p);
    }
    cfg.validate()?;
    if a.print_config {
        print!("{}", toml::to_string(&cfg)?);
        return Ok(());
    }
    a.threads.apply();
    let device = pilotage::nn::parse_device(&a.device)?;
    let data = pilotage::data_dir();
    let cam = pilotage::map::open(&a.camera_map.unwrap_or_else(|| data.join("tiles/wv3")))?;
    let reference = pilotage::map::open(&a.map.unwrap_or_else(|| data.join("tiles/wv2")))?;
    create_parent(&a.out)?;
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    eprintln!(
        "training on camera {} against references {} (west of {:.0}%), validating on the held-out east; {} epochs × {} batches of {}, D = {}, device {:?}, {} libtorch threads",
        cam.name(),
        reference.name(),
        100.0 * (1.0 - cfg.held_out),
        cfg.epochs,
        cfg.batches_per_epoch,
        cfg.batch,
        cfg.net.dim(),
        device,
        tch::get_num_threads()
    );
    let t0 = std::time::Instant::now();
    let mut bars = Bars::new(cfg.epochs, "triplet loss");
    let st = retrieval::train(
        cam.as_ref(),
        reference.as_ref(),
        &cfg,
        device,
        &a.out,
        a.resume,
        &command,
        &mut bars,
    )?;
    bars.bar.finish_and_clear();
    let best = &st.history.iter().find(|r| r.epoch == st.best_epoch).ok_or("no epoch was trained")?.val;
    println!(
        "wrote {} (epoch {} of {}, {:.0} s this run): held-out R@1 {:.1}%, R@5 {:.1}% at rel ≥ 0",
        a.out.display(),
        st.best_epoch,
        st.epoch,
        t0.elapsed().as_secs_f64(),
        100.0 * best.r_at_1,
        100.0 * best.r_at_5
    );
    Ok(())
}

#[derive(clap::Args)]
pub struct SiameseArgs {
    /// Tiles the pairs are rendered from (default: the WorldView-3 camera date).
    #[arg(long)]
    map: Option<PathBuf>,
    /// The model to write (NAME.safetensors + NAME.json); the checkpoint goes beside it
    /// (NAME.ckpt.safetensors + .json) after every epoch.
    #[arg(long)]
    out: PathBuf,
    /// A TOML file of training settings (`[net]`, `[pairs]` and the fields below); flags win.
    #[arg(long)]
    config: Option<PathBuf>,
    #[arg(long)]
    epochs: Option<usize>,
    #[arg(long)]
    pairs_per_epoch: Option<usize>,
    #[arg(long)]
    val_pairs: Option<usize>,
    #[arg(long)]
    batch: Option<usize>,
    #[arg(long)]
    lr: Option<f64>,
    #[arg(long)]
    seed: Option<u64>,
    /// cpu, cuda, cuda:N or auto.
    #[arg(long, default_value = "cpu")]
    device: String,
    #[command(flatten)]
    threads: crate::threads::Threads,
    /// Threads rendering pairs beside training.
    #[arg(long)]
    render_threads: Option<usize>,
    /// Continue from the checkpoint beside --out (same network, pairs and seed).
    #[arg(long)]
    resume: bool,
    /// Print the effective training configuration as TOML and stop.
    #[arg(long)]
    print_config: bool,
    /// Do not train: fit the read-out gate of the model at --out on its validation pairs (its
    /// card's pair settings and seed) and rewrite its card; the weights are not touched.
    #[arg(long)]
    fit_readout_gate: bool,
    /// Do not fit the read-out gate after training (the model then always answers with its head).
    #[arg(long)]
    no_readout_gate: bool,
}

/// The progress bar of both trainings: one line per epoch, the running loss as its message.
struct Bars {
    bar: indicatif::ProgressBar,
    epochs: usize,
    loss: &'static str,
}

impl Bars {
    fn new(epochs: usize, loss: &'static str) -> Self {
        let bar = indicatif::ProgressBar::new(0);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{prefix} [{bar:30}] {pos}/{len} batches {msg} ({elapsed}, eta {eta})",
            )
            .expect("a valid template")
            .progress_chars("=> "),
        );
        Self { bar, epochs, loss }
    }
}

impl Progress for Bars {
    fn epoch_start(&mut self, epoch: usize, batches: usize) {
        self.bar.reset();
        self.bar.set_length(batches as u64);
        self.bar.set_prefix(format!("epoch {epoch}/{}", self.epochs));
    }
    fn batch(&mut self, batch: usize, loss: f64) {
        self.bar.set_position(batch as u64 + 1);
        self.bar.set_message(format!("{} {loss:.3}", self.loss));
    }
    fn epoch_end(&mut self, r: &EpochRecord) {
        let line = format!(
            "epoch {:>3}: train nll {:+.3}, lr {:.1e}, {:.0} s | held-out: translation median {:.2}% p90 {:.2}% of the footprint, rotation median {:.2}° p90 {:.2}°, within 1σ {:.0}/{:.0}/{:.0}%, nll {:+.3}",
            r.epoch,
            r.train_nll,
            r.lr,
            r.seconds,
            r.val.median_translation_pct,
            r.val.p90_translation_pct,
            r.val.median_rotation_deg,
            r.val.p90_rotation_deg,
            100.0 * r.val.within_1sigma[0],
            100.0 * r.val.within_1sigma[1],
            100.0 * r.val.within_1sigma[2],
            r.val.nll
        );
        // A hidden bar (stderr not a terminal) drops println: say it on stderr instead.
        if self.bar.is_hidden() { eprintln!("{line}") } else { self.bar.println(line) }
    }
}

pub fn run(cmd: TrainCmd) -> Result<(), Box<dyn std::error::Error>> {
    let a = match cmd {
        TrainCmd::Siamese(a) => a,
        TrainCmd::Retrieval(a) => return run_retrieval(a),
        TrainCmd::Regress(a) => return run_regress(a),
        TrainCmd::RegressPair(a) => return run_regress_pair(a),
    };
    let mut cfg: TrainConfig = read_config(a.config.as_deref())?;
    if let Some(v) = a.epochs {
        cfg.epochs = v;
    }
    if let Some(v) = a.pairs_per_epoch {
        cfg.pairs_per_epoch = v;
    }
    if let Some(v) = a.val_pairs {
        cfg.val_pairs = v;
    }
    if let Some(v) = a.batch {
        cfg.batch = v;
    }
    if let Some(v) = a.lr {
        cfg.lr = v;
    }
    if let Some(v) = a.seed {
        cfg.seed = v;
    }
    if let Some(v) = a.render_threads {
        cfg.render_threads = v;
    }
    if a.no_readout_gate {
        cfg.readout_gate = false;
    }
    cfg.validate()?;
    if a.fit_readout_gate {
        return fit_readout_gate(&a, cfg);
    }
    if a.print_config {
        print!("{}", toml::to_string(&cfg)?);
        return Ok(());
    }
    a.threads.apply();
    let device = pilotage::nn::parse_device(&a.device)?;
    let map_path = a.map.unwrap_or_else(|| pilotage::data_dir().join("tiles/wv3"));
    let map = pilotage::map::open(&map_path)?;
    create_parent(&a.out)?;
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    eprintln!(
        "training on {} (region west of {:.0}%), validating on the held-out east; {} epochs × {} pairs, batch {}, device {:?}, {} libtorch threads",
        map.name(),
        100.0 * (1.0 - cfg.pairs.held_out),
        cfg.epochs,
        cfg.pairs_per_epoch,
        cfg.batch,
        device,
        tch::get_num_threads()
    );
    let t0 = std::time::Instant::now();
    let mut bars = Bars::new(cfg.epochs, "nll");
    let st = train::train(map.as_ref(), &cfg, device, &a.out, a.resume, &command, &mut bars)?;
    bars.bar.finish_and_clear();
    let best = &st.history.iter().find(|r| r.epoch == st.best_epoch).ok_or("no epoch was trained")?.val;
    println!(
        "wrote {} (epoch {} of {}, {:.0} s this run): held-out translation median {:.2}% of the footprint, rotation median {:.2}°, within 1σ {:.0}%",
        a.out.display(),
        st.best_epoch,
        st.epoch,
        t0.elapsed().as_secs_f64(),
        best.median_translation_pct,
        best.median_rotation_deg,
        100.0 * best.within_1sigma_all
    );
    Ok(())
}

/// `train siamese --fit-readout-gate`: the gate of an existing model, its weights untouched.
fn fit_readout_gate(a: &SiameseArgs, flags: TrainConfig) -> Result<(), Box<dyn std::error::Error>> {
    a.threads.apply();
    let device = pilotage::nn::parse_device(&a.device)?;
    let (mut net, card) = pilotage::nn::SiameseDisplacementNet::load(&a.out, device)?;
    // The validation pairs the model was trained with (its card), else the flags' settings.
    let mut cfg = match serde_json::from_value::<train::TrainState>(card.training.clone()) {
        Ok(st) => st.config,
        Err(_) => flags.clone(),
    };
    cfg.render_threads = flags.render_threads;
    cfg.validate()?;
    let map_path = a.map.clone().unwrap_or_else(|| pilotage::data_dir().join("tiles/wv3"));
    let map = pilotage::map::open(&map_path)?;
    let val = train::validation_pairs(map.as_ref(), &cfg)?;
    let g = train::fit_readout_gate(&net, &val, cfg.seed)?;
    net.readout_gate = Some(g);
    net.write_readout_gate(&a.out)?;
    println!(
        "wrote the read-out gate of {}: the read-out answers where its fit residual is ≤ {:.4} footprint widths ({:.0}% of {} validation pairs), σ × {:.3} / {:.3} / {:.3}; median rotation error {:.2}° (head alone {:.2}°), p90 {:.2}° ({:.2}°)",
        pilotage::nn::siamese::card_path(&a.out).display(),
        g.max_fit_rms,
        100.0 * g.readout_share,
        g.pairs,
        g.sigma_scale[0],
        g.sigma_scale[1],
        g.sigma_scale[2],
        g.median_rotation_gated_deg,
        g.median_rotation_head_deg,
        g.p90_rotation_gated_deg,
        g.p90_rotation_head_deg
    );
    Ok(())
}

/// A training configuration from a TOML file (every field defaulted), or the defaults.
fn read_config<T: Default + serde::de::DeserializeOwned>(
    path: Option<&std::path::Path>,
) -> Result<T, Box<dyn std::error::Error>> {
    let Some(p) = path else { return Ok(T::default()) };
    let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
    Ok(toml::from_str(&text).map_err(|e| format!("{}: {e}", p.display()))?)
}

/// The folder a model file goes to.
fn create_parent(out: &std::path::Path) -> Result<(), Box<dyn std::error::Error>> {
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    Ok(())
}
