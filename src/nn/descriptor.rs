//! The place descriptor network for retrieval fixes (USVLoc's recipe, sized for a CPU).
//!
//! Architecture (sizes for the default 96×96 input and width c = 16):
//! - a ResNet-18-style backbone: stem conv 5×5/2 → c (48×48), then four stages of two basic
//!   residual blocks each (conv 3×3 + BN + ReLU, conv 3×3 + BN, identity or 1×1/2 projection
//!   shortcut, ReLU) with c, 2c, 4c, 8c channels, the last three halving the size (→ 6×6×8c);
//!   ResNet-18 proper is c = 64 on 224 px; the width and the input are configurable;
//! - GeM pooling (generalised mean, (mean xᵖ)^(1/p)) with a learnable p (starts at 3);
//! - an optional FC layer to D ∈ {64, 128, 256, 512} (without it D = 8c);
//! - L2 normalisation: descriptors lie on the unit sphere, so the inner product orders
//!   neighbours exactly like the Euclidean distance.
//!
//! **One branch with shared weights** serves the camera and the map. Both are nadir panchromatic
//! ortho views at one scale and orientation (the query is turned north-up by the compass
//! heading before it is described, see [`north_up_view`]); what differs between them (date,
//! sensor, season, shadows, haze) is what the training pairs teach it to ignore. Two branches
//! would double the weights to learn from the same few thousand places and let the two embed
//! differently where no pair constrains them.
//!
//! Input views are **discs** `view_m` metres across, north-up, sampled at twice the input
//! resolution and averaged 2×2 to the input, standardised (zero mean, unit variance) over the
//! disc, zero outside it. A disc is what a frame covers at every heading: the largest north-up
//! square inside a 320×240 frame turned 45° is 85 px on a side, the disc 240 px across, more
//! than twice the ground.

use super::NnError;
use std::path::{Path, PathBuf};
use tch::nn;
use tch::{Device, Kind, Tensor};

/// The card's `kind` for this network.
pub const CARD_KIND: &str = "pilotage.place-descriptor";

/// Architecture and view geometry. Part of the model card and of every index built with it.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DescriptorConfig {
    /// Network input, px (square; default 80, a multiple of 16).
    pub input: u32,
    /// Channels of the stem and the first stage, c (default 16; ResNet-18 is 64).
    pub base_channels: u32,
    /// Output size of the FC layer: 64, 128, 256 or 512; 0 = no FC (D = 8c). Default 128.
    pub fc_dim: u32,
    /// Ground diameter of the (disc-shaped) view, m (default 112: the disc inside a 320×240
    /// frame at 0.48 m/px or coarser, whatever the heading; 1.17 m per input pixel).
    pub view_m: f64,
}

impl Default for DescriptorConfig {
    fn default() -> Self {
        Self { input: 96, base_channels: 16, fc_dim: 128, view_m: 112.0 }
    }
}

impl DescriptorConfig {
    pub fn validate(&self) -> Result<(), NnError> {
        let bad = |field, value: String, reason| Err(NnError::BadConfig { field, value, reason });
        if self.input < 32 || !self.input.is_multiple_of(16) || self.input > 512 {
            return bad("input", self.input.to_string(), "must be a multiple of 16 in 32..=512");
        }
        if !(4..=128).contains(&self.base_channels) {
            return bad("base_channels", self.base_channels.to_string(), "must be in 4..=128");
        }
        if ![0, 64, 128, 256, 512].contains(&self.fc_dim) {
            return bad("fc_dim", self.fc_dim.to_string(), "must be 0 (no FC), 64, 128, 256 or 512");
        }
        if !(self.view_m.is_finite() && self.view_m >= 10.0 && self.view_m <= 2000.0) {
            return bad("view_m", self.view_m.to_string(), "must be in 10..=2000 m");
        }
        Ok(())
    }
    /// Descriptor size D.
    pub fn dim(&self) -> usize {
        if self.fc_dim == 0 { 8 * self.base_channels as usize } else { self.fc_dim as usize }
    }
    /// Side of the sampled view before the area average, px (twice the input).
    pub fn sample_px(&self) -> u32 {
        2 * self.input
    }
}

/// The JSON card beside the weights.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct DescriptorCard {
    pub kind: String,
    /// [`super::CARD_FORMAT`], checked on load.
    pub format: u32,
    pub config: DescriptorConfig,
    #[serde(default)]
    pub training: serde_json::Value,
}

fn conv(p: nn::Path, i: i64, o: i64, k: i64, stride: i64) -> nn::Conv2D {
    nn::conv2d(p, i, o, k, nn::ConvConfig { stride, padding: k / 2, bias: false, ..Default::default() })
}

struct BasicBlock {
    c1: nn::Conv2D,
    b1: nn::BatchNorm,
    c2: nn::Conv2D,
    b2: nn::BatchNorm,
    down: Option<(nn::Conv2D, nn::BatchNorm)>,
}

impl BasicBlock {
    fn new(p: &nn::Path, i: i64, o: i64, stride: i64) -> Self {
        let down = (stride != 1 || i != o).then(|| {
            (conv(p / "down", i, o, 1, stride), nn::batch_norm2d(p / "down_bn", o, Default::default()))
        });
        Self {
            c1: conv(p / "c1", i, o, 3, stride),
            b1: nn::batch_norm2d(p / "b1", o, Default::default()),
            c2: conv(p / "c2", o, o, 3, 1),
            b2: nn::batch_norm2d(p / "b2", o, Default::default()),
            down,
        }
    }
    fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let y = x.apply(&self.c1).apply_t(&self.b1, train).relu().apply(&self.c2).apply_t(&self.b2, train);
        let s = match &self.down {
            Some((c, b)) => x.apply(c).apply_t(b, train),
            None => x.shallow_clone(),
        };
        (y + s).relu()
    }
}

/// The ResNet-18-style backbone shared by the descriptor and the regression networks: stem
/// conv 5×5/2 → c, then four stages of two basic blocks with c, 2c, 4c, 8c channels (the last
/// three halving the size). Its variables live directly under the given path (`stem`,
/// `stem_bn`, `s1b1` … `s4b2`), so a backbone's weights are interchangeable between the two.
pub(crate) struct Backbone {
    stem: nn::Conv2D,
    stem_bn: nn::BatchNorm,
    blocks: Vec<BasicBlock>,
    /// Channels of the output, 8c.
    pub out_channels: i64,
}

impl Backbone {
    pub(crate) fn new(root: &nn::Path, c: i64) -> Self {
        let stem = conv(root / "stem", 1, c, 5, 2);
        let stem_bn = nn::batch_norm2d(root / "stem_bn", c, Default::default());
        let mut blocks = Vec::new();
        let mut ch = c;
        for (s, mult) in [1i64, 2, 4, 8].iter().enumerate() {
            let o = c * mult;
            for b in 0..2 {
                let stride = if s > 0 && b == 0 { 2 } else { 1 };
                blocks.push(BasicBlock::new(&(root / format!("s{}b{}", s + 1, b + 1)), ch, o, stride));
                ch = o;
            }
        }
        Self { stem, stem_bn, blocks, out_channels: ch }
    }
    /// Feature maps [N, 8c, S/16, S/16] of views [N, 1, S, S].
    pub(crate) fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let mut y = x.apply(&self.stem).apply_t(&self.stem_bn, train).relu();
        for b in &self.blocks {
            y = b.forward_t(&y, train);
        }
        y
    }
}

/// GeM pooling, (mean xᵖ)^(1/p) over the spatial axes, p clamped to ≥ 1 (between the mean at
/// p = 1 and the max as p → ∞).
pub(crate) fn gem(y: &Tensor, p: &Tensor) -> Tensor {
    let p = p.clamp_min(1.0);
    y.clamp_min(1e-6).pow(&p).mean_dim([2i64, 3].as_slice(), false, Kind::Float).pow(&p.reciprocal())
}

/// The descriptor network and its weights.
pub struct DescriptorNet {
    pub config: DescriptorConfig,
    vs: nn::VarStore,
    backbone: Backbone,
    gem_p: Tensor,
    fc: Option<nn::Linear>,
    /// FNV-1a 64 of the weights file it was loaded from (0 for a fresh network): an index
    /// records it, so that an index built by another model is refused.
    pub fingerprint: u64,
}

impl DescriptorNet {
    /// A freshly initialised network (call `tch::manual_seed` first for a reproducible start).
    pub fn new(config: DescriptorConfig, device: Device) -> Result<Self, NnError> {
        config.validate()?;
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let backbone = Backbone::new(&root, config.base_channels as i64);
        let ch = backbone.out_channels;
        let gem_p = root.var("gem_p", &[1], nn::Init::Const(3.0));
        let fc = (config.fc_dim > 0)
            .then(|| nn::linear(&root / "fc", ch, config.fc_dim as i64, Default::default()));
        Ok(Self { config, vs, backbone, gem_p, fc, fingerprint: 0 })
    }

    pub fn var_store(&self) -> &nn::VarStore {
        &self.vs
    }
    pub fn device(&self) -> Device {
        self.vs.device()
    }
    pub fn dim(&self) -> usize {
        self.config.dim()
    }
    /// The current GeM exponent p.
    pub fn gem_p(&self) -> f64 {
        self.gem_p.double_value(&[0])
    }

    /// Descriptors [N, D] (unit length) of prepared views [N, 1, S, S].
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let pooled = gem(&self.backbone.forward_t(x, train), &self.gem_p);
        let d = match &self.fc {
            Some(fc) => pooled.apply(fc),
            None => pooled,
        };
        &d / (d.norm_scalaropt_dim(2, [1i64].as_slice(), true) + 1e-12)
    }

    /// Descriptors of views prepared by [`prepare_view`], one row of D per view.
    pub fn describe(&self, views: &[Vec<f32>]) -> Result<Vec<Vec<f32>>, NnError> {
        if views.is_empty() {
            return Ok(Vec::new());
        }
        let x = views_batch(views, self.config.input)?.to_device(self.device());
        let d = tch::no_grad(|| self.forward_t(&x, false));
        let all = Vec::<f32>::try_from(d.to_device(Device::Cpu).flatten(0, -1))?;
        Ok(all.chunks(self.dim()).map(|c| c.to_vec()).collect())
    }

    /// As [`describe`](Self::describe), with `mirrored` each view's descriptor followed by its
    /// east–west mirror image's, the pair scaled by 1/√2: rows of 2·D, still of unit length,
    /// whose inner product is the mean of the two views' similarities. The network was trained
    /// with whole-batch mirror images (the USVLoc rule), so the mirror is a second, in-training
    /// look at the same ground; a query and a reference both described this way compare like
    /// with like (the mirror of a north-up view is a view of the mirrored ground, north still
    /// up). Both halves run in one batch.
    pub fn describe_mirrored(&self, views: &[Vec<f32>], mirrored: bool) -> Result<Vec<Vec<f32>>, NnError> {
        if !mirrored {
            return self.describe(views);
        }
        if views.is_empty() {
            return Ok(Vec::new());
        }
        let x = views_batch(views, self.config.input)?.to_device(self.device());
        let both = Tensor::cat(&[&x, &x.flip([3i64].as_slice())], 0);
        let d = tch::no_grad(|| self.forward_t(&both, false));
        let n = views.len() as i64;
        let pair = Tensor::cat(&[d.narrow(0, 0, n), d.narrow(0, n, n)], 1) * std::f64::consts::FRAC_1_SQRT_2;
        let all = Vec::<f32>::try_from(pair.to_device(Device::Cpu).flatten(0, -1))?;
        Ok(all.chunks(2 * self.dim()).map(|c| c.to_vec()).collect())
    }

    /// Writes the weights (`path`, safetensors, atomically) and the card beside them.
    pub fn save(&self, path: &Path, training: serde_json::Value) -> Result<(), NnError> {
        super::save_model(
            &self.vs,
            path,
            &DescriptorCard {
                kind: CARD_KIND.into(),
                format: super::CARD_FORMAT,
                config: self.config,
                training,
            },
        )
    }

    /// Loads a model written by [`save`](Self::save), checking kind, architecture, names and
    /// shapes; records the weights file's fingerprint.
    pub fn load(path: &Path, device: Device) -> Result<(Self, DescriptorCard), NnError> {
        let cp = card_path(path);
        let card: DescriptorCard = super::read_card(path, CARD_KIND, "place descriptor model")?;
        card.config.validate().map_err(|e| NnError::File { path: cp, reason: e.to_string() })?;
        let mut net = Self::new(card.config, device)?;
        super::siamese::load_checked(&mut net.vs, path)?;
        net.fingerprint = file_fingerprint(path)?;
        Ok((net, card))
    }
}

/// Prepared views (each `input`² values, from [`prepare_view`]) as one batch [N, 1, S, S];
/// a view of another length is an error that says so.
pub fn views_batch(views: &[Vec<f32>], input: u32) -> Result<Tensor, NnError> {
    let s = input as usize;
    let mut flat = Vec::with_capacity(views.len() * s * s);
    for v in views {
        if v.len() != s * s {
            return Err(NnError::BadInput {
                what: "prepared view length",
                got: v.len().to_string(),
                want: (s * s).to_string(),
            });
        }
        flat.extend_from_slice(v);
    }
    Ok(Tensor::from_slice(&flat).view([views.len() as i64, 1, s as i64, s as i64]))
}

/// The card beside a weights file.
pub fn card_path(weights: &Path) -> PathBuf {
    weights.with_extension("json")
}

/// FNV-1a 64 of a file's bytes.
pub fn file_fingerprint(path: &Path) -> Result<u64, NnError> {
    let bytes =
        std::fs::read(path).map_err(|e| NnError::File { path: path.into(), reason: e.to_string() })?;
    Ok(fnv1a(&bytes))
}

pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// Samples the north-up descriptor view out of a camera frame.
///
/// `frame` is `width`×`height` grey bytes, row-major, of a nadir camera with square ground
/// pixels of `mpp` metres whose image up points `heading` radians clockwise from north (the
/// compass). The view is the `view_m`-metre square around the frame centre, north-up, at
/// `out_px` pixels per side (bilinear); only its inscribed disc is used, and pixels outside the
/// frame are taken from its edge. Fails, naming the sizes, when the frame does not cover the
/// disc at this scale (fly higher or use a smaller `view_m`).
pub fn north_up_view(
    frame: &[u8],
    width: u32,
    height: u32,
    mpp: f64,
    heading: f64,
    view_m: f64,
    out_px: u32,
) -> Result<Vec<u8>, NnError> {
    north_up_view_shifted(frame, width, height, mpp, heading, view_m, out_px, 0.0)
}

/// How far, in frame pixels along the image's right axis, a view disc can move from the frame
/// centre and stay inside the frame (one pixel of margin): the side discs of a multi-disc
/// query ([`north_up_view_shifted`] at ± this). None when that is under 4 px (the frame's long
/// side barely covers the disc: a side disc would add nothing).
pub fn side_disc_shift_px(width: u32, height: u32, mpp: f64, view_m: f64) -> Option<f64> {
    let (cx, cy) = (0.5 * (width as f64 - 1.0), 0.5 * (height as f64 - 1.0));
    let radius_px = 0.5 * view_m / mpp;
    let shift = (cx - radius_px - 1.0).floor();
    (mpp.is_finite() && mpp > 0.0 && radius_px <= cy && shift >= 4.0).then_some(shift)
}

/// The ground offset (m north, m east) of a point `shift_px` frame pixels right of the frame
/// centre, for a camera of `mpp` m/px whose image up points `heading` (rad from north).
pub fn frame_shift_ne(shift_px: f64, mpp: f64, heading: f64) -> [f64; 2] {
    let (s, c) = heading.sin_cos();
    [-s * shift_px * mpp, c * shift_px * mpp]
}

/// One view disc of a camera frame, prepared for a network ([`frame_discs`]).
#[derive(Debug, Clone, PartialEq)]
pub struct ViewDisc {
    /// The network input ([`prepare_view`]).
    pub input: Vec<f32>,
    /// Where the disc's ground centre lies from the camera's, m north and m east.
    pub offset_ne: [f64; 2],
}

/// The view discs of a frame (arguments as [`north_up_view`]): the centre disc first, then,
/// with `side_discs` and a frame wide enough ([`side_disc_shift_px`]), the discs shifted left
/// and right along the frame's long axis, each with its ground offset.
#[allow(clippy::too_many_arguments)]
pub fn frame_discs(
    cfg: &DescriptorConfig,
    frame: &[u8],
    width: u32,
    height: u32,
    mpp: f64,
    heading: f64,
    side_discs: bool,
) -> Result<Vec<ViewDisc>, NnError> {
    let mut shifts = vec![0.0];
    if side_discs && let Some(m) = side_disc_shift_px(width, height, mpp, cfg.view_m) {
        shifts.extend([-m, m]);
    }
    shifts
        .into_iter()
        .map(|m| {
            let view =
                north_up_view_shifted(frame, width, height, mpp, heading, cfg.view_m, cfg.sample_px(), m)?;
            Ok(ViewDisc { input: prepare_view(cfg, &view)?, offset_ne: frame_shift_ne(m, mpp, heading) })
        })
        .collect()
}

/// As [`north_up_view`], the view centred `shift_px` frame pixels right of the frame centre
/// (negative: left), on the image's horizontal axis; its ground centre lies
/// [`frame_shift_ne`] from the camera's. The disc must lie inside the frame.
#[allow(clippy::too_many_arguments)]
pub fn north_up_view_shifted(
    frame: &[u8],
    width: u32,
    height: u32,
    mpp: f64,
    heading: f64,
    view_m: f64,
    out_px: u32,
    shift_px: f64,
) -> Result<Vec<u8>, NnError> {
    let (w, h) = (width as usize, height as usize);
    if w < 2 || h < 2 || frame.len() != w * h {
        return Err(NnError::BadInput {
            what: "frame",
            got: format!("{} bytes for {width}×{height}", frame.len()),
            want: "width·height bytes of grey, at least 2×2".into(),
        });
    }
    if !(mpp.is_finite() && mpp > 0.0 && heading.is_finite() && shift_px.is_finite()) {
        return Err(NnError::BadInput {
            what: "frame scale / heading / disc shift",
            got: format!("{mpp} m/px, {heading} rad, {shift_px} px"),
            want: "a finite scale > 0, a finite heading and a finite shift".into(),
        });
    }
    let (s, c) = heading.sin_cos();
    let (fcx, cy) = (0.5 * (w as f64 - 1.0), 0.5 * (h as f64 - 1.0));
    let cx = fcx + shift_px;
    let step = view_m / out_px as f64;
    let half = 0.5 * (out_px as f64 - 1.0);
    // Output pixel (i, j) → ground (north, east) → frame pixel (u, v).
    let to_frame = |i: f64, j: f64| {
        let (e, n) = ((i - half) * step, -(j - half) * step);
        let right = -n * s + e * c;
        let down = -(n * c + e * s);
        (cx + right / mpp, cy + down / mpp)
    };
    // The disc of the view must lie inside the frame (its radius in frame pixels, from the
    // centre, against the distance to the nearest edge), whatever the heading.
    let radius_px = 0.5 * view_m / mpp;
    if radius_px > (fcx - shift_px.abs()).min(cy) {
        return Err(NnError::BadInput {
            what: "frame footprint",
            got: format!(
                "{width}×{height} px at {mpp:.3} m/px ({:.0}×{:.0} m)",
                w as f64 * mpp,
                h as f64 * mpp
            ),
            want: format!(
                "a frame whose shorter side covers the {view_m:.0} m view disc (at least {:.0} px at this scale)",
                view_m / mpp + 1.0
            ),
        });
    }
    let px = |x: usize, y: usize| frame[y * w + x] as f64;
    let mut out = vec![0u8; (out_px * out_px) as usize];
    for j in 0..out_px as usize {
        for i in 0..out_px as usize {
            let (u, v) = to_frame(i as f64, j as f64);
            let (u, v) = (u.clamp(0.0, w as f64 - 1.0), v.clamp(0.0, h as f64 - 1.0));
            let (x0, y0) = ((u.floor() as usize).min(w - 2), (v.floor() as usize).min(h - 2));
            let (ax, ay) = (u - x0 as f64, v - y0 as f64);
            let top = px(x0, y0) + (px(x0 + 1, y0) - px(x0, y0)) * ax;
            let bot = px(x0, y0 + 1) + (px(x0 + 1, y0 + 1) - px(x0, y0 + 1)) * ax;
            out[j * out_px as usize + i] = (top + (bot - top) * ay + 0.5).clamp(0.0, 255.0) as u8;
        }
    }
    Ok(out)
}

/// The network input of a sampled view (`sample_px` square, from [`north_up_view`] or a map
/// render): 2×2 average to the input size, then standardised over the view disc (zero mean,
/// unit variance; a flat view is scaled as if σ were 1 grey level), zero outside it.
pub fn prepare_view(cfg: &DescriptorConfig, view: &[u8]) -> Result<Vec<f32>, NnError> {
    let (s, n) = (cfg.sample_px() as usize, cfg.input as usize);
    if view.len() != s * s {
        return Err(NnError::BadInput {
            what: "sampled view",
            got: format!("{} bytes", view.len()),
            want: format!("{s}×{s} = {} bytes", s * s),
        });
    }
    let mut out = vec![0f32; n * n];
    for y in 0..n {
        for x in 0..n {
            let (a, b) = (2 * y * s + 2 * x, (2 * y + 1) * s + 2 * x);
            out[y * n + x] =
                0.25 * (view[a] as f32 + view[a + 1] as f32 + view[b] as f32 + view[b + 1] as f32);
        }
    }
    let mask = disc_mask(n);
    let inside: Vec<f64> = out.iter().zip(&mask).filter(|(_, m)| **m).map(|(v, _)| *v as f64).collect();
    let mean = inside.iter().sum::<f64>() / inside.len() as f64;
    let var = inside.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / inside.len() as f64;
    let inv = 1.0 / var.sqrt().max(1.0);
    for (v, m) in out.iter_mut().zip(&mask) {
        *v = if *m { ((*v as f64 - mean) * inv) as f32 } else { 0.0 };
    }
    Ok(out)
}

/// The east–west mirror image of a prepared `n`×`n` view (each row reversed): what
/// [`DescriptorNet::describe_mirrored`] describes as a view's second look. The disc mask and the
/// standardisation are symmetric, so this equals preparing the mirrored sample.
pub fn mirror_view(v: &[f32], n: usize) -> Vec<f32> {
    v.chunks(n).flat_map(|row| row.iter().rev().copied()).collect()
}

/// Which pixels of an `n`×`n` input lie in its inscribed disc.
pub fn disc_mask(n: usize) -> Vec<bool> {
    let c = 0.5 * (n as f64 - 1.0);
    let r2 = (0.5 * n as f64).powi(2);
    (0..n * n).map(|i| ((i % n) as f64 - c).powi(2) + ((i / n) as f64 - c).powi(2) <= r2).collect()
}
