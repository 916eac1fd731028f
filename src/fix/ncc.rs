//! Map matching by normalised cross-correlation (NCC) of gradient magnitude.
//!
//! The frame (north-aligned, scale known) is searched for in a larger window of the reference
//! map rendered around a prior position. Gradient magnitude rather than intensity makes the
//! score insensitive to the brightness and contrast changes between dates and sensors; the
//! peak of OpenCV's `TM_CCOEFF_NORMED` is refined to sub-pixel by a parabola through its
//! neighbours in each axis. ../shared/DATA.md measured this across the two Longmont dates with a
//! 400×400 search window and a prior up to 20 m off: 100 of 100 frames found, median 1.2 m,
//! p95 2.5 m.

use super::FixError;
use crate::geo::{Geodetic, LatLon, LocalFrame, Ned};
use crate::map::{MapSource, RenderRequest};
use opencv::core::{self, Mat, Point, Scalar};
use opencv::imgproc;
use opencv::prelude::*;

/// Configuration of the matcher.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct NccConfig {
    /// Width of the reference search window, px (default 400).
    pub search_width: u32,
    /// Height of the reference search window, px (default 400).
    pub search_height: u32,
    /// Gaussian blur σ applied before the gradient, px (default 1.0; 0 disables).
    pub blur_sigma: f64,
    /// Radius around the best peak excluded when looking for the second peak, px (default 8).
    pub peak_exclusion: i32,
    /// Least share of the frame's 16×16 px blocks that must carry texture (mean Sobel gradient
    /// magnitude ≥ `texture_threshold`, grey levels per px) for a match to be tried (defaults
    /// 0.5 and 4). A frame that is mostly water or a flat roof correlates with whatever edge
    /// it has left, and two consecutive frames agree on the same wrong place: on a flat disc
    /// painted over both dates such pairs were confirmed 22 m off (tests/it/lost_track.rs).
    pub min_texture_fraction: f64,
    pub texture_threshold: f64,
    /// Grey value for the parts of the search window beyond the map's data; `None` (the
    /// default) makes such a window an error. Retrieval sets it: a candidate near the map's
    /// edge is still searched where there is data.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fill: Option<u8>,
}

impl Default for NccConfig {
    fn default() -> Self {
        Self {
            search_width: 400,
            search_height: 400,
            blur_sigma: 1.0,
            peak_exclusion: 8,
            min_texture_fraction: 0.5,
            texture_threshold: 4.0,
            fill: None,
        }
    }
}

/// The outcome of one match.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NccMatch {
    /// Where the frame centre lies on the reference map.
    pub position: LatLon,
    /// That position relative to the prior, m.
    pub offset_from_prior: Ned,
    /// Correlation at the peak, in [-1, 1].
    pub score: f64,
    /// Best correlation outside the exclusion zone around the peak.
    pub second_score: f64,
    /// Peak position in the score map, px (sub-pixel).
    pub peak_px: (f64, f64),
    /// Curvature of the score at the peak along the frame's x and y, score per px²
    /// (2·peak − left − right; 0 where the peak lies on the score map's border).
    pub curvature: (f64, f64),
    /// Whether the peak lies on the border of the score map (the true peak may be outside).
    pub on_border: bool,
}

impl NccMatch {
    /// Peak distinctiveness: score / second score (larger is more certain).
    pub fn peak_ratio(&self) -> f64 {
        self.score / self.second_score.max(1e-6)
    }
}

fn to_mat(data: &[u8], width: u32, height: u32) -> Result<Mat, FixError> {
    crate::cv::gray_mat(data, width, height)
        .ok_or(FixError::BadFrame { width, height, len: data.len() })?
        .map_err(Into::into)
}

/// Gradient magnitude (Sobel 3×3 after an optional Gaussian blur), 32-bit float.
pub fn gradient_magnitude(img: &Mat, blur_sigma: f64) -> Result<Mat, FixError> {
    Ok(crate::cv::gradient_magnitude(img, blur_sigma)?)
}

/// Parabolic sub-pixel offset of a peak from its two neighbours, in (-0.5, 0.5).
fn parabolic(l: f64, c: f64, r: f64) -> f64 {
    let den = l - 2.0 * c + r;
    if den.abs() < 1e-12 { 0.0 } else { (0.5 * (l - r) / den).clamp(-0.5, 0.5) }
}

/// Matches a grey frame against a reference map around a prior.
///
/// `frame` is `width`×`height` bytes, row-major, with square pixels of `mpp` ground metres and
/// its up direction `rotation` radians clockwise from north (both known from the altimeter and
/// the attitude). The search window is rendered from `map` at the same scale and rotation.
#[allow(clippy::too_many_arguments)]
pub fn match_frame(
    frame: &[u8],
    width: u32,
    height: u32,
    mpp: f64,
    rotation: f64,
    prior: LatLon,
    map: &dyn MapSource,
    cfg: &NccConfig,
) -> Result<NccMatch, FixError> {
    if cfg.search_width <= width || cfg.search_height <= height {
        return Err(FixError::BadConfig {
            field: "search_width/search_height",
            value: format!("{}×{}", cfg.search_width, cfg.search_height),
            reason: "the search window must be larger than the frame",
        });
    }
    let frame_mat = to_mat(frame, width, height)?;
    let g_frame = gradient_magnitude(&frame_mat, cfg.blur_sigma)?;
    let textured = crate::cv::texture_fraction(&g_frame, cfg.texture_threshold)?;
    if textured < cfg.min_texture_fraction {
        return Err(FixError::LowTexture { fraction: textured, needed: cfg.min_texture_fraction });
    }
    let mut req =
        RenderRequest::north_up(prior, cfg.search_width, cfg.search_height, mpp).with_rotation(rotation);
    req.fill = cfg.fill;
    let reference = map.render(&req)?;
    let ref_mat = to_mat(&reference.data, reference.width, reference.height)?;
    let g_ref = gradient_magnitude(&ref_mat, cfg.blur_sigma)?;
    let mut scores = Mat::default();
    imgproc::match_template_def(&g_ref, &g_frame, &mut scores, imgproc::TM_CCOEFF_NORMED)?;

    let mut max_val = 0.0;
    let mut max_loc = Point::default();
    core::min_max_loc(&scores, None, Some(&mut max_val), None, Some(&mut max_loc), &core::no_array())?;
    let (cols, rows) = (scores.cols(), scores.rows());
    let at = |x: i32, y: i32| -> Result<f64, FixError> { Ok(*scores.at_2d::<f32>(y, x)? as f64) };
    let (sx, cx) = if max_loc.x > 0 && max_loc.x < cols - 1 {
        let (l, r) = (at(max_loc.x - 1, max_loc.y)?, at(max_loc.x + 1, max_loc.y)?);
        (parabolic(l, max_val, r), 2.0 * max_val - l - r)
    } else {
        (0.0, 0.0)
    };
    let (sy, cy) = if max_loc.y > 0 && max_loc.y < rows - 1 {
        let (u, d) = (at(max_loc.x, max_loc.y - 1)?, at(max_loc.x, max_loc.y + 1)?);
        (parabolic(u, max_val, d), 2.0 * max_val - u - d)
    } else {
        (0.0, 0.0)
    };
    let on_border = max_loc.x == 0 || max_loc.y == 0 || max_loc.x == cols - 1 || max_loc.y == rows - 1;

    // Second peak: mask out the neighbourhood of the best one.
    let mut masked = scores.try_clone()?;
    let r = cfg.peak_exclusion;
    imgproc::rectangle(
        &mut masked,
        core::Rect::new(max_loc.x - r, max_loc.y - r, 2 * r + 1, 2 * r + 1),
        Scalar::all(-1.0),
        -1,
        imgproc::LINE_8,
        0,
    )?;
    let mut second = 0.0;
    core::min_max_loc(&masked, None, Some(&mut second), None, None, &core::no_array())?;

    // Frame centre in reference-window pixels, then ground offset from the window centre.
    let px = max_loc.x as f64 + sx;
    let py = max_loc.y as f64 + sy;
    let cu = px + 0.5 * (width as f64 - 1.0);
    let cv = py + 0.5 * (height as f64 - 1.0);
    let (dn, de) = req.pixel_offset_ne(cu, cv);
    let frame_l = LocalFrame::new(Geodetic::new(prior.lat, prior.lon, 0.0));
    let offset = Ned::new(dn, de, 0.0);
    let position = frame_l.to_geodetic(offset).latlon();
    Ok(NccMatch {
        position,
        offset_from_prior: offset,
        score: max_val,
        second_score: second,
        peak_px: (px, py),
        curvature: (cx, cy),
        on_border,
    })
}

/// Sub-pixel translation between two equally sized grey images by phase correlation (OpenCV
/// `phaseCorrelate` with a Hanning window): returns (dx, dy, response), where `b` shows the scene
/// of `a` moved by (dx, dy) pixels (x right, y down). For registration checks and VO seeding.
pub fn phase_shift(a: &[u8], b: &[u8], width: u32, height: u32) -> Result<(f64, f64, f64), FixError> {
    Ok(crate::cv::phase_shift(&to_mat(a, width, height)?, &to_mat(b, width, height)?)?)
}

/// The map matcher's settings as a fix source ([`NccFixSource`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NccFixConfig {
    /// The matcher itself, its search window the one used while on track.
    pub ncc: NccConfig,
    /// The fix's σ, m, each axis: the larger of `sigma_m` and, in pixels of the coarser of
    /// the frame's and the map's ground resolution, the larger of `sigma_px` and
    /// `sigma_ratio_px` / (r − 1), r being the match's best/second peak ratio: a peak that
    /// barely stands out of the window's others sits off the true place by more.
    pub sigma_m: f64,
    pub sigma_px: f64,
    pub sigma_ratio_px: f64,
    /// A match whose peak scores below this is refused as weak.
    pub min_score: f64,
    /// A match whose best/second peak ratio is below this is refused as ambiguous.
    pub min_peak_ratio: f64,
    /// The search window's side while lost, px.
    pub lost_search_px: u32,
    /// While lost with the prior's σ above this (m), a first search at `coarse_factor`
    /// times the pixel size sets the prior of the full-resolution one.
    pub coarse_above_std: f64,
    pub coarse_factor: u32,
    /// Frames wider than this, px, are matched at the integer fraction of their resolution
    /// that brings them to it or under (area-averaged, the pixel size scaled alike): the
    /// windows above are in pixels of a frame this wide.
    pub match_width: u32,
    /// The frame's rotation is searched up to this far either side of the prior's heading,
    /// degrees, in steps of `heading_step_deg` (0: the prior's heading is taken as true). The
    /// search runs around the matched place, in a window `heading_margin_px` wider than the
    /// frame on each side, and the full window is then searched again at the heading found:
    /// a frame matched 2–3° off its heading lands tens of metres off on a coarse map.
    pub heading_search_deg: f64,
    pub heading_step_deg: f64,
    pub heading_margin_px: u32,
    /// The heading's 1σ, rad: the fix's σ in ground pixels, the larger of [`fix_sigma_px`] and
    /// `sigma_m` over the ground pixel, times this, over the frame's half width in pixels (a
    /// position error of σ px at the frame's edge).
    pub heading_sigma_gain: f64,
    /// The search's heading and its match are taken only where that match's best/second peak
    /// ratio is at least this, the range the heading's σ was calibrated over, and the σ is at
    /// most `heading_step_deg`; otherwise the match at the prior's heading stands, with no
    /// heading.
    pub heading_min_peak_ratio: f64,
}

/// Where the frame's match peaks over its rotation about `yaw`: the rotation, rad, found by a
/// hill climb over `heading_step_deg` steps from `yaw` and a parabola through the best step
/// and its neighbours. `None` when the best lies at `heading_search_deg` (the peak may be
/// beyond), when no step scores at all, or when the search is off.
#[allow(clippy::too_many_arguments)]
pub fn search_heading(
    frame: &[u8],
    width: u32,
    height: u32,
    mpp: f64,
    yaw: f64,
    at: LatLon,
    map: &dyn MapSource,
    c: &NccFixConfig,
) -> Option<f64> {
    let step = c.heading_step_deg;
    if !(c.heading_search_deg > 0.0 && step > 0.0 && step.is_finite()) {
        return None;
    }
    let kmax = (c.heading_search_deg / step).floor() as i32;
    if kmax < 1 {
        return None;
    }
    let mut cfg = c.ncc;
    cfg.search_width = width + 2 * c.heading_margin_px.max(2);
    cfg.search_height = height + 2 * c.heading_margin_px.max(2);
    cfg.min_texture_fraction = 0.0;
    let score = |k: i32| -> f64 {
        match match_frame(frame, width, height, mpp, yaw + (k as f64 * step).to_radians(), at, map, &cfg) {
            Ok(m) if m.score.is_finite() => m.score,
            _ => f64::NEG_INFINITY,
        }
    };
    let mut s = std::collections::BTreeMap::new();
    for k in -1..=1 {
        s.insert(k, score(k));
    }
    let mut best = 0;
    loop {
        for (&k, &v) in &s {
            if v > s[&best] {
                best = k;
            }
        }
        if !s[&best].is_finite() || best.abs() >= kmax {
            return None;
        }
        let missing: Vec<i32> = [best - 1, best + 1].into_iter().filter(|k| !s.contains_key(k)).collect();
        if missing.is_empty() {
            break;
        }
        for k in missing {
            s.insert(k, score(k));
        }
    }
    let (l, r) = (s[&(best - 1)], s[&(best + 1)]);
    if !(l.is_finite() && r.is_finite()) {
        return None;
    }
    Some(((best as f64 + parabolic(l, s[&best], r)) * step).to_radians())
}

/// A match's σ per axis in ground pixels ([`NccFixConfig::sigma_px`], `sigma_ratio_px`)
/// for its best/second peak ratio.
pub fn fix_sigma_px(c: &NccFixConfig, peak_ratio: f64) -> f64 {
    let excess = if peak_ratio.is_nan() { 1e-3 } else { (peak_ratio - 1.0).max(1e-3) };
    c.sigma_px.max(c.sigma_ratio_px / excess)
}

/// The reference map searched around the prior by [`match_frame`]: the navigator's default
/// fix source. While lost the window widens to `lost_search_px` (shrunk again where it
/// would leave the map) and, with the prior uncertain, a coarse search comes first. Its
/// answers ask to be confirmed by the next frame's ([`super::FixAnswer::needs_confirmation`]),
/// and their error is mostly an offset shared with the fixes of nearby frames
/// ([`super::FixAnswer::shares_bias`]; `pilotage eval ncc` measures how much).
pub struct NccFixSource<'a> {
    pub reference: &'a dyn MapSource,
    pub cfg: NccFixConfig,
}

impl super::FixSource for NccFixSource<'_> {
    fn fix(&self, req: &super::FixRequest) -> super::FixReport {
        use super::{FixAnswer, FixRefusal, FixReport};
        let c = &self.cfg;
        let mut rep = FixReport::new("ncc");
        let ground_px = req.mpp.max(self.reference.native_resolution());
        rep.sigma_m = c.sigma_m.max(c.sigma_px * ground_px);
        // A frame wider than the windows are set for: matched at a fraction of its resolution.
        let factor = req.width.div_ceil(c.match_width.max(1)).max(1);
        let (small, (w, h), mpp) = if factor > 1 {
            match crate::cv::downsample(req.pixels, req.width, req.height, factor) {
                Some(Ok((p, sw, sh))) => (Some(p), (sw, sh), req.mpp * req.width as f64 / sw as f64),
                Some(Err(e)) => return rep.refusing(FixRefusal::NoMatch(e.to_string())),
                None => {
                    return rep.refusing(FixRefusal::NoMatch(format!(
                        "{} bytes for a {}×{} frame",
                        req.pixels.len(),
                        req.width,
                        req.height
                    )));
                }
            }
        } else {
            (None, (req.width, req.height), req.mpp)
        };
        let pixels = small.as_deref().unwrap_or(req.pixels);
        let mut ncc = c.ncc;
        if req.lost {
            ncc.search_width = ncc.search_width.max(c.lost_search_px);
            ncc.search_height = ncc.search_height.max(c.lost_search_px);
        }
        let mut prior = req.prior;
        if req.lost && req.prior_std_m > c.coarse_above_std && c.coarse_factor > 1 {
            // Coarse to fine: the frame and the reference at `coarse_factor`× the pixel size.
            if let Some(Ok((small, sw, sh))) = crate::cv::downsample(pixels, w, h, c.coarse_factor) {
                let cmpp = mpp * c.coarse_factor as f64;
                let mut cc = c.ncc;
                cc.search_width = cc.search_width.max(sw + 16);
                cc.search_height = cc.search_height.max(sh + 16);
                cc.peak_exclusion = (cc.peak_exclusion / c.coarse_factor as i32).max(2);
                if let Ok(m) = match_frame(&small, sw, sh, cmpp, req.yaw, prior, self.reference, &cc)
                    && m.score >= c.min_score
                    && m.peak_ratio() >= c.min_peak_ratio
                {
                    prior = m.position;
                }
            }
        }
        rep.search_px = ncc.search_width;
        let mut result = match_frame(pixels, w, h, mpp, req.yaw, prior, self.reference, &ncc);
        // A wide window near the edge of the map: shrink it until it fits (an unreadable tile
        // is refused by name at once).
        while matches!(
            result,
            Err(FixError::Map(
                crate::map::MapError::OutsideMap { .. } | crate::map::MapError::MissingTile { .. }
            ))
        ) && ncc.search_width > c.ncc.search_width
        {
            ncc.search_width = (ncc.search_width - 100).max(c.ncc.search_width);
            ncc.search_height = (ncc.search_height - 100).max(c.ncc.search_height);
            rep.search_px = ncc.search_width;
            result = match_frame(pixels, w, h, mpp, req.yaw, prior, self.reference, &ncc);
        }
        let mut m = match result {
            Ok(m) => m,
            Err(e) => return rep.refusing(FixRefusal::from_error(&e)),
        };
        let mut heading = None;
        // The search runs where its heading can be finer than its step: not on a map whose
        // `sigma_m` floor spans many pixels (Longmont's 2 m over 0.45 m pixels: 5° at best).
        let finest = c.heading_sigma_gain * c.sigma_px.max(c.sigma_m / ground_px) / (0.5 * w as f64);
        if m.score >= c.min_score
            && finest <= c.heading_step_deg.to_radians()
            && let Some(d) = search_heading(pixels, w, h, mpp, req.yaw, m.position, self.reference, c)
        {
            // The whole window again at the heading found: its place, score and ratio replace
            // the first match's where the peak stands out as far as the heading's σ was
            // calibrated for and that σ is finer than the search's step (a fine map, whose
            // 2 m floor spans many pixels, learns nothing from it); otherwise the match at
            // the prior's heading stands.
            if let Ok(m2) = match_frame(pixels, w, h, mpp, req.yaw + d, prior, self.reference, &ncc)
                && m2.score >= m.score
                && m2.peak_ratio() >= c.heading_min_peak_ratio
            {
                let px = fix_sigma_px(c, m2.peak_ratio()).max(c.sigma_m / ground_px);
                let sigma = c.heading_sigma_gain * px / (0.5 * w as f64);
                if sigma <= c.heading_step_deg.to_radians() {
                    m = m2;
                    heading = Some((crate::geo::wrap_pi(req.yaw + d), sigma));
                }
            }
        }
        let sigma = c.sigma_m.max(fix_sigma_px(c, m.peak_ratio()) * ground_px);
        rep.sigma_m = sigma;
        rep.answer = Some(FixAnswer {
            position: m.position,
            cov_ne: nalgebra::Matrix2::identity() * sigma.powi(2),
            score: m.score,
            peak_ratio: m.peak_ratio(),
            needs_confirmation: true,
            shares_bias: true,
            heading,
        });
        if m.score < c.min_score {
            rep.refused = Some(FixRefusal::WeakPeak);
        } else if m.peak_ratio() < c.min_peak_ratio {
            rep.refused = Some(FixRefusal::Ambiguous);
        }
        rep
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The σ model of [`fix_sigma_px`]: the floor for a distinct peak, k / (r − 1) for one that
    /// barely stands out, and a large finite σ (never NaN) for a ratio below 1 or not a number.
    #[test]
    fn a_fix_sigma_grows_as_its_peak_stops_standing_out() {
        let c = NccFixConfig {
            ncc: NccConfig::default(),
            sigma_m: 2.0,
            sigma_px: 0.3,
            sigma_ratio_px: 0.7,
            min_score: 0.15,
            min_peak_ratio: 1.1,
            lost_search_px: 800,
            coarse_above_std: 30.0,
            coarse_factor: 4,
            match_width: 320,
            heading_search_deg: 5.0,
            heading_step_deg: 1.0,
            heading_margin_px: 8,
            heading_sigma_gain: 1.0,
            heading_min_peak_ratio: 2.0,
        };
        assert_eq!(fix_sigma_px(&c, 10.0), c.sigma_px);
        assert_eq!(fix_sigma_px(&c, f64::INFINITY), c.sigma_px);
        assert!((fix_sigma_px(&c, 1.35) - c.sigma_ratio_px / 0.35).abs() < 1e-12);
        assert!(fix_sigma_px(&c, 1.1) > fix_sigma_px(&c, 1.5));
        for r in [f64::NAN, 0.5, f64::NEG_INFINITY] {
            let s = fix_sigma_px(&c, r);
            assert!(s.is_finite() && s >= c.sigma_ratio_px * 1e3 - 1e-9, "r {r}: {s}");
        }
    }
}
