//! ORB features and a homography between two grey frames (OpenCV): RANSAC on the ratio-tested
//! matches, then a least-squares refit on the inliers.

use nalgebra::Matrix3;
use opencv::core::{self, DMatch, KeyPoint, Mat, Point2f, Scalar, Vector};
use opencv::prelude::*;
use opencv::{calib3d, features2d};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum FeatureError {
    #[error("opencv: {0}")]
    OpenCv(#[from] opencv::Error),
    #[error("frame of {width}×{height} px with {len} bytes: expected width·height bytes")]
    BadFrame { width: u32, height: u32, len: usize },
    #[error("only {inliers} RANSAC inliers of {matches} matches (need {needed})")]
    TooFewInliers { inliers: usize, matches: usize, needed: usize },
    /// The homography is not the near-similarity that a level nadir camera over flat ground
    /// sees between two frames (a wrong model fitted to repetitive or featureless ground).
    /// Too little of a frame carries texture (water, snow, a flat roof): features there are
    /// few, and those on the edge of the flat part give wrong homographies.
    #[error("frame {which} has too little texture: {fraction:.2} of it is textured, {needed:.2} needed")]
    LowTexture { which: u8, fraction: f64, needed: f64 },
    #[error("degenerate homography: {what} = {value:.4} (allowed {limit})")]
    Degenerate { what: &'static str, value: f64, limit: f64 },
    #[error(
        "attitude roll {roll_deg}°, pitch {pitch_deg}° at {altitude_agl} m AGL: cannot level the frame (not finite, or the ground is out of view)"
    )]
    BadAttitude { roll_deg: f64, pitch_deg: f64, altitude_agl: f64 },
}

/// Settings (defaults from ../shared/DATA.md's measurement: 2000 ORB features, ratio 0.8).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct OrbConfig {
    pub features: i32,
    /// Use SIFT (float descriptors, L2) instead of ORB: slower, more robust to viewpoint and
    /// scale changes (oblique photographs). Default false.
    pub sift: bool,
    pub ratio: f32,
    /// Keep a match only if it is also the best match the other way, frame 2 → frame 1
    /// (default false: the ratio test and RANSAC already suffice on the flights here).
    pub cross_check: bool,
    /// The model RANSAC fits to the matches before the refinement (which always fits a full
    /// homography): `homography` (default), `affine` (6 dof) or `similarity` (4 dof: rotation,
    /// scale, shift — a level camera over flat ground; needs fewer inliers).
    pub model: MotionModel,
    /// RANSAC reprojection threshold, px.
    pub ransac_px: f64,
    pub min_inliers: usize,
    /// Affine simulation (ASIFT; OpenCV's `AffineFeature` around the ORB or SIFT detector):
    /// features are also detected on each frame warped through tilts √2^1 … √2^n and the
    /// rotations that go with each, so that views tens of degrees apart in obliquity still
    /// match. n = `affine_tilts` (0: off, the default; 5 in the ASIFT paper). About 40
    /// simulated views per frame at n = 5: for real oblique photographs, not 10 Hz VO.
    pub affine_tilts: i32,
}

/// The transform RANSAC fits between the matched features.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MotionModel {
    Homography,
    Affine,
    Similarity,
}

impl Default for OrbConfig {
    fn default() -> Self {
        Self {
            features: 2000,
            sift: false,
            ratio: 0.8,
            cross_check: false,
            model: MotionModel::Homography,
            ransac_px: 2.0,
            min_inliers: 15,
            affine_tilts: 0,
        }
    }
}

/// A homography x₂ ~ H x₁ from frame 1 to frame 2, with its support.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HomographyEstimate {
    pub h: Matrix3<f64>,
    pub matches: usize,
    pub inliers: usize,
    /// RMS reprojection residual of the inliers under `h`, px.
    pub rms_px: f64,
    /// RMS distance of the inliers (frame 1) from their centroid, px: how far apart the
    /// support is, which sets how well the turn is determined.
    pub spread_px: f64,
}

/// The inliers' RMS residual under `h` and their RMS spread about their centroid (frame 1), px.
fn support_geometry(h: &Matrix3<f64>, q1: &Vector<Point2f>, q2: &Vector<Point2f>) -> (f64, f64) {
    let n = q1.len().max(1) as f64;
    let (mut r2, mut cx, mut cy) = (0.0, 0.0, 0.0);
    for (a, b) in q1.iter().zip(q2.iter()) {
        let p = h * nalgebra::Vector3::new(a.x as f64, a.y as f64, 1.0);
        r2 += (p.x / p.z - b.x as f64).powi(2) + (p.y / p.z - b.y as f64).powi(2);
        cx += a.x as f64;
        cy += a.y as f64;
    }
    let (cx, cy) = (cx / n, cy / n);
    let s2: f64 = q1.iter().map(|a| (a.x as f64 - cx).powi(2) + (a.y as f64 - cy).powi(2)).sum();
    ((r2 / n).sqrt(), (s2 / n).sqrt())
}

fn to_mat(data: &[u8], width: u32, height: u32) -> Result<Mat, FeatureError> {
    crate::cv::gray_mat(data, width, height)
        .ok_or(FeatureError::BadFrame { width, height, len: data.len() })?
        .map_err(Into::into)
}

fn to_matrix3(m: &Mat) -> Result<Matrix3<f64>, FeatureError> {
    let mut h = Matrix3::zeros();
    for r in 0..3 {
        for c in 0..3 {
            h[(r, c)] = *m.at_2d::<f64>(r as i32, c as i32)?;
        }
    }
    Ok(h / h[(2, 2)])
}

/// A 2×3 affine `Mat` as a 3×3 one (last row 0 0 1); empty stays empty.
fn affine_to_3x3(a: &Mat) -> Result<Mat, FeatureError> {
    if a.empty() {
        return Ok(Mat::default());
    }
    let mut m = Mat::new_rows_cols_with_default(3, 3, core::CV_64F, Scalar::all(0.0))?;
    for r in 0..2 {
        for c in 0..3 {
            *m.at_2d_mut::<f64>(r, c)? = *a.at_2d::<f64>(r, c)?;
        }
    }
    *m.at_2d_mut::<f64>(2, 2)? = 1.0;
    Ok(m)
}

/// Fits `model` to the correspondences as a 3×3 `Mat` (empty when OpenCV finds none): robustly
/// (RANSAC at `threshold` px, inlier `mask`) or as a refit of inliers (least squares for the
/// homography, LMedS for the affine models, which have no plain least-squares method).
fn fit_model(
    model: MotionModel,
    a: &Vector<Point2f>,
    b: &Vector<Point2f>,
    mask: &mut Mat,
    robust: bool,
    threshold: f64,
) -> Result<Mat, FeatureError> {
    let method = if robust { calib3d::RANSAC } else { calib3d::LMEDS };
    Ok(match model {
        MotionModel::Homography => {
            calib3d::find_homography(a, b, mask, if robust { calib3d::RANSAC } else { 0 }, threshold)?
        }
        MotionModel::Affine => {
            affine_to_3x3(&calib3d::estimate_affine_2d(a, b, mask, method, threshold, 2000, 0.99, 10)?)?
        }
        MotionModel::Similarity => affine_to_3x3(&calib3d::estimate_affine_partial_2d(
            a, b, mask, method, threshold, 2000, 0.99, 10,
        )?)?,
    })
}

/// Two frame-2 features of an affine-simulated detection closer than this are copies of one
/// (px): the ratio test skips them.
const DUPLICATE_PX: f32 = 3.0;

/// Estimates the homography from frame 1 to frame 2.
pub fn estimate_homography(
    f1: &[u8],
    f2: &[u8],
    width: u32,
    height: u32,
    cfg: &OrbConfig,
) -> Result<HomographyEstimate, FeatureError> {
    estimate_homography_with_prior(f1, f2, width, height, cfg, None)
}

/// As [`estimate_homography`], with an optional prior `(h0, radius_px)`: windowed matching.
/// A feature of frame 1 may only match one of frame 2 within `radius_px` of where `h0` puts
/// it, and the ratio test compares the two best candidates inside that window, so that
/// repetitive texture elsewhere in the frame no longer vetoes a good match.
pub fn estimate_homography_with_prior(
    f1: &[u8],
    f2: &[u8],
    width: u32,
    height: u32,
    cfg: &OrbConfig,
    prior: Option<(&Matrix3<f64>, f64)>,
) -> Result<HomographyEstimate, FeatureError> {
    estimate_homography_into(f1, f2, width, height, cfg, prior, None)
}

/// As [`estimate_homography_with_prior`]; with `inliers`, the RANSAC inliers are appended to
/// it as (frame 1 x, y, frame 2 x, y) px.
pub fn estimate_homography_into(
    f1: &[u8],
    f2: &[u8],
    width: u32,
    height: u32,
    cfg: &OrbConfig,
    prior: Option<(&Matrix3<f64>, f64)>,
    inliers: Option<&mut Vec<[f32; 4]>>,
) -> Result<HomographyEstimate, FeatureError> {
    let (m1, m2) = (to_mat(f1, width, height)?, to_mat(f2, width, height)?);
    let (mut k1, mut k2) = (Vector::<KeyPoint>::new(), Vector::<KeyPoint>::new());
    let (mut d1, mut d2) = (Mat::default(), Mat::default());
    let (mut detector, norm): (core::Ptr<features2d::Feature2D>, i32) = if cfg.sift {
        (features2d::SIFT::create(cfg.features, 3, 0.04, 10.0, 1.6)?.into(), core::NORM_L2)
    } else {
        let mut orb = features2d::ORB::create_def()?;
        orb.set_max_features(cfg.features)?;
        (orb.into(), core::NORM_HAMMING)
    };
    if cfg.affine_tilts > 0 {
        detector = features2d::AffineFeature::create(
            &detector,
            cfg.affine_tilts,
            0,
            std::f32::consts::SQRT_2,
            72.0,
        )?
        .into();
    }
    detector.detect_and_compute_def(&m1, &core::no_array(), &mut k1, &mut d1)?;
    detector.detect_and_compute_def(&m2, &core::no_array(), &mut k2, &mut d2)?;
    let mut knn = Vector::<Vector<DMatch>>::new();
    // With affine simulation the same physical feature is detected in several simulated views:
    // its copies sit within a pixel or two of each other, and the ratio test must compare the
    // best with the best *elsewhere*, so more neighbours are fetched.
    let simulated = cfg.affine_tilts > 0;
    let k = if prior.is_some() || simulated { 8 } else { 2 };
    if !d1.empty() && !d2.empty() {
        let matcher = features2d::BFMatcher::new(norm, false)?;
        matcher.knn_train_match_def(&d1, &d2, &mut knn, k)?;
    }
    // Cross-check: the best frame-1 feature for every frame-2 feature.
    let mut back = Vector::<DMatch>::new();
    if cfg.cross_check && !d1.empty() && !d2.empty() {
        features2d::BFMatcher::new(norm, false)?.train_match_def(&d2, &d1, &mut back)?;
    }
    let mut reverse = vec![-1i32; k2.len()];
    for m in back.iter() {
        if let Some(r) = reverse.get_mut(m.query_idx as usize) {
            *r = m.train_idx;
        }
    }
    let (mut p1, mut p2) = (Vector::<Point2f>::new(), Vector::<Point2f>::new());
    for m in knn.iter() {
        // Candidates in order of descriptor distance; with a prior, only those in the window.
        let mut cands: Vec<DMatch> = Vec::with_capacity(2);
        for c in m.iter() {
            if let Some((h0, r)) = prior {
                let (a, b) = (k1.get(c.query_idx as usize)?.pt(), k2.get(c.train_idx as usize)?.pt());
                let q = h0 * nalgebra::Vector3::new(a.x as f64, a.y as f64, 1.0);
                if ((q.x / q.z - b.x as f64).powi(2) + (q.y / q.z - b.y as f64).powi(2)).sqrt() > r {
                    continue;
                }
            }
            if simulated && let Some(first) = cands.first() {
                let (a, b) = (k2.get(first.train_idx as usize)?.pt(), k2.get(c.train_idx as usize)?.pt());
                if (a.x - b.x).hypot(a.y - b.y) < DUPLICATE_PX {
                    continue;
                }
            }
            cands.push(c);
            if cands.len() == 2 {
                break;
            }
        }
        let keep = match cands.as_slice() {
            [a, b] => a.distance < cfg.ratio * b.distance,
            // A single candidate passes only inside a prior's window, or when every other of the
            // nearest is a copy of it (affine simulation).
            [_] => prior.is_some() || simulated,
            _ => false,
        };
        let keep = keep
            && (!cfg.cross_check || reverse.get(cands[0].train_idx as usize) == Some(&cands[0].query_idx));
        if keep {
            let a = cands[0];
            p1.push(k1.get(a.query_idx as usize)?.pt());
            p2.push(k2.get(a.train_idx as usize)?.pt());
        }
    }
    let matches = p1.len();
    if matches < cfg.min_inliers.max(4) {
        return Err(FeatureError::TooFewInliers { inliers: 0, matches, needed: cfg.min_inliers });
    }
    let mut mask = Mat::default();
    let h = fit_model(cfg.model, &p1, &p2, &mut mask, true, cfg.ransac_px)?;
    if h.empty() {
        return Err(FeatureError::TooFewInliers { inliers: 0, matches, needed: cfg.min_inliers });
    }
    let (mut q1, mut q2) = (Vector::<Point2f>::new(), Vector::<Point2f>::new());
    for i in 0..matches {
        if *mask.at_2d::<u8>(i as i32, 0)? != 0 {
            q1.push(p1.get(i)?);
            q2.push(p2.get(i)?);
        }
    }
    let count = q1.len();
    if count < cfg.min_inliers {
        return Err(FeatureError::TooFewInliers { inliers: count, matches, needed: cfg.min_inliers });
    }
    if let Some(out) = inliers {
        out.extend(q1.iter().zip(q2.iter()).map(|(a, b)| [a.x, a.y, b.x, b.y]));
    }
    let inliers = count;
    // Refit on the inliers alone, in the chosen model.
    let refit = fit_model(cfg.model, &q1, &q2, &mut Mat::default(), false, 3.0)?;
    let h = if refit.empty() { to_matrix3(&h)? } else { to_matrix3(&refit)? };
    let (rms_px, spread_px) = support_geometry(&h, &q1, &q2);
    Ok(HomographyEstimate { h, matches, inliers, rms_px, spread_px })
}

/// Settings of the sub-pixel refinement.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct RefineConfig {
    /// Grid of patch centres, columns × rows, over the central part of the frame.
    pub grid: (u32, u32),
    /// Patch side, px (odd).
    pub patch: i32,
    /// Search radius around the first estimate, px.
    pub search: i32,
    /// Patches whose correlation peak is below this are dropped.
    pub min_score: f64,
    /// Fraction of the frame on each side left out of the grid (border, warp edges).
    pub margin: f64,
}

impl Default for RefineConfig {
    fn default() -> Self {
        Self { grid: (12, 9), patch: 31, search: 4, min_score: 0.7, margin: 0.12 }
    }
}

fn parabolic(l: f64, c: f64, r: f64) -> f64 {
    let den = l - 2.0 * c + r;
    if den.abs() < 1e-12 { 0.0 } else { (0.5 * (l - r) / den).clamp(-0.5, 0.5) }
}

/// Refines a homography estimate to sub-pixel accuracy: frame 2 is warped into frame 1 by the
/// estimate, a grid of patches of frame 1 is located in the warped frame by normalised
/// cross-correlation with a parabolic sub-pixel peak, and the homography is fitted again by
/// least squares on those correspondences (RANSAC first, 0.5 px). ../shared/DATA.md: ORB +
/// homography alone reaches a median 0.49 px; ≤ 0.3 px takes a step like this one.
pub fn refine_homography(
    f1: &[u8],
    f2: &[u8],
    width: u32,
    height: u32,
    h0: &Matrix3<f64>,
    cfg: &RefineConfig,
) -> Result<HomographyEstimate, FeatureError> {
    let (m1, m2) = (to_mat(f1, width, height)?, to_mat(f2, width, height)?);
    let warped = crate::cv::warp_inverse(&m2, h0)?;
    let half = cfg.patch / 2;
    let (gx, gy) = cfg.grid;
    let (mut p1, mut p2) = (Vector::<Point2f>::new(), Vector::<Point2f>::new());
    let (w, h) = (width as f64, height as f64);
    for j in 0..gy {
        for i in 0..gx {
            let x =
                (w * (cfg.margin + (1.0 - 2.0 * cfg.margin) * (i as f64 + 0.5) / gx as f64)).round() as i32;
            let y =
                (h * (cfg.margin + (1.0 - 2.0 * cfg.margin) * (j as f64 + 0.5) / gy as f64)).round() as i32;
            let r = half + cfg.search;
            if x - r < 0 || y - r < 0 || x + r >= width as i32 || y + r >= height as i32 {
                continue;
            }
            let tpl = Mat::roi(&m1, core::Rect::new(x - half, y - half, cfg.patch, cfg.patch))?;
            let win = Mat::roi(&warped, core::Rect::new(x - r, y - r, 2 * r + 1, 2 * r + 1))?;
            let mut sc = Mat::default();
            opencv::imgproc::match_template_def(&win, &tpl, &mut sc, opencv::imgproc::TM_CCOEFF_NORMED)?;
            let mut best = 0.0;
            let mut loc = core::Point::default();
            core::min_max_loc(&sc, None, Some(&mut best), None, Some(&mut loc), &core::no_array())?;
            let n = sc.cols();
            if best < cfg.min_score || loc.x <= 0 || loc.y <= 0 || loc.x >= n - 1 || loc.y >= n - 1 {
                continue;
            }
            let at = |xx: i32, yy: i32| -> Result<f64, FeatureError> { Ok(*sc.at_2d::<f32>(yy, xx)? as f64) };
            let sx = parabolic(at(loc.x - 1, loc.y)?, best, at(loc.x + 1, loc.y)?);
            let sy = parabolic(at(loc.x, loc.y - 1)?, best, at(loc.x, loc.y + 1)?);
            // The patch of frame 1 at (x, y) sits at (x, y) + δ in the warped frame 2, that is at
            // H0 ((x, y) + δ) in frame 2.
            let (qx, qy) = (
                x as f64 + loc.x as f64 + sx - cfg.search as f64,
                y as f64 + loc.y as f64 + sy - cfg.search as f64,
            );
            let q = h0 * nalgebra::Vector3::new(qx, qy, 1.0);
            p1.push(Point2f::new(x as f32, y as f32));
            p2.push(Point2f::new((q.x / q.z) as f32, (q.y / q.z) as f32));
        }
    }
    let n = p1.len();
    if n < 8 {
        return Err(FeatureError::TooFewInliers { inliers: n, matches: n, needed: 8 });
    }
    let mut mask = Mat::default();
    calib3d::find_homography(&p1, &p2, &mut mask, calib3d::RANSAC, 0.5)?;
    let (mut q1, mut q2) = (Vector::<Point2f>::new(), Vector::<Point2f>::new());
    for i in 0..n {
        if *mask.at_2d::<u8>(i as i32, 0)? != 0 {
            q1.push(p1.get(i)?);
            q2.push(p2.get(i)?);
        }
    }
    if q1.len() < 8 {
        return Err(FeatureError::TooFewInliers { inliers: q1.len(), matches: n, needed: 8 });
    }
    let mut none = Mat::default();
    let hm = calib3d::find_homography(&q1, &q2, &mut none, 0, 3.0)?;
    let h = to_matrix3(&hm)?;
    let (rms_px, spread_px) = support_geometry(&h, &q1, &q2);
    Ok(HomographyEstimate { h, matches: n, inliers: q1.len(), rms_px, spread_px })
}

/// Visual odometry from ORB features and a refined homography, for a level nadir camera over flat
/// ground: the body-frame displacement (x forward, y right) and heading change between two
/// frames, as the filter's [`pilotage_filters::Odometry`] measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeatureOdometry {
    pub camera: crate::camera::Camera,
    pub orb: OrbConfig,
    pub refine: RefineConfig,
    /// Position noise of the refined homography at the frame centre, px (1σ per axis; default
    /// 0.15). tests/vo_feature.rs measures 0.023 px mean, 0.047 px max on rendered same-date
    /// frames; the margin is for real cameras (blur, noise, parallax, rolling shutter).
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
    /// `NccConfig`). Measured over a flat disc painted on the tiles (tests/lost_track.rs): frames
    /// a quarter textured gave 1.2 m steps with 3–5° heading errors.
    pub min_texture_fraction: f64,
    pub texture_threshold: f64,
}

impl FeatureOdometry {
    pub fn new(camera: crate::camera::Camera) -> Self {
        Self {
            camera,
            orb: OrbConfig::default(),
            refine: RefineConfig::default(),
            sigma_px: 0.15,
            geometry_gain: 3.0,
            max_scale_change: 0.15,
            max_anisotropy: 0.1,
            min_texture_fraction: 0.5,
            texture_threshold: 4.0,
        }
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
        attitude: Option<[super::Attitude; 2]>,
        inliers: Option<&mut Vec<[f32; 4]>>,
    ) -> Result<(pilotage_filters::Odometry, HomographyEstimate), FeatureError> {
        let k = self.camera.intrinsics;
        let (w, h) = (k.width, k.height);
        if self.min_texture_fraction > 0.0 {
            for (which, f) in [(1u8, f1), (2, f2)] {
                let m = to_mat(f, w, h)?;
                let fraction = crate::cv::texture_fraction(
                    &crate::cv::gradient_magnitude(&m, 1.0)?,
                    self.texture_threshold,
                )?;
                if fraction < self.min_texture_fraction {
                    return Err(FeatureError::LowTexture {
                        which,
                        fraction,
                        needed: self.min_texture_fraction,
                    });
                }
            }
        }
        let orb = estimate_homography_into(f1, f2, w, h, &self.orb, None, inliers)?;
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
        a1: super::Attitude,
        a2: super::Attitude,
        altitude_agl: f64,
    ) -> Result<Matrix3<f64>, FeatureError> {
        let pose = |a: super::Attitude| crate::camera::Pose {
            position: crate::geo::LatLon::from_deg(0.0, 0.0),
            altitude_agl,
            roll: a.roll,
            pitch: a.pitch,
            yaw: 0.0,
        };
        let level =
            crate::camera::Camera::nadir(self.camera.intrinsics).ground_to_image(&pose(Default::default()));
        let bad = |a: super::Attitude| FeatureError::BadAttitude {
            roll_deg: a.roll.to_degrees(),
            pitch_deg: a.pitch.to_degrees(),
            altitude_agl,
        };
        let to_level = |a: super::Attitude| -> Result<Matrix3<f64>, FeatureError> {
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
