//! The cross-date localisation experiment: render a camera frame from one date's map at a true
//! pose, then find it on the other date's map around a prior that is off by up to a few tens of
//! metres. This is the smoke job of the README and the first real absolute fix.

use super::ErrorStats;
use crate::fix::FixError;
use crate::fix::ncc::{self, NccConfig, NccMatch};
use crate::geo::{Geodetic, LatLon, LocalFrame, Ned};
use crate::map::{GeoBounds, MapError, MapSource, RenderRequest};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

/// One experiment's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CrossDateConfig {
    /// Frame size, px (default 320×240).
    pub width: u32,
    pub height: u32,
    /// Ground resolution of the frame, m/px (default 0.5).
    pub mpp: f64,
    /// Largest prior error, m (default 20).
    pub max_prior_error: f64,
    pub ncc: NccConfig,
}

impl Default for CrossDateConfig {
    fn default() -> Self {
        Self { width: 320, height: 240, mpp: 0.5, max_prior_error: 20.0, ncc: NccConfig::default() }
    }
}

/// One trial's outcome.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trial {
    pub truth: LatLon,
    pub prior: LatLon,
    pub matched: NccMatch,
    /// Estimate minus truth, m.
    pub error: Ned,
    /// Prior minus truth, m.
    pub prior_error: Ned,
    /// Wall time of the match (render of the search window included), s.
    pub seconds: f64,
}

impl Trial {
    pub fn error_m(&self) -> f64 {
        self.error.horizontal_norm()
    }
}

/// Runs one trial at a given truth and prior.
pub fn run_trial(
    camera_map: &dyn MapSource,
    reference_map: &dyn MapSource,
    truth: LatLon,
    prior: LatLon,
    cfg: &CrossDateConfig,
) -> Result<Trial, FixError> {
    let frame = camera_map.render(&RenderRequest::north_up(truth, cfg.width, cfg.height, cfg.mpp))?;
    let t0 = Instant::now();
    let matched =
        ncc::match_frame(&frame.data, cfg.width, cfg.height, cfg.mpp, 0.0, prior, reference_map, &cfg.ncc)?;
    let seconds = t0.elapsed().as_secs_f64();
    let lf = LocalFrame::new(Geodetic::new(truth.lat, truth.lon, 0.0));
    let mut error = lf.latlon_to_ned(matched.position);
    let mut prior_error = lf.latlon_to_ned(prior);
    error.d = 0.0;
    prior_error.d = 0.0;
    Ok(Trial { truth, prior, matched, error, prior_error, seconds })
}

/// The box where both maps hold data, shrunk by `margin` metres on every side.
pub fn common_area(a: &dyn MapSource, b: &dyn MapSource, margin: f64) -> GeoBounds {
    let (ba, bb) = (a.bounds(), b.bounds());
    let mut g = GeoBounds {
        south: ba.south.max(bb.south),
        west: ba.west.max(bb.west),
        north: ba.north.min(bb.north),
        east: ba.east.min(bb.east),
    };
    let dlat = margin / crate::geo::wgs84::meridional_radius(g.centre().lat);
    let dlon = margin / (crate::geo::wgs84::prime_vertical_radius(g.centre().lat) * g.centre().lat.cos());
    g.south += dlat;
    g.north -= dlat;
    g.west += dlon;
    g.east -= dlon;
    g
}

/// Runs `n` seeded random trials: truth uniform over the common area, prior error uniform in
/// direction and in [0, max_prior_error] metres. Positions whose windows reach outside either
/// map are drawn again (the tile rectangle is larger than the imagery it holds).
pub fn run_trials(
    camera_map: &dyn MapSource,
    reference_map: &dyn MapSource,
    n: usize,
    seed: u64,
    cfg: &CrossDateConfig,
    mut progress: impl FnMut(&Trial),
) -> Result<Vec<Trial>, FixError> {
    let half_diag = 0.5 * (cfg.ncc.search_width as f64).hypot(cfg.ncc.search_height as f64) * cfg.mpp;
    let area = common_area(camera_map, reference_map, half_diag + cfg.max_prior_error);
    if area.south >= area.north || area.west >= area.east {
        return Err(FixError::BadConfig {
            field: "maps",
            value: format!("{} / {}", camera_map.name(), reference_map.name()),
            reason: "the maps have no common area large enough for the search window",
        });
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(n);
    let mut redraws = 0usize;
    while out.len() < n {
        let truth =
            LatLon::new(rng.random_range(area.south..area.north), rng.random_range(area.west..area.east));
        let bearing = rng.random_range(0.0..std::f64::consts::TAU);
        let dist = rng.random_range(0.0..=cfg.max_prior_error);
        let lf = LocalFrame::new(Geodetic::new(truth.lat, truth.lon, 0.0));
        let prior = lf.to_geodetic(Ned::new(dist * bearing.cos(), dist * bearing.sin(), 0.0)).latlon();
        match run_trial(camera_map, reference_map, truth, prior, cfg) {
            Ok(t) => {
                progress(&t);
                out.push(t);
            }
            Err(FixError::Map(MapError::OutsideMap { .. })) if redraws < 100 * n.max(1) => redraws += 1,
            Err(e) => return Err(e),
        }
    }
    Ok(out)
}

/// Error statistics of a set of trials, m.
pub fn stats(trials: &[Trial]) -> Option<ErrorStats> {
    ErrorStats::of(&trials.iter().map(Trial::error_m).collect::<Vec<_>>())
}
