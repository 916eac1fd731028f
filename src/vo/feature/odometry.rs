use super::*;

/// What [`FeatureOdometry`] keeps of the last frames it saw (their texture fraction and
/// features), so that a frame sequence, where each frame is frame 2 of one pair and frame 1 of
/// the next, measures each frame once. A frame is recognised by its bytes (compared in full),
/// so a caller that reuses a buffer for a new image gets no stale answer. A clone starts empty.
#[derive(Default)]
pub struct FrameCache(std::sync::Mutex<Vec<CachedFrame>>);

pub(super) struct CachedFrame {
    pub(super) frame: Vec<u8>,
    pub(super) width: u32,
    /// Texture fraction at the threshold it was measured with.
    pub(super) texture: Option<(f64, f64)>,
    pub(super) features: Option<(OrbConfig, std::sync::Arc<FrameFeatures>)>,
}

/// Frames kept: the two of the last pair.
pub(super) const CACHED_FRAMES: usize = 2;

impl FrameCache {
    fn with<T>(&self, frame: &[u8], width: u32, f: impl FnOnce(&CachedFrame) -> Option<T>) -> Option<T> {
        let cache = self.0.lock().unwrap_or_else(|p| p.into_inner());
        cache.iter().find(|c| c.width == width && c.frame == frame).and_then(f)
    }
    fn update(&self, frame: &[u8], width: u32, f: impl FnOnce(&mut CachedFrame)) {
        let mut cache = self.0.lock().unwrap_or_else(|p| p.into_inner());
        let i = match cache.iter().position(|c| c.width == width && c.frame == frame) {
            Some(i) => i,
            None => {
                if cache.len() >= CACHED_FRAMES {
                    cache.remove(0);
                }
                cache.push(CachedFrame { frame: frame.to_vec(), width, texture: None, features: None });
                cache.len() - 1
            }
        };
        f(&mut cache[i]);
    }
    /// Forgets every frame.
    pub fn clear(&self) {
        self.0.lock().unwrap_or_else(|p| p.into_inner()).clear();
    }
}

impl Clone for FrameCache {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl PartialEq for FrameCache {
    /// A cache is not part of the odometry's settings.
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

impl std::fmt::Debug for FrameCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let n = self.0.lock().map(|c| c.len()).unwrap_or(0);
        write!(f, "FrameCache({n} frames)")
    }
}

/// Visual odometry from ORB features and a refined homography, for a level nadir camera over flat
/// ground: the body-frame displacement (x forward, y right) and heading change between two
/// frames, as the filter's [`pilotage_filters::Odometry`] measurement.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureOdometry {
    pub camera: crate::camera::Camera,
    pub orb: OrbConfig,
    pub refine: RefineConfig,
    /// Position noise of the refined homography at the frame centre, px (1σ per axis; default
    /// 0.05; the turn's σ is this over the quarter-height lever, × √2). On the held-out pairs
    /// of `pilotage eval vo --by-effect` through the realistic camera's noise and vignetting
    /// (the `camera` set) the 68.3% quantile of |error| / σ is 0.50–0.60 per axis: twice the
    /// measured noise, the margin for what the simulator leaves out (parallax, rolling
    /// shutter); under noise σ 8 it is about 1 (docs/camera.md).
    pub sigma_px: f64,
    /// κ of the covariance from the inlier geometry: the refined homography's inliers (n of
    /// them, RMS residual r px, RMS spread s px about their centroid) give σ = κ·r/√n px per
    /// axis at the frame centre and κ·r/(√n·s) rad for the turn; the reported σ is the larger
    /// of that and the `sigma_px` floor (default κ = 3, fitted as docs/results.md says; 0: the
    /// floor alone).
    pub geometry_gain: f64,
    /// Largest scale change between two frames, as |s − 1| (default 0.15: a 15% altitude change
    /// in one frame interval is far beyond any drone's climb rate).
    pub max_scale_change: f64,
    /// Largest anisotropy of the homography's local Jacobian at the frame centre, as
    /// σ₁/σ₂ − 1 (default 0.1; 0 for a pure similarity). Roll/pitch changes between frames
    /// add a little; a wrong fit adds a lot.
    pub max_anisotropy: f64,
    /// Least share of each frame's 16×16 px blocks with a mean Sobel gradient of at least
    /// `texture_threshold` grey levels per px (defaults 0.5 and 4, as the map matcher's
    /// `NccConfig`). Measured over a flat disc painted on the tiles (tests/it/lost_track.rs): frames
    /// a quarter textured gave 1.2 m steps with 3–5° heading errors.
    pub min_texture_fraction: f64,
    pub texture_threshold: f64,
    /// The last pair's frames, measured (see [`FrameCache`]).
    pub cache: FrameCache,
}

impl FeatureOdometry {
    pub fn new(camera: crate::camera::Camera) -> Self {
        Self {
            camera,
            orb: OrbConfig::default(),
            refine: RefineConfig::default(),
            sigma_px: 0.05,
            geometry_gain: 3.0,
            max_scale_change: 0.15,
            max_anisotropy: 0.1,
            min_texture_fraction: 0.5,
            texture_threshold: 4.0,
            cache: FrameCache::default(),
        }
    }

    /// The share of textured blocks of a frame (cached).
    fn texture(&self, frame: &[u8], w: u32, h: u32) -> Result<f64, FeatureError> {
        let t = self.texture_threshold;
        if let Some(v) = self.cache.with(frame, w, |c| c.texture.filter(|x| x.0 == t).map(|x| x.1)) {
            return Ok(v);
        }
        let m = to_mat(frame, w, h)?;
        let v = crate::cv::texture_fraction(&crate::cv::gradient_magnitude(&m, 1.0)?, t)?;
        self.cache.update(frame, w, |c| c.texture = Some((t, v)));
        Ok(v)
    }

    /// The ORB homography between two of the camera's frames, as [`estimate_homography_into`],
    /// each frame's features detected once ([`FrameCache`]): the hybrid's windowed stage matches
    /// the frames the plain stage has just detected.
    pub fn match_frames(
        &self,
        f1: &[u8],
        f2: &[u8],
        prior: Option<(&Matrix3<f64>, f64)>,
        inliers: Option<&mut Vec<[f32; 4]>>,
    ) -> Result<HomographyEstimate, FeatureError> {
        let k = self.camera.intrinsics;
        let (a, b) = (self.features(f1, k.width, k.height)?, self.features(f2, k.width, k.height)?);
        match_features(&a, &b, &self.orb, prior, inliers)
    }

    /// A frame's features (cached).
    fn features(&self, frame: &[u8], w: u32, h: u32) -> Result<std::sync::Arc<FrameFeatures>, FeatureError> {
        let orb = self.orb;
        if let Some(v) =
            self.cache.with(frame, w, |c| c.features.as_ref().filter(|x| x.0 == orb).map(|x| x.1.clone()))
        {
            return Ok(v);
        }
        let v = std::sync::Arc::new(detect_features(frame, w, h, &orb)?);
        self.cache.update(frame, w, |c| c.features = Some((orb, v.clone())));
        Ok(v)
    }

    /// Rejects a homography that a level camera over flat ground cannot produce.
    fn check_shape(&self, hinv: &Matrix3<f64>, cx: f64, cy: f64) -> Result<(), FeatureError> {
        // Jacobian of x ↦ H⁻¹x (dehomogenised) at the frame centre.
        let p = hinv * nalgebra::Vector3::new(cx, cy, 1.0);
        if p.z.abs() < 1e-12 {
            return Err(FeatureError::Degenerate { what: "w at the centre", value: p.z, limit: 0.0 });
        }
        let (x, y, w) = (p.x, p.y, p.z);
        let j = nalgebra::Matrix2::new(
            (hinv[(0, 0)] * w - x * hinv[(2, 0)]) / (w * w),
            (hinv[(0, 1)] * w - x * hinv[(2, 1)]) / (w * w),
            (hinv[(1, 0)] * w - y * hinv[(2, 0)]) / (w * w),
            (hinv[(1, 1)] * w - y * hinv[(2, 1)]) / (w * w),
        );
        let det = j.determinant();
        if det.is_nan() || det <= 0.0 {
            return Err(FeatureError::Degenerate { what: "Jacobian determinant", value: det, limit: 0.0 });
        }
        let sv = j.singular_values();
        let (s1, s2) = (sv[0].max(sv[1]), sv[0].min(sv[1]));
        let scale = (s1 * s2).sqrt();
        if (scale - 1.0).abs() > self.max_scale_change {
            return Err(FeatureError::Degenerate {
                what: "scale change",
                value: scale - 1.0,
                limit: self.max_scale_change,
            });
        }
        let aniso = s1 / s2 - 1.0;
        if aniso > self.max_anisotropy {
            return Err(FeatureError::Degenerate {
                what: "anisotropy",
                value: aniso,
                limit: self.max_anisotropy,
            });
        }
        Ok(())
    }

    /// The odometry from frame 1 (taken at `t0`) to frame 2 (at `t1`), at `altitude_agl` metres
    /// above the ground.
    pub fn measure(
        &self,
        f1: &[u8],
        t0: f64,
        f2: &[u8],
        t1: f64,
        altitude_agl: f64,
    ) -> Result<pilotage_filters::Odometry, FeatureError> {
        self.measure_with_support(f1, t0, f2, t1, altitude_agl).map(|(o, _)| o)
    }

    /// As [`measure`](Self::measure), with the refined homography and its support (patch
    /// inliers of the refinement grid).
    pub fn measure_with_support(
        &self,
        f1: &[u8],
        t0: f64,
        f2: &[u8],
        t1: f64,
        altitude_agl: f64,
    ) -> Result<(pilotage_filters::Odometry, HomographyEstimate), FeatureError> {
        self.measure_into(f1, t0, f2, t1, altitude_agl, None, None)
    }

    /// As [`measure_with_support`](Self::measure_with_support). With `attitude` (each frame's
    /// roll and pitch) the homography is first turned into
    /// the one a level nadir camera at the same places would have seen: a tilt of the body
    /// shifts the whole image by about h·tan(tilt) on the ground (6 m for 3° at 120 m), which
    /// is not motion. With `inliers`, the ORB homography's inlier correspondences are appended
    /// to it (frame 1 x, y → frame 2 x, y, px).
    #[allow(clippy::too_many_arguments)]
    pub fn measure_into(
        &self,
        f1: &[u8],
        t0: f64,
        f2: &[u8],
        t1: f64,
        altitude_agl: f64,
        attitude: Option<[crate::vo::Attitude; 2]>,
        inliers: Option<&mut Vec<[f32; 4]>>,
    ) -> Result<(pilotage_filters::Odometry, HomographyEstimate), FeatureError> {
        let k = self.camera.intrinsics;
        let (w, h) = (k.width, k.height);
        if self.min_texture_fraction > 0.0 {
            for (which, f) in [(1u8, f1), (2, f2)] {
                let fraction = self.texture(f, w, h)?;
                if fraction < self.min_texture_fraction {
                    return Err(FeatureError::LowTexture {
                        which,
                        fraction,
                        needed: self.min_texture_fraction,
                    });
                }
            }
        }
        let orb = self.match_frames(f1, f2, None, inliers)?;
        let mut est = refine_homography(f1, f2, w, h, &orb.h, &self.refine)?;
        if let Some([a1, a2]) = attitude {
            est.h = self.levelled(&est.h, a1, a2, altitude_agl)?;
        }
        Ok((self.odometry_from_homography(&est, t0, t1, altitude_agl)?, est))
    }

    /// The frame-1 → frame-2 homography `h` of frames taken at attitudes `a1`, `a2` as a level
    /// nadir camera at the same places would have seen it: L₂ · h · L₁⁻¹, Lᵢ taking frame i's
    /// pixels to the level camera's (through the ground plane `altitude_agl` below; a pure
    /// rotation about the camera centre, so the altitude cancels; the mount's tilt goes too).
    pub fn levelled(
        &self,
        h: &Matrix3<f64>,
        a1: crate::vo::Attitude,
        a2: crate::vo::Attitude,
        altitude_agl: f64,
    ) -> Result<Matrix3<f64>, FeatureError> {
        let pose = |a: crate::vo::Attitude| crate::camera::Pose {
            position: crate::geo::LatLon::from_deg(0.0, 0.0),
            altitude_agl,
            roll: a.roll,
            pitch: a.pitch,
            yaw: 0.0,
        };
        let level =
            crate::camera::Camera::nadir(self.camera.intrinsics).ground_to_image(&pose(Default::default()));
        let bad = |a: crate::vo::Attitude| FeatureError::BadAttitude {
            roll_deg: a.roll.to_degrees(),
            pitch_deg: a.pitch.to_degrees(),
            altitude_agl,
        };
        let to_level = |a: crate::vo::Attitude| -> Result<Matrix3<f64>, FeatureError> {
            if !(a.roll.is_finite() && a.pitch.is_finite() && altitude_agl > 0.0) {
                return Err(bad(a));
            }
            let g = self.camera.image_to_ground(&pose(a)).ok_or_else(|| bad(a))?;
            Ok(level * g)
        };
        let l1_inv = to_level(a1)?.try_inverse().ok_or_else(|| bad(a1))?;
        let m = to_level(a2)? * h * l1_inv;
        Ok(m / m[(2, 2)])
    }

    /// Checks a frame-1 → frame-2 homography (a level camera over flat ground must give a
    /// near-similarity) and turns it into the odometry at `altitude_agl`.
    pub fn odometry_from_homography(
        &self,
        est: &HomographyEstimate,
        t0: f64,
        t1: f64,
        altitude_agl: f64,
    ) -> Result<pilotage_filters::Odometry, FeatureError> {
        let k = self.camera.intrinsics;
        let h = k.height;
        let Some(hinv) = est.h.try_inverse() else {
            return Err(FeatureError::TooFewInliers {
                inliers: est.inliers,
                matches: est.matches,
                needed: 8,
            });
        };
        self.check_shape(&hinv, k.cx, k.cy)?;
        let map1 = |u: f64, v: f64| {
            let p = hinv * nalgebra::Vector3::new(u, v, 1.0);
            (p.x / p.z, p.y / p.z)
        };
        // Frame 2's centre seen in frame 1 gives the displacement; its "up" axis, the turn.
        let (u1, v1) = map1(k.cx, k.cy);
        let lever = 0.25 * h as f64;
        let (ua, va) = map1(k.cx, k.cy - lever);
        let gsd = altitude_agl / k.fx;
        let dx = (k.cy - v1) * gsd;
        let dy = (u1 - k.cx) * gsd;
        let dtheta = (ua - u1).atan2(-(va - v1));
        let (mut s_xy, mut s_th) = (self.sigma_px, self.sigma_px * std::f64::consts::SQRT_2 / lever);
        if self.geometry_gain > 0.0 && est.inliers > 0 {
            let per = self.geometry_gain * est.rms_px / (est.inliers as f64).sqrt();
            s_xy = s_xy.max(per);
            s_th = s_th.max(per / est.spread_px.max(1.0));
        }
        let var_xy = (s_xy * gsd).powi(2);
        let var_th = s_th.powi(2);
        let cov = nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::new(var_xy, var_xy, var_th));
        Ok(pilotage_filters::Odometry { t0, t1, dx, dy, dtheta, cov })
    }
}
