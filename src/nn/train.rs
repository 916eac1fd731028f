//! Training the Siamese displacement network: pairs rendered on the fly from the training
//! region, the Gaussian negative log-likelihood, Adam(W) with clipped gradients and a cosine
//! learning rate, validation on the held-out region after every epoch, a checkpoint after every
//! epoch, and resume from it.
//!
//! Determinism: pair `i` of epoch `e` is rendered from seed `mix(seed, e, i)` and the weights
//! start from `tch::manual_seed(seed)`, so a run is reproducible on one machine with one thread
//! count (libtorch's CPU kernels reduce in thread-dependent order).

use super::NnError;
use super::pairs::{Pair, PairConfig, PairSampler, Region};
use super::siamese::{Readout, ReadoutGate, SiameseConfig, SiameseDisplacementNet, THETA_SCALE};
use crate::map::MapSource;
use crate::stats::nearest_rank;
use std::path::{Path, PathBuf};
use tch::nn::OptimizerConfig;
use tch::{Device, Kind, Tensor};

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub epochs: usize,
    /// Pairs per batch (default 32).
    pub batch: usize,
    /// Training pairs per epoch, fresh each epoch (default 4096).
    pub pairs_per_epoch: usize,
    /// Held-out validation pairs, the same every epoch (default 512).
    pub val_pairs: usize,
    /// Peak learning rate (default 2e-3), decayed by a cosine to 5% of it.
    pub lr: f64,
    /// AdamW weight decay (default 1e-4).
    pub weight_decay: f64,
    /// Gradients are clipped to this global norm (default 5).
    pub clip_norm: f64,
    /// β of the β-NLL loss (default 0.5; 0 is the plain Gaussian NLL).
    pub nll_beta: f64,
    /// Weight of the correspondence cross-entropy beside the NLL (default 0.2; 0 turns it off).
    pub match_weight: f64,
    pub seed: u64,
    /// Threads that render pairs beside the training thread (default 1).
    pub render_threads: usize,
    /// Fit a [`ReadoutGate`] on the validation pairs after the last epoch (default true; false:
    /// the model always answers with its head).
    pub readout_gate: bool,
    pub net: SiameseConfig,
    pub pairs: PairConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            epochs: 12,
            batch: 32,
            pairs_per_epoch: 4096,
            val_pairs: 512,
            lr: 2e-3,
            weight_decay: 1e-4,
            clip_norm: 5.0,
            nll_beta: 0.5,
            match_weight: 0.2,
            seed: 1,
            render_threads: 1,
            readout_gate: true,
            net: SiameseConfig::default(),
            pairs: PairConfig::default(),
        }
    }
}

impl TrainConfig {
    pub fn validate(&self) -> Result<(), NnError> {
        let bad = |field, value: String, reason| Err(NnError::BadConfig { field, value, reason });
        if self.epochs == 0 {
            return bad("epochs", "0".into(), "must be at least 1");
        }
        if self.batch < 2 {
            return bad("batch", self.batch.to_string(), "batch norm needs at least 2");
        }
        if self.pairs_per_epoch < self.batch {
            return bad("pairs_per_epoch", self.pairs_per_epoch.to_string(), "must be at least one batch");
        }
        if self.val_pairs == 0 {
            return bad("val_pairs", "0".into(), "must be at least 1");
        }
        if self.readout_gate && self.val_pairs < READOUT_GATE_MIN_PAIRS {
            return bad(
                "val_pairs",
                self.val_pairs.to_string(),
                "the read-out gate is fitted on the validation pairs: at least 40 (or readout_gate = false)",
            );
        }
        if !(self.lr > 0.0 && self.lr < 1.0) {
            return bad("lr", self.lr.to_string(), "must be in (0, 1)");
        }
        if !(self.weight_decay >= 0.0 && self.weight_decay.is_finite()) {
            return bad("weight_decay", self.weight_decay.to_string(), "must be ≥ 0");
        }
        if !(self.clip_norm > 0.0 && self.clip_norm.is_finite()) {
            return bad("clip_norm", self.clip_norm.to_string(), "must be > 0");
        }
        if !(0.0..=1.0).contains(&self.nll_beta) {
            return bad("nll_beta", self.nll_beta.to_string(), "must be in 0..=1");
        }
        if !(self.match_weight >= 0.0 && self.match_weight.is_finite()) {
            return bad("match_weight", self.match_weight.to_string(), "must be ≥ 0");
        }
        if self.render_threads == 0 || self.render_threads > 64 {
            return bad("render_threads", self.render_threads.to_string(), "must be in 1..=64");
        }
        let ar_cam = self.pairs.width as f64 / self.pairs.height as f64;
        let ar_net = self.net.input_width as f64 / self.net.input_height as f64;
        if (ar_cam / ar_net - 1.0).abs() > 0.01 {
            return bad(
                "pairs.width/height",
                format!("{}×{}", self.pairs.width, self.pairs.height),
                "must have the network input's aspect ratio",
            );
        }
        self.net.validate()?;
        self.pairs.validate()
    }
}

/// Figures of the network on a set of pairs.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SiameseMetrics {
    pub pairs: usize,
    /// Median and 90th percentile of the translation error, % of the footprint width.
    pub median_translation_pct: f64,
    pub p90_translation_pct: f64,
    /// Median and 90th percentile of |dθ error|, degrees.
    pub median_rotation_deg: f64,
    pub p90_rotation_deg: f64,
    /// Share of |error| ≤ 1σ, per output (dx, dy, dθ) and over all three: 68.3% if calibrated.
    pub within_1sigma: [f64; 3],
    pub within_1sigma_all: f64,
    /// Mean Gaussian NLL per output (normalised units).
    pub nll: f64,
}

/// Errors of one prediction.
#[derive(Debug, Clone, Copy)]
pub struct PairError {
    /// Translation error, footprint widths; rotation error, rad.
    pub translation: f64,
    pub rotation: f64,
    /// |error| / σ per output.
    pub z: [f64; 3],
}

pub fn pair_error(p: &Pair, o: &super::SiameseOutput) -> PairError {
    let (ex, ey) = (o.dx - p.dx / p.footprint, o.dy - p.dy / p.footprint);
    let et = crate::geo::wrap_pi(o.dtheta - p.dtheta);
    PairError {
        translation: ex.hypot(ey),
        rotation: et.abs(),
        z: [ex.abs() / o.sigma[0], ey.abs() / o.sigma[1], et.abs() / o.sigma[2]],
    }
}

impl SiameseMetrics {
    pub fn of(errors: &[PairError], nll: f64) -> Self {
        let t: Vec<f64> = errors.iter().map(|e| 100.0 * e.translation).collect();
        let r: Vec<f64> = errors.iter().map(|e| e.rotation.to_degrees()).collect();
        let n = errors.len().max(1) as f64;
        let within = |k: usize| errors.iter().filter(|e| e.z[k] <= 1.0).count() as f64 / n;
        let within_1sigma = [within(0), within(1), within(2)];
        Self {
            pairs: errors.len(),
            median_translation_pct: nearest_rank(&t, 0.5),
            p90_translation_pct: nearest_rank(&t, 0.9),
            median_rotation_deg: nearest_rank(&r, 0.5),
            p90_rotation_deg: nearest_rank(&r, 0.9),
            within_1sigma,
            within_1sigma_all: within_1sigma.iter().sum::<f64>() / 3.0,
            nll,
        }
    }
}

/// Targets of a pair in the network's normalised units.
fn target(p: &Pair) -> [f32; 3] {
    [(p.dx / p.footprint) as f32, (p.dy / p.footprint) as f32, (p.dtheta / THETA_SCALE) as f32]
}

/// A batch ready for the network.
struct Batch {
    a: Tensor,
    b: Tensor,
    y: Tensor,
}

fn make_batch(net_cfg: &SiameseConfig, pairs: &[Pair]) -> Result<Batch, NnError> {
    let (w, h) = (net_cfg.input_width, net_cfg.input_height);
    let n = pairs.len() as i64;
    let mut av = Vec::with_capacity(pairs.len() * (w * h) as usize);
    let mut bv = Vec::with_capacity(av.capacity());
    let mut yv = Vec::with_capacity(3 * pairs.len());
    for p in pairs {
        av.extend(super::siamese::prepare(&p.f1, p.width, p.height, w, h)?);
        bv.extend(super::siamese::prepare(&p.f2, p.width, p.height, w, h)?);
        yv.extend(target(p));
    }
    let shape = [n, 1, h as i64, w as i64];
    Ok(Batch {
        a: Tensor::from_slice(&av).view(shape),
        b: Tensor::from_slice(&bv).view(shape),
        y: Tensor::from_slice(&yv).view([n, 3]),
    })
}

/// Gaussian negative log-likelihood, mean over the batch and the outputs (constant dropped).
pub fn gaussian_nll(mean: &Tensor, logvar: &Tensor, y: &Tensor) -> Tensor {
    ((y - mean).square() * (-logvar).exp() + logvar).mean(Kind::Float) * 0.5
}

/// β-NLL (Seitzer et al., ICLR 2022): each term of the NLL weighted by σ^(2β), the weight held
/// constant in the gradient. With β = 0 it is the NLL; with β > 0 a large predicted σ no longer
/// starves the mean of gradient (the NLL's weakness early in training).
pub fn beta_nll(mean: &Tensor, logvar: &Tensor, y: &Tensor, beta: f64) -> Tensor {
    let w = (logvar.detach() * beta).exp();
    ((y - mean).square() * (-logvar).exp() + logvar).multiply(&w).mean(Kind::Float) * 0.5
}

/// SplitMix64 of (seed, epoch, index): the seed of one pair.
pub fn pair_seed(seed: u64, epoch: u64, index: u64) -> u64 {
    let mut z = seed ^ epoch.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ index.wrapping_mul(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Renders pairs `range` of `epoch` with `threads` threads (in order).
pub fn render_pairs(
    sampler: &PairSampler,
    seed: u64,
    epoch: u64,
    range: std::ops::Range<u64>,
    threads: usize,
) -> Result<Vec<Pair>, NnError> {
    let idx: Vec<u64> = range.collect();
    if threads <= 1 || idx.len() < 2 {
        return idx.iter().map(|&i| sampler.sample(pair_seed(seed, epoch, i))).collect();
    }
    let chunk = idx.len().div_ceil(threads);
    std::thread::scope(|s| {
        let handles: Vec<_> = idx
            .chunks(chunk)
            .map(|c| {
                s.spawn(move || {
                    c.iter()
                        .map(|&i| sampler.sample(pair_seed(seed, epoch, i)))
                        .collect::<Result<Vec<_>, _>>()
                })
            })
            .collect();
        let mut out = Vec::with_capacity(idx.len());
        for h in handles {
            out.extend(h.join().expect("a pair renderer panicked")?);
        }
        Ok(out)
    })
}

/// Evaluates the network on pairs (batches of 64).
pub fn evaluate(
    net: &SiameseDisplacementNet,
    pairs: &[Pair],
) -> Result<(SiameseMetrics, Vec<PairError>), NnError> {
    let mut errors = Vec::with_capacity(pairs.len());
    let mut nll_sum = 0.0;
    for (p, r) in pairs.iter().zip(readouts(net, pairs)?) {
        let o = r.gated(net.readout_gate.as_ref());
        let t = target(p);
        let m = [o.dx, o.dy, o.dtheta / THETA_SCALE];
        let s = [o.sigma[0], o.sigma[1], o.sigma[2] / THETA_SCALE];
        for k in 0..3 {
            let lv = 2.0 * s[k].ln();
            nll_sum += 0.5 * ((t[k] as f64 - m[k]).powi(2) / (s[k] * s[k]) + lv);
        }
        errors.push(pair_error(p, &o));
    }
    let nll = nll_sum / (3.0 * pairs.len().max(1) as f64);
    Ok((SiameseMetrics::of(&errors, nll), errors))
}

/// One epoch's record.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct EpochRecord {
    pub epoch: usize,
    pub train_nll: f64,
    pub lr: f64,
    pub seconds: f64,
    pub val: SiameseMetrics,
}

/// What a checkpoint's card holds besides the model's.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct TrainState {
    pub config: TrainConfig,
    pub map: String,
    /// Epochs done.
    pub epoch: usize,
    pub history: Vec<EpochRecord>,
    /// Best validation median translation error so far, and its epoch.
    pub best_epoch: usize,
    pub best_median_translation_pct: f64,
    pub device: String,
    pub threads: i32,
    pub command: String,
}

/// The checkpoint written beside `out` after every epoch: `NAME.ckpt.safetensors` (+ `.json`).
pub fn checkpoint_path(out: &Path) -> PathBuf {
    out.with_extension("ckpt.safetensors")
}

/// Progress callbacks of [`train`]: a batch done (index within the epoch, running loss) and an
/// epoch done.
pub trait Progress {
    fn epoch_start(&mut self, _epoch: usize, _batches: usize) {}
    fn batch(&mut self, _batch: usize, _loss: f64) {}
    fn epoch_end(&mut self, _rec: &EpochRecord) {}
}

impl Progress for () {}

/// Trains (or, with `resume`, continues from the checkpoint beside `out`) and writes the best
/// model (by validation median translation error) to `out`.
pub fn train(
    map: &dyn MapSource,
    cfg: &TrainConfig,
    device: Device,
    out: &Path,
    resume: bool,
    command: &str,
    progress: &mut dyn Progress,
) -> Result<TrainState, NnError> {
    cfg.validate()?;
    let ckpt = checkpoint_path(out);
    tch::manual_seed(cfg.seed as i64);
    let mut net = SiameseDisplacementNet::new(cfg.net, device)?;
    let mut state = if resume {
        let (loaded, card) = SiameseDisplacementNet::load(&ckpt, device)?;
        let st: TrainState = serde_json::from_value(card.training.clone()).map_err(|e| NnError::File {
            path: super::siamese::card_path(&ckpt),
            reason: format!("not a training checkpoint: {e}"),
        })?;
        if st.config.net != cfg.net || st.config.pairs != cfg.pairs || st.config.seed != cfg.seed {
            return Err(NnError::File {
                path: super::siamese::card_path(&ckpt),
                reason: "the checkpoint was trained with another network, pair or seed configuration".into(),
            });
        }
        net = loaded;
        TrainState { config: cfg.clone(), command: command.into(), ..st }
    } else {
        TrainState {
            config: cfg.clone(),
            map: map.name(),
            epoch: 0,
            history: Vec::new(),
            best_epoch: 0,
            best_median_translation_pct: f64::INFINITY,
            device: format!("{device:?}"),
            threads: tch::get_num_threads(),
            command: command.into(),
        }
    };
    let train_sampler = PairSampler::new(map, cfg.pairs, Region::Train)?;
    // Validation pairs: their own seed space, rendered once.
    let val = validation_pairs(map, cfg)?;
    let mut opt = tch::nn::adamw(0.9, 0.999, cfg.weight_decay).build(net.var_store(), cfg.lr)?;
    let batches = cfg.pairs_per_epoch / cfg.batch;
    for epoch in state.epoch + 1..=cfg.epochs {
        let t0 = std::time::Instant::now();
        let frac = (epoch - 1) as f64 / cfg.epochs.max(2) as f64;
        let lr = cfg.lr * (0.05 + 0.95 * 0.5 * (1.0 + (std::f64::consts::PI * frac).cos()));
        opt.set_lr(lr);
        progress.epoch_start(epoch, batches);
        let mut loss_sum = 0.0;
        // Render batch k+1 while batch k trains.
        let render = |k: usize| {
            let r = (k * cfg.batch) as u64..((k + 1) * cfg.batch) as u64;
            render_pairs(&train_sampler, cfg.seed, epoch as u64, r, cfg.render_threads)
                .and_then(|p| make_batch(&cfg.net, &p))
        };
        let mut next = Some(render(0)?);
        for k in 0..batches {
            let batch = next.take().expect("a batch is ready");
            let (b, rendered) = std::thread::scope(|s| {
                let h = (k + 1 < batches).then(|| s.spawn(|| render(k + 1)));
                let a = batch.a.to_device(device);
                let bb = batch.b.to_device(device);
                let y = batch.y.to_device(device);
                // Teacher forcing: match under the hypothesis nearest the truth, and train the
                // hypothesis scores to pick it.
                let k_true = net.true_hypothesis(&y);
                let f = net.forward_full(&a, &bb, true, Some(&k_true));
                let sel = f.hyp_logits.cross_entropy_for_logits(&k_true);
                let (idx, inside) = net.match_targets(&y, &f.chosen);
                let nll = beta_nll(&f.mean, &f.logvar, &y, cfg.nll_beta);
                // Correspondence loss: cross-entropy of each frame-1 cell's match distribution
                // against the cell it truly falls in (cells that leave frame 2 excluded).
                let lp = (f.prob.gather(2, &idx.unsqueeze(2), false).squeeze_dim(2) + 1e-8).log();
                let ce = -(lp * &inside).sum(Kind::Float) / (inside.sum(Kind::Float) + 1.0);
                let loss = nll + (ce + sel) * cfg.match_weight;
                opt.backward_step_clip_norm(&loss, cfg.clip_norm);
                (loss.double_value(&[]), h.map(|h| h.join().expect("the pair renderer panicked")))
            });
            if !b.is_finite() {
                return Err(NnError::Diverged { epoch, batch: k, loss: b });
            }
            if let Some(r) = rendered {
                next = Some(r?);
            }
            loss_sum += b;
            progress.batch(k, loss_sum / (k + 1) as f64);
        }
        let (vm, _) = evaluate(&net, &val)?;
        let rec = EpochRecord {
            epoch,
            train_nll: loss_sum / batches as f64,
            lr,
            seconds: t0.elapsed().as_secs_f64(),
            val: vm,
        };
        progress.epoch_end(&rec);
        state.history.push(rec);
        state.epoch = epoch;
        if vm.median_translation_pct < state.best_median_translation_pct {
            state.best_median_translation_pct = vm.median_translation_pct;
            state.best_epoch = epoch;
            net.save(out, serde_json::to_value(&state).expect("state serialises"))?;
        }
        net.save(&ckpt, serde_json::to_value(&state).expect("state serialises"))?;
    }
    if cfg.readout_gate && state.best_epoch > 0 {
        let (mut best, _) = SiameseDisplacementNet::load(out, device)?;
        best.readout_gate = Some(fit_readout_gate(&best, &val, cfg.seed)?);
        best.write_readout_gate(out)?;
    }
    Ok(state)
}

/// The network's raw read-outs of `pairs`, prepared and run 64 at a time.
fn readouts(net: &SiameseDisplacementNet, pairs: &[Pair]) -> Result<Vec<Readout>, NnError> {
    let mut reads = Vec::with_capacity(pairs.len());
    for chunk in pairs.chunks(64) {
        let prepared = chunk
            .iter()
            .map(|p| Ok((net.prepare(&p.f1, p.width, p.height)?, net.prepare(&p.f2, p.width, p.height)?)))
            .collect::<Result<Vec<_>, NnError>>()?;
        reads.extend(net.readout_prepared(&prepared)?);
    }
    Ok(reads)
}

/// Fewest pairs a [`ReadoutGate`] is fitted on.
pub const READOUT_GATE_MIN_PAIRS: usize = 40;

/// The validation pairs of a training configuration (held-out region, the validation's own
/// seed space: the pairs `train` validates on and fits the [`ReadoutGate`] on).
pub fn validation_pairs(map: &dyn MapSource, cfg: &TrainConfig) -> Result<Vec<Pair>, NnError> {
    let sampler = PairSampler::new(map, cfg.pairs, Region::HeldOut)?;
    render_pairs(&sampler, cfg.seed, u64::MAX, 0..cfg.val_pairs as u64, cfg.render_threads.max(2))
}

/// Fits a [`ReadoutGate`] on `pairs` (the validation pairs: post-hoc, like a calibration; the
/// evaluations draw other pairs). The threshold on the trained fit's residual is, among 0
/// (never the read-out), the 2.5%, 5%, … 97.5% quantiles of the residuals and ∞ (always), the
/// one of least median rotation error whose 90th-percentile rotation error is no worse than
/// the head's alone (the read-out's answers have the heavier tail). The σ scale then makes 68.3%
/// of the read-out's answers fall inside 1σ, per output; with fewer than 20 such answers there
/// is nothing to scale it on and the gate never opens.
pub fn fit_readout_gate(
    net: &SiameseDisplacementNet,
    pairs: &[Pair],
    seed: u64,
) -> Result<ReadoutGate, NnError> {
    if pairs.len() < READOUT_GATE_MIN_PAIRS {
        return Err(NnError::BadConfig {
            field: "val_pairs",
            value: pairs.len().to_string(),
            reason: "the read-out gate needs at least 40 pairs",
        });
    }
    let reads = readouts(net, pairs)?;
    let rotation = |gate: Option<&ReadoutGate>| {
        let e: Vec<f64> = pairs
            .iter()
            .zip(&reads)
            .map(|(p, r)| crate::geo::wrap_pi(r.gated(gate).dtheta - p.dtheta).abs().to_degrees())
            .collect();
        (nearest_rank(&e, 0.5), nearest_rank(&e, 0.9))
    };
    let rms: Vec<f64> = reads.iter().map(|r| r.fit_rms).filter(|v| v.is_finite()).collect();
    let mut candidates = vec![0.0];
    candidates.extend((1..40).map(|k| nearest_rank(&rms, k as f64 / 40.0)));
    candidates.push(f64::MAX);
    let (med_h, p90_h) = rotation(None);
    let mut gate = ReadoutGate {
        max_fit_rms: 0.0,
        sigma_scale: [1.0; 3],
        pairs: pairs.len(),
        seed,
        readout_share: 0.0,
        median_rotation_head_deg: med_h,
        median_rotation_gated_deg: med_h,
        p90_rotation_head_deg: p90_h,
        p90_rotation_gated_deg: p90_h,
    };
    for c in candidates {
        let g = ReadoutGate { max_fit_rms: c, ..gate };
        let (med, p90) = rotation(Some(&g));
        if med < gate.median_rotation_gated_deg && p90 <= p90_h {
            gate = ReadoutGate { median_rotation_gated_deg: med, p90_rotation_gated_deg: p90, ..g };
        }
    }
    // σ of the read-out's answers.
    let taken: Vec<(&Pair, &Readout)> =
        pairs.iter().zip(&reads).filter(|(_, r)| r.fit_rms <= gate.max_fit_rms).collect();
    if taken.len() < 20 {
        // Too few answers to scale σ on: no gate.
        return Ok(ReadoutGate {
            max_fit_rms: 0.0,
            median_rotation_gated_deg: med_h,
            p90_rotation_gated_deg: p90_h,
            ..gate
        });
    }
    gate.readout_share = taken.len() as f64 / pairs.len() as f64;
    for k in 0..3 {
        let z: Vec<f64> = taken.iter().map(|(p, r)| pair_error(p, &r.fit).z[k]).collect();
        let q = nearest_rank(&z, 0.6827);
        if q.is_finite() && q > 0.0 {
            gate.sigma_scale[k] = q;
        }
    }
    Ok(gate)
}
