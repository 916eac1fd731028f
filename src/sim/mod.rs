//! Simulation: routes, smooth trajectories along them, what a camera sees of a map (view
//! rendering), sensor readings with noise and bias, and photometric effects.

pub mod dataset;
pub mod patch;
pub mod photometric;
pub mod route;
pub mod sensors;
pub mod trajectory;
pub mod view;

pub use dataset::Dataset;
pub use patch::FlatPatch;
pub use photometric::Photometric;
pub use route::{Route, RouteError, Waypoint};
pub use sensors::{SensorConfig, SensorReading, Sensors};
pub use trajectory::{Sample, TrajectoryConfig, fly};
pub use view::{render_view, render_view_through};

use crate::camera::{Camera, Distortion, Pose};
use crate::map::{MapSource, Window};

/// One step of a simulated flight: the truth, the sensors' readings, and the camera frame.
#[derive(Debug, Clone)]
pub struct Frame {
    pub index: usize,
    pub truth: Sample,
    pub sensors: SensorReading,
    pub image: Window,
}

/// The simulator as an iterator, for use in-process: each item is the next frame of the flight
/// (or the error that stopped it: a frame reaching outside the map, for example).
pub struct Simulator<'a> {
    map: &'a dyn MapSource,
    camera: Camera,
    samples: std::vec::IntoIter<Sample>,
    sensors: Sensors,
    photometric: Photometric,
    lens: Distortion,
    seed: u64,
    index: usize,
}

impl<'a> Simulator<'a> {
    pub fn new(
        map: &'a dyn MapSource,
        camera: Camera,
        route: &Route,
        trajectory: &TrajectoryConfig,
        sensors: SensorConfig,
        photometric: Photometric,
        seed: u64,
    ) -> Result<Self, RouteError> {
        photometric.validate().map_err(|(field, value)| RouteError::Setting {
            field,
            value,
            reason: "out of range",
        })?;
        Ok(Self {
            map,
            camera,
            samples: fly(route, trajectory)?.into_iter(),
            sensors: Sensors::new(sensors, seed)?,
            photometric,
            lens: Distortion::default(),
            seed,
            index: 0,
        })
    }

    /// The camera's frames seen through `lens` (optics: before the photometric effects).
    pub fn with_lens(mut self, lens: Distortion) -> Self {
        self.lens = lens;
        self
    }
}

impl Simulator<'_> {
    /// Frames still to come.
    pub fn remaining(&self) -> usize {
        self.samples.len()
    }
}

impl Iterator for Simulator<'_> {
    type Item = Result<Frame, view::ViewError>;

    fn next(&mut self) -> Option<Self::Item> {
        let truth = self.samples.next()?;
        let pose = Pose {
            position: truth.position,
            altitude_agl: truth.alt_agl,
            roll: truth.roll,
            pitch: truth.pitch,
            yaw: truth.yaw,
        };
        let index = self.index;
        self.index += 1;
        let sensors = self.sensors.read(&truth);
        Some(render_view_through(self.map, &self.camera, &self.lens, &pose, None).map(|mut image| {
            let seed = self.seed.wrapping_mul(1_000_003).wrapping_add(index as u64);
            self.photometric.apply(&mut image.data, image.width, image.height, seed);
            Frame { index, truth, sensors, image }
        }))
    }
}
