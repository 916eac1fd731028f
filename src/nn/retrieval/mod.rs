//! Training the place descriptor network (USVLoc's recipe) on views rendered from two dates.
//!
//! - The **reference grid**: views of the reference map, north-up, every `spacing_m` metres
//!   ([`ReferenceGrid`]); the index (fix::index) is built on the same grid.
//! - A **batch** holds `batch` camera views, each rendered from the camera date's map at a
//!   random place, heading and altitude, with random photometric effects, then turned north-up
//!   by a compass reading that is off by up to `max_heading_error_deg` and scaled by an
//!   altimeter off by up to `max_scale_error` ([`north_up_view`],
//!   the very code a query goes through); and for each camera view one **positive**, a random
//!   one of the `positives_k` grid references nearest to it, rendered from the reference date.
//!   The camera places of a batch lie in one `cluster_m` square, at least `min_separation_m`
//!   apart, so that the negatives are nearby, confusable places rather than easy far ones.
//! - **Online mining of all triplets**: every other reference in the batch is a negative of
//!   each camera view (B(B−1) = 240 triplets for B = 16), except references closer than
//!   `negative_min_m` to it, which would be near-positives (rel ≥ 0 up to 20 m); those
//!   triplets get weight 0, every other one weight 1.
//! - **Loss**: the weighted soft-margin triplet loss ln(1 + exp(α (d_pos − d_neg))), α = 10,
//!   with Euclidean distances between unit descriptors, averaged over the weighted triplets.
//! - **Flips**: with probability ½ the whole batch (camera views and references) is mirrored
//!   left–right at once. Mirroring one view alone would pair it with a place it does not show.
//!   Optionally (`batch_rotations`) the whole batch is also turned by a multiple of 90°: the
//!   database stays north-aligned, but the network sees its training ground as eight maps.
//! - Validation after every epoch on the held-out east of the map (`held_out`, default 35%,
//!   never trained on): a database of the grid references there and `val_queries` camera
//!   views, R@1 / R@5 at rel ≥ 0 (rel = 1 − Δψ/12° − Δpos/20 m). The best epoch by R@1 is
//!   kept; a checkpoint is written after every epoch; `resume` continues it.
//! - **Map ground** (`map_ground`, with `init` to fine-tune a trained model): that share of the
//!   batches takes its camera views from the reference map itself, anywhere in the area, the
//!   held-out east included: the map is carried on board before the flight, so the network may
//!   learn its places; the camera date of the held-out ground stays unseen.

use super::NnError;
use super::descriptor::{DescriptorConfig, DescriptorNet, north_up_view, prepare_view};
use super::pairs::{Effects, draw_effects};
use super::train::{Progress, pair_seed};
use crate::geo::{Geodetic, LatLon, LocalFrame, Ned};
use crate::map::{GeoBounds, MapError, MapSource, RenderRequest};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use tch::nn::OptimizerConfig;
use tch::{Device, Kind, Tensor};

mod train;

pub use train::*;

/// The paper's relevance score of a retrieved place: 1 − Δψ/12° − Δpos/20 m (≥ 0 counts as a
/// correct retrieval).
pub fn relevance(heading_error: f64, position_error_m: f64) -> f64 {
    1.0 - heading_error.abs().to_degrees() / 12.0 - position_error_m / 20.0
}

pub use crate::map::ReferenceGrid;

/// How the training and validation camera views are drawn.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraSampling {
    /// Frame, px, and horizontal field of view (defaults 320×240, 60°: the flights').
    pub width: u32,
    pub height: u32,
    pub hfov_deg: f64,
    /// Altitude above ground, m, uniform (default 135–160: 0.49–0.58 m/px, where a 320×240
    /// frame covers the 112 m view disc).
    pub min_altitude: f64,
    pub max_altitude: f64,
    /// Compass error, degrees, uniform in ± this (default 3).
    pub max_heading_error_deg: f64,
    /// Altimeter scale error, uniform in ± this fraction (default 0.02).
    pub max_scale_error: f64,
    pub effects: Effects,
    /// Share of views whose exposure is then crushed (default 0): brightness redrawn from
    /// −25…−10 and contrast from 1.05…1.25, the corner of the mix that sends this dark
    /// imagery's shadows to black (docs/log/regression.md, "where the gross views are"). For
    /// training a descriptor on such frames; 0 draws nothing more.
    pub dark_share: f64,
}

impl Default for CameraSampling {
    fn default() -> Self {
        Self {
            width: 320,
            height: 240,
            hfov_deg: 60.0,
            min_altitude: 135.0,
            max_altitude: 160.0,
            max_heading_error_deg: 3.0,
            max_scale_error: 0.02,
            effects: Effects::Mixed,
            dark_share: 0.0,
        }
    }
}

impl CameraSampling {
    pub fn validate(&self) -> Result<(), NnError> {
        let bad =
            |field, value: f64, reason| Err(NnError::BadConfig { field, value: value.to_string(), reason });
        if self.width < 32 || self.height < 32 {
            return bad("camera.width/height", self.width.min(self.height) as f64, "must be at least 32 px");
        }
        if !(self.hfov_deg > 1.0 && self.hfov_deg < 150.0) {
            return bad("camera.hfov_deg", self.hfov_deg, "must be in (1, 150)");
        }
        if !(self.min_altitude > 0.0
            && self.max_altitude >= self.min_altitude
            && self.max_altitude.is_finite())
        {
            return bad("camera.min_altitude/max_altitude", self.min_altitude, "need 0 < min ≤ max");
        }
        if !(0.0..=45.0).contains(&self.max_heading_error_deg) {
            return bad("camera.max_heading_error_deg", self.max_heading_error_deg, "must be in 0..=45");
        }
        if !(0.0..0.5).contains(&self.max_scale_error) {
            return bad("camera.max_scale_error", self.max_scale_error, "must be in [0, 0.5)");
        }
        if !(0.0..=1.0).contains(&self.dark_share) {
            return bad("camera.dark_share", self.dark_share, "must be a share in [0, 1]");
        }
        Ok(())
    }
    /// Focal length, px.
    pub fn fx(&self) -> f64 {
        0.5 * self.width as f64 / (0.5 * self.hfov_deg.to_radians()).tan()
    }
}

/// One rendered camera view and its truth.
#[derive(Debug, Clone)]
pub struct CameraView {
    /// The full camera frame, `width`×`height` grey.
    pub frame: Vec<u8>,
    pub width: u32,
    pub height: u32,
    /// Ground metres per frame pixel (truth) and the one the altimeter gives.
    pub mpp: f64,
    pub mpp_measured: f64,
    pub position: LatLon,
    /// True heading and the compass reading, rad.
    pub heading: f64,
    pub heading_measured: f64,
}

/// Draws camera views from a region of the camera map.
pub struct ViewSampler<'a> {
    map: &'a dyn MapSource,
    pub sampling: CameraSampling,
    area: GeoBounds,
}

impl<'a> ViewSampler<'a> {
    pub fn new(map: &'a dyn MapSource, sampling: CameraSampling, area: GeoBounds) -> Result<Self, NnError> {
        sampling.validate()?;
        Ok(Self { map, sampling, area })
    }
    pub fn area(&self) -> GeoBounds {
        self.area
    }

    /// The view for `seed`, at a random place of `within` (default: the sampler's area) whose
    /// whole frame lies in the sampler's area.
    pub fn sample(&self, seed: u64, within: Option<GeoBounds>) -> Result<CameraView, NnError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let s = &self.sampling;
        let box_ = within.unwrap_or(self.area);
        for _ in 0..400 {
            let altitude = rng.random_range(s.min_altitude..=s.max_altitude);
            let mpp = altitude / s.fx();
            let heading = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
            let p = LatLon::new(
                rng.random_range(box_.south..=box_.north),
                rng.random_range(box_.west..=box_.east),
            );
            let radius = 0.5 * mpp * (s.width as f64).hypot(s.height as f64);
            if !inside(&self.area, p, radius) {
                continue;
            }
            let req = RenderRequest::north_up(p, s.width, s.height, mpp).with_rotation(heading);
            let mut frame = match self.map.render(&req) {
                Ok(w) => w.data,
                Err(MapError::OutsideMap { .. }) => continue,
                Err(e) => return Err(e.into()),
            };
            let mut fx = draw_effects(s.effects, &mut rng);
            if s.dark_share > 0.0 && rng.random_bool(s.dark_share) {
                fx.brightness = rng.random_range(-25.0..-10.0);
                fx.contrast = rng.random_range(1.05..1.25);
            }
            fx.apply(&mut frame, s.width, s.height, rng.random());
            let he = s.max_heading_error_deg.to_radians();
            let heading_measured = heading + if he > 0.0 { rng.random_range(-he..=he) } else { 0.0 };
            let se = s.max_scale_error;
            let mpp_measured = mpp * (1.0 + if se > 0.0 { rng.random_range(-se..=se) } else { 0.0 });
            return Ok(CameraView {
                frame,
                width: s.width,
                height: s.height,
                mpp,
                mpp_measured,
                position: p,
                heading,
                heading_measured,
            });
        }
        Err(NnError::BadConfig {
            field: "map",
            value: self.map.name(),
            reason: "400 draws in a row fell outside the region: the region is too small for the frame",
        })
    }
}

/// Whether the square of half-side `r` metres around `p` lies inside `area`.
pub fn inside(area: &GeoBounds, p: LatLon, r: f64) -> bool {
    let lf = LocalFrame::new(Geodetic::new(p.lat, p.lon, 0.0));
    [(r, r), (-r, -r), (r, -r), (-r, r)]
        .iter()
        .all(|&(n, e)| area.contains(lf.to_geodetic(Ned::new(n, e, 0.0)).latlon()))
}

/// The training and held-out parts of a map: west and east of a meridian at `held_out` of its
/// width from the east.
pub fn split(bounds: GeoBounds, held_out: f64) -> (GeoBounds, GeoBounds) {
    let m = bounds.west + (1.0 - held_out) * (bounds.east - bounds.west);
    (GeoBounds { east: m, ..bounds }, GeoBounds { west: m, ..bounds })
}

/// The reference view of grid node `p`: north-up, `view_m` square, from the reference map,
/// prepared for the network.
pub fn reference_view(map: &dyn MapSource, cfg: &DescriptorConfig, p: LatLon) -> Result<Vec<f32>, NnError> {
    let s = cfg.sample_px();
    let w = map.render(&RenderRequest::north_up(p, s, s, cfg.view_m / s as f64))?;
    prepare_view(cfg, &w.data)
}

/// The grid nodes whose reference view lies wholly on the map's data (a tile rectangle's
/// bounds can reach beyond the imagery), with their prepared views.
pub fn render_nodes(
    map: &dyn MapSource,
    cfg: &DescriptorConfig,
    grid: &ReferenceGrid,
) -> Result<(Vec<usize>, Vec<Vec<f32>>), NnError> {
    let (mut ids, mut views) = (Vec::new(), Vec::new());
    for i in 0..grid.len() {
        match reference_view(map, cfg, grid.node(i)) {
            Ok(v) => {
                ids.push(i);
                views.push(v);
            }
            Err(NnError::Map(MapError::OutsideMap { .. })) => {}
            Err(e) => return Err(e),
        }
    }
    Ok((ids, views))
}

/// The query view of a camera frame, prepared for the network.
pub fn query_view(cfg: &DescriptorConfig, v: &CameraView) -> Result<Vec<f32>, NnError> {
    let view = north_up_view(
        &v.frame,
        v.width,
        v.height,
        v.mpp_measured,
        v.heading_measured,
        cfg.view_m,
        cfg.sample_px(),
    )?;
    prepare_view(cfg, &view)
}
