//! Pinhole camera: intrinsics, pose, ground footprint and the image ↔ ground homography for flat
//! ground, nadir and oblique.
//!
//! Frames: local NED (metres, origin at the point on the ground below the camera), body FRD
//! (x forward, y right, z down) and the OpenCV camera frame (x right, y down, z along the optical
//! axis). A camera mounted looking straight down has its image "up" pointing forward; a mount
//! tilt turns it forward about the camera x axis (0 = nadir, 45° = oblique).
//!
//! Radiometry: the lens's vignetting law ([`vignetting_loss`]) and a per-frame flat field
//! ([`flatten_vignetting`]) that takes an estimated vignetting out of a grey frame before a
//! network describes it.
//!
//! Real lenses: OpenCV's Brown–Conrady distortion, the calibration file it is read from, and the
//! undistortion of frames before VO and fixes see them ([`lens`]).

pub mod lens;

pub use lens::{Calibration, CalibrationError, Distortion, Undistorter};

use crate::geo::{Geodetic, LatLon, LocalFrame, Ned};
use nalgebra::{Matrix3, Rotation3, Vector3};
use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum CameraError {
    #[error("camera {field} = {value} is invalid: {reason}")]
    BadParameter { field: &'static str, value: f64, reason: &'static str },
    #[error("pixel ({u}, {v}) looks at or above the horizon: its ray never meets the ground")]
    AboveHorizon { u: f64, v: f64 },
}

/// Pinhole intrinsics in pixels. Pixel centres sit at integer coordinates.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// From the image size and the horizontal field of view (radians), square pixels, principal
    /// point at the image centre ((W−1)/2, (H−1)/2).
    pub fn from_hfov(width: u32, height: u32, hfov: f64) -> Result<Self, CameraError> {
        if width == 0 || height == 0 {
            return Err(CameraError::BadParameter {
                field: "width/height",
                value: width.min(height) as f64,
                reason: "must be > 0",
            });
        }
        if !(hfov.is_finite() && hfov > 0.0 && hfov < std::f64::consts::PI) {
            return Err(CameraError::BadParameter {
                field: "hfov",
                value: hfov,
                reason: "must be in (0, π)",
            });
        }
        let f = 0.5 * width as f64 / (0.5 * hfov).tan();
        Ok(Self {
            width,
            height,
            fx: f,
            fy: f,
            cx: 0.5 * (width as f64 - 1.0),
            cy: 0.5 * (height as f64 - 1.0),
        })
    }

    /// From explicit focal lengths and principal point.
    pub fn new(width: u32, height: u32, fx: f64, fy: f64, cx: f64, cy: f64) -> Result<Self, CameraError> {
        for (field, value) in [("fx", fx), ("fy", fy)] {
            if !(value.is_finite() && value > 0.0) {
                return Err(CameraError::BadParameter { field, value, reason: "must be finite and > 0" });
            }
        }
        for (field, value) in [("cx", cx), ("cy", cy)] {
            if !value.is_finite() {
                return Err(CameraError::BadParameter { field, value, reason: "must be finite" });
            }
        }
        Ok(Self { width, height, fx, fy, cx, cy })
    }

    pub fn k(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    pub fn hfov(&self) -> f64 {
        2.0 * (0.5 * self.width as f64 / self.fx).atan()
    }
}

/// Where the camera is and how the vehicle is oriented.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Pose {
    pub position: LatLon,
    /// Height above the (flat) ground, m.
    pub altitude_agl: f64,
    /// Body attitude, radians (ZYX: yaw about down, pitch about right, roll about forward).
    pub roll: f64,
    pub pitch: f64,
    pub yaw: f64,
}

impl Pose {
    pub fn validate(&self) -> Result<(), CameraError> {
        let vals = [
            ("lat", self.position.lat),
            ("lon", self.position.lon),
            ("altitude_agl", self.altitude_agl),
            ("roll", self.roll),
            ("pitch", self.pitch),
            ("yaw", self.yaw),
        ];
        for (field, value) in vals {
            if !value.is_finite() {
                return Err(CameraError::BadParameter { field, value, reason: "not finite" });
            }
        }
        if self.altitude_agl <= 0.0 {
            return Err(CameraError::BadParameter {
                field: "altitude_agl",
                value: self.altitude_agl,
                reason: "must be > 0 (above the ground)",
            });
        }
        Ok(())
    }

    /// Rotation body → NED.
    pub fn r_ned_body(&self) -> Rotation3<f64> {
        Rotation3::from_euler_angles(self.roll, self.pitch, self.yaw)
    }
}

/// A camera: intrinsics and its mount on the body.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Camera {
    pub intrinsics: Intrinsics,
    /// Mount tilt forward from nadir, radians (0 = straight down).
    pub tilt: f64,
}

impl Camera {
    pub fn nadir(intrinsics: Intrinsics) -> Self {
        Self { intrinsics, tilt: 0.0 }
    }

    /// Rotation camera → body. Nadir: camera x = body right, camera y = body backward (image up
    /// is forward), camera z = body down; the tilt turns the optical axis forward.
    pub fn r_body_cam(&self) -> Rotation3<f64> {
        let nadir = Rotation3::from_matrix_unchecked(Matrix3::new(
            0.0, -1.0, 0.0, //
            1.0, 0.0, 0.0, //
            0.0, 0.0, 1.0,
        ));
        // Positive tilt turns the optical axis forward: about camera x, Rx(tilt)·z = (0, −sin, cos),
        // which the nadir mount maps to body (sin tilt, 0, cos tilt).
        nadir * Rotation3::from_axis_angle(&Vector3::x_axis(), self.tilt)
    }

    /// Rotation camera → NED for a pose.
    pub fn r_ned_cam(&self, pose: &Pose) -> Rotation3<f64> {
        pose.r_ned_body() * self.r_body_cam()
    }

    /// Homography from ground (north, east, 1) in metres, relative to the point below the
    /// camera, to image pixels (u, v, 1), for flat ground `altitude_agl` below the camera.
    pub fn ground_to_image(&self, pose: &Pose) -> Matrix3<f64> {
        // x ~ K R_cn (X − C), C = (0, 0, −h): for X = (n, e, 0), x ~ K [r1 r2 h·r3] (n, e, 1).
        let r_cn = self.r_ned_cam(pose).inverse().into_inner();
        let h = pose.altitude_agl;
        let m = Matrix3::from_columns(&[
            r_cn.column(0).into_owned(),
            r_cn.column(1).into_owned(),
            r_cn.column(2) * h,
        ]);
        self.intrinsics.k() * m
    }

    /// Inverse of [`Self::ground_to_image`].
    pub fn image_to_ground(&self, pose: &Pose) -> Option<Matrix3<f64>> {
        self.ground_to_image(pose).try_inverse()
    }

    /// The ground point (north, east relative to the point below the camera) seen at pixel
    /// (u, v), by intersecting the pixel's ray with the ground.
    pub fn pixel_to_ground(&self, pose: &Pose, u: f64, v: f64) -> Result<Ned, CameraError> {
        let k = &self.intrinsics;
        let d_cam = Vector3::new((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0);
        let d = self.r_ned_cam(pose) * d_cam;
        // The ray must go down, and not graze the horizon (beyond 89°).
        if d.z <= d.norm() * (1.0f64.to_radians()).sin() {
            return Err(CameraError::AboveHorizon { u, v });
        }
        let t = pose.altitude_agl / d.z;
        Ok(Ned::new(t * d.x, t * d.y, 0.0))
    }

    /// The pixel at which a ground point (relative north/east, m) appears; `None` behind the
    /// camera.
    pub fn ground_to_pixel(&self, pose: &Pose, ground: Ned) -> Option<(f64, f64)> {
        let x = self.ground_to_image(pose) * Vector3::new(ground.n, ground.e, 1.0);
        (x.z > 0.0).then(|| (x.x / x.z, x.y / x.z))
    }

    /// The ground footprint: the four image corners on the ground, as latitude/longitude, in
    /// the order top-left, top-right, bottom-right, bottom-left.
    pub fn footprint(&self, pose: &Pose) -> Result<[LatLon; 4], CameraError> {
        pose.validate()?;
        let k = &self.intrinsics;
        let (w, h) = (k.width as f64 - 1.0, k.height as f64 - 1.0);
        let lf = LocalFrame::new(Geodetic::new(pose.position.lat, pose.position.lon, 0.0));
        let mut out = [pose.position; 4];
        for (i, (u, v)) in
            [(-0.5, -0.5), (w + 0.5, -0.5), (w + 0.5, h + 0.5), (-0.5, h + 0.5)].iter().enumerate()
        {
            let g = self.pixel_to_ground(pose, *u, *v)?;
            out[i] = lf.to_geodetic(g).latlon();
        }
        Ok(out)
    }

    /// Ground sample distance at the image centre for a level nadir pose, m/px.
    pub fn nadir_gsd(&self, altitude_agl: f64) -> f64 {
        altitude_agl / self.intrinsics.fx
    }
}

/// The vignetting law: the fraction of the corner's brightness loss at normalised radius `r`
/// (0 at the principal point, 1 at the frame's corner; beyond 1 it keeps growing). The
/// cos⁴-like falloff 1/(1 + r²)², scaled so that the corner's loss is 1: a frame with vignetting
/// v is multiplied by 1 − v · `vignetting_loss(r)` (the simulator's `sim::photometric`).
pub fn vignetting_loss(r: f64) -> f64 {
    let fall = 1.0 / (1.0 + r * r).powi(2);
    (1.0 - fall) / 0.75
}

/// The normalised radius of pixel (x, y) of a `width`×`height` frame (centred, 1 at the corner):
/// the argument of [`vignetting_loss`].
pub fn frame_radius(x: usize, y: usize, width: usize, height: usize) -> f64 {
    let (cx, cy) = (0.5 * (width as f64 - 1.0), 0.5 * (height as f64 - 1.0));
    let rmax = cx.hypot(cy).max(0.5);
    (x as f64 - cx).hypot(y as f64 - cy) / rmax
}

/// Rings of [`vignetting_loss`] the flat field is fitted on.
const FLAT_FIELD_RINGS: usize = 12;

/// Least R² of the rings' fit for the flat field to act: below it the ring profile is the
/// scene's, not the lens's law. Chosen on the regression head's 400 validation views
/// (docs/log/regression.md, "Vignetting"): mean error with the photometric mix 17.7 m at R² ≥ 0
/// (every darkening taken out) and at 0.7, 18.8 at 0.8, 21.4 at 0.9 (30.4 without the flat
/// field); at 0.7 the flat field touches 8% of clean frames instead of 47%.
pub const FLAT_FIELD_MIN_R2: f64 = 0.7;

/// A frame's vignetting as the flat field sees it ([`fit_vignetting`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VignettingFit {
    /// Darkening at the corner, grey levels (positive: darker at the corners).
    pub darkening: f64,
    /// How much of the ring medians' spread the law explains (weighted R², 0..1).
    pub r2: f64,
}

/// Fits the vignetting law to a grey `width`×`height` frame: the frame is cut into 12 rings of
/// equal [`vignetting_loss`], and the ring medians (robust to a bright roof or a dark field)
/// are fitted, weighted by the rings' pixel counts, with a line a − darkening · loss. None when
/// the frame is too small, of the wrong length, or flat.
pub fn fit_vignetting(frame: &[u8], width: u32, height: u32) -> Option<VignettingFit> {
    let (w, h) = (width as usize, height as usize);
    if w < 8 || h < 8 || frame.len() != w * h {
        return None;
    }
    fit_with_loss(frame, &loss_map(w, h))
}

/// [`vignetting_loss`] at every pixel of a `w`×`h` frame, row-major.
fn loss_map(w: usize, h: usize) -> Vec<f32> {
    (0..w * h).map(|i| vignetting_loss(frame_radius(i % w, i / w, w, h)) as f32).collect()
}

fn fit_with_loss(frame: &[u8], loss: &[f32]) -> Option<VignettingFit> {
    let min_count = (frame.len() / 1000).max(16);
    let mut hist = vec![[0u32; 256]; FLAT_FIELD_RINGS];
    for (&v, &l) in frame.iter().zip(loss) {
        let ring = ((l as f64 * FLAT_FIELD_RINGS as f64) as usize).min(FLAT_FIELD_RINGS - 1);
        hist[ring][v as usize] += 1;
    }
    // (mean loss of the ring, median grey level, pixels)
    let mut rings = Vec::with_capacity(FLAT_FIELD_RINGS);
    for (k, hk) in hist.iter().enumerate() {
        let n: u32 = hk.iter().sum();
        if (n as usize) < min_count {
            continue;
        }
        let (mut acc, mut med) = (0u32, 0usize);
        for (v, c) in hk.iter().enumerate() {
            acc += c;
            if 2 * acc >= n {
                med = v;
                break;
            }
        }
        rings.push(((k as f64 + 0.5) / FLAT_FIELD_RINGS as f64, med as f64, n as f64));
    }
    if rings.len() < 3 {
        return None;
    }
    let sw: f64 = rings.iter().map(|r| r.2).sum();
    let ml = rings.iter().map(|r| r.0 * r.2).sum::<f64>() / sw;
    let mm = rings.iter().map(|r| r.1 * r.2).sum::<f64>() / sw;
    let sll: f64 = rings.iter().map(|r| r.2 * (r.0 - ml).powi(2)).sum();
    let smm: f64 = rings.iter().map(|r| r.2 * (r.1 - mm).powi(2)).sum();
    let slm: f64 = rings.iter().map(|r| r.2 * (r.0 - ml) * (r.1 - mm)).sum();
    if sll <= 1e-12 || smm <= 1e-12 {
        return None;
    }
    let slope = slm / sll;
    Some(VignettingFit { darkening: -slope, r2: (slm * slm / (sll * smm)).clamp(0.0, 1.0) })
}

/// Takes an estimated vignetting out of a grey `width`×`height` frame, in place, and returns
/// the corner's darkening it took out, grey levels (0 when it took none out).
///
/// The law is fitted ([`fit_vignetting`]), and when the frame darkens towards the corners by
/// half a grey level or more and the law explains the ring profile (R² ≥
/// [`FLAT_FIELD_MIN_R2`]), darkening · loss is added back to every pixel. Only a darkening is
/// taken out: ground has no preferred radial brightness, so a brightening is the scene's, and
/// undoing it would only damage a clean frame. The correction is additive: after contrast,
/// gamma and haze a frame's grey levels are no longer the radiance the vignetting multiplied,
/// and per-view standardisation downstream takes out the rest of the gain. Why
/// (docs/log/regression.md, "Vignetting"): under haze the scene's contrast shrinks but the
/// vignetting's gradient does not, and the place descriptor reads the gradient as ground.
pub fn flatten_vignetting(frame: &mut [u8], width: u32, height: u32) -> f64 {
    let (w, h) = (width as usize, height as usize);
    if w < 8 || h < 8 || frame.len() != w * h {
        return 0.0;
    }
    let loss = loss_map(w, h);
    let Some(fit) = fit_with_loss(frame, &loss) else {
        return 0.0;
    };
    if !(fit.darkening >= 0.5 && fit.r2 >= FLAT_FIELD_MIN_R2) {
        return 0.0;
    }
    for (v, &l) in frame.iter_mut().zip(&loss) {
        *v = (*v as f64 + fit.darkening * l as f64).round().clamp(0.0, 255.0) as u8;
    }
    fit.darkening
}

/// The frame with its vignetting taken out ([`flatten_vignetting`]) when `flat_field` holds,
/// else the frame itself, uncopied: what the fix sources read when their config says so.
pub fn flat_fielded(flat_field: bool, frame: &[u8], width: u32, height: u32) -> std::borrow::Cow<'_, [u8]> {
    if flat_field {
        let mut f = frame.to_vec();
        flatten_vignetting(&mut f, width, height);
        std::borrow::Cow::Owned(f)
    } else {
        std::borrow::Cow::Borrowed(frame)
    }
}
