//! The Siamese displacement network: two grey frames in, the camera's motion between them out,
//! with a Gaussian uncertainty per output.
//!
//! Architecture (all sizes for the default 128×96 input):
//! - one convolutional branch, **shared weights**, run on both frames as one batch (its batch
//!   norm sees both): conv 5×5/2 → c, conv 3×3/2 → 2c, conv 3×3 → 2c, conv 3×3/2 → 4c
//!   (each conv + batch norm + ReLU), giving a 16×12 map of 4c features per frame;
//! - fusion by **concatenation and a global correlation layer**: the cosine similarity of every
//!   cell of frame 1's map with every cell of frame 2's (16·12 = 192 channels per cell of frame
//!   1), concatenated with both feature maps. The correlation makes displacement an explicit
//!   matching problem, which trains in minutes on a CPU where concatenation alone does not;
//! - a **geometric read-out**: for every cell of frame 1, a local soft arg-max over the
//!   correlation (a softmax with a learned temperature, then the mean over the 3×3 cells around
//!   its peak) gives where it lies in frame 2, with a confidence (the squared probability mass
//!   of that neighbourhood times a learned per-cell validity); a weighted 2-D Procrustes fit of those
//!   correspondences gives the rotation and translation in closed form, turned into (dx, dy, dθ)
//!   of the camera. This is the thesis's "regress (dx, dy, θ)" with the geometry built in, so
//!   the convolutions only have to learn features that match;
//! - a conv + fully connected head (conv 3×3/2 → h, conv 3×3/2 → 2h, flatten, with the
//!   geometric estimate, its total weight and its fit residual appended; FC 256, FC 6) that
//!   adds a learned correction to the geometric estimate and predicts the three log-variances;
//! - at inference, a **read-out gate** ([`ReadoutGate`], fitted after training and kept in the
//!   card): where the geometric fit is good (small residual) the answer is that fit refined by
//!   a few more robust re-weightings, with the head's σ rescaled; elsewhere the head's. The
//!   refined fit is the more precise answer wherever the frames overlap well; the head's
//!   correction pays only where they barely do.
//!
//! Outputs are normalised: dx (forward) and dy (right), body frame of frame 1, in units of the
//! frame's ground footprint width; dθ (frame 2's heading minus frame 1's) in units of
//! [`THETA_SCALE`] rad. Trained with the Gaussian negative log-likelihood (nn::train).

use super::NnError;
use std::path::{Path, PathBuf};
use tch::nn;
use tch::{Device, Kind, Tensor};

/// Turn hypotheses, degrees: frame 2 is matched turned by each, and the best-supported one is
/// kept, so that the features only have to match within ±10° of a ±30° range.
pub const HYPOTHESES_DEG: [f64; 3] = [-20.0, 0.0, 20.0];
/// Unit of the network's dθ output, rad (30°, the training range).
pub const THETA_SCALE: f64 = std::f64::consts::FRAC_PI_6;
/// The card's `kind` for this network.
pub const CARD_KIND: &str = "pilotage.siamese-displacement";
/// Log-variances are clamped to this range (σ from 0.0009 to 20 footprints / 600°), which keeps
/// the NLL finite on outliers early in training.
const LOGVAR_RANGE: (f64, f64) = (-14.0, 6.0);

/// Architecture of the network. Part of the model card: a file trained with other values does
/// not load.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiameseConfig {
    /// Network input, px (frames are area-resampled to it). Default 128×96 (4:3).
    pub input_width: u32,
    pub input_height: u32,
    /// Channels of the first branch layer, c (default 16).
    pub base_channels: u32,
    /// Channels of the first head layer, h (default 96).
    pub head_channels: u32,
}

impl Default for SiameseConfig {
    fn default() -> Self {
        Self { input_width: 128, input_height: 96, base_channels: 16, head_channels: 96 }
    }
}

impl SiameseConfig {
    pub fn validate(&self) -> Result<(), NnError> {
        for (field, v) in [("input_width", self.input_width), ("input_height", self.input_height)] {
            if v < 32 || v % 16 != 0 || v > 1024 {
                return Err(NnError::BadConfig {
                    field,
                    value: v.to_string(),
                    reason: "must be a multiple of 16 in 32..=1024",
                });
            }
        }
        for (field, v) in [("base_channels", self.base_channels), ("head_channels", self.head_channels)] {
            if !(4..=512).contains(&v) {
                return Err(NnError::BadConfig { field, value: v.to_string(), reason: "must be in 4..=512" });
            }
        }
        Ok(())
    }
    /// Cells of the branch's output map (input / 8 per side).
    fn cells(&self) -> (i64, i64) {
        (self.input_width as i64 / 8, self.input_height as i64 / 8)
    }
}

/// The JSON card beside the weights.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct ModelCard {
    pub kind: String,
    /// [`super::CARD_FORMAT`], checked on load.
    pub format: u32,
    pub config: SiameseConfig,
    /// How it was trained and what it reached (free-form; written by nn::train).
    #[serde(default)]
    pub training: serde_json::Value,
    /// Where the predictions are the read-out's own (absent: always the head's; see
    /// [`ReadoutGate`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub readout_gate: Option<ReadoutGate>,
}

/// Where the prediction reports the geometric read-out's own motion instead of the head's.
///
/// The head corrects the read-out's rigid fit of the cell correspondences from the correlation
/// volume. Refined by a few robust re-weightings, the fit alone is the better answer where the
/// frames overlap well (on 400 held-out pairs of the training mix: median turn error 0.95°
/// against the head's 2.50°, translation 0.87% of the footprint against 1.68%), and the worse
/// one where they barely overlap (at 30–50% overlap 8–12° against 7–8°: the head has learned
/// what a weak fit means). The trained fit's residual tells them apart. Fitted after training
/// on the validation pairs ([`crate::nn::train::fit_readout_gate`]), with its own σ scale:
/// where the read-out answers, σ is the head's times `sigma_scale`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReadoutGate {
    /// The read-out answers where the trained fit's RMS residual is at most this, footprint
    /// widths (0: never).
    pub max_fit_rms: f64,
    /// Factors on the head's σ of (dx, dy, dθ) where the read-out answers: the 68.3% quantile
    /// of |error| / σ over those pairs.
    pub sigma_scale: [f64; 3],
    /// What it was fitted on (the validation pairs of the training: seed, count), the share the
    /// read-out answers there, and their median (p90) rotation error, head alone and gated, °.
    pub pairs: usize,
    pub seed: u64,
    pub readout_share: f64,
    pub median_rotation_head_deg: f64,
    pub median_rotation_gated_deg: f64,
    pub p90_rotation_head_deg: f64,
    pub p90_rotation_gated_deg: f64,
}

impl ReadoutGate {
    pub fn validate(&self) -> Result<(), NnError> {
        if !(self.max_fit_rms.is_finite() && self.max_fit_rms >= 0.0) {
            return Err(NnError::BadConfig {
                field: "readout_gate.max_fit_rms",
                value: self.max_fit_rms.to_string(),
                reason: "must be a finite number ≥ 0 (footprint widths)",
            });
        }
        if let Some(v) = self.sigma_scale.iter().find(|v| !(v.is_finite() && **v > 0.0)) {
            return Err(NnError::BadConfig {
                field: "readout_gate.sigma_scale",
                value: v.to_string(),
                reason: "must be finite and > 0",
            });
        }
        Ok(())
    }
}

/// One pair's raw read-outs: the head's prediction (no gate), the geometric read-out's own
/// motion (σ: the head's) and the trained fit's RMS residual (footprint widths).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Readout {
    pub head: SiameseOutput,
    pub fit: SiameseOutput,
    pub fit_rms: f64,
}

impl Readout {
    /// The prediction under `gate`.
    pub fn gated(&self, gate: Option<&ReadoutGate>) -> SiameseOutput {
        match gate {
            Some(g) if self.fit_rms <= g.max_fit_rms => {
                let k = g.sigma_scale;
                let s = self.fit.sigma;
                SiameseOutput { sigma: [s[0] * k[0], s[1] * k[1], s[2] * k[2]], ..self.fit }
            }
            _ => self.head,
        }
    }
}

/// One prediction, in the network's normalised units (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SiameseOutput {
    /// Forward and right displacement, footprint widths.
    pub dx: f64,
    pub dy: f64,
    /// Heading change, rad.
    pub dtheta: f64,
    /// 1σ of dx and dy (footprint widths) and of dθ (rad).
    pub sigma: [f64; 3],
}

/// The turn hypotheses in normalised units ([`THETA_SCALE`]), [K] on `device`.
fn hypothesis_turns(device: Device) -> Tensor {
    Tensor::from_slice(&HYPOTHESES_DEG.map(|d| (d.to_radians() / THETA_SCALE) as f32)).to_device(device)
}

/// Where the motion `geo` [n, 3] (normalised) puts frame 1's cells `p` [cells, 2] in frame 2:
/// q = R(φ)(p − p*), the inverse of [`procrustes_motion`]. Returns (qx, qy), each [n, cells].
fn motion_to_positions(p: &Tensor, geo: &Tensor, width: f64) -> (Tensor, Tensor) {
    let psx = geo.select(1, 1) * width;
    let psy = -geo.select(1, 0) * width;
    let phi = -geo.select(1, 2) * THETA_SCALE;
    let (c, s) = (phi.cos().unsqueeze(1), phi.sin().unsqueeze(1));
    let px = p.select(1, 0).unsqueeze(0) - psx.unsqueeze(1);
    let py = p.select(1, 1).unsqueeze(0) - psy.unsqueeze(1);
    (&c * &px - &s * &py, &s * &px + &c * &py)
}

/// Scale of the robust re-weighting of the correspondences, input px (one cell).
const ROBUST_PX: f64 = 8.0;

/// The refinement of the read-out's own answer ([`Readout::fit`]): this many more robust
/// re-weightings at this scale (input px). Chosen on 600 pairs of the training region (median
/// turn error of the read-out 1.81° with none, 1.04° with 2 at 8 px, 1.04° with 3 at 4 px,
/// 0.98° with 3 at 6 px, 1.06° with 5 at 3 px).
const REFINE_ITERATIONS: usize = 3;
const REFINE_ROBUST_PX: f64 = 6.0;

/// Squared distance [n, cells] of each correspondence from where the motion `geo` [n, 3]
/// (normalised) puts it: the inverse of [`procrustes_motion`].
fn fit_residual2(p: &Tensor, q: &Tensor, geo: &Tensor, width: f64) -> Tensor {
    let (qx, qy) = motion_to_positions(p, geo, width);
    (q.select(2, 0) - qx).square() + (q.select(2, 1) - qy).square()
}

/// Inputs the geometric read-out adds to the head: its (dx, dy, dθ), ln of its mean weight, and
/// its fit residual.
const GEO_FEATURES: i64 = 5;

/// The camera motion that a weighted rigid fit q ≈ R(φ) p + t of cell correspondences implies.
///
/// `p` [cells, 2] are frame 1's cell centres and `q` [n, cells, 2] where they lie in frame 2
/// (input px from the image centre, x right, y down); `w` [n, cells] their weights. Returns
/// (dx, dy, dθ) in normalised units [n, 3] (dx forward and dy right in footprint widths = `width`
/// px; dθ in [`THETA_SCALE`]), the total weight \[n\], and the weighted RMS residual in footprint
/// widths \[n\].
///
/// Geometry (image y down): the scene turning by φ in the image means the camera turned by
/// dθ = −φ; frame 2's centre lies at p* = R(φ)ᵀ(−t) in frame 1, so the camera moved forward by
/// −p*_y and right by p*_x (tests/it/vo_siamese.rs checks this against the camera model).
pub fn procrustes_motion(p: &Tensor, q: &Tensor, w: &Tensor, width: f64) -> (Tensor, Tensor, Tensor) {
    let wsum = w.sum_dim_intlist(1, false, Kind::Float); // [n]
    let wn = (w / wsum.unsqueeze(1)).unsqueeze(2); // [n, i, 1]
    let pbar = (p.unsqueeze(0) * &wn).sum_dim_intlist(1, false, Kind::Float); // [n, 2]
    let qbar = (q * &wn).sum_dim_intlist(1, false, Kind::Float); // [n, 2]
    let pc = p.unsqueeze(0) - pbar.unsqueeze(1);
    let qc = q - qbar.unsqueeze(1);
    let (px, py) = (pc.select(2, 0), pc.select(2, 1));
    let (qx, qy) = (qc.select(2, 0), qc.select(2, 1));
    let wv = wn.squeeze_dim(2);
    let s_cos = ((&px * &qx + &py * &qy) * &wv).sum_dim_intlist(1, false, Kind::Float);
    let s_sin = ((&px * &qy - &py * &qx) * &wv).sum_dim_intlist(1, false, Kind::Float);
    let phi = s_sin.atan2(&s_cos);
    let (c, s) = (phi.cos(), phi.sin());
    // t = q̄ − R p̄
    let (pbx, pby) = (pbar.select(1, 0), pbar.select(1, 1));
    let tx = qbar.select(1, 0) - (&c * &pbx - &s * &pby);
    let ty = qbar.select(1, 1) - (&s * &pbx + &c * &pby);
    // p* = Rᵀ(−t)
    let psx = -(&c * &tx + &s * &ty);
    let psy = -(-&s * &tx + &c * &ty);
    let geo = Tensor::stack(&[-psy / width, psx / width, -&phi / THETA_SCALE], 1);
    // Residual of the fit.
    let rx = &qx - (&c.unsqueeze(1) * &px - &s.unsqueeze(1) * &py);
    let ry = &qy - (&s.unsqueeze(1) * &px + &c.unsqueeze(1) * &py);
    let rms = ((rx.square() + ry.square()) * &wv).sum_dim_intlist(1, false, Kind::Float).sqrt() / width;
    (geo, wsum, rms)
}

fn conv(p: nn::Path, i: i64, o: i64, k: i64, stride: i64) -> nn::Conv2D {
    nn::conv2d(p, i, o, k, nn::ConvConfig { stride, padding: k / 2, bias: false, ..Default::default() })
}

struct Block {
    conv: nn::Conv2D,
    bn: nn::BatchNorm,
}

impl Block {
    fn new(p: &nn::Path, name: &str, i: i64, o: i64, k: i64, stride: i64) -> Self {
        let p = p / name;
        Self {
            conv: conv(&p / "conv", i, o, k, stride),
            bn: nn::batch_norm2d(&p / "bn", o, Default::default()),
        }
    }
    fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        self.linear_t(x, train).relu()
    }
    /// Conv + batch norm without the ReLU.
    fn linear_t(&self, x: &Tensor, train: bool) -> Tensor {
        x.apply(&self.conv).apply_t(&self.bn, train)
    }
}

/// What the forward pass computes.
pub struct Forward {
    /// Means [N, 3] and log-variances [N, 3], normalised units.
    pub mean: Tensor,
    pub logvar: Tensor,
    /// For each cell of frame 1, the probability of each cell of the chosen hypothesis' frame 2
    /// [N, cells, cells].
    pub prob: Tensor,
    /// Scores of the turn hypotheses [N, K], and the one taken \[N\] (int64).
    pub hyp_logits: Tensor,
    pub chosen: Tensor,
    /// The geometric read-out's own motion [N, 3] (normalised, refined, without the head's
    /// correction) and the trained fit's weighted RMS residual \[N\] (footprint widths).
    pub fit: Tensor,
    pub fit_rms: Tensor,
}

/// The network and its weights.
pub struct SiameseDisplacementNet {
    pub config: SiameseConfig,
    vs: nn::VarStore,
    branch: Vec<Block>,
    head: Vec<Block>,
    fc1: nn::Linear,
    fc2: nn::Linear,
    /// 1×1 conv of frame 1's features: each cell's validity logit.
    valid: nn::Conv2D,
    /// ln of the soft arg-max temperature.
    log_beta: Tensor,
    /// ln of the scale of the hypothesis scores.
    log_sel: Tensor,
    /// Cell centres, input px from the image centre (x right, y down), [cells, 2].
    cells: Tensor,
    /// Where [`predict`](Self::predict) answers with the read-out's own motion (from the card;
    /// `None`: always the head's).
    pub readout_gate: Option<ReadoutGate>,
}

impl SiameseDisplacementNet {
    /// A freshly initialised network on `device` (weights from libtorch's generator: call
    /// `tch::manual_seed` first for a reproducible start).
    pub fn new(config: SiameseConfig, device: Device) -> Result<Self, NnError> {
        config.validate()?;
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let c = config.base_channels as i64;
        let h = config.head_channels as i64;
        let b = &root / "branch";
        let branch = vec![
            Block::new(&b, "l1", 1, c, 5, 2),
            Block::new(&b, "l2", c, 2 * c, 3, 2),
            Block::new(&b, "l3", 2 * c, 2 * c, 3, 1),
            Block::new(&b, "l4", 2 * c, 4 * c, 3, 2),
        ];
        let (cw, ch) = config.cells();
        let hp = &root / "head";
        let head =
            vec![Block::new(&hp, "l1", 8 * c + cw * ch, h, 3, 2), Block::new(&hp, "l2", h, 2 * h, 3, 2)];
        let flat = 2 * h * ((cw + 3) / 4) * ((ch + 3) / 4) + GEO_FEATURES;
        let fc1 = nn::linear(&hp / "fc1", flat, 256, Default::default());
        // The last layer starts small: predictions near zero motion, σ near one unit.
        let fc2 = nn::linear(
            &hp / "fc2",
            256,
            6,
            nn::LinearConfig {
                ws_init: nn::Init::Randn { mean: 0.0, stdev: 1e-3 },
                bs_init: Some(nn::Init::Const(0.0)),
                bias: true,
            },
        );
        let valid = nn::conv2d(&root / "valid", 4 * c, 1, 1, Default::default());
        let log_beta = root.var("log_beta", &[1], nn::Init::Const(20f64.ln()));
        let log_sel = root.var("log_sel", &[1], nn::Init::Const(20f64.ln()));
        let (iw, ih) = (config.input_width as f64, config.input_height as f64);
        let mut xy = Vec::with_capacity((2 * cw * ch) as usize);
        for j in 0..ch {
            for i in 0..cw {
                xy.push((8.0 * i as f64 + 3.5 - 0.5 * (iw - 1.0)) as f32);
                xy.push((8.0 * j as f64 + 3.5 - 0.5 * (ih - 1.0)) as f32);
            }
        }
        let cells = Tensor::from_slice(&xy).view([cw * ch, 2]).to_device(device);
        Ok(Self { config, vs, branch, head, fc1, fc2, valid, log_beta, log_sel, cells, readout_gate: None })
    }

    pub fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }
    pub fn var_store_mut(&mut self) -> &mut nn::VarStore {
        &mut self.vs
    }
    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Forward pass on two batches of prepared inputs, each [N, 1, H, W] float. Returns the
    /// means [N, 3] and the log-variances [N, 3] (normalised units).
    pub fn forward_t(&self, a: &Tensor, b: &Tensor, train: bool) -> (Tensor, Tensor) {
        let f = self.forward_full(a, b, train, None);
        (f.mean, f.logvar)
    }

    /// For every cell of frame 1, the cell of frame 2 it truly falls in ([N, cells] int64) and
    /// whether it falls inside frame 2 at all ([N, cells] float 0/1), from the true motion `y`
    /// [N, 3] in normalised units. The targets of the training's correspondence loss.
    pub fn match_targets(&self, y: &Tensor, chosen: &Tensor) -> (Tensor, Tensor) {
        // In the chosen hypothesis' frame the turn is dθ + α_k.
        let alpha = hypothesis_turns(y.device());
        let y = &Tensor::stack(
            &[y.select(1, 0), y.select(1, 1), y.select(1, 2) + alpha.index_select(0, chosen)],
            1,
        );
        let (cw, ch) = self.config.cells();
        let iw = self.config.input_width as f64;
        let ih = self.config.input_height as f64;
        let (qx, qy) = motion_to_positions(&self.cells, y, iw);
        let col = ((qx + 0.5 * (iw - 1.0) - 3.5) / 8.0).round();
        let row = ((qy + 0.5 * (ih - 1.0) - 3.5) / 8.0).round();
        let inside = col
            .ge(0.0)
            .logical_and(&col.le((cw - 1) as f64))
            .logical_and(&row.ge(0.0))
            .logical_and(&row.le((ch - 1) as f64));
        let idx = (row.clamp(0.0, (ch - 1) as f64) * cw as f64 + col.clamp(0.0, (cw - 1) as f64))
            .to_kind(Kind::Int64);
        (idx, inside.to_kind(Kind::Float))
    }

    /// The forward pass with its intermediate correspondence probabilities.
    pub fn forward_full(&self, a: &Tensor, b: &Tensor, train: bool, force: Option<&Tensor>) -> Forward {
        let n = a.size()[0];
        let (ih, iw_px) = (a.size()[2], a.size()[3]);
        let dev = a.device();
        let kk = HYPOTHESES_DEG.len() as i64;
        // Frame 2 turned by each hypothesis: b_k(x) = b(R(α_k) x) about the centre (grid
        // coordinates are normalised per axis, hence the aspect factors).
        let mut th = Vec::with_capacity(6 * kk as usize);
        let asp = ih as f64 / iw_px as f64;
        for a_deg in HYPOTHESES_DEG {
            let (s, c) = a_deg.to_radians().sin_cos();
            th.extend([c, -s * asp, 0.0, s / asp, c, 0.0].map(|v| v as f32));
        }
        let theta = Tensor::from_slice(&th)
            .view([1, kk, 2, 3])
            .to_device(dev)
            .expand([n, kk, 2, 3], false)
            .reshape([n * kk, 2, 3]);
        let grid = Tensor::affine_grid_generator(&theta, [n * kk, 1, ih, iw_px], false);
        let bk = b.unsqueeze(1).expand([n, kk, 1, ih, iw_px], false).reshape([n * kk, 1, ih, iw_px]);
        let bk = bk.grid_sampler(&grid, 0, 0, false);
        let mut f = Tensor::cat(&[a, &bk], 0);
        let last = self.branch.len() - 1;
        for l in &self.branch[..last] {
            f = l.forward_t(&f, train);
        }
        // The last branch layer stays linear for the correlation: zero-mean features whose
        // cosine similarity is near 0 off the match (after a ReLU all are positive and every
        // pair of cells looks alike).
        let f = self.branch[last].linear_t(&f, train);
        let (fa, fbk) = (f.narrow(0, 0, n), f.narrow(0, n, n * kk));
        let sz = fa.size();
        let (c, hh, ww) = (sz[1], sz[2], sz[3]);
        let hw = hh * ww;
        let unit = |x: &Tensor| x / (x.square().sum_dim_intlist(1, true, Kind::Float) + 1e-6).sqrt();
        let na = unit(&fa).view([n, 1, c, hw]);
        let nbk = unit(&fbk).view([n, kk, c, hw]);
        // ab[n, k, i, j] = <a_i, b_k,j>.
        let ab = na.transpose(2, 3).matmul(&nbk).reshape([n * kk, hw, hw]);
        // Geometric read-out: soft arg-max of each frame-1 cell in frame 2, weighted Procrustes.
        let prob = (&ab * self.log_beta.exp()).softmax(-1, Kind::Float);
        // Local soft arg-max: the probability-weighted mean over the 3×3 cells around the most
        // likely one. A global mean is pulled towards the frame centre by the mass spread over
        // all other cells, which shrinks large displacements.
        let best = prob.argmax(-1, true); // [n·k, i, 1]
        let (bc, br) = (best.remainder(ww), best.floor_divide_scalar(ww));
        let jc = Tensor::arange(hw, (Kind::Int64, dev)).remainder(ww).view([1, 1, hw]);
        let jr = Tensor::arange(hw, (Kind::Int64, dev)).floor_divide_scalar(ww).view([1, 1, hw]);
        let near = (jc - bc).abs().le(1).logical_and(&(jr - br).abs().le(1)).to_kind(Kind::Float);
        let local = &prob * near;
        let mass = local.sum_dim_intlist(-1, true, Kind::Float); // [n·k, i, 1]
        let q = (&local / (&mass + 1e-9)).matmul(&self.cells); // [n·k, i, 2]
        let valid =
            fa.apply(&self.valid).sigmoid().view([n, 1, hw]).expand([n, kk, hw], false).reshape([n * kk, hw]);
        // Weight: the local mass squared (≈ 1 at a clear match, ≈ (9/cells)² for a cell that
        // left the frame) times the cell's learned validity.
        let w = mass.squeeze_dim(2).square() * valid + 1e-6;
        let iw = self.config.input_width as f64;
        let (geo0, _, _) = procrustes_motion(&self.cells, &q, &w, iw);
        // One robust re-weighting: cells far (≫ one cell) from the first fit are outliers.
        let r2 = fit_residual2(&self.cells, &q, &geo0.detach(), iw);
        let w0 = w.shallow_clone();
        let w = &w * (r2 / (-2.0 * ROBUST_PX * ROBUST_PX)).exp() + 1e-6;
        let (geo, wsum, rms) = procrustes_motion(&self.cells, &q, &w, iw);
        // The read-out's own answer, refined: more robust re-weightings, from the trained fit,
        // of the first weights (the head's input stays the one-pass fit it was trained on).
        // (Not while training: nothing learns from it.)
        let mut refined = geo.detach();
        let (qd, w0) = (q.detach(), w0.detach());
        for _ in 0..if train { 0 } else { REFINE_ITERATIONS } {
            let r2 = fit_residual2(&self.cells, &qd, &refined, iw);
            let wr = &w0 * (r2 / (-2.0 * REFINE_ROBUST_PX * REFINE_ROBUST_PX)).exp() + 1e-6;
            refined = procrustes_motion(&self.cells, &qd, &wr, iw).0;
        }
        // The hypothesis whose correspondences carry the most weight.
        let hyp_logits = (wsum.view([n, kk]) / hw as f64) * self.log_sel.exp();
        let chosen = match force {
            Some(k) => k.shallow_clone(),
            None => hyp_logits.argmax(1, false),
        };
        let pick = Tensor::arange(n, (Kind::Int64, dev)) * kk + &chosen;
        let alpha = hypothesis_turns(dev);
        // dθ = dθ_k − α_k (frame 2 was turned by α_k before matching); translation unchanged.
        let geo_k = geo.index_select(0, &pick);
        let geo_c = &geo_k
            - Tensor::stack(
                &[
                    Tensor::zeros_like(&chosen).to_kind(Kind::Float),
                    Tensor::zeros_like(&chosen).to_kind(Kind::Float),
                    alpha.index_select(0, &chosen),
                ],
                1,
            );
        let ab_c = ab.index_select(0, &pick);
        let corr = ab_c.transpose(1, 2).reshape([n, hw, hh, ww]);
        let fb = fbk.index_select(0, &pick);
        let mut x = Tensor::cat(&[fa.relu(), fb.relu(), corr], 1);
        for l in &self.head {
            x = l.forward_t(&x, train);
        }
        let wsum_c = wsum.index_select(0, &pick);
        let rms_c = rms.index_select(0, &pick);
        let extra = Tensor::cat(
            &[geo_c.detach(), (wsum_c / hw as f64).log().unsqueeze(1), rms_c.detach().unsqueeze(1)],
            1,
        );
        let x = Tensor::cat(&[x.flatten(1, -1), extra], 1).apply(&self.fc1).relu().apply(&self.fc2);
        let fit = refined.index_select(0, &pick)
            - Tensor::stack(
                &[
                    Tensor::zeros_like(&chosen).to_kind(Kind::Float),
                    Tensor::zeros_like(&chosen).to_kind(Kind::Float),
                    alpha.index_select(0, &chosen),
                ],
                1,
            );
        let mean = geo_c + x.narrow(1, 0, 3);
        let logvar = x.narrow(1, 3, 3).clamp(LOGVAR_RANGE.0, LOGVAR_RANGE.1);
        let fit_rms = rms_c.detach();
        Forward { mean, logvar, prob: prob.index_select(0, &pick), hyp_logits, chosen, fit, fit_rms }
    }

    /// The hypothesis nearest the true turn (normalised `y` [N, 3]): the one that leaves the
    /// smallest residual turn dθ + α_k.
    pub fn true_hypothesis(&self, y: &Tensor) -> Tensor {
        let dev = y.device();
        let alpha = hypothesis_turns(dev);
        (y.select(1, 2).unsqueeze(1) + alpha.unsqueeze(0)).abs().argmin(1, false)
    }

    /// Prepares one frame (grey, row-major `width`×`height`) as the network's input: an area
    /// resample to the input size, then zero mean and unit variance (which takes out
    /// brightness and contrast).
    pub fn prepare(&self, frame: &[u8], width: u32, height: u32) -> Result<Vec<f32>, NnError> {
        prepare(frame, width, height, self.config.input_width, self.config.input_height)
    }

    /// Predicts the motion from frame 1 to frame 2 (same size, grey). Frames must have the
    /// input's aspect ratio (within 1%).
    pub fn predict(&self, f1: &[u8], f2: &[u8], width: u32, height: u32) -> Result<SiameseOutput, NnError> {
        let (a, b) = (self.prepare(f1, width, height)?, self.prepare(f2, width, height)?);
        Ok(self.predict_prepared(&[(a, b)])?[0])
    }

    /// Predicts a batch of prepared pairs (under [`readout_gate`](Self::readout_gate)).
    pub fn predict_prepared(&self, pairs: &[(Vec<f32>, Vec<f32>)]) -> Result<Vec<SiameseOutput>, NnError> {
        Ok(self.readout_prepared(pairs)?.iter().map(|r| r.gated(self.readout_gate.as_ref())).collect())
    }

    /// The raw read-outs of a batch of prepared pairs: the head's prediction and the geometric
    /// read-out's own, before any [`ReadoutGate`].
    pub fn readout_prepared(&self, pairs: &[(Vec<f32>, Vec<f32>)]) -> Result<Vec<Readout>, NnError> {
        if pairs.is_empty() {
            return Ok(Vec::new());
        }
        let (w, h) = (self.config.input_width as i64, self.config.input_height as i64);
        let n = pairs.len() as i64;
        let mut av = Vec::with_capacity((n * w * h) as usize);
        let mut bv = Vec::with_capacity((n * w * h) as usize);
        for (a, b) in pairs {
            if a.len() as i64 != w * h || b.len() as i64 != w * h {
                return Err(NnError::BadInput {
                    what: "prepared input length",
                    got: format!("{} / {}", a.len(), b.len()),
                    want: (w * h).to_string(),
                });
            }
            av.extend_from_slice(a);
            bv.extend_from_slice(b);
        }
        let dev = self.device();
        let ta = Tensor::from_slice(&av).view([n, 1, h, w]).to_device(dev);
        let tb = Tensor::from_slice(&bv).view([n, 1, h, w]).to_device(dev);
        let f = tch::no_grad(|| self.forward_full(&ta, &tb, false, None));
        let flat =
            |t: &Tensor| Vec::<f32>::try_from(t.to_device(Device::Cpu).to_kind(Kind::Float).flatten(0, -1));
        let (mean, logvar, fit, rms) = (flat(&f.mean)?, flat(&f.logvar)?, flat(&f.fit)?, flat(&f.fit_rms)?);
        Ok((0..pairs.len())
            .map(|i| {
                let m = |k: usize| mean[3 * i + k] as f64;
                let g = |k: usize| fit[3 * i + k] as f64;
                let s = |k: usize| (0.5 * logvar[3 * i + k] as f64).exp();
                let sigma = [s(0), s(1), s(2) * THETA_SCALE];
                Readout {
                    head: SiameseOutput { dx: m(0), dy: m(1), dtheta: m(2) * THETA_SCALE, sigma },
                    fit: SiameseOutput { dx: g(0), dy: g(1), dtheta: g(2) * THETA_SCALE, sigma },
                    fit_rms: rms[i] as f64,
                }
            })
            .collect())
    }

    /// Writes the weights (`path`, safetensors) and the card (`path` with extension `json`).
    pub fn save(&self, path: &Path, training: serde_json::Value) -> Result<(), NnError> {
        super::save_model(
            &self.vs,
            path,
            &ModelCard {
                kind: CARD_KIND.into(),
                format: super::CARD_FORMAT,
                config: self.config,
                training,
                readout_gate: self.readout_gate,
            },
        )
    }

    /// Rewrites only the card of the model at `path` with this network's
    /// [`readout_gate`](Self::readout_gate), keeping its training record; the weights file is
    /// not touched.
    pub fn write_readout_gate(&self, path: &Path) -> Result<(), NnError> {
        let mut card = read_card(path)?;
        card.readout_gate = self.readout_gate;
        let cp = card_path(path);
        let tmp = path.with_extension("tmp.json");
        let text = serde_json::to_string_pretty(&card).expect("a card serialises") + "\n";
        std::fs::write(&tmp, text).map_err(|e| NnError::File { path: tmp.clone(), reason: e.to_string() })?;
        std::fs::rename(&tmp, &cp).map_err(|e| NnError::File { path: cp, reason: e.to_string() })
    }

    /// Loads a model written by [`save`](Self::save): the card first (its kind and architecture),
    /// then the weights, each checked by name and shape against the architecture.
    pub fn load(path: &Path, device: Device) -> Result<(Self, ModelCard), NnError> {
        let card = read_card(path)?;
        let mut net = Self::new(card.config, device)?;
        load_checked(&mut net.vs, path)?;
        net.readout_gate = card.readout_gate;
        Ok((net, card))
    }
}

/// The card beside a weights file.
pub fn card_path(weights: &Path) -> PathBuf {
    weights.with_extension("json")
}

fn read_card(path: &Path) -> Result<ModelCard, NnError> {
    let cp = card_path(path);
    let card: ModelCard = super::read_card(path, CARD_KIND, "Siamese displacement model")?;
    card.config.validate().map_err(|e| NnError::File { path: cp.clone(), reason: e.to_string() })?;
    if let Some(g) = &card.readout_gate {
        g.validate().map_err(|e| NnError::File { path: cp, reason: e.to_string() })?;
    }
    Ok(card)
}

/// Loads a safetensors file into `vs`, checking that it holds exactly the store's variables
/// with the same shapes (libtorch's copy would broadcast some mismatches silently).
pub(crate) fn load_checked(vs: &mut nn::VarStore, path: &Path) -> Result<(), NnError> {
    let file_err = |reason: String| NnError::File { path: path.into(), reason };
    let tensors =
        Tensor::read_safetensors(path).map_err(|e| file_err(format!("not a readable model: {e}")))?;
    let have: std::collections::HashMap<String, Tensor> = tensors.into_iter().collect();
    let want = vs.variables();
    for (name, var) in &want {
        match have.get(name) {
            None => return Err(file_err(format!("has no tensor {name:?}: a model of another architecture"))),
            Some(t) if t.size() != var.size() => {
                return Err(file_err(format!(
                    "tensor {name:?} is {:?}, this architecture needs {:?}",
                    t.size(),
                    var.size()
                )));
            }
            Some(_) => {}
        }
    }
    if let Some(extra) = have.keys().find(|k| !want.contains_key(*k)) {
        return Err(file_err(format!("holds a tensor {extra:?} this architecture does not have")));
    }
    vs.load(path).map_err(|e| file_err(e.to_string()))?;
    Ok(())
}

/// Area resample of a grey frame to `ow`×`oh`, then zero mean / unit variance.
pub fn prepare(frame: &[u8], width: u32, height: u32, ow: u32, oh: u32) -> Result<Vec<f32>, NnError> {
    let (w, h) = (width as usize, height as usize);
    if w == 0 || h == 0 || frame.len() != w * h {
        return Err(NnError::BadInput {
            what: "frame",
            got: format!("{} bytes for {width}×{height}", frame.len()),
            want: "width·height bytes of grey".into(),
        });
    }
    let (ar_in, ar_out) = (width as f64 / height as f64, ow as f64 / oh as f64);
    if (ar_in / ar_out - 1.0).abs() > 0.01 || width < ow || height < oh {
        return Err(NnError::BadInput {
            what: "frame size",
            got: format!("{width}×{height}"),
            want: format!("at least {ow}×{oh} with its aspect ratio {ar_out:.3}"),
        });
    }
    let (ow, oh) = (ow as usize, oh as usize);
    // Separable box filter with fractional coverage: rows first, then columns.
    let weights = |n_in: usize, n_out: usize| -> Vec<Vec<(usize, f32)>> {
        let s = n_in as f64 / n_out as f64;
        (0..n_out)
            .map(|o| {
                let (a, b) = (o as f64 * s, (o + 1) as f64 * s);
                let mut v = Vec::new();
                let mut i = a.floor() as usize;
                while (i as f64) < b && i < n_in {
                    let cover = (b.min(i as f64 + 1.0) - a.max(i as f64)) / s;
                    if cover > 0.0 {
                        v.push((i, cover as f32));
                    }
                    i += 1;
                }
                v
            })
            .collect()
    };
    let (wx, wy) = (weights(w, ow), weights(h, oh));
    let mut tmp = vec![0f32; h * ow];
    for y in 0..h {
        let row = &frame[y * w..(y + 1) * w];
        for (o, ws) in wx.iter().enumerate() {
            tmp[y * ow + o] = ws.iter().map(|&(i, c)| row[i] as f32 * c).sum();
        }
    }
    let mut out = vec![0f32; oh * ow];
    for (o, ws) in wy.iter().enumerate() {
        for &(i, c) in ws {
            for x in 0..ow {
                out[o * ow + x] += tmp[i * ow + x] * c;
            }
        }
    }
    let n = out.len() as f64;
    let mean = out.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = out.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    // A flat frame (σ < 1 grey level) is scaled as if σ were 1: noise stays noise.
    let inv = 1.0 / var.sqrt().max(1.0);
    for v in &mut out {
        *v = ((*v as f64 - mean) * inv) as f32;
    }
    Ok(out)
}
