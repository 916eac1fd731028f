//! Visual odometry sources, each producing a `pilotage_filters::Odometry`: ORB features and a
//! refined homography (feature `vision`), the Siamese network (feature `nn`), and the hybrid of
//! both (both features). [`OdometrySource`] is the seam the navigator flies on.

#[cfg(feature = "vision")]
pub mod feature;
#[cfg(all(feature = "vision", feature = "nn"))]
pub mod hybrid;
#[cfg(feature = "nn")]
pub mod siamese;

use crate::camera::Camera;
use pilotage_filters::Odometry;

/// Roll and pitch of the body when a frame was taken (the AHRS), radians; the convention of
/// [`crate::camera::Pose`].
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Attitude {
    pub roll: f64,
    pub pitch: f64,
}

/// A frame-to-frame odometry source: two grey frames of the camera (row-major, the camera's
/// size) and the altitude above ground in, the filter's measurement or why not out.
pub trait OdometrySource {
    /// Short name for reports ("features", "hybrid", ...).
    fn name(&self) -> &'static str;
    fn camera(&self) -> &Camera;
    fn odometry(&self, f1: &[u8], t0: f64, f2: &[u8], t1: f64, altitude_agl: f64)
    -> Result<Odometry, String>;
    /// As [`odometry`](Self::odometry), with each frame's roll and pitch when the caller wants
    /// the camera's tilt taken out of the motion (sources that cannot ignore it), and the inlier
    /// correspondences behind the answer (frame 1 x, y → frame 2 x, y, px; none from sources
    /// without any) for the rerun view.
    fn odometry_detailed(
        &self,
        f1: &[u8],
        t0: f64,
        f2: &[u8],
        t1: f64,
        altitude_agl: f64,
        attitude: Option<[Attitude; 2]>,
    ) -> (Result<Odometry, String>, Vec<[f32; 4]>) {
        let _ = attitude;
        (self.odometry(f1, t0, f2, t1, altitude_agl), Vec::new())
    }
}

#[cfg(feature = "vision")]
impl OdometrySource for feature::FeatureOdometry {
    fn name(&self) -> &'static str {
        "features"
    }
    fn camera(&self) -> &Camera {
        &self.camera
    }
    fn odometry(
        &self,
        f1: &[u8],
        t0: f64,
        f2: &[u8],
        t1: f64,
        altitude_agl: f64,
    ) -> Result<Odometry, String> {
        self.measure(f1, t0, f2, t1, altitude_agl).map_err(|e| e.to_string())
    }
    fn odometry_detailed(
        &self,
        f1: &[u8],
        t0: f64,
        f2: &[u8],
        t1: f64,
        altitude_agl: f64,
        attitude: Option<[Attitude; 2]>,
    ) -> (Result<Odometry, String>, Vec<[f32; 4]>) {
        let mut matches = Vec::new();
        match self.measure_into(f1, t0, f2, t1, altitude_agl, attitude, Some(&mut matches)) {
            Ok((o, _)) => (Ok(o), matches),
            // The ORB fit may have passed before the refinement or the shape check failed.
            Err(e) => (Err(e.to_string()), Vec::new()),
        }
    }
}

#[cfg(feature = "nn")]
impl OdometrySource for siamese::SiameseOdometry {
    fn name(&self) -> &'static str {
        "siamese"
    }
    fn camera(&self) -> &Camera {
        &self.camera
    }
    fn odometry(
        &self,
        f1: &[u8],
        t0: f64,
        f2: &[u8],
        t1: f64,
        altitude_agl: f64,
    ) -> Result<Odometry, String> {
        self.measure(f1, t0, f2, t1, altitude_agl).map_err(|e| e.to_string())
    }
}

#[cfg(all(feature = "vision", feature = "nn"))]
impl OdometrySource for hybrid::HybridOdometry {
    fn name(&self) -> &'static str {
        "hybrid"
    }
    fn camera(&self) -> &Camera {
        &self.features.camera
    }
    fn odometry(
        &self,
        f1: &[u8],
        t0: f64,
        f2: &[u8],
        t1: f64,
        altitude_agl: f64,
    ) -> Result<Odometry, String> {
        self.measure(f1, t0, f2, t1, altitude_agl).map(|m| m.odometry).map_err(|e| e.to_string())
    }
    /// The network was trained on level pairs: the attitude is not used (yet).
    fn odometry_detailed(
        &self,
        f1: &[u8],
        t0: f64,
        f2: &[u8],
        t1: f64,
        altitude_agl: f64,
        _attitude: Option<[Attitude; 2]>,
    ) -> (Result<Odometry, String>, Vec<[f32; 4]>) {
        let mut matches = Vec::new();
        let o = self.measure_into(f1, t0, f2, t1, altitude_agl, Some(&mut matches)).map(|m| m.odometry);
        (o.map_err(|e| e.to_string()), matches)
    }
}
