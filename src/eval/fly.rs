//! A whole flight with the truth beside it: the simulator's frames (or a recording's) split
//! into what the navigator sees ([`CameraFrame`]) and the truth, which the navigator never
//! sees; each estimate is joined to the truth of its frame's time here ([`Step`], and
//! [`ScoredFix`] for the fixes). What the flight produced is a [`FlightLog`];
//! [`super::flight`] turns it into the summary and the files of `pilotage fly`.

use crate::camera::Camera;
use crate::geo::{LatLon, LocalFrame};
use crate::map::MapSource;
use crate::nav::{CameraFrame, Estimate, FixRecord, NavConfig, Navigator, Telemetry};
use crate::sim::{Photometric, Route, RouteError, Sample, SensorConfig, Simulator, TrajectoryConfig};
use std::time::Instant;

/// A fix record joined to the truth of its frame's time.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ScoredFix {
    #[serde(flatten)]
    pub record: FixRecord,
    /// Distance of the fix from the truth, m (NaN before an answer).
    pub error: f64,
    /// The truth's squared Mahalanobis distance under the fix's own covariance (NaN before an
    /// answer): the fix source's consistency apart from the filter's, χ²₂ mean 2 when its
    /// covariance is honest.
    pub d2: f64,
    /// The fix's heading minus the truth's, rad (NaN where the fix measured none).
    pub heading_error: f64,
}

impl ScoredFix {
    /// `record` against the truth `truth` (local frame north and east, m; heading, rad) of
    /// its frame.
    pub fn of(record: FixRecord, origin: &LocalFrame, truth: (f64, f64, f64)) -> Self {
        let truth_ne = (truth.0, truth.1);
        let heading_error = record.heading.map_or(f64::NAN, |(h, _)| crate::geo::wrap_pi(h - truth.2));
        let (mut error, mut d2) = (f64::NAN, f64::NAN);
        if let Some(p) = record.position {
            let ne = origin.latlon_to_ned(p);
            let d = nalgebra::Vector2::new(ne.n - truth_ne.0, ne.e - truth_ne.1);
            error = d.x.hypot(d.y);
            if let Some(c) = record.cov_ne {
                let cov = nalgebra::Matrix2::new(c[0][0], c[0][1], c[1][0], c[1][1]);
                d2 = cov.cholesky().map_or(f64::NAN, |c| d.dot(&c.solve(&d)));
            }
        }
        Self { record, error, d2, heading_error }
    }
}

impl std::ops::Deref for ScoredFix {
    type Target = FixRecord;
    fn deref(&self) -> &FixRecord {
        &self.record
    }
}

/// One navigator estimate joined to the truth of its frame's time.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    /// The navigator's estimate (its fields read through `Step` too).
    pub est: Estimate,
    pub truth: LatLon,
    /// The truth in the local frame of the start, m.
    pub truth_ne: (f64, f64),
    pub truth_yaw: f64,
    /// Horizontal error of the estimate, m.
    pub error: f64,
    /// The estimate's heading less the truth's, rad in (−π, π].
    pub heading_error: f64,
    /// The baselines' horizontal errors, m.
    pub vo_only_error: f64,
    pub vo_compass_error: f64,
    pub fix_only_error: Option<f64>,
    /// The estimate's fix and delivered records, scored ([`Estimate::fix`],
    /// [`Estimate::delivered`]; those two are left empty).
    pub fix: Option<ScoredFix>,
    pub delivered: Vec<ScoredFix>,
}

impl std::ops::Deref for Step {
    type Target = Estimate;
    fn deref(&self) -> &Estimate {
        &self.est
    }
}

/// The truth of each frame seen so far, by time, in the local frame of the start.
#[derive(Debug, Clone, Default)]
struct TruthTrack {
    t: Vec<f64>,
    ne: Vec<(f64, f64, f64)>,
}

impl TruthTrack {
    fn push(&mut self, t: f64, ne: (f64, f64), yaw: f64) {
        self.t.push(t);
        self.ne.push((ne.0, ne.1, yaw));
    }
    /// The truth (north, east, heading) at a frame's time `t` (a record's time is its
    /// frame's, exactly); NaN for a time no frame had.
    fn at(&self, t: f64) -> (f64, f64, f64) {
        let i = self.t.partition_point(|&x| x < t);
        match self.t.get(i) {
            Some(&x) if x == t => self.ne[i],
            _ => (f64::NAN, f64::NAN, f64::NAN),
        }
    }
}

impl Step {
    /// `e` against the truth `truth` of its frame.
    fn join(mut e: Estimate, truth: &Sample, origin: &LocalFrame, track: &TruthTrack) -> Self {
        let g = origin.latlon_to_ned(truth.position);
        let err = |(n, e): (f64, f64)| (n - g.n).hypot(e - g.e);
        let score = |r: FixRecord| {
            let at = track.at(r.t);
            ScoredFix::of(r, origin, at)
        };
        let fix = e.fix.take().map(score);
        let delivered = std::mem::take(&mut e.delivered).into_iter().map(score).collect();
        Self {
            truth: truth.position,
            truth_ne: (g.n, g.e),
            truth_yaw: truth.yaw,
            error: err(e.estimate_ne),
            heading_error: crate::geo::wrap_pi(e.yaw - truth.yaw),
            vo_only_error: err(e.vo_only_ne),
            vo_compass_error: err(e.vo_compass_ne),
            fix_only_error: e.fix_only_ne.map(err),
            fix,
            delivered,
            est: e,
        }
    }
}

/// A simulated or recorded frame split into what the navigator sees and the truth.
fn split(f: crate::sim::Frame) -> (CameraFrame, Sample) {
    let s = f.sensors;
    let frame = CameraFrame {
        t: s.t,
        width: f.image.width,
        height: f.image.height,
        pixels: f.image.data,
        telemetry: Telemetry {
            roll: s.roll,
            pitch: s.pitch,
            roll_sigma: None,
            pitch_sigma: None,
            height_m: s.baro_alt,
            heading: s.compass_heading,
            heading_sigma: None,
            heading_fresh: true,
            gnss: None,
        },
    };
    (frame, f.truth)
}

/// Everything a flight needs besides the maps.
#[derive(Debug, Clone)]
pub struct FlightSetup {
    pub route: Route,
    pub camera: Camera,
    pub trajectory: TrajectoryConfig,
    pub sensors: SensorConfig,
    pub photometric: Photometric,
    pub nav: NavConfig,
    pub seed: u64,
    /// Stop after this many frames (all when `None`).
    pub max_frames: Option<usize>,
}

/// A flown route: every step, and the wall time spent rendering frames (the simulator) and in
/// the navigator.
#[derive(Debug, Clone)]
pub struct FlightLog {
    pub steps: Vec<Step>,
    pub fixes: Vec<ScoredFix>,
    pub render_s: f64,
    pub wall_s: f64,
    /// The local frame's origin (the start), degrees.
    pub origin_lat_deg: f64,
    pub origin_lon_deg: f64,
    pub resets: u32,
    /// The filter's position-fix gate, σ (NIS = test ratio · gate²).
    pub position_gate: f64,
}

#[derive(Debug, thiserror::Error)]
pub enum FlightError {
    #[error(transparent)]
    Route(#[from] RouteError),
    #[error("frame {index}: {source}")]
    View { index: usize, source: crate::sim::view::ViewError },
    #[error(transparent)]
    Dataset(#[from] crate::sim::dataset::DatasetError),
    #[error(transparent)]
    Nav(#[from] crate::nav::NavError),
    #[error("the route gave no frames")]
    Empty,
}

/// Flies `setup.route`: the camera sees `camera_map`, fixes match against `reference`.
/// `observe(frame, step, done, total)` is called after every frame (progress, recording).
pub fn fly(
    setup: &FlightSetup,
    camera_map: &dyn MapSource,
    reference: &dyn MapSource,
    observe: impl FnMut(&CameraFrame, &Step, usize, usize),
) -> Result<FlightLog, FlightError> {
    fly_with(setup, camera_map, reference, crate::nav::Plugins::default(), observe)
}

/// As [`fly`], on another odometry source than the default ORB features (`None`: those).
pub fn fly_with<'a>(
    setup: &FlightSetup,
    camera_map: &dyn MapSource,
    reference: &'a dyn MapSource,
    plugins: crate::nav::Plugins<'a>,
    observe: impl FnMut(&CameraFrame, &Step, usize, usize),
) -> Result<FlightLog, FlightError> {
    let sim = Simulator::new(
        camera_map,
        setup.camera,
        &setup.route,
        &setup.trajectory,
        setup.sensors,
        setup.photometric,
        setup.seed,
    )?;
    let total = setup.max_frames.map_or(sim.remaining(), |m| m.min(sim.remaining()));
    let frames =
        sim.take(total).enumerate().map(|(index, f)| f.map_err(|source| FlightError::View { index, source }));
    fly_frames_with(frames, total, setup.camera, setup.nav, reference, plugins, observe)
}

/// Flies a recorded flight (`pilotage sim`'s format, [`crate::sim::Dataset`]), with `plugins`
/// (default: ORB features, NCC map fixes).
pub fn fly_dataset<'a>(
    mut dataset: crate::sim::Dataset,
    max_frames: Option<usize>,
    nav: NavConfig,
    reference: &'a dyn MapSource,
    plugins: crate::nav::Plugins<'a>,
    observe: impl FnMut(&CameraFrame, &Step, usize, usize),
) -> Result<FlightLog, FlightError> {
    let total = max_frames.map_or(dataset.remaining(), |m| m.min(dataset.remaining()));
    let camera = dataset.camera;
    let frames = dataset.by_ref().take(total).map(|f| f.map_err(FlightError::from));
    fly_frames_with(frames, total, camera, nav, reference, plugins, observe)
}

/// Any frame source through the navigator. The time spent producing frames (rendering or
/// reading them) is `FlightLog::render_s`.
pub fn fly_frames(
    frames: impl Iterator<Item = Result<crate::sim::Frame, FlightError>>,
    total: usize,
    camera: Camera,
    nav_cfg: NavConfig,
    reference: &dyn MapSource,
    observe: impl FnMut(&CameraFrame, &Step, usize, usize),
) -> Result<FlightLog, FlightError> {
    fly_frames_with(frames, total, camera, nav_cfg, reference, crate::nav::Plugins::default(), observe)
}

/// As [`fly_frames`], on another odometry source (`None`: the default ORB features).
pub fn fly_frames_with<'a>(
    mut frames: impl Iterator<Item = Result<crate::sim::Frame, FlightError>>,
    total: usize,
    camera: Camera,
    nav_cfg: NavConfig,
    reference: &'a dyn MapSource,
    plugins: crate::nav::Plugins<'a>,
    mut observe: impl FnMut(&CameraFrame, &Step, usize, usize),
) -> Result<FlightLog, FlightError> {
    let start = Instant::now();
    let mut nav: Option<Box<Navigator>> = None;
    let mut plugins = Some(plugins);
    let mut steps = Vec::with_capacity(total);
    let mut track = TruthTrack::default();
    let mut render_s = 0.0;
    for i in 0..total {
        let c = Instant::now();
        let Some(f) = frames.next() else { break };
        let (frame, truth) = split(f?);
        render_s += c.elapsed().as_secs_f64();
        if nav.is_none() {
            // Start where the vehicle is (the last GNSS position before the outage), heading
            // from the compass. Boxed: the navigator holds three filters, too large for a
            // debug build's test-thread stack when kept inline in this frame.
            let mut p = plugins.take().unwrap_or_default();
            let fixes = p.fixes.take().unwrap_or_else(|| {
                Box::new(crate::fix::ncc::NccFixSource { reference, cfg: nav_cfg.ncc_fix() })
            });
            let mut n = Box::new(Navigator::new(
                nav_cfg,
                camera,
                fixes,
                truth.position,
                frame.telemetry.heading,
                frame.t,
            )?);
            n.install(p);
            nav = Some(n);
        }
        let n = nav.as_mut().expect("set above");
        let g = n.origin().latlon_to_ned(truth.position);
        track.push(frame.t, (g.n, g.e), truth.yaw);
        let estimate = n.step(frame);
        let mut step = Step::join(estimate, &truth, n.origin(), &track);
        if let Some(f) = n.last_frame() {
            observe(f, &step, i + 1, total);
        }
        // The inlier lists are for the observer (rerun); a whole flight of them is megabytes.
        step.est.vo_matches = Vec::new();
        steps.push(step);
    }
    let nav = nav.ok_or(FlightError::Empty)?;
    let o = nav.origin().origin();
    Ok(FlightLog {
        steps,
        fixes: nav.fixes().iter().map(|r| ScoredFix::of(r.clone(), nav.origin(), track.at(r.t))).collect(),
        render_s,
        wall_s: start.elapsed().as_secs_f64(),
        origin_lat_deg: o.lat.to_degrees(),
        origin_lon_deg: o.lon.to_degrees(),
        resets: nav.filter().reset_counter(),
        position_gate: nav_cfg.filter.position_gate,
    })
}
