use super::*;

/// One prediction, in ROI-normalised units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prediction {
    pub x: f64,
    pub y: f64,
    pub sigma_x: f64,
    pub sigma_y: f64,
    pub rho: f64,
    /// How familiar the view looks: the head's largest cosine between the descriptor and a
    /// prototype. A view of another date or season that
    /// resembles no trained place scores low, and its σ deserves less trust.
    pub familiarity: f64,
}

impl Prediction {
    /// Squared Mahalanobis distance of a normalised (x, y) from this prediction.
    pub fn mahalanobis2(&self, x: f64, y: f64) -> f64 {
        let (zx, zy) = ((x - self.x) / self.sigma_x, (y - self.y) / self.sigma_y);
        let q = 1.0 - self.rho * self.rho;
        (zx * zx - 2.0 * self.rho * zx * zy + zy * zy) / q
    }
    /// The covariance in metres, (north, east) order, σ recalibrated by `cal`.
    pub fn covariance_ne(&self, roi: &Roi, cal: &Calibration) -> nalgebra::Matrix2<f64> {
        let sn = cal.sigma(self.sigma_y * roi.height_m, self.familiarity);
        let se = cal.sigma(self.sigma_x * roi.width_m, self.familiarity);
        let c = self.rho * sn * se;
        nalgebra::Matrix2::new(sn * sn, c, c, se * se)
    }
}

/// The regression network and its weights.
pub struct RegressionNet {
    pub config: RegressionConfig,
    pub roi: Roi,
    pub(super) vs: nn::VarStore,
    pub(super) backbone: Backbone,
    pub(super) gem_p: Tensor,
    /// The place descriptor's FC layer (to D, then L2 norm).
    pub(super) desc_fc: Option<nn::Linear>,
    /// The anchors' learned positions, x and y [M].
    pub(super) cells: Option<(Tensor, Tensor)>,
    /// The anchors' prototypes [M, D], log of the logit scale [1], log σ₀ [2].
    pub(super) anchors: Option<(Tensor, Tensor, Tensor)>,
    /// With `mirror_weight` > 0: the unit descriptors of the carried map's mirrored views at
    /// the anchors' places [M, D] (not trained).
    pub(super) mirror: Option<Tensor>,
    /// With `turn_weight` > 0: the unit descriptors of the carried map's views at the anchors'
    /// places, turned by each of [`TURNS`] [2M, D] (not trained).
    pub(super) turns: Option<Tensor>,
    /// The descriptor's whitening, mean [D] and matrix [D, D] (not trained: fitted on the bank),
    /// when `config.whitening` > 0.
    pub(super) whiten: Option<(Tensor, Tensor)>,
    /// FNV-1a 64 of the weights file it was loaded from (0 for a fresh network).
    pub fingerprint: u64,
    /// The descriptor model the backbone was copied from, and its fingerprint.
    pub(super) backbone_source: Option<(PathBuf, u64)>,
    /// Multiplies the anchors head's logits for the spread (a calibration's `logit_scale`;
    /// 1 = raw); the mean is the trained posterior's.
    pub(super) logit_scale: f64,
    /// The content key of the backbone's and GeM's weights ([`crate::nn::cache`]), taken at
    /// their first use; reset wherever they are loaded.
    pub(super) backbone_key: std::sync::OnceLock<crate::nn::cache::Key>,
}

/// Bounds of log σ in normalised units: e^−9 of a 1 km area is 0.1 m, e^0 the whole area.
pub(super) const LOG_SIGMA_RANGE: (f64, f64) = (-9.0, 0.0);

/// (μ, log σ, ρ) of a softmax `p` [N, K] over places at (px, py) [K], plus a spread σ₀²
/// [N or 1, 2].
pub(super) fn moments(p: &Tensor, px: &Tensor, py: &Tensor, s0: &Tensor) -> (Tensor, Tensor, Tensor) {
    let (lo, hi) = LOG_SIGMA_RANGE;
    let m = |c: &Tensor| p.matmul(&c.unsqueeze(1));
    let (mx, my) = (m(px), m(py));
    let vx = (m(&px.square()) - mx.square()).clamp_min(0.0) + s0.narrow(1, 0, 1);
    let vy = (m(&py.square()) - my.square()).clamp_min(0.0) + s0.narrow(1, 1, 1);
    let cov = m(&(px * py)) - &mx * &my;
    let rho = (cov / (&vx * &vy).sqrt()).clamp(-0.95, 0.95);
    let ls = (Tensor::cat(&[vx, vy], 1).log() * 0.5).clamp(lo, hi);
    (Tensor::cat(&[mx, my], 1), ls, rho)
}

impl RegressionNet {
    pub fn new(config: RegressionConfig, roi: Roi, device: Device) -> Result<Self, NnError> {
        config.validate()?;
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let backbone = Backbone::new(&root, config.base_channels as i64);
        let ch = backbone.out_channels;
        let gem_p = root.var("gem_p", &[1], nn::Init::Const(3.0));
        let desc_fc = Some(nn::linear(&root / "fc", ch, config.descriptor_dim as i64, Default::default()));
        let fdim = config.descriptor_dim as i64;
        let whiten = (config.whitening > 0.0).then(|| {
            let w = &root / "whiten";
            (w.zeros_no_train("mean", &[fdim]), w.zeros_no_train("matrix", &[fdim, fdim]))
        });
        let m = config.anchors as i64;
        let a = &root / "anchors";
        let w = a.var("prototypes", &[m, fdim], nn::Init::Randn { mean: 0.0, stdev: 1.0 });
        let px = a.var("x", &[m], nn::Init::Uniform { lo: 0.0, up: 1.0 });
        let py = a.var("y", &[m], nn::Init::Uniform { lo: 0.0, up: 1.0 });
        let scale = a.var("log_scale", &[1], nn::Init::Const(20f64.ln()));
        let s0 = a.var("log_sigma0", &[2], nn::Init::Const(-4.0));
        let anchors = Some((w, scale, s0));
        let cells = Some((px, py));
        let mirror = (config.mirror_weight > 0.0).then(|| a.zeros_no_train("mirror_prototypes", &[m, fdim]));
        let turns = (config.turn_weight > 0.0)
            .then(|| a.zeros_no_train("turn_prototypes", &[TURNS.len() as i64 * m, fdim]));
        Ok(Self {
            config,
            roi,
            vs,
            backbone,
            gem_p,
            desc_fc,
            cells,
            anchors,
            mirror,
            turns,
            whiten,
            fingerprint: 0,
            backbone_source: None,
            logit_scale: 1.0,
            backbone_key: std::sync::OnceLock::new(),
        })
    }

    pub fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }
    /// Multiplies the anchors head's logits for the covariance from now on (1 = the trained
    /// network); the mean stays the trained posterior's.
    pub fn set_logit_scale(&mut self, k: f64) {
        self.logit_scale = k;
    }
    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Copies the backbone's and GeM's weights from another model's file (a place descriptor
    /// model): every variable of this network whose name starts `stem`, `s1b1` … or is `gem_p`
    /// must be in the file with the same shape.
    pub fn init_backbone_from(&mut self, path: &Path) -> Result<(), NnError> {
        let file_err = |reason: String| NnError::File { path: path.into(), reason };
        let card: crate::nn::descriptor::DescriptorCard =
            crate::nn::read_card(path, crate::nn::descriptor::CARD_KIND, "place descriptor model")?;
        let v = self.config.view();
        if card.config.input != v.input || card.config.view_m != v.view_m {
            return Err(file_err(format!(
                "its views are {} px over {} m, this network's {} px over {} m: the features would not match",
                card.config.input, card.config.view_m, v.input, v.view_m
            )));
        }
        let copied = copy_tensors(&self.vs, path, |n| !is_head_var(n), false)?;
        if copied == 0 {
            return Err(file_err("no backbone tensor to copy".into()));
        }
        self.backbone_source = Some((path.to_path_buf(), crate::nn::descriptor::file_fingerprint(path)?));
        self.backbone_key = std::sync::OnceLock::new();
        Ok(())
    }

    /// The pooled backbone [N, 8c] of views [N, 1, S, S]. The backbone is frozen, so in
    /// evaluation mode this is a function of the views and its weights alone, and is kept in
    /// the cache where one is set ([`crate::nn::cache::Cache::from_env`]).
    fn pooled_t(&self, x: &Tensor, train: bool) -> Tensor {
        let compute = || gem(&self.backbone.forward_t(x, train), &self.gem_p);
        match crate::nn::cache::Cache::from_env() {
            Some(cache) if !train => {
                let weights = *self.backbone_key.get_or_init(|| {
                    crate::nn::cache::weights_key(&self.vs, |n| !is_head_var(n) && !n.starts_with("fc."))
                });
                crate::nn::cache::rows(&cache, "backbone", weights, x, compute)
            }
            _ => compute(),
        }
    }

    /// Anchors head: the prototypes and positions start from a random subset of training
    /// features and their targets (no-op for the other heads).
    pub fn init_anchors(&mut self, features: &Tensor, targets: &Tensor, seed: u64) {
        if let (Some((w, _, _)), Some((px, py))) = (&self.anchors, &self.cells) {
            tch::manual_seed(seed as i64);
            let n = features.size()[0];
            let m = w.size()[0].min(n);
            let idx = Tensor::randperm(n, (Kind::Int64, features.device())).narrow(0, 0, m);
            tch::no_grad(|| {
                w.shallow_clone().narrow(0, 0, m).copy_(&features.index_select(0, &idx));
                let t = targets.index_select(0, &idx);
                px.shallow_clone().narrow(0, 0, m).copy_(&t.select(1, 0));
                py.shallow_clone().narrow(0, 0, m).copy_(&t.select(1, 1));
            });
        }
    }
}

impl RegressionNet {
    /// The head's outputs [N, 6]: μx, μy (normalised), log σx, log σy (clamped), ρ, and the
    /// view's familiarity (see [`Prediction::familiarity`]).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        // The backbone is frozen: its batch norm reads its running statistics, in training too.
        self.head_t(&self.features_t(x, false), train)
    }

    /// The features the head reads, of views [N, 1, S, S]: the pooled backbone [N, 8c] or,
    /// with `descriptor_dim`, the unit place descriptor [N, D], whitened when the config says so.
    pub fn features_t(&self, x: &Tensor, train: bool) -> Tensor {
        self.whiten_t(&self.raw_features_t(x, train))
    }

    /// [`features_t`](Self::features_t) before the whitening.
    pub(super) fn raw_features_t(&self, x: &Tensor, train: bool) -> Tensor {
        let f = self.pooled_t(x, train);
        match &self.desc_fc {
            Some(fc) => {
                let d = f.apply(fc);
                &d / (d.norm_scalaropt_dim(2, [1i64].as_slice(), true) + 1e-12)
            }
            None => f,
        }
    }

    /// Whitened unit descriptors of unit descriptors `f` [N, D] (`f` itself without whitening).
    pub(super) fn whiten_t(&self, f: &Tensor) -> Tensor {
        match &self.whiten {
            Some((mean, matrix)) => {
                let y = (f - mean).matmul(&matrix.transpose(0, 1));
                &y / (y.norm_scalaropt_dim(2, [1i64].as_slice(), true) + 1e-12)
            }
            None => f.shallow_clone(),
        }
    }

    /// Fits the whitening on unwhitened descriptors `f` [N, D] (the bank's views of the carried
    /// map) with the retrieval index's fit ([`crate::whiten::fit`]); with `matched` (unwhitened
    /// descriptors of camera views and of the carried map at the same places, [M, D] each), the
    /// whitening learnt from those pairs instead ([`crate::whiten::fit_matched`]), centred on
    /// the bank's mean.
    pub(super) fn fit_whitening(
        &mut self,
        f: &Tensor,
        matched: Option<(&Tensor, &Tensor)>,
    ) -> Result<(), NnError> {
        let Some((mean, matrix)) = &mut self.whiten else { return Ok(()) };
        let s = self.config.whitening;
        let (n, d) = (f.size()[0], f.size()[1]);
        let rows_of =
            |t: &Tensor| Vec::<f32>::try_from(t.to_device(Device::Cpu).to_kind(Kind::Float).flatten(0, -1));
        let rows = rows_of(f)?;
        let fitted = match matched {
            None => crate::whiten::fit(&rows, d as usize, s),
            Some((q, r)) => crate::whiten::fit_matched(&rows_of(q)?, &rows_of(r)?, &rows, d as usize, s),
        };
        let what = if matched.is_some() { "matched pairs" } else { "bank views" };
        let m = matched.map_or(n, |(q, _)| q.size()[0]);
        let w = fitted.map_err(|e| {
            let (value, reason) = match e {
                crate::whiten::WhitenError::TooFewRows { .. } => {
                    (format!("{s} with {m} {what} of D {d}"), "a whitening needs more views than D")
                }
                crate::whiten::WhitenError::NoVariance => {
                    (format!("{s}"), "the descriptors (or their differences) do not vary")
                }
                _ => (format!("{s}"), "the descriptors are not finite, or the shrinkage is not positive"),
            };
            NnError::BadConfig { field: "whitening", value, reason }
        })?;
        let dev = mean.device();
        tch::no_grad(|| {
            mean.copy_(&Tensor::from_slice(&w.mean).to_device(dev));
            matrix.copy_(&Tensor::from_slice(&w.matrix).view([d, d]).to_device(dev));
        });
        Ok(())
    }

    /// The head's outputs from unit descriptors (see [`forward_t`](Self::forward_t)).
    pub fn head_t(&self, f: &Tensor, train: bool) -> Tensor {
        let Some((w, scale, _)) = &self.anchors else { unreachable!("the head has its anchors") };
        let wn = w / (w.norm_scalaropt_dim(2, [1i64].as_slice(), true) + 1e-12);
        let cos = f.matmul(&wn.transpose(0, 1));
        let familiarity = cos.amax([1i64].as_slice(), true);
        let logits = (cos * scale.exp()).dropout(self.config.dropout, train);
        let (mu, ls, rho) = self.anchors_posterior_t(&logits, !train);
        self.outputs_t(mu, ls, rho, familiarity)
    }

    /// The network's output columns ([`OUTPUTS`]) of a posterior's (μ, log σ, ρ) and the
    /// views' familiarity.
    pub(super) fn outputs_t(&self, mu: Tensor, ls: Tensor, rho: Tensor, fam: Tensor) -> Tensor {
        Tensor::cat(&[mu, ls, rho, fam], 1)
    }

    /// The anchors head's (μ, log σ, ρ) of logits over its places [N, M]: the moments of
    /// their softmax (at the calibration's logit scale) plus the learned spread σ₀². With
    /// `refine` and [`RegressionConfig::refine_scale`] > 0 the mean is the refined one
    /// ([`refined_mean_t`](Self::refined_mean_t)) and the spread its second moment about it.
    pub(super) fn anchors_posterior_t(&self, logits: &Tensor, refine: bool) -> (Tensor, Tensor, Tensor) {
        let (lo, hi) = LOG_SIGMA_RANGE;
        let (Some((_, _, s0)), Some((px, py))) = (&self.anchors, &self.cells) else {
            unreachable!("called for the anchors head only")
        };
        let p = logits.softmax(1, Kind::Float);
        let s0 = (s0.clamp(lo, hi) * 2.0).exp().unsqueeze(0);
        let (px, py) = (px.clamp(0.0, 1.0), py.clamp(0.0, 1.0));
        let refine = refine && self.config.refine_scale > 0.0;
        if !refine && self.logit_scale == 1.0 {
            return moments(&p, &px, &py, &s0);
        }
        // The mean from the trained posterior (or refined), the covariance the second moment
        // of the softened posterior (the trained one uncalibrated) about that mean.
        let (mx, my) = if refine {
            self.refined_mean_t(logits, &px, &py)
        } else {
            let m = |c: &Tensor| p.matmul(&c.unsqueeze(1));
            (m(&px), m(&py))
        };
        let ps =
            if self.logit_scale == 1.0 { p } else { (logits * self.logit_scale).softmax(1, Kind::Float) };
        let (dx, dy) = (px.unsqueeze(0) - &mx, py.unsqueeze(0) - &my);
        let sum = |t: Tensor| (&ps * t).sum_dim_intlist([1i64].as_slice(), true, Kind::Float);
        let vx = sum(dx.square()) + s0.narrow(1, 0, 1);
        let vy = sum(dy.square()) + s0.narrow(1, 1, 1);
        let cov = sum(&dx * &dy);
        let rho = (cov / (&vx * &vy).sqrt()).clamp(-0.95, 0.95);
        let ls = (Tensor::cat(&[vx, vy], 1).log() * 0.5).clamp(lo, hi);
        (Tensor::cat(&[mx, my], 1), ls, rho)
    }

    /// The refined mean [N, 1] × 2 of logits [N, M] ([`RegressionConfig::refine_scale`]): the
    /// softmax of the logits times the refinement's scale over the anchors (at `px`, `py`,
    /// normalised) within [`RegressionConfig::refine_radius_m`] of each row's most likely one.
    pub(super) fn refined_mean_t(&self, logits: &Tensor, px: &Tensor, py: &Tensor) -> (Tensor, Tensor) {
        let best = logits.argmax(1, false);
        let (cx, cy) = (px.index_select(0, &best).unsqueeze(1), py.index_select(0, &best).unsqueeze(1));
        let d2 = ((px.unsqueeze(0) - cx) * self.roi.width_m).square()
            + ((py.unsqueeze(0) - cy) * self.roi.height_m).square();
        let r = self.config.refine_radius_m;
        let w = (logits * self.config.refine_scale)
            .masked_fill(&d2.gt(r * r), f64::NEG_INFINITY)
            .softmax(1, Kind::Float);
        (w.matmul(&px.unsqueeze(1)), w.matmul(&py.unsqueeze(1)))
    }

    /// The anchors head's output ([`OUTPUTS`] columns) for logits it did not compute itself
    /// (the combined logits of [`disc_logits`](Self::disc_logits)) and the views'
    /// familiarity [N, 1]. No dropout.
    pub fn head_from_logits_t(&self, logits: &Tensor, familiarity: &Tensor) -> Tensor {
        let (mu, ls, rho) = self.anchors_posterior_t(logits, true);
        self.outputs_t(mu, ls, rho, familiarity.shallow_clone())
    }
}

impl RegressionNet {
    /// Predictions for prepared views (from [`prepare_view`] with [`RegressionConfig::view`]).
    pub fn predict(&self, views: &[Vec<f32>]) -> Result<Vec<Prediction>, NnError> {
        let mut out = Vec::with_capacity(views.len());
        for chunk in views.chunks(128) {
            let x = views_batch(chunk, self.config.input)?.to_device(self.device());
            let o = tch::no_grad(|| self.forward_t(&x, false));
            let v = Vec::<f64>::try_from(o.to_kind(Kind::Double).to_device(Device::Cpu).flatten(0, -1))?;
            out.extend(v.chunks(OUTPUTS).map(prediction_of));
        }
        Ok(out)
    }
}
