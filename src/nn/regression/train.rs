use super::*;

/// The loss of a batch: `o` [N, 5] from [`RegressionNet::forward_t`], `y` [N, 2] normalised
/// targets. The NLL is per view (both coordinates together), with ln 2π dropped.
pub fn loss(o: &Tensor, y: &Tensor, kind: Loss) -> Tensor {
    let d = y - o.narrow(1, 0, 2);
    match kind {
        Loss::Mse => d.square().sum_dim_intlist([1i64].as_slice(), false, Kind::Float).mean(Kind::Float),
        Loss::Euclidean => (d.square().sum_dim_intlist([1i64].as_slice(), false, Kind::Float) + 1e-12)
            .sqrt()
            .mean(Kind::Float),
        Loss::Nll => {
            let ls = o.narrow(1, 2, 2);
            let z = &d * (-&ls).exp();
            let (zx, zy) = (z.narrow(1, 0, 1), z.narrow(1, 1, 1));
            let rho = o.narrow(1, 4, 1);
            let q = (-rho.square() + 1.0).clamp_min(1e-6);
            let m = (zx.square() - &rho * &zx * &zy * 2.0 + zy.square()) / (&q * 2.0);
            (ls.sum_dim_intlist([1i64].as_slice(), true, Kind::Float) + q.log() * 0.5 + m).mean(Kind::Float)
        }
    }
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RegressionTrainConfig {
    pub epochs: usize,
    /// Views per batch (default 32).
    pub batch: usize,
    /// Camera views of the other date validated after every epoch, and the temperature is
    /// fitted on (default 400).
    pub val_views: usize,
    /// Peak learning rate (default 1e-3), cosine-decayed to 5% of it.
    pub lr: f64,
    /// Adam's L2 weight decay (default 0).
    pub weight_decay: f64,
    pub clip_norm: f64,
    pub loss: Loss,
    /// Compass error of the training views, degrees (uniform ±; default 3) and altimeter
    /// scale error (±; default 0.02): the camera path's, so that the views look like queries.
    pub max_heading_error_deg: f64,
    pub max_scale_error: f64,
    /// Photometric effects of the training views (default clean: the bank views stand for the
    /// carried map, as the retrieval references do; with the frozen descriptor, views under the
    /// VO mix made worse prototypes, measured in docs/regression.md).
    pub effects: Effects,
    /// Fraction of the area's east–west extent, in the east, where the camera date is never
    /// trained on (default 0.35, the retrieval split): a checkerboard of 100 m squares there
    /// splits it into the validation (and calibration) views and the test of `eval regress`.
    pub held_out: f64,
    /// Share of each batch drawn from the camera date west of the held-out part, through the
    /// camera path (full frame, compass, altimeter, north-up); the rest are views of the
    /// carried map anywhere (default 0: the carried map alone; with half the batch from the
    /// camera date west of the split, the other date's held-out error doubled, 52 → 104 m
    /// median: the head learnt to recognise the date before the place).
    pub camera_share: f64,
    /// Matching pairs the head's whitening is learnt from (with the frozen descriptor and
    /// `net.whitening` > 0): camera views of the other date west of the held-out part, through
    /// the camera path with the validation camera's effects (and the card's flat field), each
    /// with the carried map's clean north-up view of the same place. The whitening then whitens
    /// their differences ([`crate::whiten::fit_matched`]): what the date and the camera change
    /// weighs little in the anchors' cosine (default 8 000, 1.5–2 min of rendering on 2 cores;
    /// docs/regression.md). 0: the PCA whitening of the bank's views. A settings file that
    /// leaves it out gets the default, as for every other field.
    pub matched_pairs: usize,
    pub seed: u64,
    /// The place descriptor model the head reads, frozen (its backbone, GeM p and FC; the same
    /// width and view): required (`train regress` names fixtures/models/retrieval.safetensors
    /// unless told).
    pub init_backbone: Option<PathBuf>,
    /// The training views rendered once, whose descriptors the head trains on for `epochs`
    /// passes (default 24 576).
    pub bank_views: usize,
    /// The σ recalibration fitted at the end, on the validation views read with the card's
    /// looks (default quantile, the shipped cards'). During training each kept epoch gets the
    /// spread's normal, read without the looks.
    pub calibration: CalibrationMode,
    /// The fix source's deployed-camera stage fitted at the end ([`DeployedScale`]; default
    /// the clean camera of the simulated flights, the fix source's 60 m limit and the
    /// filter's 5σ gate); none leaves the card without one.
    pub deployed: Option<DeployedFit>,
    pub net: RegressionConfig,
    /// The validation camera (default 320×240, 60°, 135–160 m AGL, retrieval's).
    pub camera: CameraSampling,
}

impl Default for RegressionTrainConfig {
    fn default() -> Self {
        Self {
            epochs: 10,
            batch: 64,
            val_views: 400,
            lr: 1e-3,
            weight_decay: 0.0,
            clip_norm: 5.0,
            loss: Loss::Nll,
            max_heading_error_deg: 3.0,
            max_scale_error: 0.02,
            effects: Effects::Clean,
            held_out: 0.35,
            camera_share: 0.0,
            matched_pairs: 8_000,
            seed: 1,
            init_backbone: None,
            net: RegressionConfig::default(),
            bank_views: 24_576,
            calibration: CalibrationMode::Quantile,
            deployed: Some(DeployedFit::default()),
            camera: CameraSampling::default(),
        }
    }
}

impl RegressionTrainConfig {
    pub fn validate(&self) -> Result<(), NnError> {
        let bad = |field, value: String, reason| Err(NnError::BadConfig { field, value, reason });
        if self.epochs == 0 {
            return bad("epochs", "0".into(), "must be at least 1");
        }
        if !(2..=512).contains(&self.batch) {
            return bad("batch", self.batch.to_string(), "must be in 2..=512 (batch norm needs 2)");
        }
        if self.val_views < 10 {
            return bad("val_views", self.val_views.to_string(), "must be at least 10");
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
        if !(0.0..=45.0).contains(&self.max_heading_error_deg) {
            return bad("max_heading_error_deg", self.max_heading_error_deg.to_string(), "must be in 0..=45");
        }
        if !(0.0..0.5).contains(&self.max_scale_error) {
            return bad("max_scale_error", self.max_scale_error.to_string(), "must be in [0, 0.5)");
        }
        if !(self.held_out > 0.0 && self.held_out < 1.0) {
            return bad("held_out", self.held_out.to_string(), "must be in (0, 1)");
        }
        if self.init_backbone.is_none() {
            return bad(
                "init_backbone",
                "none".into(),
                "the head reads a frozen place descriptor: name its model",
            );
        }
        if self.bank_views < self.batch {
            return bad("bank_views", self.bank_views.to_string(), "must hold at least one batch");
        }
        if self.matched_pairs > 0 && self.matched_pairs <= self.net.descriptor_dim as usize {
            return bad(
                "matched_pairs",
                self.matched_pairs.to_string(),
                "a learnt whitening needs more pairs than the descriptor has dimensions",
            );
        }
        if !(0.0..=1.0).contains(&self.camera_share) {
            return bad("camera_share", self.camera_share.to_string(), "must be in [0, 1]");
        }
        self.net.validate()?;
        self.camera.validate()
    }
}

/// One epoch's record.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct RegressionEpoch {
    pub epoch: usize,
    pub train_loss: f64,
    pub lr: f64,
    pub seconds: f64,
    /// Camera views of the other date in the validation part (the model selection).
    pub val: RegressionMetrics,
    /// The same places' views of the carried map's date through the camera path: what the
    /// network learnt of the area, without the change of date.
    pub val_same_date: RegressionMetrics,
}

/// What a checkpoint's card holds besides the model's.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct RegressionTrainState {
    pub config: RegressionTrainConfig,
    pub map: String,
    pub camera_map: String,
    pub epoch: usize,
    pub history: Vec<RegressionEpoch>,
    /// Best validation mean error so far (m) and its epoch.
    pub best_epoch: usize,
    pub best_mean_m: f64,
    pub device: String,
    pub threads: i32,
    pub command: String,
}

pub trait RegressionProgress: Progress {
    fn regression_epoch_end(&mut self, _rec: &RegressionEpoch) {}
}

impl RegressionProgress for () {}

pub fn checkpoint_path(out: &Path) -> PathBuf {
    out.with_extension("ckpt.safetensors")
}

/// The seed space of the validation views (the test views of `eval regress` use another).
pub const VAL_SEED: u64 = 0x7A11_DA7E;

/// Trains on views of `map` (the carried reference), validates on camera views of
/// `camera_map` after every epoch, and keeps the best epoch (validation mean error) at `out`.
/// The epochs read the views without the looks of `cfg.net` (mirror images, quarter turns)
/// and without the refinement: those read the trained anchors, so they are fitted at the end
/// ([`finish`]). For the NLL loss the kept head then gets its looks' prototypes on `map`, the
/// σ recalibration on the validation views ([`recalibrate`], `cfg.calibration`) and the fix
/// source's deployed-camera stage (`cfg.deployed`, [`DeployedScale`]).
#[allow(clippy::too_many_arguments)]
pub fn train(
    map: &dyn MapSource,
    camera_map: &dyn MapSource,
    cfg: &RegressionTrainConfig,
    device: Device,
    out: &Path,
    resume: bool,
    command: &str,
    progress: &mut dyn RegressionProgress,
) -> Result<RegressionTrainState, NnError> {
    cfg.validate()?;
    let ckpt = checkpoint_path(out);
    let roi = Roi::new(common_bounds(map, camera_map)?);
    tch::manual_seed(cfg.seed as i64);
    let mut net = RegressionNet::new(trained_reading(&cfg.net), roi, device)?;
    let state = if resume {
        let (loaded, card) = RegressionNet::load(&ckpt, device)?;
        let st: RegressionTrainState =
            serde_json::from_value(card.training.clone()).map_err(|e| NnError::File {
                path: ckpt.with_extension("json"),
                reason: format!("not a regression training checkpoint: {e}"),
            })?;
        if st.config.net != cfg.net || st.config.seed != cfg.seed || st.config.loss != cfg.loss {
            return Err(NnError::File {
                path: ckpt.with_extension("json"),
                reason: "the checkpoint was trained with another network, loss or seed".into(),
            });
        }
        net = loaded;
        RegressionTrainState { config: cfg.clone(), command: command.into(), ..st }
    } else {
        if let Some(p) = &cfg.init_backbone {
            net.init_backbone_from(p)?;
        }
        RegressionTrainState {
            config: cfg.clone(),
            map: map.name(),
            camera_map: camera_map.name(),
            epoch: 0,
            history: Vec::new(),
            best_epoch: 0,
            best_mean_m: f64::INFINITY,
            device: format!("{device:?}"),
            threads: tch::get_num_threads(),
            command: command.into(),
        }
    };
    let regions = Regions::of(&roi, cfg.held_out, cfg.net.view_m);
    let val = ViewSet::sample_part(
        camera_map,
        &regions,
        Part::Validation,
        cfg.camera,
        &cfg.net,
        cfg.seed ^ VAL_SEED,
        cfg.val_views,
    )?;
    let val_same = ViewSet::sample_part(
        map,
        &regions,
        Part::Validation,
        cfg.camera,
        &cfg.net,
        cfg.seed ^ VAL_SEED ^ 0x5A3E,
        cfg.val_views / 2,
    )?;
    let matched = if state.epoch == 0 { matched_pair_inputs(map, camera_map, &regions, cfg)? } else { None };
    let cam_sampler = ViewSampler::new(camera_map, cfg.camera, camera_map.bounds())?;
    let mut opt = nn::adam(0.9, 0.999, cfg.weight_decay).build(net.var_store(), cfg.lr)?;
    let s = cfg.net.input as i64;
    let n_cam = (cfg.camera_share * cfg.batch as f64).round() as u64;
    let make = |epoch: u64, k: u64| -> Result<(Tensor, Tensor), NnError> {
        let mut xs = Vec::with_capacity(cfg.batch * (s * s) as usize);
        let mut ys = Vec::with_capacity(cfg.batch * 2);
        for i in 0..cfg.batch as u64 {
            let seed = pair_seed(cfg.seed, epoch, k * 4096 + i);
            if i < n_cam {
                let v = cam_sampler.sample(seed, Some(regions.train_camera))?;
                xs.extend(camera_input(&cfg.net, &v)?);
                let (x, y) = roi.normalise(v.position);
                ys.extend([x as f32, y as f32]);
            } else {
                let (v, y) = training_view(map, &roi, cfg, seed)?;
                xs.extend(v);
                ys.extend(y);
            }
        }
        let b = cfg.batch as i64;
        Ok((Tensor::from_slice(&xs).view([b, 1, s, s]), Tensor::from_slice(&ys).view([b, 2])))
    };
    let state = train_head(
        &mut net,
        &mut opt,
        &make,
        matched.as_ref(),
        &val,
        &val_same,
        cfg,
        out,
        &ckpt,
        state,
        progress,
    )?;
    finish(out, map, camera_map, cfg, state)
}

/// How the epochs read the views: `net` without its looks and refinement.
pub(super) fn trained_reading(net: &RegressionConfig) -> RegressionConfig {
    RegressionConfig { mirror_weight: 0.0, turn_weight: 0.0, refine_scale: 0.0, ..*net }
}

/// Seeds of the matched pairs' camera views (`seed ^ PAIRS_SEED`).
pub const PAIRS_SEED: u64 = 0x9A1E_5EED;

/// The matched pairs' prepared inputs ([`RegressionTrainConfig::matched_pairs`]), [M, 1, S, S]
/// each: camera views west of the held-out part, and the carried map's clean north-up views
/// of the same places (places whose view falls off the carried map's data are left out).
/// None without matched pairs or a whitening.
pub(super) fn matched_pair_inputs(
    map: &dyn MapSource,
    camera_map: &dyn MapSource,
    regions: &Regions,
    cfg: &RegressionTrainConfig,
) -> Result<Option<(Tensor, Tensor)>, NnError> {
    if cfg.matched_pairs == 0 || cfg.net.whitening <= 0.0 {
        return Ok(None);
    }
    let net = RegressionConfig { side_discs: false, ..cfg.net };
    let set = ViewSet::sample(
        camera_map,
        regions.train_camera,
        cfg.camera,
        &net,
        cfg.seed ^ PAIRS_SEED,
        cfg.matched_pairs,
    )?;
    let vc = cfg.net.view();
    let sp = vc.sample_px();
    let (mut q, mut r) = (Vec::new(), Vec::new());
    for (v, input) in set.views.iter().zip(set.inputs) {
        let req = RenderRequest::north_up(v.position, sp, sp, vc.view_m / sp as f64);
        match map.render(&req) {
            Ok(w) => {
                r.push(prepare_view(&vc, &w.data)?);
                q.push(input);
            }
            Err(MapError::OutsideMap { .. }) => continue,
            Err(e) => return Err(e.into()),
        }
    }
    Ok(Some((views_batch(&q, cfg.net.input)?, views_batch(&r, cfg.net.input)?)))
}

/// The end of a training run, for the NLL loss: the kept head read as `cfg.net` says (its
/// looks' prototypes fitted on `map`, the carried map, and its refinement), recalibrated on its
/// validation views by `cfg.calibration` where that reading or mode differs from the epochs',
/// then the fix-source stage for the deployed camera on its validation places. A head so poor
/// that no view passes the fix source's limit keeps no stage (the fix source then uses the
/// calibrated σ as it is), which the card shows.
pub(super) fn finish(
    out: &Path,
    map: &dyn MapSource,
    camera_map: &dyn MapSource,
    cfg: &RegressionTrainConfig,
    state: RegressionTrainState,
) -> Result<RegressionTrainState, NnError> {
    if cfg.loss != Loss::Nll || state.best_epoch == 0 {
        return Ok(state);
    }
    if trained_reading(&cfg.net) != cfg.net || cfg.calibration != CalibrationMode::Spread {
        let reading = Reading {
            carried: Some(map),
            mirror_weight: Some(cfg.net.mirror_weight),
            turn_weight: Some(cfg.net.turn_weight),
            refine_scale: Some(cfg.net.refine_scale),
            refine_radius_m: Some(cfg.net.refine_radius_m),
        };
        recalibrate(out, camera_map, cfg.calibration, None, reading)?;
    }
    if let Some(d) = cfg.deployed {
        match fit_deployed(out, camera_map, d) {
            Ok(_) | Err(NnError::NothingToFit { .. }) => {}
            Err(e) => return Err(e),
        }
    }
    Ok(state)
}

/// [`bank_features`] before the whitening.
pub(super) fn bank_raw_features(net: &RegressionNet, x: &Tensor) -> Tensor {
    in_chunks(x, |c| net.raw_features_t(&c.to_device(net.device()), false))
}

/// Pooled backbone features of prepared views, 256 at a time, no gradient, batch norm in
/// evaluation mode.
pub(super) fn bank_features(net: &RegressionNet, x: &Tensor) -> Tensor {
    in_chunks(x, |c| net.features_t(&c.to_device(net.device()), false))
}

/// `f` over `x` [N, …] 256 rows at a time, without gradient, the results concatenated.
pub(super) fn in_chunks(x: &Tensor, f: impl Fn(&Tensor) -> Tensor) -> Tensor {
    let n = x.size()[0];
    let mut parts = Vec::new();
    let mut i = 0;
    while i < n {
        let m = (n - i).min(256);
        parts.push(tch::no_grad(|| f(&x.narrow(0, i, m))));
        i += m;
    }
    Tensor::cat(&parts, 0)
}

/// What the head reads of a view set, computed once for the calibration's many scales (and
/// `eval regress`'s raw and calibrated readings): the features of its views, or with side
/// discs their combined logits and familiarity. The logit scale is applied after it.
pub(crate) enum HeadInput {
    Features(Tensor),
    Logits(Tensor, Tensor),
}

pub(crate) fn head_input(net: &RegressionNet, set: &ViewSet) -> Result<HeadInput, NnError> {
    Ok(match &set.discs {
        Some(d) if net.uses_side_discs() => {
            let (l, fam) = net.disc_logits(d)?;
            HeadInput::Logits(l, fam)
        }
        _ => HeadInput::Features(bank_features(net, &views_batch(&set.inputs, net.config.input)?)),
    })
}

pub(crate) fn score_input(
    net: &RegressionNet,
    input: &HeadInput,
    set: &ViewSet,
) -> Result<Vec<Scored>, NnError> {
    match input {
        HeadInput::Features(f) => score_features(net, f, set),
        HeadInput::Logits(l, fam) => {
            let o = tch::no_grad(|| net.head_from_logits_t(l, fam));
            scored_outputs(net, &o, set)
        }
    }
}

/// Scores the head on precomputed features of a view set.
pub(super) fn score_features(net: &RegressionNet, f: &Tensor, set: &ViewSet) -> Result<Vec<Scored>, NnError> {
    let o = tch::no_grad(|| net.head_t(f, false));
    scored_outputs(net, &o, set)
}

pub(super) fn scored_outputs(net: &RegressionNet, o: &Tensor, set: &ViewSet) -> Result<Vec<Scored>, NnError> {
    let v = Vec::<f64>::try_from(o.to_kind(Kind::Double).to_device(Device::Cpu).flatten(0, -1))?;
    Ok(v.chunks(OUTPUTS)
        .zip(&set.views)
        .map(|(r, view)| scored(net, prediction_of(r), view.position))
        .collect())
}

pub(super) fn prediction_of(r: &[f64]) -> Prediction {
    Prediction { x: r[0], y: r[1], sigma_x: r[2].exp(), sigma_y: r[3].exp(), rho: r[4], familiarity: r[5] }
}

/// Columns of the network's output: μx, μy, log σx, log σy, ρ, familiarity.
pub const OUTPUTS: usize = 6;

pub(super) fn scored(net: &RegressionNet, p: Prediction, truth: LatLon) -> Scored {
    Scored::at(&net.roi, p, truth)
}

/// The training: `bank_views` training views rendered once and described by the frozen
/// backbone, then `epochs` shuffled passes of the head over them.
#[allow(clippy::too_many_arguments)]
pub(super) fn train_head(
    net: &mut RegressionNet,
    opt: &mut nn::Optimizer,
    make: &(dyn Fn(u64, u64) -> Result<(Tensor, Tensor), NnError> + Sync),
    matched: Option<&(Tensor, Tensor)>,
    val: &ViewSet,
    val_same: &ViewSet,
    cfg: &RegressionTrainConfig,
    out: &Path,
    ckpt: &Path,
    mut state: RegressionTrainState,
    progress: &mut dyn RegressionProgress,
) -> Result<RegressionTrainState, NnError> {
    let t0 = std::time::Instant::now();
    // The bank: rendered in chunks of one batch (seeds of "epoch 0"), two threads rendering
    // while the backbone describes.
    let chunks = cfg.bank_views.div_ceil(cfg.batch) as u64;
    progress.epoch_start(0, chunks as usize);
    let (mut fs, mut ys) = (Vec::new(), Vec::new());
    let mut next = Some(make(0, 0)?);
    for k in 0..chunks {
        let (x, y) = next.take().expect("a chunk is ready");
        let (f, rendered) = std::thread::scope(|sc| {
            let h = (k + 1 < chunks).then(|| sc.spawn(|| make(0, k + 1)));
            (bank_raw_features(net, &x), h.map(|h| h.join().expect("the view renderer panicked")))
        });
        fs.push(f);
        ys.push(y.to_device(net.device()));
        if let Some(r) = rendered {
            next = Some(r?);
        }
        progress.batch(k as usize, 0.0);
    }
    let (bank, targets) = (Tensor::cat(&fs, 0), Tensor::cat(&ys, 0));
    // Views of the carried map only (the first `n_cam` of each chunk are camera-date views).
    let n_cam = (cfg.camera_share * cfg.batch as f64).round() as i64;
    let refs: Vec<i64> = (0..bank.size()[0]).filter(|r| r % cfg.batch as i64 >= n_cam).collect();
    let refs = Tensor::from_slice(&refs).to_device(bank.device());
    if state.epoch == 0 {
        // The whitening, like the retrieval index's, from the carried map's statistics.
        // (Or the whitening learnt from matching pairs, centred the same way.)
        let m = matched.map(|(q, r)| (bank_raw_features(net, q), bank_raw_features(net, r)));
        net.fit_whitening(&bank.index_select(0, &refs), m.as_ref().map(|(q, r)| (q, r)))?;
    }
    let bank = net.whiten_t(&bank);
    if state.epoch == 0 {
        // Prototypes from views of the carried map only: started from camera-date views, a
        // query of that date would find its date before its place.
        net.init_anchors(&bank.index_select(0, &refs), &targets.index_select(0, &refs), cfg.seed);
    }
    let fv = bank_features(net, &views_batch(&val.inputs, cfg.net.input)?);
    let fvs = bank_features(net, &views_batch(&val_same.inputs, cfg.net.input)?);
    let bank_seconds = t0.elapsed().as_secs_f64();
    let n = bank.size()[0];
    let b = cfg.batch as i64;
    let steps = n / b;
    for epoch in state.epoch + 1..=cfg.epochs {
        let t1 = std::time::Instant::now();
        let frac = (epoch - 1) as f64 / cfg.epochs.max(2) as f64;
        let lr = cfg.lr * (0.05 + 0.95 * 0.5 * (1.0 + (std::f64::consts::PI * frac).cos()));
        opt.set_lr(lr);
        progress.epoch_start(epoch, steps as usize);
        tch::manual_seed(pair_seed(cfg.seed, epoch as u64, 0) as i64);
        let perm = Tensor::randperm(n, (Kind::Int64, net.device()));
        let mut loss_sum = 0.0;
        for k in 0..steps {
            let idx = perm.narrow(0, k * b, b);
            let o = net.head_t(&bank.index_select(0, &idx), true);
            let l = loss(&o, &targets.index_select(0, &idx), cfg.loss);
            opt.backward_step_clip_norm(&l, cfg.clip_norm);
            let l = l.double_value(&[]);
            if !l.is_finite() {
                return Err(NnError::Diverged { epoch, batch: k as usize, loss: l });
            }
            loss_sum += l;
            progress.batch(k as usize, loss_sum / (k + 1) as f64);
        }
        let sc = score_features(net, &fv, val)?;
        let rec = RegressionEpoch {
            epoch,
            train_loss: loss_sum / steps as f64,
            lr,
            seconds: t1.elapsed().as_secs_f64() + if epoch == 1 { bank_seconds } else { 0.0 },
            val: RegressionMetrics::of(&sc, &net.roi),
            val_same_date: RegressionMetrics::of(&score_features(net, &fvs, val_same)?, &net.roi),
        };
        progress.regression_epoch_end(&rec);
        let mean = rec.val.mean_m;
        state.history.push(rec);
        state.epoch = epoch;
        if mean < state.best_mean_m {
            state.best_mean_m = mean;
            state.best_epoch = epoch;
            let cal = if cfg.loss == Loss::Nll {
                Some(fit_full_calibration(net, val, CalibrationMode::Spread)?)
            } else {
                None
            };
            net.save(out, cfg.loss, cal, serde_json::to_value(&state).expect("state serialises"))?;
        }
    }
    // The bank is not kept: a resumed run renders it again (same seeds, same bank).
    net.save(ckpt, cfg.loss, None, serde_json::to_value(&state).expect("state serialises"))?;
    Ok(state)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The bivariate NLL of the loss function against its closed form, term by term, and the MSE
    /// and Euclidean losses against their definitions.
    #[test]
    fn losses_match_their_closed_forms() {
        // Two views: (μx, μy, log σx, log σy, ρ) and the targets.
        let rows = [[0.40f64, 0.55, -3.0, -2.5, 0.6], [0.70, 0.20, -4.0, -4.5, -0.3]];
        let ys = [[0.43f64, 0.50], [0.69, 0.22]];
        let o = Tensor::from_slice(&rows.concat().iter().map(|&v| v as f32).collect::<Vec<_>>()).view([2, 5]);
        let y = Tensor::from_slice(&ys.concat().iter().map(|&v| v as f32).collect::<Vec<_>>()).view([2, 2]);
        let mut nll = 0.0;
        let (mut mse, mut euc) = (0.0, 0.0);
        for (r, t) in rows.iter().zip(&ys) {
            let (sx, sy, rho) = (r[2].exp(), r[3].exp(), r[4]);
            let (dx, dy) = (t[0] - r[0], t[1] - r[1]);
            // −log N(d; 0, Σ) + log 2π, Σ = [[sx², ρ sx sy], [ρ sx sy, sy²]].
            let det = sx * sx * sy * sy * (1.0 - rho * rho);
            let inv = [[sy * sy / det, -rho * sx * sy / det], [-rho * sx * sy / det, sx * sx / det]];
            let q = dx * (inv[0][0] * dx + inv[0][1] * dy) + dy * (inv[1][0] * dx + inv[1][1] * dy);
            nll += 0.5 * det.ln() + 0.5 * q;
            mse += dx * dx + dy * dy;
            euc += (dx * dx + dy * dy).sqrt();
            // The prediction's Mahalanobis distance is the same quadratic form.
            let p = Prediction { x: r[0], y: r[1], sigma_x: sx, sigma_y: sy, rho, familiarity: 1.0 };
            assert!((p.mahalanobis2(t[0], t[1]) - q).abs() < 1e-9 * q.max(1.0));
        }
        let got = |k| loss(&o, &y, k).double_value(&[]);
        assert!((got(Loss::Nll) - nll / 2.0).abs() < 1e-4, "{} vs {}", got(Loss::Nll), nll / 2.0);
        assert!((got(Loss::Mse) - mse / 2.0).abs() < 1e-6);
        assert!((got(Loss::Euclidean) - euc / 2.0).abs() < 1e-6);
    }
}
