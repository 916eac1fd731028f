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
pub(super) fn dot16(a: &[i16], b: &[i16]) -> i32 {
    a.chunks_exact(16)
        .zip(b.chunks_exact(16))
        .map(|(x, y)| x.iter().zip(y).map(|(&u, &v)| u as i32 * v as i32).sum::<i32>())
        .sum()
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
