use super::*;
use crate::nn::cache::{Cache, Hasher, Key, Reader, Writer};

/// Where the views of each part are centred (their view discs lie inside the part).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Regions {
    /// Camera-date training views: west of the held-out part.
    pub train_camera: GeoBounds,
    /// The held-out east, shrunk by the view radius: validation and test views are centred
    /// here, in a checkerboard of `block_m` squares (validation on one colour, test on the
    /// other), so that both sample the same kinds of ground.
    pub held_out: GeoBounds,
    pub block_m: f64,
    pub(super) roi: Roi,
}

/// The two colours of the held-out checkerboard.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Part {
    Validation,
    Test,
}

/// Side of the held-out checkerboard's squares, m.
pub const BLOCK_M: f64 = 100.0;

/// `b` shrunk by `m` metres on every side (at its centre's scale).
pub fn shrink(b: GeoBounds, m: f64) -> GeoBounds {
    let c = b.centre();
    let lf = LocalFrame::new(Geodetic::new(c.lat, c.lon, 0.0));
    let d = lf.to_geodetic(Ned::new(m, m, 0.0)).latlon();
    let (dlat, dlon) = (d.lat - c.lat, d.lon - c.lon);
    GeoBounds { south: b.south + dlat, north: b.north - dlat, west: b.west + dlon, east: b.east - dlon }
}

impl Regions {
    pub fn of(roi: &Roi, held_out: f64, view_m: f64) -> Self {
        let b = roi.bounds;
        let m = b.west + (1.0 - held_out) * (b.east - b.west);
        let r = 0.5 * view_m;
        Self {
            train_camera: shrink(GeoBounds { east: m, ..b }, r),
            held_out: shrink(GeoBounds { west: m, ..b }, r),
            block_m: BLOCK_M,
            roi: *roi,
        }
    }
    /// Which colour of the checkerboard `p` lies on.
    pub fn part(&self, p: LatLon) -> Part {
        let (x, y) = self.roi.normalise(p);
        let (i, j) =
            ((x * self.roi.width_m / self.block_m).floor(), (y * self.roi.height_m / self.block_m).floor());
        if (i + j).rem_euclid(2.0) < 0.5 { Part::Validation } else { Part::Test }
    }
}

/// The network input of a camera view: turned north-up by the compass, scaled by the
/// altimeter, the `view_m` disc, prepared.
pub fn camera_input(cfg: &RegressionConfig, v: &CameraView) -> Result<Vec<f32>, NnError> {
    frame_input(cfg, &v.frame, v.width, v.height, v.mpp_measured, v.heading_measured)
}

/// A camera view's discs: the centre one and the two side discs ([`frame_discs`]).
pub fn camera_discs(cfg: &RegressionConfig, v: &CameraView) -> Result<Vec<ViewDisc>, NnError> {
    regression_discs(cfg, &v.frame, v.width, v.height, v.mpp_measured, v.heading_measured)
}

/// The frame the head reads: flattened ([`crate::camera::flatten_vignetting`]) when the card
/// says `flat_field`, then through the card's [`RegressionConfig::tone`] (the frame itself
/// when neither changes it).
pub fn head_frame<'a>(
    cfg: &RegressionConfig,
    frame: &'a [u8],
    width: u32,
    height: u32,
) -> std::borrow::Cow<'a, [u8]> {
    cfg.tone.apply(crate::camera::flat_fielded(cfg.flat_field, frame, width, height))
}

/// The three discs of a grey frame of `mpp` m/px whose image up points `heading` rad from
/// north, as the head reads them ([`head_frame`], then [`frame_discs`]).
pub fn regression_discs(
    cfg: &RegressionConfig,
    frame: &[u8],
    width: u32,
    height: u32,
    mpp: f64,
    heading: f64,
) -> Result<Vec<ViewDisc>, NnError> {
    let f = head_frame(cfg, frame, width, height);
    frame_discs(&cfg.view(), &f, width, height, mpp, heading, true)
}

/// The network input of a grey frame of `mpp` m/px whose image up points `heading` rad from
/// north (see [`north_up_view`]; flattened first when the card says `flat_field`).
pub fn frame_input(
    cfg: &RegressionConfig,
    frame: &[u8],
    width: u32,
    height: u32,
    mpp: f64,
    heading: f64,
) -> Result<Vec<f32>, NnError> {
    let vc = cfg.view();
    let f = head_frame(cfg, frame, width, height);
    let view = north_up_view(&f, width, height, mpp, heading, vc.view_m, vc.sample_px())?;
    prepare_view(&vc, &view)
}

/// One training view rendered from the carried map: a random place whose view disc lies on the
/// data, rotated by a compass error and scaled by an altimeter error, photometric effects.
/// Returns the prepared input and the normalised target.
pub fn training_view(
    map: &dyn MapSource,
    roi: &Roi,
    cfg: &RegressionTrainConfig,
    seed: u64,
) -> Result<(Vec<f32>, [f32; 2]), NnError> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let vc = cfg.net.view();
    let sp = vc.sample_px();
    let b = roi.bounds;
    for _ in 0..400 {
        let p = LatLon::new(rng.random_range(b.south..=b.north), rng.random_range(b.west..=b.east));
        let he = cfg.max_heading_error_deg.to_radians();
        let rot = if he > 0.0 { rng.random_range(-he..=he) } else { 0.0 };
        let se = cfg.max_scale_error;
        let scale = 1.0 + if se > 0.0 { rng.random_range(-se..=se) } else { 0.0 };
        let req = RenderRequest::north_up(p, sp, sp, scale * vc.view_m / sp as f64).with_rotation(rot);
        let mut view = match map.render(&req) {
            Ok(w) => w.data,
            Err(MapError::OutsideMap { .. }) => continue,
            Err(e) => return Err(e.into()),
        };
        draw_effects(cfg.effects, &mut rng).apply(&mut view, sp, sp, rng.random());
        let (x, y) = roi.normalise(p);
        return Ok((prepare_view(&vc, &view)?, [x as f32, y as f32]));
    }
    Err(NnError::BadConfig {
        field: "map",
        value: map.name(),
        reason: "400 draws in a row fell off the map's data: the area is too small for the view",
    })
}

/// Camera views of a date at random places of the ROI, with their prepared inputs.
pub struct ViewSet {
    pub views: Vec<CameraView>,
    pub inputs: Vec<Vec<f32>>,
    /// Each view's discs ([`camera_discs`]) when the network reads side discs.
    pub discs: Option<Vec<Vec<ViewDisc>>>,
}

impl ViewSet {
    /// The set's first `n` views (all of them where there are fewer): the set of `n` views
    /// drawn from the same seed.
    pub fn first(&self, n: usize) -> ViewSet {
        let n = n.min(self.views.len());
        ViewSet {
            views: self.views[..n].to_vec(),
            inputs: self.inputs[..n].to_vec(),
            discs: self.discs.as_ref().map(|d| d[..n].to_vec()),
        }
    }

    /// `n` views centred in `within` (frames anywhere on the camera map), from `seed`'s
    /// sequence (view i from `pair_seed(seed, u64::MAX, i)`).
    pub fn sample(
        camera_map: &dyn MapSource,
        within: GeoBounds,
        sampling: CameraSampling,
        net: &RegressionConfig,
        seed: u64,
        n: usize,
    ) -> Result<Self, NnError> {
        let key = set_key(camera_map, within, b"all", sampling, net, seed, n);
        cached(key, || Self::sample_where(camera_map, within, |_| true, sampling, net, seed, n))
    }

    /// `n` views of one part of the held-out checkerboard.
    pub fn sample_part(
        camera_map: &dyn MapSource,
        regions: &Regions,
        part: Part,
        sampling: CameraSampling,
        net: &RegressionConfig,
        seed: u64,
        n: usize,
    ) -> Result<Self, NnError> {
        let which = serde_json::to_vec(&(regions, part)).unwrap_or_default();
        let key = set_key(camera_map, regions.held_out, &which, sampling, net, seed, n);
        cached(key, || {
            Self::sample_where(
                camera_map,
                regions.held_out,
                |p| regions.part(p) == part,
                sampling,
                net,
                seed,
                n,
            )
        })
    }

    /// `n` views centred in `within` where `keep` holds (draws that fail it are skipped).
    pub fn sample_where(
        camera_map: &dyn MapSource,
        within: GeoBounds,
        keep: impl Fn(LatLon) -> bool,
        sampling: CameraSampling,
        net: &RegressionConfig,
        seed: u64,
        n: usize,
    ) -> Result<Self, NnError> {
        let sampler = ViewSampler::new(camera_map, sampling, camera_map.bounds())?;
        let mut views = Vec::with_capacity(n);
        let mut i = 0u64;
        while views.len() < n {
            if i > 20 * n as u64 + 100 {
                return Err(NnError::BadConfig {
                    field: "held_out",
                    value: format!("{n} views"),
                    reason: "too few draws land in the requested part of the area",
                });
            }
            let v = sampler.sample(pair_seed(seed, u64::MAX, i), Some(within))?;
            i += 1;
            if keep(v.position) {
                views.push(v);
            }
        }
        Self::read(views, net)
    }

    /// The same views' frames read again as `net` reads them (its flat field, tone and discs).
    pub fn read_as(&self, net: &RegressionConfig) -> Result<Self, NnError> {
        Self::read(self.views.clone(), net)
    }

    fn read(views: Vec<CameraView>, net: &RegressionConfig) -> Result<Self, NnError> {
        let inputs = views.iter().map(|v| camera_input(net, v)).collect::<Result<Vec<_>, _>>()?;
        let discs = net
            .side_discs
            .then(|| views.iter().map(|v| camera_discs(net, v)).collect::<Result<Vec<_>, _>>())
            .transpose()?;
        Ok(Self { views, inputs, discs })
    }
}

/// The cache key of a view set ([`crate::nn::cache`]): everything its views and their reading
/// are a function of. `None` (no caching) without a cache or for a map without files.
fn set_key(
    camera_map: &dyn MapSource,
    within: GeoBounds,
    which: &[u8],
    sampling: CameraSampling,
    net: &RegressionConfig,
    seed: u64,
    n: usize,
) -> Option<(Cache, Key)> {
    let cache = Cache::from_env()?;
    let map = crate::nn::cache::map_key(camera_map)?;
    let mut h = Hasher::new();
    h.bytes(b"regression view set");
    h.u64(map.0);
    h.u64(map.1);
    for v in [within.south, within.north, within.west, within.east] {
        h.f64(v);
    }
    h.bytes(which);
    h.bytes(&serde_json::to_vec(&sampling).ok()?);
    h.bytes(&serde_json::to_vec(net).ok()?);
    h.u64(seed);
    h.u64(n as u64);
    Some((cache, h.finish()))
}

/// The set `make` gives, read from the cache under `key` where it was stored before.
fn cached(
    key: Option<(Cache, Key)>,
    make: impl FnOnce() -> Result<ViewSet, NnError>,
) -> Result<ViewSet, NnError> {
    let Some((cache, key)) = key else { return make() };
    if let Some(set) = cache.get("views", key).and_then(|b| ViewSet::decode(&b)) {
        return Ok(set);
    }
    let set = make()?;
    cache.put("views", key, &set.encode());
    Ok(set)
}

impl ViewSet {
    fn encode(&self) -> Vec<u8> {
        let mut w = Writer::default();
        w.u64(self.views.len() as u64);
        for v in &self.views {
            w.bytes(&v.frame);
            w.u64(v.width as u64);
            w.u64(v.height as u64);
            for x in [v.mpp, v.mpp_measured, v.position.lat, v.position.lon, v.heading, v.heading_measured] {
                w.f64(x);
            }
        }
        for i in &self.inputs {
            w.f32s(i);
        }
        w.u64(self.discs.is_some() as u64);
        for d in self.discs.iter().flatten() {
            w.u64(d.len() as u64);
            for disc in d {
                w.f32s(&disc.input);
                w.f64(disc.offset_ne[0]);
                w.f64(disc.offset_ne[1]);
            }
        }
        w.0
    }

    /// The set [`encode`](Self::encode) wrote; `None` for bytes of anything else.
    fn decode(b: &[u8]) -> Option<ViewSet> {
        let mut r = Reader(b);
        let n = usize::try_from(r.u64()?).ok()?;
        let mut views = Vec::with_capacity(n.min(1 << 16));
        for _ in 0..n {
            let frame = r.bytes()?;
            let (width, height) = (u32::try_from(r.u64()?).ok()?, u32::try_from(r.u64()?).ok()?);
            let mut x = [0.0; 6];
            for v in &mut x {
                *v = r.f64()?;
            }
            let [mpp, mpp_measured, lat, lon, heading, heading_measured] = x;
            let position = LatLon { lat, lon };
            views.push(CameraView {
                frame,
                width,
                height,
                mpp,
                mpp_measured,
                position,
                heading,
                heading_measured,
            });
        }
        let inputs = (0..n).map(|_| r.f32s()).collect::<Option<Vec<_>>>()?;
        let discs = match r.u64()? {
            0 => None,
            1 => Some(
                (0..n)
                    .map(|_| {
                        let k = usize::try_from(r.u64()?).ok()?;
                        (0..k)
                            .map(|_| Some(ViewDisc { input: r.f32s()?, offset_ne: [r.f64()?, r.f64()?] }))
                            .collect::<Option<Vec<_>>>()
                    })
                    .collect::<Option<Vec<_>>>()?,
            ),
            _ => return None,
        };
        r.done().then_some(ViewSet { views, inputs, discs })
    }
}

/// Errors and Mahalanobis distances of predictions against the truth.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RegressionMetrics {
    pub views: usize,
    pub mean_m: f64,
    pub median_m: f64,
    pub p95_m: f64,
    /// Mean NLL per view of the raw (uncalibrated) normal, metres, with ln 2π.
    pub nll: f64,
    /// Coverage of the raw 1σ/2σ/3σ ellipses.
    pub coverage: [f64; 3],
}

/// Per-view outcome of an evaluation.
#[derive(Debug, Clone, Copy)]
pub struct Scored {
    pub prediction: Prediction,
    /// Error east and north, m.
    pub error_e: f64,
    pub error_n: f64,
    /// Squared Mahalanobis distance under the raw σ.
    pub d2: f64,
}

impl Scored {
    /// A prediction over `roi` scored against the truth.
    pub fn at(roi: &Roi, p: Prediction, truth: LatLon) -> Self {
        let (x, y) = roi.normalise(truth);
        Scored {
            prediction: p,
            error_e: (p.x - x) * roi.width_m,
            error_n: (p.y - y) * roi.height_m,
            d2: p.mahalanobis2(x, y),
        }
    }
    pub fn error(&self) -> f64 {
        self.error_e.hypot(self.error_n)
    }
    /// Squared Mahalanobis distance of the truth under the recalibrated covariance.
    pub fn d2_calibrated(&self, roi: &Roi, cal: &Calibration) -> f64 {
        let c = self.prediction.covariance_ne(roi, cal);
        let det = c[(0, 0)] * c[(1, 1)] - c[(0, 1)] * c[(1, 0)];
        let (n, e) = (self.error_n, self.error_e);
        (c[(1, 1)] * n * n - 2.0 * c[(0, 1)] * n * e + c[(0, 0)] * e * e) / det
    }
}

/// Scores a network on a view set.
pub fn score(net: &RegressionNet, set: &ViewSet) -> Result<Vec<Scored>, NnError> {
    let preds = match &set.discs {
        Some(d) if net.uses_side_discs() => net.predict_discs(d)?,
        _ => net.predict(&set.inputs)?,
    };
    Ok(preds.into_iter().zip(&set.views).map(|(p, v)| scored(net, p, v.position)).collect())
}

/// Scores a network on a view set from the cosines of its discs
/// ([`RegressionNet::disc_cosines`] of `set.discs`), read under the network's config as it is
/// now: as [`score`] for a network that reads the side discs, without describing them again.
pub fn score_cosines(net: &RegressionNet, set: &ViewSet, cos: &DiscCosines) -> Result<Vec<Scored>, NnError> {
    let Some(discs) = &set.discs else {
        return Err(NnError::BadInput {
            what: "view set",
            got: "no discs".into(),
            want: "a set sampled for a network that reads the side discs".into(),
        });
    };
    let preds = net.predict_cosines(discs, cos)?;
    Ok(preds.into_iter().zip(&set.views).map(|(p, v)| scored(net, p, v.position)).collect())
}

impl RegressionMetrics {
    pub fn of(scored: &[Scored], roi: &Roi) -> Self {
        let e: Vec<f64> = scored.iter().map(Scored::error).collect();
        let d2: Vec<f64> = scored.iter().map(|s| s.d2).collect();
        let n = scored.len().max(1) as f64;
        let nll = scored
            .iter()
            .map(|s| {
                let p = &s.prediction;
                let (sx, sy) = (p.sigma_x * roi.width_m, p.sigma_y * roi.height_m);
                (2.0 * std::f64::consts::PI * sx * sy * (1.0 - p.rho * p.rho).sqrt()).ln() + 0.5 * s.d2
            })
            .sum::<f64>()
            / n;
        Self {
            views: scored.len(),
            mean_m: e.iter().sum::<f64>() / n,
            median_m: nearest_rank(&e, 0.5),
            p95_m: nearest_rank(&e, 0.95),
            nll,
            coverage: coverage(&d2, 1.0),
        }
    }
}

/// The validation views a model was selected and calibrated on, rebuilt from its card (the
/// same region, camera, seeds and count as in training), or the same draws rendered with other
/// photometric `effects`.
pub fn validation_set(
    camera_map: &dyn MapSource,
    card: &RegressionCard,
    effects: Option<crate::nn::pairs::Effects>,
) -> Result<ViewSet, NnError> {
    validation_views(camera_map, card, effects, None)
}

/// [`validation_set`] with `n` views instead of the card's `val_views`: the same draws in
/// the same order, so the card's views are the first `val_views` of a larger set.
pub fn validation_views(
    camera_map: &dyn MapSource,
    card: &RegressionCard,
    effects: Option<crate::nn::pairs::Effects>,
    n: Option<usize>,
) -> Result<ViewSet, NnError> {
    let st = card.training_state()?;
    let c = &st.config;
    let regions = Regions::of(&card.roi, c.held_out, card.config.view_m);
    let camera = CameraSampling { effects: effects.unwrap_or(c.camera.effects), ..c.camera };
    ViewSet::sample_part(
        camera_map,
        &regions,
        Part::Validation,
        camera,
        &card.config,
        c.seed ^ VAL_SEED,
        n.unwrap_or(c.val_views),
    )
}
