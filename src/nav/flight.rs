//! A whole flight: the simulator's frames through the navigator, with the time of each stage.
//! What the flight produced is a [`FlightLog`]; `eval::flight` turns it into the summary and the
//! files of `pilotage fly`.

use super::{NavConfig, Navigator, Step};
use crate::camera::Camera;
use crate::map::MapSource;
use crate::sim::{Photometric, Route, RouteError, SensorConfig, Simulator, TrajectoryConfig};
use std::time::Instant;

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
    pub fixes: Vec<super::FixRecord>,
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
    Nav(#[from] super::NavError),
    #[error("the route gave no frames")]
    Empty,
}

/// Flies `setup.route`: the camera sees `camera_map`, fixes match against `reference`.
/// `observe(frame, step, done, total)` is called after every frame (progress, recording).
pub fn fly(
    setup: &FlightSetup,
    camera_map: &dyn MapSource,
    reference: &dyn MapSource,
    observe: impl FnMut(&crate::sim::Frame, &Step, usize, usize),
) -> Result<FlightLog, FlightError> {
    fly_with(setup, camera_map, reference, super::Plugins::default(), observe)
}

/// As [`fly`], on another odometry source than the default ORB features (`None`: those).
pub fn fly_with<'a>(
    setup: &FlightSetup,
    camera_map: &dyn MapSource,
    reference: &'a dyn MapSource,
    plugins: super::Plugins<'a>,
    observe: impl FnMut(&crate::sim::Frame, &Step, usize, usize),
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
    plugins: super::Plugins<'a>,
    observe: impl FnMut(&crate::sim::Frame, &Step, usize, usize),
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
    observe: impl FnMut(&crate::sim::Frame, &Step, usize, usize),
) -> Result<FlightLog, FlightError> {
    fly_frames_with(frames, total, camera, nav_cfg, reference, super::Plugins::default(), observe)
}

/// As [`fly_frames`], on another odometry source (`None`: the default ORB features).
pub fn fly_frames_with<'a>(
    mut frames: impl Iterator<Item = Result<crate::sim::Frame, FlightError>>,
    total: usize,
    camera: Camera,
    nav_cfg: NavConfig,
    reference: &'a dyn MapSource,
    plugins: super::Plugins<'a>,
    mut observe: impl FnMut(&crate::sim::Frame, &Step, usize, usize),
) -> Result<FlightLog, FlightError> {
    let start = Instant::now();
    let mut nav: Option<Box<Navigator>> = None;
    let mut plugins = Some(plugins);
    let mut steps = Vec::with_capacity(total);
    let mut render_s = 0.0;
    for i in 0..total {
        let c = Instant::now();
        let Some(f) = frames.next() else { break };
        let f = f?;
        render_s += c.elapsed().as_secs_f64();
        if nav.is_none() {
            // Start where the vehicle is (the last GNSS position before the outage), heading
            // from the compass. Boxed: the navigator holds three filters, too large for a
            // debug build's test-thread stack when kept inline in this frame.
            let mut n = Box::new(Navigator::new(
                nav_cfg,
                camera,
                reference,
                f.truth.position,
                f.sensors.compass_heading,
                f.truth.t,
            )?);
            if let Some(p) = plugins.take() {
                n.install(p);
            }
            nav = Some(n);
        }
        let n = nav.as_mut().expect("set above");
        let mut step = n.step(f);
        if let Some(f) = n.last_frame() {
            observe(f, &step, i + 1, total);
        }
        // The inlier lists are for the observer (rerun); a whole flight of them is megabytes.
        step.vo_matches = Vec::new();
        steps.push(step);
    }
    let nav = nav.ok_or(FlightError::Empty)?;
    let o = nav.origin().origin();
    Ok(FlightLog {
        steps,
        fixes: nav.fixes().to_vec(),
        render_s,
        wall_s: start.elapsed().as_secs_f64(),
        origin_lat_deg: o.lat.to_degrees(),
        origin_lon_deg: o.lon.to_degrees(),
        resets: nav.filter().reset_counter(),
        position_gate: nav_cfg.filter.position_gate,
    })
}
