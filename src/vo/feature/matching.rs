use super::*;

/// The keypoints and descriptors of one frame ([`detect_features`]), for matching against
/// several others: in a frame sequence each frame is frame 2 of one pair and frame 1 of the
/// next, so [`FeatureOdometry`] detects once per frame.
pub struct FrameFeatures {
    pub(super) points: Vec<Point2f>,
    pub(super) descriptors: Mat,
    /// ORB's 256-bit descriptors packed for [`hamming_knn`] (empty for SIFT).
    pub(super) packed: Vec<[u64; 4]>,
    /// The settings it was detected with (matching refuses a mix of detectors).
    pub(super) sift: bool,
    pub(super) affine_tilts: i32,
    pub(super) features: i32,
}

impl FrameFeatures {
    pub fn len(&self) -> usize {
        self.points.len()
    }
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// `frame` with its grey levels stretched linearly so that the darkest and the brightest
/// `percent` % of its pixels reach 0 and 255 (0: the frame as it is). FAST's corner threshold
/// is in grey levels, so a hazy, dim or flat-lit frame (or the Longmont tiles' own narrow
/// range) yields few corners; ORB's binary tests are unchanged by a monotone stretch.
pub fn stretched(frame: &[u8], percent: f64) -> std::borrow::Cow<'_, [u8]> {
    if !(percent > 0.0 && percent < 50.0) || frame.is_empty() {
        return std::borrow::Cow::Borrowed(frame);
    }
    let mut hist = [0usize; 256];
    for &v in frame {
        hist[v as usize] += 1;
    }
    let tail = (percent / 100.0 * frame.len() as f64).ceil() as usize;
    let level = |order: &mut dyn Iterator<Item = usize>| {
        let mut acc = 0;
        for i in order {
            acc += hist[i];
            if acc >= tail.max(1) {
                return i;
            }
        }
        0
    };
    let (lo, hi) = (level(&mut (0..256)), level(&mut (0..256).rev()));
    if hi <= lo {
        return std::borrow::Cow::Borrowed(frame);
    }
    let scale = 255.0 / (hi - lo) as f64;
    let lut: Vec<u8> =
        (0..256).map(|v| ((v as f64 - lo as f64) * scale).round().clamp(0.0, 255.0) as u8).collect();
    std::borrow::Cow::Owned(frame.iter().map(|&v| lut[v as usize]).collect())
}

/// Detects and describes a grey `width`×`height` frame's features with `cfg`'s detector.
pub fn detect_features(
    frame: &[u8],
    width: u32,
    height: u32,
    cfg: &OrbConfig,
) -> Result<FrameFeatures, FeatureError> {
    let frame = stretched(frame, cfg.stretch_percent);
    let frame = &frame[..];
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
pub(super) fn hamming(q: &[u64; 4], d: &[u64; 4]) -> u32 {
    (q[0] ^ d[0]).count_ones()
        + (q[1] ^ d[1]).count_ones()
        + (q[2] ^ d[2]).count_ones()
        + (q[3] ^ d[3]).count_ones()
}

/// The k-best list of [`hamming_knn`]: sorted by distance, ties keep the earlier index.
#[inline(always)]
pub(super) fn keep_best(best: &mut [(u32, u32); 16], k: usize, dist: u32, j: u32) {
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
pub(super) fn hamming_knn_generic(a: &[[u64; 4]], b: &[[u64; 4]], k: usize) -> Vec<Vec<(i32, f32)>> {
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

    #[test]
    fn a_stretch_spans_the_grey_range_and_keeps_the_order() {
        let frame: Vec<u8> = (0..1000).map(|i| 100 + (i % 51) as u8).collect();
        let s = super::stretched(&frame, 1.0);
        assert_eq!((*s.iter().min().unwrap(), *s.iter().max().unwrap()), (0, 255));
        let mut pairs: Vec<(u8, u8)> = frame.iter().copied().zip(s.iter().copied()).collect();
        pairs.sort();
        assert!(pairs.windows(2).all(|w| w[0].1 <= w[1].1), "the order of grey levels is kept");
        assert!(matches!(super::stretched(&frame, 0.0), std::borrow::Cow::Borrowed(_)));
        assert!(matches!(super::stretched(&[7u8; 100], 1.0), std::borrow::Cow::Borrowed(_)));
    }
}
