use super::*;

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
    /// σ of a Gaussian, px, that smooths frame 1 and the warped frame 2 before the
    /// correlation (default 1; 0: off). Sensor noise is white and the ground's texture is
    /// not: at σ 1 the noise falls about 3.5× (1/(2√π σ)) and the texture much less, so the
    /// patches of a noisy frame keep their correlation peak above `min_score`
    /// (docs/camera.md).
    pub smooth_sigma: f64,
}

impl Default for RefineConfig {
    fn default() -> Self {
        Self { grid: (12, 9), patch: 31, search: 4, min_score: 0.7, margin: 0.12, smooth_sigma: 1.0 }
    }
}

/// OpenCV's `TM_CCOEFF_NORMED` of the `p`×`p` patch of `a` at `ta` (top-left) against every
/// shift of it inside the `(p+n−1)`² window of `b` at `wb`, n×n scores row-major into `out`;
/// exact integer sums (both images are `stride` wide u8), 0 where either side is flat. Both
/// rectangles must lie inside the images (the caller checks).
#[allow(clippy::too_many_arguments)]
pub(super) fn ncc_scores(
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
    let mut dots = Vec::with_capacity(n * n);
    Padded { tpl: &tpl, win: &win, p, pp, ww, n }.dots(&mut dots);
    out.clear();
    for dy in 0..n {
        for dx in 0..n {
            let sti = dots[dy * n + dx];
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

/// A template and its search window as [`ncc_scores`] lays them out: `tpl` is p rows of `pp`
/// values (a multiple of 16, zero-padded), `win` rows of `ww` values, at least `n − 1 + p` of
/// them, for n×n shifts.
struct Padded<'a> {
    tpl: &'a [i16],
    win: &'a [i16],
    p: usize,
    pp: usize,
    ww: usize,
    n: usize,
}

impl Padded<'_> {
    /// The template's dot product with the window at each shift, row-major into `dots`. Exact
    /// integer sums (values 0–255: below 2³¹ for up to 33 000 products), so every path gives
    /// the same numbers.
    fn dots(&self, dots: &mut Vec<i32>) {
        let Self { tpl, win, p, pp, ww, n } = *self;
        assert!(
            pp.is_multiple_of(16) && tpl.len() >= p * pp && ww >= n - 1 + pp && win.len() >= (n - 1 + p) * ww
        );
        dots.clear();
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: the CPU has AVX2 (checked just above); the sizes are checked above.
                unsafe { self.dots_avx2(dots) };
                return;
            }
        }
        self.dots_generic(dots);
    }

    fn dots_generic(&self, dots: &mut Vec<i32>) {
        let Self { tpl, win, p, pp, ww, n } = *self;
        for dy in 0..n {
            for dx in 0..n {
                let mut s = 0i32;
                for r in 0..p {
                    let (t, o) = (&tpl[r * pp..(r + 1) * pp], (dy + r) * ww + dx);
                    s += t.iter().zip(&win[o..o + pp]).map(|(&u, &v)| u as i32 * v as i32).sum::<i32>();
                }
                dots.push(s);
            }
        }
    }

    /// [`Self::dots`] with AVX2: 16 products a step (`vpmaddwd`), summed across lanes once per
    /// shift.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn dots_avx2(&self, dots: &mut Vec<i32>) {
        let Self { tpl, win, p, pp, ww, n } = *self;
        use std::arch::x86_64::*;
        let blocks = pp / 16;
        for dy in 0..n {
            for dx in 0..n {
                let mut acc = _mm256_setzero_si256();
                for r in 0..p {
                    let (t, w) =
                        (&tpl[r * pp..(r + 1) * pp], &win[(dy + r) * ww + dx..(dy + r) * ww + dx + pp]);
                    for b in 0..blocks {
                        // SAFETY: both slices hold `pp` = 16 × blocks values; loadu has no alignment
                        // requirement.
                        let (x, y) = unsafe {
                            (
                                _mm256_loadu_si256(t.as_ptr().add(16 * b) as *const __m256i),
                                _mm256_loadu_si256(w.as_ptr().add(16 * b) as *const __m256i),
                            )
                        };
                        acc = _mm256_add_epi32(acc, _mm256_madd_epi16(x, y));
                    }
                }
                let s = _mm_add_epi32(_mm256_castsi256_si128(acc), _mm256_extracti128_si256::<1>(acc));
                let s = _mm_add_epi32(s, _mm_shuffle_epi32::<0b01_00_11_10>(s));
                let s = _mm_add_epi32(s, _mm_shuffle_epi32::<0b10_11_00_01>(s));
                dots.push(_mm_cvtsi128_si32(s));
            }
        }
    }
}

pub(super) fn parabolic(l: f64, c: f64, r: f64) -> f64 {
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
    let mut warped = crate::cv::warp_inverse(&m2, h0)?;
    let smoothed;
    let f1 = if cfg.smooth_sigma > 0.0 {
        let smooth = |m: &Mat| -> Result<Mat, FeatureError> {
            let mut out = Mat::default();
            let s = cfg.smooth_sigma;
            opencv::imgproc::gaussian_blur(
                m,
                &mut out,
                core::Size::new(0, 0),
                s,
                s,
                core::BORDER_REFLECT_101,
            )?;
            Ok(out)
        };
        warped = smooth(&warped)?;
        smoothed = smooth(&to_mat(f1, width, height)?)?;
        smoothed.data_bytes()?
    } else {
        f1
    };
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// `ncc_scores` is OpenCV's `TM_CCOEFF_NORMED` (OpenCV sums in float: agreement to 1e-4)
    /// except on a flat template, where it is 0, and the AVX2 and generic dot products are the same integers, on random texture with a
    /// flat corner and patch sides that leave padding in the last 16-lane block.
    #[test]
    fn ncc_scores_is_opencvs_normed_correlation() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let (width, height) = (96usize, 80usize);
        let img = |rng: &mut rand_chacha::ChaCha8Rng| -> Vec<u8> {
            (0..width * height)
                .map(|i| if i % width < 20 && i / width < 20 { 90 } else { rng.random::<u8>() })
                .collect()
        };
        let (a, b) = (img(&mut rng), img(&mut rng));
        for (p, n, ta, wb) in
            [(31, 9, (30, 25), (26, 21)), (17, 5, (40, 40), (38, 39)), (15, 7, (0, 0), (1, 2))]
        {
            let mut out = Vec::new();
            ncc_scores(&a, width, &b, ta, wb, p, n, &mut out);
            let mat = |d: &[u8], x: i32, y: i32, s: i32| {
                let m = to_mat(d, width as u32, height as u32).unwrap();
                Mat::roi(&m, core::Rect::new(x, y, s, s)).unwrap().try_clone().unwrap()
            };
            let (t, w) = (mat(&a, ta.0, ta.1, p), mat(&b, wb.0, wb.1, p + n - 1));
            let mut want = Mat::default();
            opencv::imgproc::match_template_def(&w, &t, &mut want, opencv::imgproc::TM_CCOEFF_NORMED)
                .unwrap();
            if ta == (0, 0) {
                // The template lies in the flat corner: 0 at every shift (OpenCV says 1).
                assert!(out.iter().all(|&v| v == 0.0), "{out:?}");
                continue;
            }
            for dy in 0..n {
                for dx in 0..n {
                    let (got, w) = (out[(dy * n + dx) as usize], *want.at_2d::<f32>(dy, dx).unwrap() as f64);
                    assert!((got - w).abs() < 1e-4, "p {p}, shift ({dx}, {dy}): {got} against OpenCV's {w}");
                }
            }
        }
        // The two paths of the dot products, on the padded layout ncc_scores builds.
        let (p, pp, n) = (31usize, 32usize, 9usize);
        let ww = n - 1 + pp;
        let tpl: Vec<i16> =
            (0..p * pp).map(|i| if i % pp < p { rng.random::<u8>() as i16 } else { 0 }).collect();
        let win: Vec<i16> = (0..(n - 1 + p) * ww).map(|_| rng.random::<u8>() as i16).collect();
        let (mut fast, mut slow) = (Vec::new(), Vec::new());
        let padded = Padded { tpl: &tpl, win: &win, p, pp, ww, n };
        padded.dots(&mut fast);
        padded.dots_generic(&mut slow);
        assert_eq!(fast, slow);
        assert_eq!(fast.len(), n * n);
    }
}
