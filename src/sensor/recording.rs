//! A camera's recording: its images ([`Images`]: an image folder, a video), the vehicle's
//! telemetry on the same clock, and the camera's calibration, read as [`CameraFrame`]s.
//!
//! Each frame is checked against the calibration's size, undistorted where the calibration has
//! a lens model, and handed on with the telemetry at its exposure. A frame that cannot be read
//! is an error of that frame alone ([`FrameError`]), so a caller can count it and go on.

use super::telemetry::{TelemetryTrack, read_telemetry};
use super::{CameraFrame, SourceError};
use crate::camera::{Calibration, Camera, Undistorter};
use crate::geo::LatLon;
use std::path::{Path, PathBuf};

/// A frame that could not be read: the rest of the recording still can.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    #[error("{frames_csv}, line {line}: frame {path}: {why}")]
    File { frames_csv: PathBuf, line: usize, path: PathBuf, why: String },
    #[error("{video}, frame {index} (t = {t} s): {why}")]
    Video { video: PathBuf, index: usize, t: f64, why: String },
}

/// A grey image: width, height and row-major grey levels.
pub type Grey = (u32, u32, Vec<u8>);

/// Where a recording's images come from; each kind is one file of this module.
pub trait Images: Send {
    /// Every frame's exposure time on the sensor clock, in increasing order, known before any
    /// frame is read.
    fn stamps(&self) -> &[f64];
    /// Frame `i`'s image, grey; called with `i` = 0, 1, 2… in turn.
    fn read(&mut self, i: usize) -> Result<Grey, FrameError>;
    /// Where frame `i` is, for an error of the frame as a whole.
    fn error(&self, i: usize, why: String) -> FrameError;
    /// Once the source has found that it holds fewer frames than it has stamps: how many.
    fn frames_held(&self) -> Option<usize> {
        None
    }
}

/// Where a video's exposure times come from.
#[derive(Debug, Clone, PartialEq)]
pub enum Stamps {
    /// A CSV file with a `t` column, one row per frame of the video, in order.
    File(PathBuf),
    /// Frame `i` at `t0 + i / fps`.
    Rate { fps: f64, t0: f64 },
}

/// What [`Recording::open`] reads besides the input; each `None` is the default beside it.
#[derive(Debug, Clone, Default)]
pub struct OpenOptions {
    /// The camera's calibration file. Default: calibration.yaml, .yml or .json in the folder
    /// (for a video: beside it).
    pub calibration: Option<PathBuf>,
    /// The telemetry file. Default: telemetry.csv in the folder (beside a video).
    pub telemetry: Option<PathBuf>,
    /// A video's stamps. Default: the CSV file of the video's name with the extension `.csv`.
    pub stamps: Option<Stamps>,
}

/// What a recording's frames met on the way, counted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct RecordingCounts {
    /// Frames handed on.
    pub frames: usize,
    /// Frames whose image could not be read ([`FrameError`]), and stamps a video has no frame for.
    pub unreadable: usize,
    /// Frames whose telemetry was held over a gap.
    pub stale_telemetry: usize,
}

/// The frames' stamps, read before any frame: the median interval, and the intervals off it.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct FrameTiming {
    pub median_interval_s: f64,
    /// Intervals over 1.5 median ones: frames that never arrived.
    pub gaps: usize,
    pub max_interval_s: f64,
    /// The largest difference of any other interval from the median, ms: the stamps' jitter.
    pub max_jitter_ms: f64,
}

impl FrameTiming {
    fn of(t: &[f64]) -> Self {
        let mut d: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
        if d.is_empty() {
            return FrameTiming::default();
        }
        let med = crate::stats::median(&d);
        d.sort_by(f64::total_cmp);
        let gaps = d.iter().filter(|&&x| x > 1.5 * med).count();
        let max_jitter_ms =
            1e3 * d.iter().filter(|&&x| x <= 1.5 * med).map(|x| (x - med).abs()).fold(0.0, f64::max);
        FrameTiming { median_interval_s: med, gaps, max_interval_s: d[d.len() - 1], max_jitter_ms }
    }
}

/// A recording as a source of [`CameraFrame`]s.
pub struct Recording {
    images: Box<dyn Images>,
    telemetry: TelemetryTrack,
    telemetry_path: PathBuf,
    pub calibration: Calibration,
    undistorter: Option<Undistorter>,
    next: usize,
    pub counts: RecordingCounts,
}

impl Recording {
    /// Opens `input`: a folder with frames.csv ([`super::folder`]), or a video file
    /// ([`super::video`], feature `vision`).
    pub fn open(input: &Path, opts: &OpenOptions) -> Result<Self, SourceError> {
        let dir = if input.is_dir() {
            input.to_path_buf()
        } else {
            input.parent().map(Path::to_path_buf).unwrap_or_default()
        };
        let cal_path = match &opts.calibration {
            Some(p) => p.clone(),
            None => ["calibration.yaml", "calibration.yml", "calibration.json"]
                .iter()
                .map(|n| dir.join(n))
                .find(|p| p.is_file())
                .ok_or_else(|| SourceError::File {
                    path: dir.clone(),
                    why: "no calibration.yaml, .yml or .json here (or give the camera's calibration file)"
                        .into(),
                })?,
        };
        let calibration = Calibration::load(&cal_path)?;
        let images: Box<dyn Images> = if input.is_dir() {
            if opts.stamps.is_some() {
                return Err(SourceError::File {
                    path: input.to_path_buf(),
                    why: "a folder's stamps are its frames.csv: timestamps and a frame rate are for a video"
                        .into(),
                });
            }
            Box::new(super::folder::Folder::open(input)?)
        } else {
            open_video(input, opts.stamps.as_ref())?
        };
        let telemetry_path = opts.telemetry.clone().unwrap_or_else(|| dir.join("telemetry.csv"));
        let telemetry = TelemetryTrack::new(&read_telemetry(&telemetry_path)?);
        let undistorter = (!calibration.distortion.is_none()).then(|| Undistorter::new(&calibration));
        Ok(Recording {
            images,
            telemetry,
            telemetry_path,
            calibration,
            undistorter,
            next: 0,
            counts: RecordingCounts::default(),
        })
    }

    /// The camera, mounted `tilt` rad forward from nadir.
    pub fn camera(&self, tilt: f64) -> Camera {
        Camera { intrinsics: self.calibration.intrinsics, tilt }
    }

    /// The first GNSS reading of the telemetry: where the vehicle was when it was last known.
    pub fn start(&self) -> Option<(f64, LatLon)> {
        self.telemetry.first_gnss()
    }

    /// The telemetry file read.
    pub fn telemetry_path(&self) -> &Path {
        &self.telemetry_path
    }

    /// The frames' stamps: gaps and jitter.
    pub fn timing(&self) -> FrameTiming {
        FrameTiming::of(self.images.stamps())
    }

    /// Frames still to come.
    pub fn remaining(&self) -> usize {
        self.images.stamps().len() - self.next
    }

    fn read(&mut self, i: usize) -> Result<CameraFrame, FrameError> {
        let t = self.images.stamps()[i];
        let (w, h, mut pixels) = self.images.read(i)?;
        let k = self.calibration.intrinsics;
        if (w, h) != (k.width, k.height) {
            return Err(self
                .images
                .error(i, format!("{w}×{h} px, the calibration's camera is {}×{}", k.width, k.height)));
        }
        if let Some(u) = &self.undistorter {
            pixels = u.apply(&pixels).map_err(|why| self.images.error(i, why))?;
        }
        let (mut telemetry, stale) = self.telemetry.at(t).expect("the track has a heading and a height");
        telemetry.gnss = self.telemetry.gnss_since(i.checked_sub(1).map(|j| self.images.stamps()[j]), t);
        if stale {
            self.counts.stale_telemetry += 1;
        }
        Ok(CameraFrame { t, width: k.width, height: k.height, pixels, telemetry })
    }
}

#[cfg(feature = "vision")]
fn open_video(input: &Path, stamps: Option<&Stamps>) -> Result<Box<dyn Images>, SourceError> {
    Ok(Box::new(super::video::Video::open(input, stamps)?))
}

#[cfg(not(feature = "vision"))]
fn open_video(input: &Path, _: Option<&Stamps>) -> Result<Box<dyn Images>, SourceError> {
    Err(SourceError::File {
        path: input.to_path_buf(),
        why: "not a folder, and this build reads no video (feature `vision`)".into(),
    })
}

impl Iterator for Recording {
    type Item = Result<CameraFrame, FrameError>;

    fn next(&mut self) -> Option<Self::Item> {
        let n = self.images.stamps().len();
        if self.next >= n || self.images.frames_held().is_some_and(|held| self.next >= held) {
            // A video shorter than its stamps: the stamps past its end are frames lost.
            self.counts.unreadable += n - self.next.min(n);
            self.next = n;
            return None;
        }
        let i = self.next;
        self.next += 1;
        let r = self.read(i);
        match &r {
            Ok(_) => self.counts.frames += 1,
            Err(_) => self.counts.unreadable += 1,
        }
        Some(r)
    }
}
