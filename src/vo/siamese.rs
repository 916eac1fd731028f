//! Visual odometry from the Siamese displacement network (feature `nn`): coarse, but it answers
//! over any ground, and says how far to trust the answer (its σ becomes the covariance).

use crate::camera::Camera;
use crate::nn::{NnError, SiameseDisplacementNet, SiameseOutput};
use pilotage_filters::Odometry;

#[derive(Debug, thiserror::Error)]
pub enum SiameseError {
    #[error(transparent)]
    Nn(#[from] NnError),
    #[error("bad {field} = {value}: {reason}")]
    BadInput { field: &'static str, value: f64, reason: &'static str },
}

/// The network as an odometry source for a level nadir camera over flat ground.
pub struct SiameseOdometry {
    pub net: SiameseDisplacementNet,
    pub camera: Camera,
    /// Multiplies the network's σ (default 1: the shipped model's 1σ holds 60–76% of its
    /// held-out errors, tests/it/vo_siamese.rs).
    pub sigma_scale: f64,
}

impl SiameseOdometry {
    /// Fails when the camera's frames do not have the network input's aspect ratio.
    pub fn new(net: SiameseDisplacementNet, camera: Camera) -> Result<Self, SiameseError> {
        let k = camera.intrinsics;
        let ar_cam = k.width as f64 / k.height as f64;
        let ar_net = net.config.input_width as f64 / net.config.input_height as f64;
        if (ar_cam / ar_net - 1.0).abs() > 0.01 || k.width < net.config.input_width {
            return Err(NnError::BadInput {
                what: "camera frame size",
                got: format!("{}×{}", k.width, k.height),
                want: format!(
                    "at least {}×{} with that aspect ratio",
                    net.config.input_width, net.config.input_height
                ),
            }
            .into());
        }
        Ok(Self { net, camera, sigma_scale: 1.0 })
    }

    /// Loads a model (`NAME.safetensors` + `NAME.json`) onto the CPU for `camera`.
    pub fn load(model: &std::path::Path, camera: Camera) -> Result<Self, SiameseError> {
        let (net, _) = SiameseDisplacementNet::load(model, tch::Device::Cpu)?;
        Self::new(net, camera)
    }

    /// Ground width of the frame at `altitude_agl`, m.
    pub fn footprint(&self, altitude_agl: f64) -> f64 {
        let k = self.camera.intrinsics;
        k.width as f64 * altitude_agl / k.fx
    }

    /// The network's raw prediction (normalised units).
    pub fn predict(&self, f1: &[u8], f2: &[u8]) -> Result<SiameseOutput, SiameseError> {
        let k = self.camera.intrinsics;
        Ok(self.net.predict(f1, f2, k.width, k.height)?)
    }

    /// Turns a prediction into the filter's measurement at `altitude_agl`.
    pub fn to_odometry(&self, o: &SiameseOutput, t0: f64, t1: f64, altitude_agl: f64) -> Odometry {
        let w = self.footprint(altitude_agl);
        let s = self.sigma_scale;
        let cov = nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::new(
            (s * o.sigma[0] * w).powi(2),
            (s * o.sigma[1] * w).powi(2),
            (s * o.sigma[2]).powi(2),
        ));
        Odometry { t0, t1, dx: o.dx * w, dy: o.dy * w, dtheta: o.dtheta, cov }
    }

    /// The odometry from frame 1 (at `t0`) to frame 2 (at `t1`), `altitude_agl` above the ground.
    pub fn measure(
        &self,
        f1: &[u8],
        t0: f64,
        f2: &[u8],
        t1: f64,
        altitude_agl: f64,
    ) -> Result<Odometry, SiameseError> {
        if !(altitude_agl.is_finite() && altitude_agl > 0.0) {
            return Err(SiameseError::BadInput {
                field: "altitude_agl",
                value: altitude_agl,
                reason: "must be > 0",
            });
        }
        let o = self.predict(f1, f2)?;
        Ok(self.to_odometry(&o, t0, t1, altitude_agl))
    }
}
