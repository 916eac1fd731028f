//! What the navigator takes: camera frames stamped on the sensor clock, each with the vehicle's
//! telemetry at its exposure. Any producer makes them: the simulator, a recorded flight, an
//! image folder, a video or a live camera. Nothing here knows where the vehicle really is.

pub mod folder;
pub mod recording;
mod table;
pub mod telemetry;
#[cfg(feature = "vision")]
pub mod video;

pub use recording::{FrameError, FrameTiming, OpenOptions, Recording, RecordingCounts, Stamps};

/// A recording that cannot be read at all: the file, line and field at fault.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    #[error("{path}: {why}")]
    File { path: std::path::PathBuf, why: String },
    #[error("{path}, line {line}: {why}")]
    Line { path: std::path::PathBuf, line: usize, why: String },
    #[error("{path}, line {line}, field `{field}` = {value:?}: {why}")]
    Field { path: std::path::PathBuf, line: usize, field: String, value: String, why: String },
    #[error(transparent)]
    Calibration(#[from] crate::camera::CalibrationError),
}

/// The vehicle's telemetry at a frame's exposure, on the frame's clock.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Telemetry {
    /// Roll and pitch, rad (the odometry levels the frames with them when
    /// `nav::NavConfig::level_with_attitude` is set).
    pub roll: f64,
    pub pitch: f64,
    /// σ of this roll and pitch, rad; `None`: not known, and the levelled odometry carries no
    /// attitude error.
    pub roll_sigma: Option<f64>,
    pub pitch_sigma: Option<f64>,
    /// Height of the camera above the ground, m (a barometric altitude less the ground's
    /// elevation): the frames' scale, m/px = height / fx.
    pub height_m: f64,
    /// Compass heading, rad clockwise from north.
    pub heading: f64,
    /// σ of this heading, rad; `None`: the navigator's `compass_sigma_deg`.
    pub heading_sigma: Option<f64>,
    /// Whether the heading was read at this exposure (or interpolated between readings around
    /// it); false where an older reading was held over a gap, and the navigator then does not
    /// fuse it as a compass measurement.
    pub heading_fresh: bool,
    /// A GNSS reading taken since the previous frame (the latest), for monitoring: the
    /// navigator compares it with its estimate and never fuses it.
    pub gnss: Option<GnssReading>,
}

/// A GNSS position reading handed on with a frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct GnssReading {
    pub position: crate::geo::LatLon,
    /// How long before the frame's exposure it was taken, s (≥ 0).
    pub age_s: f64,
    /// The receiver's own horizontal σ, m, where it states one (MAVLink GPS_RAW_INT `h_acc`,
    /// taken for each axis: conservative if it is the horizontal radius); `None`: the
    /// navigator's `[nav] gnss_sigma_m`.
    pub sigma_m: Option<f64>,
}

/// One grey camera frame as the navigator takes it.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrame {
    /// Sensor clock time of the exposure, s. Frames come in increasing time.
    pub t: f64,
    pub width: u32,
    pub height: u32,
    /// Grey levels, row-major, `width × height`.
    pub pixels: Vec<u8>,
    pub telemetry: Telemetry,
}
