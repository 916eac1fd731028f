//! The hybrid of the network and the features (features `vision` + `nn`): the thesis's
//! pipeline (network, then ORB + homography, then a check) done so that it is never worse than
//! the features where they work and still answers where they fail.
//!
//! For each frame pair:
//! 1. the network predicts (dx, dy, dθ) with σ;
//! 2. frames with too little texture go straight to the network (features there are few and
//!    those at the edge of the flat part give wrong homographies);
//! 3. plain [`FeatureOdometry`]; its answer is kept if it agrees with the network (a χ² test of
//!    the difference under both covariances) or if many refinement patches support it;
//! 4. otherwise ORB with **windowed matching** around where the network puts each feature
//!    (radius from its σ), then the sub-pixel refinement; kept if it agrees;
//! 5. otherwise the network's motion **seeds the refinement** directly: frame 2 is warped by
//!    it, phase correlation takes out the residual shift, and the patch refinement fits the
//!    homography (covariance inflated); kept if it agrees, or if many patches support it;
//! 6. otherwise an unconfirmed feature answer from step 3 (or a seeded one with some patch
//!    support), and failing those the network's answer, with its own σ.

use super::feature::{FeatureError, FeatureOdometry, HomographyEstimate, refine_homography};
use super::siamese::{SiameseError, SiameseOdometry};
use crate::nn::SiameseOutput;
use nalgebra::{Matrix3, Vector3};
use pilotage_filters::Odometry;

#[derive(Debug, thiserror::Error)]
pub enum HybridError {
    #[error(transparent)]
    Siamese(#[from] SiameseError),
    #[error(transparent)]
    Feature(#[from] FeatureError),
    #[error("the feature and network cameras differ: {0}")]
    Camera(String),
}

/// Which stage gave the answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum HybridSource {
    Features,
    Windowed,
    Seeded,
    Network,
}

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HybridConfig {
    /// Windowed matching radius: this many of the network's σ (px), within the bounds below
    /// (defaults 3, 12 px, 96 px).
    pub window_sigma: f64,
    pub min_window_px: f64,
    pub max_window_px: f64,
    /// A feature answer agrees with the network when the squared Mahalanobis distance of the
    /// difference under the sum of both covariances is below this (default 25: 5σ in 3 degrees
    /// of freedom; the network's σ is calibrated only to about ±8% of coverage).
    pub agree_chi2: f64,
    /// Covariance inflation of a seeded refinement's answer (default 4, i.e. σ × 2).
    pub seeded_inflation: f64,
    /// A feature or seeded answer that disagrees with the network is still kept with at least
    /// this many patch inliers (of the 12×9 refinement grid) at 0.5 px (default 30).
    pub verified_inliers: usize,
    /// When nothing is verified, a seeded refinement with at least this many patch inliers is
    /// still preferred to the network's answer (default 12).
    pub min_unverified_inliers: usize,
}

impl Default for HybridConfig {
    fn default() -> Self {
        Self {
            window_sigma: 3.0,
            min_window_px: 12.0,
            max_window_px: 96.0,
            agree_chi2: 25.0,
            seeded_inflation: 4.0,
            verified_inliers: 30,
            min_unverified_inliers: 12,
        }
    }
}

/// A hybrid measurement and where it came from.
#[derive(Debug, Clone)]
pub struct HybridMeasurement {
    pub odometry: Odometry,
    pub source: HybridSource,
    /// The network's raw prediction.
    pub network: SiameseOutput,
    /// Why each feature stage that ran did not give the answer.
    pub rejected: Vec<String>,
}

/// The ORB inliers of the plain and the windowed feature stages.
#[derive(Default)]
struct StageInliers {
    plain: Vec<[f32; 4]>,
    windowed: Vec<[f32; 4]>,
}

pub struct HybridOdometry {
    pub features: FeatureOdometry,
    pub network: SiameseOdometry,
    pub config: HybridConfig,
}

/// The frame-1 → frame-2 pixel homography of a motion (normalised units), for a level nadir
/// camera with frames `width` px wide and principal point (cx, cy).
pub fn homography_from_motion(o: &SiameseOutput, width: f64, cx: f64, cy: f64) -> Matrix3<f64> {
    // q = R(φ)(p − p*) in centred px, φ = −dθ, p* = frame 2's centre in frame 1.
    let (psx, psy) = (o.dy * width, -o.dx * width);
    let (s, c) = (-o.dtheta).sin_cos();
    let r = Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0);
    let t = |x: f64, y: f64| Matrix3::new(1.0, 0.0, x, 0.0, 1.0, y, 0.0, 0.0, 1.0);
    t(cx, cy) * r * t(-psx, -psy) * t(-cx, -cy)
}

impl HybridOdometry {
    pub fn new(features: FeatureOdometry, network: SiameseOdometry) -> Result<Self, HybridError> {
        if features.camera != network.camera {
            return Err(HybridError::Camera(format!("{:?} vs {:?}", features.camera, network.camera)));
        }
        Ok(Self { features, network, config: HybridConfig::default() })
    }

    /// Default ORB features and the Siamese model at `model` (loaded onto the CPU), for `camera`.
    pub fn load(model: &std::path::Path, camera: crate::camera::Camera) -> Result<Self, HybridError> {
        Self::new(FeatureOdometry::new(camera), SiameseOdometry::load(model, camera)?)
    }

    fn agrees(&self, a: &Odometry, b: &Odometry) -> Result<(), String> {
        let d = Vector3::new(a.dx - b.dx, a.dy - b.dy, crate::geo::wrap_pi(a.dtheta - b.dtheta));
        let s = a.cov + b.cov;
        let d2 = s.try_inverse().map(|si| (d.transpose() * si * d)[0]).unwrap_or(f64::INFINITY);
        if d2 < self.config.agree_chi2 {
            Ok(())
        } else {
            Err(format!("disagrees with the network: d² {d2:.1} ≥ {}", self.config.agree_chi2))
        }
    }

    /// The odometry from frame 1 (at `t0`) to frame 2 (at `t1`), `altitude_agl` above the ground.
    pub fn measure(
        &self,
        f1: &[u8],
        t0: f64,
        f2: &[u8],
        t1: f64,
        altitude_agl: f64,
    ) -> Result<HybridMeasurement, HybridError> {
        self.measure_into(f1, t0, f2, t1, altitude_agl, None)
    }

    /// As [`measure`](Self::measure); with `inliers`, the ORB inlier correspondences of the
    /// feature stage that gave the answer are appended to it (none for a seeded or network
    /// answer), as (frame 1 x, y, frame 2 x, y) px.
    pub fn measure_into(
        &self,
        f1: &[u8],
        t0: f64,
        f2: &[u8],
        t1: f64,
        altitude_agl: f64,
        inliers: Option<&mut Vec<[f32; 4]>>,
    ) -> Result<HybridMeasurement, HybridError> {
        // Collected always (a few hundred points): the stage that answers is known only at the end.
        let mut stages = StageInliers::default();
        let m = self.measure_collecting(f1, t0, f2, t1, altitude_agl, &mut stages)?;
        if let Some(out) = inliers {
            match m.source {
                HybridSource::Features => out.extend(stages.plain),
                HybridSource::Windowed => out.extend(stages.windowed),
                HybridSource::Seeded | HybridSource::Network => {}
            }
        }
        Ok(m)
    }

    fn measure_collecting(
        &self,
        f1: &[u8],
        t0: f64,
        f2: &[u8],
        t1: f64,
        altitude_agl: f64,
        stages: &mut StageInliers,
    ) -> Result<HybridMeasurement, HybridError> {
        let o = self.network.predict(f1, f2)?;
        if !(altitude_agl.is_finite() && altitude_agl > 0.0) {
            return Err(SiameseError::BadInput {
                field: "altitude_agl",
                value: altitude_agl,
                reason: "must be > 0",
            }
            .into());
        }
        let net = self.network.to_odometry(&o, t0, t1, altitude_agl);
        let mut rejected = Vec::new();
        // A feature answer the network did not confirm: still preferred to the network's own
        // at the end (a refined homography that passed the shape checks is rarely wrong; the
        // network is, at large displacements).
        let mut unverified: Option<(Odometry, HybridSource)> = None;
        let answer =
            |odometry, source, rejected| Ok(HybridMeasurement { odometry, source, network: o, rejected });
        let fo = &self.features;
        let k = fo.camera.intrinsics;
        let (w, h) = (k.width, k.height);
        // 3. plain features (their texture check included: a low-texture pair goes to the network).
        match fo.measure_into(f1, t0, f2, t1, altitude_agl, None, Some(&mut stages.plain)) {
            // Kept when the network agrees, or on its own with many sub-pixel patch inliers:
            // where features work the hybrid is never worse than them.
            Ok((m, est)) => match self.agrees(&m, &net) {
                Ok(()) => return answer(m, HybridSource::Features, rejected),
                Err(_) if est.inliers >= self.config.verified_inliers => {
                    return answer(m, HybridSource::Features, rejected);
                }
                Err(e) => {
                    rejected.push(format!("features: {e}, and only {} patch inliers", est.inliers));
                    unverified = Some((m, HybridSource::Features));
                }
            },
            Err(e @ FeatureError::LowTexture { .. }) => {
                rejected.push(format!("features: {e}"));
                return answer(net, HybridSource::Network, rejected);
            }
            Err(e @ FeatureError::BadFrame { .. }) => return Err(e.into()),
            Err(e) => rejected.push(format!("features: {e}")),
        }
        let h0 = homography_from_motion(&o, w as f64, k.cx, k.cy);
        // 4. windowed matching around the network's prediction.
        let sigma_px = o.sigma[0].max(o.sigma[1]) * w as f64 + o.sigma[2] * 0.5 * (w as f64).hypot(h as f64);
        let radius =
            (self.config.window_sigma * sigma_px).clamp(self.config.min_window_px, self.config.max_window_px);
        let windowed = fo
            .match_frames(f1, f2, Some((&h0, radius)), Some(&mut stages.windowed))
            .and_then(|e| refine_homography(f1, f2, w, h, &e.h, &fo.refine))
            .and_then(|e| fo.odometry_from_homography(&e, t0, t1, altitude_agl));
        match windowed {
            Ok(m) => match self.agrees(&m, &net) {
                Ok(()) => return answer(m, HybridSource::Windowed, rejected),
                Err(e) => rejected.push(format!("windowed: {e}")),
            },
            Err(e) => rejected.push(format!("windowed: {e}")),
        }
        // 5. the network's motion seeds the refinement.
        match self.seeded(f1, f2, &h0, t0, t1, altitude_agl) {
            Ok((mut m, inliers)) => {
                // Verified by the network, or on its own by many sub-pixel patch inliers (the
                // phase correlation finds a residual shift anywhere in the frame, so a seed
                // with the right turn but a wrong shift still converges).
                let verdict = self.agrees(&m, &net).or_else(|e| {
                    if inliers >= self.config.verified_inliers {
                        Ok(())
                    } else {
                        Err(format!(
                            "{e}, and only {inliers} patch inliers (< {})",
                            self.config.verified_inliers
                        ))
                    }
                });
                match verdict {
                    Ok(()) => {
                        m.cov *= self.config.seeded_inflation;
                        return answer(m, HybridSource::Seeded, rejected);
                    }
                    Err(e) => {
                        rejected.push(format!("seeded: {e}"));
                        if unverified.is_none() && inliers >= self.config.min_unverified_inliers {
                            m.cov *= self.config.seeded_inflation;
                            unverified = Some((m, HybridSource::Seeded));
                        }
                    }
                }
            }
            Err(e) => rejected.push(format!("seeded: {e}")),
        }
        match unverified {
            Some((m, source)) => answer(m, source, rejected),
            None => answer(net, HybridSource::Network, rejected),
        }
    }

    fn seeded(
        &self,
        f1: &[u8],
        f2: &[u8],
        h0: &Matrix3<f64>,
        t0: f64,
        t1: f64,
        altitude_agl: f64,
    ) -> Result<(Odometry, usize), FeatureError> {
        let fo = &self.features;
        let k = fo.camera.intrinsics;
        let (w, h) = (k.width, k.height);
        let bad = || FeatureError::BadFrame { width: w, height: h, len: f1.len().min(f2.len()) };
        let m1 = crate::cv::gray_mat(f1, w, h).ok_or_else(bad)??;
        let m2 = crate::cv::gray_mat(f2, w, h).ok_or_else(bad)??;
        let warped = crate::cv::warp_inverse(&m2, h0)?;
        // warped(x) = f2(H0 x) shows f1's scene moved by s: f2(H0 (x + s)) = f1(x).
        let (sx, sy, _) = crate::cv::phase_shift(&m1, &warped)?;
        let h1 = h0 * Matrix3::new(1.0, 0.0, sx, 0.0, 1.0, sy, 0.0, 0.0, 1.0);
        let est: HomographyEstimate = refine_homography(f1, f2, w, h, &h1, &fo.refine)?;
        // One more pass from the refined homography: the first one started up to a few px off.
        let est = refine_homography(f1, f2, w, h, &est.h, &fo.refine)?;
        Ok((fo.odometry_from_homography(&est, t0, t1, altitude_agl)?, est.inliers))
    }
}
