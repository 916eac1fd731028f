//! A recorded flight in the simulator's format (what `pilotage sim` writes) as a frame source:
//! `run.toml` (camera: width, height, hfov_deg, tilt_deg; rate_hz), `groundtruth.csv`
//! (t, lat_deg, lon_deg, alt_m, roll_deg, pitch_deg, yaw_deg), `sensors.csv` (t, roll_deg,
//! pitch_deg, baro_alt_m, compass_deg) and `frames/000000.png`, … (8-bit grey). With a
//! `calibration.yaml` (or `.json`: OpenCV's layout, [`crate::camera::Calibration`]) the camera
//! is the calibration's, and every frame is undistorted before it is handed on. A real camera's
//! recording converted to this layout flies the same way.

use super::{Frame, Sample, SensorReading};
use crate::camera::{Camera, Intrinsics};
use crate::geo::{Geodetic, LatLon, LocalFrame};
use crate::map::{RenderRequest, Window};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {why}")]
    File { path: PathBuf, why: String },
    #[error("{path}, line {line}: {why}")]
    Line { path: PathBuf, line: usize, why: String },
    #[error("{path}: field `{field}` = {value}: {why}")]
    Field { path: PathBuf, field: &'static str, value: String, why: String },
    #[error(transparent)]
    Calibration(#[from] crate::camera::CalibrationError),
}

#[derive(serde::Deserialize)]
struct RunToml {
    width: u32,
    height: u32,
    hfov_deg: f64,
    #[serde(default)]
    tilt_deg: f64,
}

fn read_csv(path: &Path, cols: usize) -> Result<Vec<Vec<f64>>, DatasetError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| DatasetError::File { path: path.to_path_buf(), why: e.to_string() })?;
    let mut rows = Vec::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        if line.trim().is_empty() {
            continue;
        }
        let err = |why: String| DatasetError::Line { path: path.to_path_buf(), line: i + 1, why };
        let v: Vec<&str> = line.split(',').collect();
        if v.len() != cols {
            return Err(err(format!("{} fields, expected {cols}", v.len())));
        }
        let mut r = Vec::with_capacity(cols);
        for (k, s) in v.iter().enumerate() {
            let x: f64 =
                s.trim().parse().map_err(|_| err(format!("field {} {s:?} is not a number", k + 1)))?;
            if !x.is_finite() {
                return Err(err(format!("field {} is {x}", k + 1)));
            }
            r.push(x);
        }
        rows.push(r);
    }
    Ok(rows)
}

/// A recorded flight: the camera it was taken with and its frames, read one at a time.
pub struct Dataset {
    dir: PathBuf,
    pub camera: Camera,
    /// The lens's undistortion, where the recording has a calibration file.
    undistorter: Option<crate::camera::Undistorter>,
    truth: Vec<Vec<f64>>,
    sensors: Vec<Vec<f64>>,
    origin: LocalFrame,
    next: usize,
}

impl Dataset {
    pub fn open(dir: impl AsRef<Path>) -> Result<Self, DatasetError> {
        let dir = dir.as_ref().to_path_buf();
        let run_path = dir.join("run.toml");
        let text = std::fs::read_to_string(&run_path)
            .map_err(|e| DatasetError::File { path: run_path.clone(), why: e.to_string() })?;
        let run: RunToml = toml::from_str(&text)
            .map_err(|e| DatasetError::File { path: run_path.clone(), why: e.to_string() })?;
        let k = Intrinsics::from_hfov(run.width, run.height, run.hfov_deg.to_radians()).map_err(|e| {
            DatasetError::Field {
                path: run_path.clone(),
                field: "hfov_deg",
                value: run.hfov_deg.to_string(),
                why: e.to_string(),
            }
        })?;
        if !(run.tilt_deg.is_finite() && run.tilt_deg.abs() < 80.0) {
            return Err(DatasetError::Field {
                path: run_path,
                field: "tilt_deg",
                value: run.tilt_deg.to_string(),
                why: "must be finite and within ±80°".into(),
            });
        }
        let (k, undistorter) = match ["calibration.yaml", "calibration.yml", "calibration.json"]
            .iter()
            .map(|n| dir.join(n))
            .find(|p| p.is_file())
        {
            Some(p) => {
                let c = crate::camera::Calibration::load(&p)?;
                let ck = c.intrinsics;
                if (ck.width, ck.height) != (run.width, run.height) {
                    return Err(DatasetError::Field {
                        path: p,
                        field: "image_width/image_height",
                        value: format!("{}×{}", ck.width, ck.height),
                        why: format!("run.toml's frames are {}×{}", run.width, run.height),
                    });
                }
                (ck, (!c.distortion.is_none()).then(|| crate::camera::Undistorter::new(&c)))
            }
            None => (k, None),
        };
        let camera = Camera { intrinsics: k, tilt: run.tilt_deg.to_radians() };
        let gt_path = dir.join("groundtruth.csv");
        let truth = read_csv(&gt_path, 7)?;
        let sensors = read_csv(&dir.join("sensors.csv"), 5)?;
        if truth.is_empty() || truth.len() != sensors.len() {
            return Err(DatasetError::File {
                path: gt_path,
                why: format!("{} ground-truth rows and {} sensor rows", truth.len(), sensors.len()),
            });
        }
        let (lat, lon) = (truth[0][1].to_radians(), truth[0][2].to_radians());
        Ok(Self {
            dir,
            camera,
            undistorter,
            truth,
            sensors,
            origin: LocalFrame::new(Geodetic::new(lat, lon, 0.0)),
            next: 0,
        })
    }

    /// Frames still to come.
    pub fn remaining(&self) -> usize {
        self.truth.len() - self.next
    }

    fn frame(&self, i: usize) -> Result<Frame, DatasetError> {
        let (g, s) = (&self.truth[i], &self.sensors[i]);
        let position = LatLon::from_deg(g[1], g[2]);
        let ned = self.origin.latlon_to_ned(position);
        // Course and speed from the neighbouring ground-truth rows (evaluation only).
        let (a, b) = (i.saturating_sub(1), (i + 1).min(self.truth.len() - 1));
        let (pa, pb) = (
            self.origin.latlon_to_ned(LatLon::from_deg(self.truth[a][1], self.truth[a][2])),
            self.origin.latlon_to_ned(LatLon::from_deg(self.truth[b][1], self.truth[b][2])),
        );
        let dt = self.truth[b][0] - self.truth[a][0];
        let (course, speed) = if dt > 0.0 {
            ((pb.e - pa.e).atan2(pb.n - pa.n), (pb.n - pa.n).hypot(pb.e - pa.e) / dt)
        } else {
            (g[6].to_radians(), 0.0)
        };
        let truth = Sample {
            t: g[0],
            position,
            alt_agl: g[3],
            roll: g[4].to_radians(),
            pitch: g[5].to_radians(),
            yaw: g[6].to_radians(),
            course,
            speed,
            ned,
        };
        let sensors = SensorReading {
            t: s[0],
            roll: s[1].to_radians(),
            pitch: s[2].to_radians(),
            baro_alt: s[3],
            compass_heading: s[4].to_radians(),
        };
        let path = self.dir.join("frames").join(format!("{i:06}.png"));
        let img =
            image::open(&path).map_err(|e| DatasetError::File { path: path.clone(), why: e.to_string() })?;
        let k = self.camera.intrinsics;
        if img.width() != k.width || img.height() != k.height {
            return Err(DatasetError::File {
                path,
                why: format!("{}×{} px, run.toml says {}×{}", img.width(), img.height(), k.width, k.height),
            });
        }
        let mut data = img.into_luma8().into_raw();
        if let Some(u) = &self.undistorter {
            data = u.apply(&data).map_err(|why| DatasetError::File { path: path.clone(), why })?;
        }
        let request = RenderRequest::north_up(position, k.width, k.height, self.camera.nadir_gsd(g[3]));
        let image = Window { request, width: k.width, height: k.height, data, filled: 0 };
        Ok(Frame { index: i, truth, sensors, image })
    }
}

impl Iterator for Dataset {
    type Item = Result<Frame, DatasetError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.next >= self.truth.len() {
            return None;
        }
        let f = self.frame(self.next);
        self.next += 1;
        Some(f)
    }
}
