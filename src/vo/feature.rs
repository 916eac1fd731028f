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
    #[error("features detected with {detected}, matched with settings {wanted}")]
    MixedFeatures { detected: String, wanted: String },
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
    let a = detect_features(f1, width, height, cfg)?;
    let b = detect_features(f2, width, height, cfg)?;
    match_features(&a, &b, cfg, prior, inliers)
}

/// The keypoints and descriptors of one frame ([`detect_features`]), for matching against
/// several others: in a frame sequence each frame is frame 2 of one pair and frame 1 of the
/// next, so [`FeatureOdometry`] detects once per frame.
pub struct FrameFeatures {
    points: Vec<Point2f>,
    descriptors: Mat,
    /// ORB's 256-bit descriptors packed for [`hamming_knn`] (empty for SIFT).
    packed: Vec<[u64; 4]>,
    /// The settings it was detected with (matching refuses a mix of detectors).
    sift: bool,
    affine_tilts: i32,
    features: i32,
}

impl FrameFeatures {
    pub fn len(&self) -> usize {
        self.points.len()
    }
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// Detects and describes a grey `width`×`height` frame's features with `cfg`'s detector.
pub fn detect_features(
    frame: &[u8],
    width: u32,
    height: u32,
    cfg: &OrbConfig,
) -> Result<FrameFeatures, FeatureError> {
    let m = to_mat(frame, width, height)?;
    let mut detector: core::Ptr<features2d::Feature2D> = if cfg.sift {
        features2d::SIFT::create(cfg.features, 3, 0.04, 10.0, 1.6)?.into()
    } else {
        let mut orb = features2d::ORB::create_def()?;
        orb.set_max_features(cfg.features)?;
        orb.into()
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
    let (mut keypoints, mut descriptors) = (Vector::<KeyPoint>::new(), Mat::default());
    detector.detect_and_compute_def(&m, &core::no_array(), &mut keypoints, &mut descriptors)?;
    let packed = if cfg.sift || descriptors.empty() {
        Vec::new()
    } else {
        if descriptors.cols() != 32 || descriptors.typ() != core::CV_8U {
            return Err(FeatureError::OpenCv(opencv::Error::new(
                core::StsBadArg,
                format!(
                    "ORB descriptors of {} bytes, type {}: expected 32 bytes",
                    descriptors.cols(),
                    descriptors.typ()
                ),
            )));
        }
        let bytes = descriptors.data_bytes()?;
        bytes
            .chunks_exact(32)
            .map(|r| {
                std::array::from_fn(|i| u64::from_le_bytes(r[8 * i..8 * i + 8].try_into().expect("8 bytes")))
            })
            .collect()
    };
    Ok(FrameFeatures {
        points: keypoints.iter().map(|k| k.pt()).collect(),
        descriptors,
        packed,
        sift: cfg.sift,
        affine_tilts: cfg.affine_tilts,
        features: cfg.features,
    })
}

/// The homography x₂ ~ H x₁ from the features of frame 1 (`a`) to those of frame 2 (`b`), as
/// [`estimate_homography_into`].
pub fn match_features(
    a: &FrameFeatures,
    b: &FrameFeatures,
    cfg: &OrbConfig,
    prior: Option<(&Matrix3<f64>, f64)>,
    inliers: Option<&mut Vec<[f32; 4]>>,
) -> Result<HomographyEstimate, FeatureError> {
    for f in [a, b] {
        if (f.sift, f.affine_tilts, f.features) != (cfg.sift, cfg.affine_tilts, cfg.features) {
            return Err(FeatureError::MixedFeatures {
                detected: format!(
                    "sift {}, affine_tilts {}, features {}",
                    f.sift, f.affine_tilts, f.features
                ),
                wanted: format!(
                    "sift {}, affine_tilts {}, features {}",
                    cfg.sift, cfg.affine_tilts, cfg.features
                ),
            });
        }
    }
    let norm = if cfg.sift { core::NORM_L2 } else { core::NORM_HAMMING };
    let (k1, k2, d1, d2) = (&a.points, &b.points, &a.descriptors, &b.descriptors);
    let pt = |k: &[Point2f], i: i32| {
        k.get(i as usize).copied().ok_or_else(|| {
            FeatureError::OpenCv(opencv::Error::new(
                core::StsOutOfRange,
                format!("match index {i} of {}", k.len()),
            ))
        })
    };
    // With affine simulation the same physical feature is detected in several simulated views:
    // its copies sit within a pixel or two of each other, and the ratio test must compare the
    // best with the best *elsewhere*, so more neighbours are fetched.
    let simulated = cfg.affine_tilts > 0;
    let k = if prior.is_some() || simulated { 8 } else { 2 };
    // Each frame-1 feature's k nearest frame-2 features (train index, distance), nearest first;
    // and, for the cross-check, each frame-2 feature's nearest frame-1 feature.
    let (knn, reverse): (Vec<Vec<(i32, f32)>>, Vec<i32>) = if d1.empty() || d2.empty() {
        (Vec::new(), vec![-1; k2.len()])
    } else if !cfg.sift {
        // ORB: exact Hamming search in Rust (hardware popcount), 4× OpenCV's BFMatcher here.
        let knn = hamming_knn(&a.packed, &b.packed, k);
        let reverse = if cfg.cross_check {
            hamming_knn(&b.packed, &a.packed, 1).iter().map(|m| m.first().map_or(-1, |x| x.0)).collect()
        } else {
            vec![-1; k2.len()]
        };
        (knn, reverse)
    } else {
        let mut m = Vector::<Vector<DMatch>>::new();
        features2d::BFMatcher::new(norm, false)?.knn_train_match_def(d1, d2, &mut m, k as i32)?;
        let mut knn = vec![Vec::new(); k1.len()];
        for row in m.iter() {
            for c in row.iter() {
                if let Some(r) = knn.get_mut(c.query_idx as usize) {
                    r.push((c.train_idx, c.distance));
                }
            }
        }
        let mut reverse = vec![-1i32; k2.len()];
        if cfg.cross_check {
            let mut back = Vector::<DMatch>::new();
            features2d::BFMatcher::new(norm, false)?.train_match_def(d2, d1, &mut back)?;
            for m in back.iter() {
                if let Some(r) = reverse.get_mut(m.query_idx as usize) {
                    *r = m.train_idx;
                }
            }
        }
        (knn, reverse)
    };
    let (mut p1, mut p2) = (Vector::<Point2f>::new(), Vector::<Point2f>::new());
    for (query, m) in knn.iter().enumerate() {
        let query = query as i32;
        // Candidates in order of descriptor distance; with a prior, only those in the window.
        let mut cands: Vec<(i32, f32)> = Vec::with_capacity(2);
        for &c in m {
            if let Some((h0, r)) = prior {
                let (a, b) = (pt(k1, query)?, pt(k2, c.0)?);
                let q = h0 * nalgebra::Vector3::new(a.x as f64, a.y as f64, 1.0);
                if ((q.x / q.z - b.x as f64).powi(2) + (q.y / q.z - b.y as f64).powi(2)).sqrt() > r {
                    continue;
                }
            }
            if simulated && let Some(first) = cands.first() {
                let (a, b) = (pt(k2, first.0)?, pt(k2, c.0)?);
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
            [a, b] => a.1 < cfg.ratio * b.1,
            // A single candidate passes only inside a prior's window, or when every other of the
            // nearest is a copy of it (affine simulation).
            [_] => prior.is_some() || simulated,
            _ => false,
        };
        let keep = keep && (!cfg.cross_check || reverse.get(cands[0].0 as usize) == Some(&query));
        if keep {
            p1.push(pt(k1, query)?);
            p2.push(pt(k2, cands[0].0)?);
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

/// For each descriptor of `a`, its `k` nearest of `b` by Hamming distance (index, distance),
/// nearest first, ties to the lower index: exact brute force, as OpenCV's `BFMatcher` with
/// `NORM_HAMMING`, but with the CPU's popcount (about 1.5 ns per pair of 256-bit
/// descriptors here against OpenCV's 5.9 ns).
pub fn hamming_knn(a: &[[u64; 4]], b: &[[u64; 4]], k: usize) -> Vec<Vec<(i32, f32)>> {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2 (checked just above).
            return unsafe { hamming_knn_avx2(a, b, k) };
        }
        if std::arch::is_x86_feature_detected!("popcnt") {
            // SAFETY: the CPU has popcnt (checked just above).
            return unsafe { hamming_knn_popcnt(a, b, k) };
        }
    }
    hamming_knn_generic(a, b, k)
}

/// Hamming distance of two 256-bit descriptors.
#[inline(always)]
fn hamming(q: &[u64; 4], d: &[u64; 4]) -> u32 {
    (q[0] ^ d[0]).count_ones()
        + (q[1] ^ d[1]).count_ones()
        + (q[2] ^ d[2]).count_ones()
        + (q[3] ^ d[3]).count_ones()
}

/// The k-best list of [`hamming_knn`]: sorted by distance, ties keep the earlier index.
#[inline(always)]
fn keep_best(best: &mut [(u32, u32); 16], k: usize, dist: u32, j: u32) {
    if dist < best[k - 1].0 {
        let mut i = k - 1;
        while i > 0 && best[i - 1].0 > dist {
            best[i] = best[i - 1];
            i -= 1;
        }
        best[i] = (dist, j);
    }
}

/// [`hamming_knn`] with AVX2: four train descriptors at a time, popcount by nibble lookup
/// (`vpshufb`) and byte sums by `vpsadbw`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn hamming_knn_avx2(a: &[[u64; 4]], b: &[[u64; 4]], k: usize) -> Vec<Vec<(i32, f32)>> {
    use std::arch::x86_64::*;
    let k = k.clamp(1, 16).min(b.len());
    if k == 0 {
        return vec![Vec::new(); a.len()];
    }
    let lut = _mm256_setr_epi8(
        0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4, 0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4,
    );
    let low = _mm256_set1_epi8(0x0f);
    let zero = _mm256_setzero_si256();
    // SAFETY (all loads below): [u64; 4] is 32 bytes; loadu has no alignment requirement.
    let load = |d: &[u64; 4]| unsafe { _mm256_loadu_si256(d.as_ptr() as *const __m256i) };
    let count = |x: __m256i| {
        let lo = _mm256_and_si256(x, low);
        let hi = _mm256_and_si256(_mm256_srli_epi16(x, 4), low);
        let c = _mm256_add_epi8(_mm256_shuffle_epi8(lut, lo), _mm256_shuffle_epi8(lut, hi));
        _mm256_sad_epu8(c, zero)
    };
    let quads = b.len() / 4;
    a.iter()
        .map(|q| {
            let qv = load(q);
            let mut best: [(u32, u32); 16] = [(u32::MAX, u32::MAX); 16];
            for g in 0..quads {
                let j = 4 * g;
                let s0 = count(_mm256_xor_si256(qv, load(&b[j])));
                let s1 = count(_mm256_xor_si256(qv, load(&b[j + 1])));
                let s2 = count(_mm256_xor_si256(qv, load(&b[j + 2])));
                let s3 = count(_mm256_xor_si256(qv, load(&b[j + 3])));
                let t01 = _mm256_add_epi64(_mm256_unpacklo_epi64(s0, s1), _mm256_unpackhi_epi64(s0, s1));
                let t23 = _mm256_add_epi64(_mm256_unpacklo_epi64(s2, s3), _mm256_unpackhi_epi64(s2, s3));
                let d = _mm256_add_epi64(
                    _mm256_permute2x128_si256(t01, t23, 0x20),
                    _mm256_permute2x128_si256(t01, t23, 0x31),
                );
                let mut out = [0u64; 4];
                // SAFETY: out is 32 bytes; storeu has no alignment requirement.
                unsafe { _mm256_storeu_si256(out.as_mut_ptr() as *mut __m256i, d) };
                for (i, &dist) in out.iter().enumerate() {
                    keep_best(&mut best, k, dist as u32, (j + i) as u32);
                }
            }
            for (j, d) in b.iter().enumerate().skip(4 * quads) {
                keep_best(&mut best, k, hamming(q, d), j as u32);
            }
            best[..k].iter().map(|&(d, j)| (j as i32, d as f32)).collect()
        })
        .collect()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "popcnt")]
unsafe fn hamming_knn_popcnt(a: &[[u64; 4]], b: &[[u64; 4]], k: usize) -> Vec<Vec<(i32, f32)>> {
    hamming_knn_generic(a, b, k)
}

#[inline(always)]
fn hamming_knn_generic(a: &[[u64; 4]], b: &[[u64; 4]], k: usize) -> Vec<Vec<(i32, f32)>> {
    let k = k.clamp(1, 16).min(b.len());
    if k == 0 {
        return vec![Vec::new(); a.len()];
    }
    a.iter()
        .map(|q| {
            // The k best so far, sorted by distance (a tiny insertion list).
            let mut best: [(u32, u32); 16] = [(u32::MAX, u32::MAX); 16];
            for (j, d) in b.iter().enumerate() {
                keep_best(&mut best, k, hamming(q, d), j as u32);
            }
            best[..k].iter().map(|&(d, j)| (j as i32, d as f32)).collect()
        })
        .collect()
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

/// OpenCV's `TM_CCOEFF_NORMED` of the `p`×`p` patch of `a` at `ta` (top-left) against every
/// shift of it inside the `(p+n−1)`² window of `b` at `wb`, n×n scores row-major into `out`;
/// exact integer sums (both images are `stride` wide u8), 0 where either side is flat. Both
/// rectangles must lie inside the images (the caller checks).
#[allow(clippy::too_many_arguments)]
fn ncc_scores(
    a: &[u8],
    stride: usize,
    b: &[u8],
    ta: (i32, i32),
    wb: (i32, i32),
    p: i32,
    n: i32,
    out: &mut Vec<f64>,
) {
    let (p, n) = (p as usize, n as usize);
    let w = p + n - 1;
    // Rows padded with zeros to a multiple of 16 lanes (template) and to reach the last shift's
    // padded row (window), so that every dot product is whole 16-lane blocks (SIMD).
    let pp = p.div_ceil(16) * 16;
    let ww = n - 1 + pp;
    let mut tpl = vec![0i16; p * pp];
    for r in 0..p {
        let o = (ta.1 as usize + r) * stride + ta.0 as usize;
        for (d, &v) in tpl[r * pp..r * pp + p].iter_mut().zip(&a[o..o + p]) {
            *d = v as i16;
        }
    }
    let mut win = vec![0i16; w * ww];
    for r in 0..w {
        let o = (wb.1 as usize + r) * stride + wb.0 as usize;
        for (d, &v) in win[r * ww..r * ww + w].iter_mut().zip(&b[o..o + w]) {
            *d = v as i16;
        }
    }
    let cnt = (p * p) as f64;
    let st: u64 = tpl.iter().map(|&v| v as u64).sum();
    let stt: u64 = tpl.iter().map(|&v| (v as i64 * v as i64) as u64).sum();
    let vt = stt as f64 - (st as f64) * (st as f64) / cnt;
    // Integral images of the window and of its square, (w+1)².
    let w1 = w + 1;
    let (mut ii, mut ii2) = (vec![0u64; w1 * w1], vec![0u64; w1 * w1]);
    for y in 0..w {
        let (mut row, mut row2) = (0u64, 0u64);
        for x in 0..w {
            let v = win[y * ww + x] as u64;
            row += v;
            row2 += v * v;
            ii[(y + 1) * w1 + x + 1] = ii[y * w1 + x + 1] + row;
            ii2[(y + 1) * w1 + x + 1] = ii2[y * w1 + x + 1] + row2;
        }
    }
    out.clear();
    for dy in 0..n {
        for dx in 0..n {
            let mut sti: i32 = 0;
            for r in 0..p {
                let t = &tpl[r * pp..(r + 1) * pp];
                let o = (dy + r) * ww + dx;
                sti += dot16(t, &win[o..o + pp]);
            }
            let rect = |m: &[u64]| {
                m[(dy + p) * w1 + dx + p] + m[dy * w1 + dx] - m[dy * w1 + dx + p] - m[(dy + p) * w1 + dx]
            };
            let (si, sii) = (rect(&ii) as f64, rect(&ii2) as f64);
            let vi = sii - si * si / cnt;
            let den = (vt * vi).sqrt();
            out.push(if den > 1e-9 * cnt { (sti as f64 - st as f64 * si / cnt) / den } else { 0.0 });
        }
    }
}

/// Σ a·b over whole 16-lane blocks (values 0–255: no overflow below 2³¹ / 65 025 lanes).
#[inline(always)]
fn dot16(a: &[i16], b: &[i16]) -> i32 {
    a.chunks_exact(16)
        .zip(b.chunks_exact(16))
        .map(|(x, y)| x.iter().zip(y).map(|(&u, &v)| u as i32 * v as i32).sum::<i32>())
        .sum()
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
    let m2 = to_mat(f2, width, height)?;
    if f1.len() != f2.len() {
        return Err(FeatureError::BadFrame { width, height, len: f1.len() });
    }
    let warped = crate::cv::warp_inverse(&m2, h0)?;
    let wdata = warped.data_bytes()?;
    if wdata.len() != f1.len() {
        return Err(FeatureError::BadFrame { width, height, len: wdata.len() });
    }
    let mut sc = Vec::new();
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
            let n = 2 * cfg.search + 1;
            ncc_scores(
                f1,
                width as usize,
                wdata,
                (x - half, y - half),
                (x - r, y - r),
                cfg.patch,
                n,
                &mut sc,
            );
            // The first maximum in row-major order (as OpenCV's minMaxLoc), off the border.
            let (mut best, mut lx, mut ly) = (f64::NEG_INFINITY, 0, 0);
            for (i, &v) in sc.iter().enumerate() {
                if v > best {
                    (best, lx, ly) = (v, i as i32 % n, i as i32 / n);
                }
            }
            if best < cfg.min_score || lx <= 0 || ly <= 0 || lx >= n - 1 || ly >= n - 1 {
                continue;
            }
            let at = |xx: i32, yy: i32| sc[(yy * n + xx) as usize];
            let sx = parabolic(at(lx - 1, ly), best, at(lx + 1, ly));
            let sy = parabolic(at(lx, ly - 1), best, at(lx, ly + 1));
            // The patch of frame 1 at (x, y) sits at (x, y) + δ in the warped frame 2, that is at
            // H0 ((x, y) + δ) in frame 2.
            let (qx, qy) = (
                x as f64 + lx as f64 + sx - cfg.search as f64,
                y as f64 + ly as f64 + sy - cfg.search as f64,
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

/// What [`FeatureOdometry`] keeps of the last frames it saw (their texture fraction and
/// features), so that a frame sequence, where each frame is frame 2 of one pair and frame 1 of
/// the next, measures each frame once. A frame is recognised by its bytes (compared in full),
/// so a caller that reuses a buffer for a new image gets no stale answer. A clone starts empty.
#[derive(Default)]
pub struct FrameCache(std::sync::Mutex<Vec<CachedFrame>>);

struct CachedFrame {
    frame: Vec<u8>,
    width: u32,
    /// Texture fraction at the threshold it was measured with.
    texture: Option<(f64, f64)>,
    features: Option<(OrbConfig, std::sync::Arc<FrameFeatures>)>,
}

/// Frames kept: the two of the last pair.
const CACHED_FRAMES: usize = 2;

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
    /// The last pair's frames, measured (see [`FrameCache`]).
    pub cache: FrameCache,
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
        attitude: Option<[super::Attitude; 2]>,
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Every path of `hamming_knn` (AVX2, popcnt, generic) against a sort of all distances, on
    /// random descriptors with many ties (only 16 distinct bits set), and lengths that leave
    /// remainders of the four-at-a-time loop.
    #[test]
    fn hamming_knn_is_exact() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for (na, nb, k) in [(37usize, 101usize, 2usize), (5, 3, 8), (64, 64, 1), (10, 0, 2), (1, 7, 16)] {
            let draw = |rng: &mut rand_chacha::ChaCha8Rng, n: usize| -> Vec<[u64; 4]> {
                (0..n)
                    .map(|_| std::array::from_fn(|i| if i == 0 { rng.random::<u64>() & 0xFFFF } else { 0 }))
                    .collect()
            };
            let (a, b) = (draw(&mut rng, na), draw(&mut rng, nb));
            let want: Vec<Vec<(i32, f32)>> = a
                .iter()
                .map(|q| {
                    let mut all: Vec<(u32, usize)> = b
                        .iter()
                        .enumerate()
                        .map(|(j, d)| ((0..4).map(|i| (q[i] ^ d[i]).count_ones()).sum::<u32>(), j))
                        .collect();
                    all.sort();
                    all.iter().take(k.min(b.len())).map(|&(d, j)| (j as i32, d as f32)).collect()
                })
                .collect();
            assert_eq!(hamming_knn(&a, &b, k), want, "{na}×{nb}, k {k}");
            assert_eq!(hamming_knn_generic(&a, &b, k), want);
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("popcnt") {
                assert_eq!(unsafe { hamming_knn_popcnt(&a, &b, k) }, want);
            }
        }
    }
}
