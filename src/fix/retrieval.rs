//! Retrieval fixes: where on the map is this frame, with no prior at all?
//!
//! 1. **Describe**: the frame is turned north-up by the compass heading and the central
//!    `view_m` square described by the place network (nn::descriptor).
//! 2. **Search**: the `top_k` reference places that best explain the frame's view discs: the
//!    centre disc and, where the frame is wide enough, two discs shifted along it, each
//!    compared with the reference view at its own ground offset
//!    ([`DescriptorIndex::search_discs`], exact inner products).
//! 3. **Verify** each candidate against the reference map: normalised cross-correlation of
//!    gradient magnitude ([`ncc`]) of the whole frame in a window of the reference
//!    map around the candidate (the same matcher as the cross-date fix; ±40 m of search at
//!    0.5 m/px with the default 480×400 window). Candidates within `dedupe_m` of one already
//!    verified are covered by its window and skipped.
//! 4. **Decide**: the best-scoring verification wins. It is rejected, typed, when its score is
//!    below `min_score`, when a verification at least `ambiguity_distance_m` away from it
//!    scores at least `ambiguity_ratio` of it (two places look alike: a fix at either could be
//!    wrong by their distance), or when, verified again at full resolution over the whole
//!    window, its peak does not stand out from the window's second peak (`min_peak_ratio`).
//! 5. **Refine the heading** (optional): the winner's correlation at the compass heading ±
//!    `heading_step_deg`, the centre walking up to two steps towards a higher side; a parabola
//!    through the last three gives the heading, and the position is matched again at it.
//! 6. **Covariance**: the dates' disagreement in the map's axes, widened for peaks that barely
//!    stand out, calibrated on development queries, never on the test queries; see
//!    [`CovarianceModel`].

use super::FixError;
use super::index::{DescriptorIndex, DiscQuery, Hit};
use super::ncc::{self, NccConfig, NccMatch};
use crate::geo::{Geodetic, LatLon, LocalFrame};
use crate::map::MapSource;
use crate::nn::descriptor::{DescriptorNet, frame_discs};
use std::time::Instant;

/// Settings of the retrieval fix.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RetrievalConfig {
    /// Candidates taken from the index and verified (default 20; duplicates within
    /// `dedupe_m` of a verified one are skipped, so about half of them are).
    pub top_k: usize,
    /// When the best of those scores below `extend_below_score` (a weak answer: the place is
    /// likely further down the index's list), the candidates down to `extend_top_k` are
    /// verified too (defaults 40 and 0.30; `extend_top_k ≤ top_k` turns it off). Chosen on the
    /// development queries (held-out seeds 7 and 3): it recovers all that verifying the top 40
    /// for every query gains (re-ranked R@5 96.5 → 98.0% and 95.0 → 96.5%) while extending
    /// 12% of the queries, ~1 more verification per fix on average instead of ~7.
    pub extend_top_k: usize,
    pub extend_below_score: f64,
    /// Verification window, frame pixels (default 480×400: ±80 px around a 320×240 frame).
    pub search_width: u32,
    pub search_height: u32,
    /// A candidate this close to one already verified is skipped, m (default 25).
    pub dedupe_m: f64,
    /// Least NCC score of a fix (default 0.22).
    pub min_score: f64,
    /// Least ratio of the winner's full-resolution correlation peak to the second peak of its
    /// window (default 1.1). At a wrong place the best peak of a window is the largest of many alike,
    /// so the two are close. Both defaults were chosen on development queries (training region,
    /// and held-out seed 7), never on the test queries (held-out seed 11; docs/retrieval.md).
    pub min_peak_ratio: f64,
    /// A rival at least `ambiguity_distance_m` away scoring ≥ this share of the best makes
    /// the fix ambiguous (defaults 0.9 and 20 m).
    pub ambiguity_ratio: f64,
    pub ambiguity_distance_m: f64,
    /// Heading refinement step, degrees (default 1.5; 0 turns it off).
    pub heading_step_deg: f64,
    /// Verify the candidates at half resolution (the frame area-averaged 2×2, the window halved),
    /// then refine only the winner at full resolution (default true: about 4× less work).
    pub coarse: bool,
    /// Margin of the full-resolution refinement window around the frame, px (default 12).
    pub refine_margin_px: u32,
    /// Describe two more view discs, shifted along the frame's long axis as far as the frame
    /// allows, and rank the places by all three ([`DescriptorIndex::search_discs`]; default
    /// true). A 320×240 frame at 135–160 m holds the 112 m disc with 21–36 m to spare on
    /// either side: the side discs see ground the centre disc does not, and a wrong place
    /// rarely matches all three. Development queries (held-out seeds 7 and 3): raw R@1 65.5 →
    /// 83.0% and 80.0 → 90.5%, R@5 87.0 → 93.0% and 91.5 → 95.0% (docs/retrieval.md).
    pub side_discs: bool,
    /// σ of the Gaussian kernel that reads a side disc's similarity between grid nodes, m
    /// (default 7, about half the 15 m grid; 5 and 10 measured the same within a point).
    pub disc_kernel_m: f64,
    /// Candidates are distinct places at least this far apart, m (default 20; 0 keeps every
    /// entry in score order). With it the top 10 cover what the top 20 in score order did.
    pub candidate_separation_m: f64,
    pub covariance: CovarianceModel,
    /// Take the vignetting out of each frame first ([`crate::camera::flatten_vignetting`]),
    /// for the descriptors and the verification alike (default true: on the test queries raw
    /// R@5 96.4% against 95.4% without, wrong fixes 0.2% against 0.4%; docs/log/retrieval.md,
    /// "Vignetting"). It acts only on a frame whose ring profile the lens
    /// law explains, so a clean frame is mostly read as it is.
    pub flat_field: bool,
}

impl Default for RetrievalConfig {
    fn default() -> Self {
        Self {
            top_k: 10,
            extend_top_k: 20,
            extend_below_score: 0.30,
            search_width: 480,
            search_height: 400,
            dedupe_m: 25.0,
            min_score: 0.22,
            min_peak_ratio: 1.1,
            ambiguity_ratio: 0.9,
            ambiguity_distance_m: 20.0,
            heading_step_deg: 1.5,
            coarse: true,
            refine_margin_px: 12,
            side_discs: true,
            disc_kernel_m: 7.0,
            candidate_separation_m: 20.0,
            covariance: CovarianceModel::default(),
            flat_field: true,
        }
    }
}

impl RetrievalConfig {
    pub fn validate(&self) -> Result<(), FixError> {
        let bad = |field, value: String, reason| Err(FixError::BadConfig { field, value, reason });
        if !(1..=100).contains(&self.top_k) {
            return bad("top_k", self.top_k.to_string(), "must be in 1..=100");
        }
        if !(1..=100).contains(&self.extend_top_k) {
            return bad("extend_top_k", self.extend_top_k.to_string(), "must be in 1..=100");
        }
        if !(-1.0..=1.0).contains(&self.extend_below_score) {
            return bad("extend_below_score", self.extend_below_score.to_string(), "must be in [-1, 1]");
        }
        if !(self.dedupe_m >= 0.0 && self.dedupe_m.is_finite()) {
            return bad("dedupe_m", self.dedupe_m.to_string(), "must be ≥ 0");
        }
        if !(-1.0..=1.0).contains(&self.min_score) {
            return bad("min_score", self.min_score.to_string(), "must be in [-1, 1]");
        }
        if !(self.min_peak_ratio >= 1.0 && self.min_peak_ratio.is_finite()) {
            return bad("min_peak_ratio", self.min_peak_ratio.to_string(), "must be ≥ 1");
        }
        if !(self.ambiguity_ratio > 0.0 && self.ambiguity_ratio <= 1.0) {
            return bad("ambiguity_ratio", self.ambiguity_ratio.to_string(), "must be in (0, 1]");
        }
        if !(self.ambiguity_distance_m >= 0.0 && self.ambiguity_distance_m.is_finite()) {
            return bad("ambiguity_distance_m", self.ambiguity_distance_m.to_string(), "must be ≥ 0");
        }
        if !(2..=200).contains(&self.refine_margin_px) {
            return bad("refine_margin_px", self.refine_margin_px.to_string(), "must be in 2..=200");
        }
        if !(self.disc_kernel_m.is_finite() && (0.5..=100.0).contains(&self.disc_kernel_m)) {
            return bad("disc_kernel_m", self.disc_kernel_m.to_string(), "must be in 0.5..=100 m");
        }
        if !(self.candidate_separation_m.is_finite() && (0.0..=1000.0).contains(&self.candidate_separation_m))
        {
            return bad(
                "candidate_separation_m",
                self.candidate_separation_m.to_string(),
                "must be in 0..=1000 m",
            );
        }
        if !(0.0..=10.0).contains(&self.heading_step_deg) {
            return bad("heading_step_deg", self.heading_step_deg.to_string(), "must be in 0..=10");
        }
        self.covariance.validate()
    }
}

/// The covariance of a fix: Σ = diag(σ_N², σ_E²) · (1 + a / (r − 1)), r the winner's
/// full-resolution peak ratio (its correlation peak over the second peak of its window).
///
/// The diagonal is how far the two dates' imagery disagree, in the map's axes
/// (../shared/DATA.md measured a spread of 1.29 m north and 0.35 m east between the Longmont
/// dates: building lean follows the satellites' off-nadir angles). The factor widens it for
/// peaks that barely stand out: on the development queries fixes with r < 1.2 had an RMS error
/// 1.4–1.5× that of the others. The peak's curvature was tried first and carried no
/// information (its fitted weight was 0): the error is the maps' disagreement, not the peak's
/// width.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CovarianceModel {
    /// σ_N, σ_E, m.
    pub floor_north_m: f64,
    pub floor_east_m: f64,
    /// a, the widening of indistinct peaks.
    pub distinct: f64,
}

impl Default for CovarianceModel {
    fn default() -> Self {
        // Fitted by `pilotage eval fixes --calibrate` on the development queries (held-out
        // region, seed 7), never on the test queries (seed 11): docs/retrieval.md.
        Self { floor_north_m: 1.408, floor_east_m: 0.557, distinct: 0.0924 }
    }
}

impl CovarianceModel {
    pub fn validate(&self) -> Result<(), FixError> {
        let ok = |v: f64| v > 0.0 && v.is_finite();
        if !(ok(self.floor_north_m)
            && ok(self.floor_east_m)
            && self.distinct >= 0.0
            && self.distinct.is_finite())
        {
            return Err(FixError::BadConfig {
                field: "covariance.floor_north_m/floor_east_m/distinct",
                value: format!("{}/{}/{}", self.floor_north_m, self.floor_east_m, self.distinct),
                reason: "need floors > 0 and distinct ≥ 0, finite",
            });
        }
        Ok(())
    }

    /// Σ (north, east), m², for a winner whose peak ratio is `ratio`.
    pub fn covariance(&self, ratio: f64) -> [[f64; 2]; 2] {
        let f = 1.0 + self.distinct / (ratio - 1.0).max(0.01);
        [[self.floor_north_m.powi(2) * f, 0.0], [0.0, self.floor_east_m.powi(2) * f]]
    }
}

/// One candidate and what its verification found.
#[derive(Debug, Clone, PartialEq)]
pub struct Candidate {
    /// Rank in the search (0 = most similar), index entry and descriptor similarity.
    pub rank: usize,
    pub hit: Hit,
    pub place: LatLon,
    /// The verification, when it ran (skipped as a duplicate, or the window left the map).
    pub verified: Option<NccMatch>,
}

/// Time spent per stage, s.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Timings {
    pub network: f64,
    pub search: f64,
    pub verify: f64,
}

/// An accepted fix.
#[derive(Debug, Clone, PartialEq)]
pub struct RetrievalFix {
    pub position: LatLon,
    /// Covariance of the position, (north, east), m².
    pub covariance: [[f64; 2]; 2],
    /// Refined heading and its σ, rad (the compass heading and the compass' σ when the
    /// refinement is off or inconclusive).
    pub heading: f64,
    pub heading_refined: bool,
    /// NCC score of the winner, and the best rival's at least `ambiguity_distance_m` away.
    pub score: f64,
    pub rival_score: f64,
    /// Which candidate won, and its full-resolution refinement.
    pub winner: usize,
    pub refined: NccMatch,
}

/// Why a query gave no fix. Not an error: the filter carries on without it.
#[derive(Debug, Clone, PartialEq)]
pub enum Rejection {
    /// No candidate could be verified (all windows left the map).
    NoCandidate,
    /// The best verification scored below `min_score`.
    Weak { score: f64, min_score: f64 },
    /// The winner's peak does not stand out in its own window (score / second peak).
    Indistinct { score: f64, second_score: f64, min_ratio: f64 },
    /// Two places `distance_m` apart scored alike.
    Ambiguous { score: f64, rival_score: f64, distance_m: f64 },
}

impl std::fmt::Display for Rejection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Rejection::NoCandidate => write!(f, "no candidate could be verified"),
            Rejection::Weak { score, min_score } => write!(f, "best score {score:.3} < {min_score:.3}"),
            Rejection::Indistinct { score, second_score, min_ratio } => write!(
                f,
                "indistinct: peak {score:.3} against {second_score:.3} in its own window (ratio < {min_ratio:.2})"
            ),
            Rejection::Ambiguous { score, rival_score, distance_m } => {
                write!(f, "ambiguous: {score:.3} and {rival_score:.3} at places {distance_m:.0} m apart")
            }
        }
    }
}

/// The outcome of one query.
#[derive(Debug, Clone, PartialEq)]
pub struct RetrievalOutcome {
    pub result: Result<RetrievalFix, Rejection>,
    pub candidates: Vec<Candidate>,
    /// The winner's full-resolution verification over the whole window (None when the
    /// decision fell before it).
    pub full: Option<NccMatch>,
    pub timings: Timings,
}

/// One view disc of a frame, described: its descriptor and its ground centre's offset from
/// the camera's, m north and m east ([`Retrieval::describe_discs`]).
#[derive(Debug, Clone, PartialEq)]
pub struct DiscDescriptor {
    pub descriptor: Vec<f32>,
    pub offset_ne: [f64; 2],
}

impl DiscDescriptor {
    /// As a query of [`DescriptorIndex::search_discs`].
    pub fn query(&self) -> DiscQuery<'_> {
        DiscQuery { descriptor: &self.descriptor, offset_ne: self.offset_ne }
    }
}

/// The retrieval fix source: a descriptor network, its index and the reference map.
pub struct Retrieval<'a> {
    pub net: DescriptorNet,
    pub index: DescriptorIndex,
    pub map: &'a dyn MapSource,
    pub config: RetrievalConfig,
}

impl<'a> Retrieval<'a> {
    /// Checks that the index was built by this very model (fingerprint and D).
    pub fn new(
        net: DescriptorNet,
        index: DescriptorIndex,
        map: &'a dyn MapSource,
        config: RetrievalConfig,
    ) -> Result<Self, FixError> {
        config.validate()?;
        let (mirrored, d) = (index.manifest.mirrored, net.dim());
        let want = if mirrored { 2 * d } else { d };
        if index.dim() != want {
            return Err(FixError::BadIndex {
                path: index.dir.clone(),
                reason: if mirrored {
                    format!(
                        "holds mirrored descriptors of D {}, the model gives D {d} (with its mirror image's, {want})",
                        index.dim()
                    )
                } else {
                    format!("holds descriptors of D {}, the model gives D {d}", index.dim())
                },
            });
        }
        if index.fingerprint() != net.fingerprint {
            return Err(FixError::BadIndex {
                path: index.dir.clone(),
                reason: format!(
                    "was built with model {} (fingerprint {}), not the one loaded (fingerprint {:016x}): rebuild it with `pilotage index build`",
                    index.manifest.model, index.manifest.model_fingerprint, net.fingerprint
                ),
            });
        }
        Ok(Self { net, index, map, config })
    }

    /// The descriptor of a frame (see [`locate`](Self::locate) for the arguments), as its index
    /// stores them (with its mirror image's when the index is mirrored).
    pub fn describe(
        &self,
        frame: &[u8],
        width: u32,
        height: u32,
        mpp: f64,
        heading: f64,
    ) -> Result<Vec<f32>, FixError> {
        let centre = frame_discs(&self.net.config, frame, width, height, mpp, heading, false)?;
        let inputs: Vec<Vec<f32>> = centre.into_iter().map(|d| d.input).collect();
        Ok(self.net.describe_mirrored(&inputs, self.index.manifest.mirrored)?.remove(0))
    }

    /// The descriptors of a frame's view discs with their ground offsets from the camera (m
    /// north, m east): the centre disc first, then, with `side_discs` and a frame wide enough,
    /// the discs shifted left and right along the frame
    /// ([`side_disc_shift_px`](crate::nn::descriptor::side_disc_shift_px)), all
    /// described in one batch. The frame is read as given: [`locate`](Self::locate) flattens
    /// it first when [`RetrievalConfig::flat_field`] says so.
    pub fn describe_discs(
        &self,
        frame: &[u8],
        width: u32,
        height: u32,
        mpp: f64,
        heading: f64,
    ) -> Result<Vec<DiscDescriptor>, FixError> {
        let discs =
            frame_discs(&self.net.config, frame, width, height, mpp, heading, self.config.side_discs)?;
        let (inputs, offsets): (Vec<Vec<f32>>, Vec<[f64; 2]>) =
            discs.into_iter().map(|d| (d.input, d.offset_ne)).unzip();
        let descriptors = self.net.describe_mirrored(&inputs, self.index.manifest.mirrored)?;
        Ok(descriptors
            .into_iter()
            .zip(offsets)
            .map(|(descriptor, offset_ne)| DiscDescriptor { descriptor, offset_ne })
            .collect())
    }

    /// Locates a nadir grey frame (`width`×`height` bytes, `mpp` ground metres per pixel from
    /// the altimeter, image up `heading` radians clockwise from north from the compass)
    /// anywhere on the map.
    pub fn locate(
        &self,
        frame: &[u8],
        width: u32,
        height: u32,
        mpp: f64,
        heading: f64,
    ) -> Result<RetrievalOutcome, FixError> {
        self.locate_within(frame, width, height, mpp, heading, None)
    }

    /// As [`locate`](Self::locate), the candidates taken only from index entries within
    /// `area = (centre, radius m)` when given (a navigator's estimate and its uncertainty).
    pub fn locate_within(
        &self,
        frame: &[u8],
        width: u32,
        height: u32,
        mpp: f64,
        heading: f64,
        area: Option<(LatLon, f64)>,
    ) -> Result<RetrievalOutcome, FixError> {
        let cfg = &self.config;
        if cfg.search_width <= width || cfg.search_height <= height {
            return Err(FixError::BadConfig {
                field: "search_width/search_height",
                value: format!("{}×{} for a {width}×{height} frame", cfg.search_width, cfg.search_height),
                reason: "the verification window must be larger than the frame",
            });
        }
        let flat = crate::camera::flat_fielded(cfg.flat_field, frame, width, height);
        let frame = &flat[..];
        let mut timings = Timings::default();
        let t = Instant::now();
        let discs = self.describe_discs(frame, width, height, mpp, heading)?;
        timings.network = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let k = cfg.extend_top_k.max(cfg.top_k);
        let queries: Vec<DiscQuery> = discs.iter().map(DiscDescriptor::query).collect();
        let hits =
            self.index.search_discs(&queries, cfg.disc_kernel_m, k, area, cfg.candidate_separation_m)?;
        timings.search = t.elapsed().as_secs_f64();

        let t = Instant::now();
        let ncc_full = NccConfig {
            search_width: cfg.search_width,
            search_height: cfg.search_height,
            // Retrieval has no prior to protect: a weak frame is judged by its score.
            min_texture_fraction: 0.0,
            fill: Some(0),
            ..NccConfig::default()
        };
        let half;
        let (vf, vw, vh, vmpp, vcfg) = if cfg.coarse {
            half = crate::cv::downsample(frame, width, height, 2).ok_or(FixError::BadFrame {
                width,
                height,
                len: frame.len(),
            })??;
            let c = NccConfig {
                search_width: cfg.search_width / 2,
                search_height: cfg.search_height / 2,
                blur_sigma: 0.5 * ncc_full.blur_sigma,
                peak_exclusion: (ncc_full.peak_exclusion / 2).max(2),
                ..ncc_full
            };
            (&half.0[..], half.1, half.2, 2.0 * mpp, c)
        } else {
            (frame, width, height, mpp, ncc_full)
        };
        let mut candidates: Vec<Candidate> = Vec::with_capacity(hits.len());
        for (rank, hit) in hits.into_iter().enumerate() {
            if rank == cfg.top_k {
                let best = candidates.iter().filter_map(|c| c.verified.as_ref()).map(|m| m.score);
                if best.fold(f64::NEG_INFINITY, f64::max) >= cfg.extend_below_score {
                    break;
                }
            }
            let place = self.index.position(hit.id);
            let lf = LocalFrame::new(Geodetic::new(place.lat, place.lon, 0.0));
            let duplicate = candidates
                .iter()
                .any(|c| c.verified.is_some() && lf.latlon_to_ned(c.place).horizontal_norm() < cfg.dedupe_m);
            let verified = if duplicate {
                None
            } else {
                match ncc::match_frame(vf, vw, vh, vmpp, heading, place, self.map, &vcfg) {
                    Ok(m) => Some(m),
                    Err(FixError::Map(crate::map::MapError::OutsideMap { .. })) => None,
                    Err(e) => return Err(e),
                }
            };
            candidates.push(Candidate { rank, hit, place, verified });
        }
        let m = cfg.refine_margin_px;
        let fine = NccConfig { search_width: width + 2 * m, search_height: height + 2 * m, ..ncc_full };
        let (result, full) =
            self.decide(frame, width, height, mpp, heading, &candidates, &ncc_full, &fine)?;
        timings.verify = t.elapsed().as_secs_f64();
        Ok(RetrievalOutcome { result, candidates, full, timings })
    }

    #[allow(clippy::too_many_arguments)]
    fn decide(
        &self,
        frame: &[u8],
        width: u32,
        height: u32,
        mpp: f64,
        heading: f64,
        candidates: &[Candidate],
        full_cfg: &NccConfig,
        ncc_cfg: &NccConfig,
    ) -> Result<(Result<RetrievalFix, Rejection>, Option<NccMatch>), FixError> {
        let cfg = &self.config;
        let verified: Vec<(usize, &NccMatch)> =
            candidates.iter().enumerate().filter_map(|(i, c)| c.verified.as_ref().map(|m| (i, m))).collect();
        let Some(&(wi, best)) = verified.iter().max_by(|a, b| a.1.score.total_cmp(&b.1.score)) else {
            return Ok((Err(Rejection::NoCandidate), None));
        };
        let lf = LocalFrame::new(Geodetic::new(best.position.lat, best.position.lon, 0.0));
        let (mut rival, mut rival_d) = (f64::NEG_INFINITY, 0.0);
        for &(_, m) in &verified {
            let d = lf.latlon_to_ned(m.position).horizontal_norm();
            if d >= cfg.ambiguity_distance_m && m.score > rival {
                rival = m.score;
                rival_d = d;
            }
        }
        if best.score < cfg.min_score {
            return Ok((Err(Rejection::Weak { score: best.score, min_score: cfg.min_score }), None));
        }
        if rival >= cfg.ambiguity_ratio * best.score {
            return Ok((
                Err(Rejection::Ambiguous { score: best.score, rival_score: rival, distance_m: rival_d }),
                None,
            ));
        }
        // The winner again at full resolution over the whole window: its peak must stand out
        // from the window's second peak (at a wrong place the best of many alike does not).
        let full =
            match ncc::match_frame(frame, width, height, mpp, heading, best.position, self.map, full_cfg) {
                Ok(f) => f,
                Err(FixError::Map(crate::map::MapError::OutsideMap { .. })) => {
                    return Ok((Err(Rejection::NoCandidate), None));
                }
                Err(e) => return Err(e),
            };
        if full.on_border || full.score < cfg.min_peak_ratio * full.second_score {
            return Ok((
                Err(Rejection::Indistinct {
                    score: full.score,
                    second_score: full.second_score,
                    min_ratio: cfg.min_peak_ratio,
                }),
                Some(full),
            ));
        }
        let mut fine = full;
        let (mut h, mut refined) = (heading, false);
        if cfg.heading_step_deg > 0.0 {
            let step = cfg.heading_step_deg.to_radians();
            let score_at = |hh: f64| {
                ncc::match_frame(frame, width, height, mpp, hh, fine.position, self.map, ncc_cfg)
                    .map(|m| m.score)
                    .unwrap_or(f64::NEG_INFINITY)
            };
            // Scores at centre − step, centre, centre + step; the centre walks (at most two
            // steps) towards a higher side before the parabola is fitted.
            let mut c = 0i32;
            let mut s = [score_at(heading - step), fine.score, score_at(heading + step)];
            for _ in 0..2 {
                if s[0] > s[1] && s[0] >= s[2] {
                    c -= 1;
                    s = [score_at(heading + (c - 1) as f64 * step), s[0], s[1]];
                } else if s[2] > s[1] && s[2] > s[0] {
                    c += 1;
                    s = [s[1], s[2], score_at(heading + (c + 1) as f64 * step)];
                } else {
                    break;
                }
            }
            let den = s[0] - 2.0 * s[1] + s[2];
            if s.iter().all(|v| v.is_finite()) && den < 0.0 {
                h = heading + (c as f64 + (0.5 * (s[0] - s[2]) / den).clamp(-1.0, 1.0)) * step;
                refined = true;
                // The position again at the refined heading: a frame turned by the compass
                // error misaligns its edges by up to W/2·sin(error) and pulls the peak.
                if let Ok(f) =
                    ncc::match_frame(frame, width, height, mpp, h, fine.position, self.map, ncc_cfg)
                    && f.score >= fine.score
                    && !f.on_border
                {
                    fine = f;
                }
            }
        }
        let covariance = cfg.covariance.covariance(full.peak_ratio());
        Ok((
            Ok(RetrievalFix {
                position: fine.position,
                covariance,
                heading: crate::geo::wrap_pi(h),
                heading_refined: refined,
                score: best.score,
                rival_score: if rival.is_finite() { rival } else { f64::NAN },
                winner: wi,
                refined: fine,
            }),
            Some(full),
        ))
    }
}

/// How [`build_index`] lays out and stores an index.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IndexOptions {
    /// Grid spacing, m (15, the USVLoc paper's).
    pub spacing_m: f64,
    /// Whiten the descriptors with this shrinkage ([`super::index::Whitening`]); None stores
    /// them raw.
    pub whitening: Option<f64>,
    /// Each node's descriptor is the mean of its own view's and those of four views this many
    /// metres north, south, east and west of it ([`DEFAULT_REFERENCE_OFFSET_M`]; 0: its own
    /// view alone). A query lies anywhere between the nodes; the mean describes the ground a
    /// node stands for rather than the one point.
    pub reference_offset_m: f64,
    /// Store each view's descriptor followed by its mirror image's
    /// ([`DescriptorNet::describe_mirrored`]; default true): the index holds 2·D and the
    /// fix describes its query discs the same way, twice the network's work for a ranking
    /// chosen on the development queries (docs/retrieval.md).
    pub mirrored: bool,
    /// Add a graph ([`super::hnsw`]) with these settings when the index holds at least
    /// `graph_min_entries` entries (default [`super::index::GRAPH_MIN_ENTRIES`]; 0: always,
    /// `usize::MAX`: never).
    pub graph: super::hnsw::GraphParams,
    pub graph_min_entries: usize,
}

/// Offset of the four extra views averaged into every reference descriptor, m. Chosen on the
/// development queries (docs/retrieval.md): 4, 6 and 8 m all beat a single view; 6 kept.
pub const DEFAULT_REFERENCE_OFFSET_M: f64 = 6.0;

impl Default for IndexOptions {
    fn default() -> Self {
        Self {
            spacing_m: 15.0,
            whitening: Some(super::index::DEFAULT_SHRINKAGE),
            reference_offset_m: DEFAULT_REFERENCE_OFFSET_M,
            mirrored: true,
            graph: super::hnsw::DEFAULT_GRAPH,
            graph_min_entries: super::index::GRAPH_MIN_ENTRIES,
        }
    }
}

impl IndexOptions {
    /// Checks the fields that no rendering can catch; the error names field and value.
    pub fn validate(&self) -> Result<(), FixError> {
        if let Some(s) = self.whitening {
            super::index::Whitening::check_shrinkage(s)?;
        }
        let o = self.reference_offset_m;
        if !(o.is_finite() && (0.0..=self.spacing_m).contains(&o)) {
            return Err(FixError::BadConfig {
                field: "reference_offset_m",
                value: o.to_string(),
                reason: "must be finite, from 0 to the grid spacing",
            });
        }
        self.graph.check().map_err(|(field, value, reason)| FixError::BadConfig { field, value, reason })
    }
}

/// Builds the index of a reference map: the grid of north-up reference views every
/// `options.spacing_m` metres where the map has data, described by `net`, whitened on their
/// own statistics unless `options.whitening` is None, written to `out`.
/// `progress(done, total)` is called as views are described.
pub fn build_index(
    net: &DescriptorNet,
    model_path: &std::path::Path,
    map: &dyn MapSource,
    options: IndexOptions,
    out: &std::path::Path,
    command: &str,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<DescriptorIndex, FixError> {
    use crate::map::ReferenceGrid;
    use crate::nn::retrieval::reference_view;
    let t0 = Instant::now();
    if net.fingerprint == 0 {
        return Err(FixError::BadConfig {
            field: "model",
            value: model_path.display().to_string(),
            reason: "an index needs a model loaded from a file (its fingerprint is recorded)",
        });
    }
    // Checked before any view is rendered (the grid checks the spacing).
    let spacing_m = options.spacing_m;
    let grid = ReferenceGrid::over(map.bounds(), spacing_m, 0.5 * net.config.view_m)?;
    options.validate()?;
    let offset = options.reference_offset_m;
    let total = grid.len();
    let (mut positions, mut vectors) = (Vec::new(), Vec::new());
    // Views to describe, and where each node's views end in that list.
    let (mut batch, mut ends) = (Vec::with_capacity(80), Vec::with_capacity(16));
    for i in 0..total {
        let p = grid.node(i);
        match reference_view(map, &net.config, p) {
            Ok(v) => {
                positions.push(p);
                batch.push(v);
                if offset > 0.0 {
                    let lf = LocalFrame::new(Geodetic::new(p.lat, p.lon, 0.0));
                    for (n, e) in [(offset, 0.0), (-offset, 0.0), (0.0, offset), (0.0, -offset)] {
                        let q = lf.to_geodetic(crate::geo::Ned::new(n, e, 0.0)).latlon();
                        // A node at the data's edge averages the views that lie on it.
                        match reference_view(map, &net.config, q) {
                            Ok(v) => batch.push(v),
                            Err(crate::nn::NnError::Map(crate::map::MapError::OutsideMap { .. })) => {}
                            Err(e) => return Err(e.into()),
                        }
                    }
                }
                ends.push(batch.len());
            }
            Err(crate::nn::NnError::Map(crate::map::MapError::OutsideMap { .. })) => {}
            Err(e) => return Err(e.into()),
        }
        if batch.len() >= 64 || (i + 1 == total && !batch.is_empty()) {
            let d = net.describe_mirrored(&batch, options.mirrored)?;
            let mut start = 0;
            for end in ends.drain(..) {
                vectors.push(mean_unit(&d[start..end]));
                start = end;
            }
            batch.clear();
            progress(i + 1, total);
        }
    }
    if vectors.is_empty() {
        return Err(FixError::BadConfig {
            field: "map",
            value: map.name(),
            reason: "no reference view of the grid lies wholly on the map's data",
        });
    }
    let whitening = options.whitening.map(|s| super::index::Whitening::fit(&vectors, s)).transpose()?;
    let manifest = super::index::IndexManifest {
        kind: super::index::INDEX_KIND.into(),
        version: super::index::VERSION,
        dim: vectors[0].len(),
        count: vectors.len(),
        model_fingerprint: format!("{:016x}", net.fingerprint),
        model: model_path.display().to_string(),
        model_config: serde_json::to_value(net.config).expect("a config serialises"),
        reference_map: map.name(),
        grid: serde_json::to_value(grid).expect("a grid serialises"),
        north_aligned: true,
        command: command.into(),
        build_seconds: t0.elapsed().as_secs_f64(),
        whitening: whitening.as_ref().map(|w| w.info),
        reference_offset_m: offset,
        mirrored: options.mirrored,
        graph: None,
    };
    DescriptorIndex::write(out, &manifest, net.fingerprint, &vectors, &positions, whitening.as_ref())?;
    if vectors.len() >= options.graph_min_entries {
        DescriptorIndex::add_graph(out, &options.graph, |_| {})?;
    }
    DescriptorIndex::open(out)
}

/// The unit mean of unit descriptors (one of them: itself).
pub fn mean_unit(ds: &[Vec<f32>]) -> Vec<f32> {
    let mut m = ds[0].clone();
    for d in &ds[1..] {
        for (a, b) in m.iter_mut().zip(d) {
            *a += b;
        }
    }
    let norm = m.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm > 0.0 {
        m.iter_mut().for_each(|x| *x /= norm);
    }
    m
}

/// How far around the prior a [`RetrievalFixSource`] searches the index: max(`min_m`,
/// `sigmas` · σ), and at least `lost_m` while lost (infinite: the whole map).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SearchRadius {
    pub sigmas: f64,
    pub min_m: f64,
    pub lost_m: f64,
}

/// Retrieval as a navigator's fix source: the index searched within [`SearchRadius`] of the
/// prior, the candidates verified against the map.
pub struct RetrievalFixSource<'s, 'a> {
    pub retrieval: &'s Retrieval<'a>,
    pub radius: SearchRadius,
}

impl super::FixSource for RetrievalFixSource<'_, '_> {
    fn fix(&self, req: &super::FixRequest) -> super::FixReport {
        use super::{FixAnswer, FixCandidate, FixRefusal, FixReport};
        let mut rep = FixReport::new("retrieval");
        let r = &self.radius;
        let floor = if req.lost { r.lost_m } else { r.min_m };
        let radius = (r.sigmas * req.prior_std_m).max(floor);
        rep.search_m = radius;
        let area = radius.is_finite().then_some((req.prior, radius));
        let o = match self.retrieval.locate_within(req.pixels, req.width, req.height, req.mpp, req.yaw, area)
        {
            Ok(o) => o,
            Err(e) => return rep.refusing(FixRefusal::from_error(&e)),
        };
        rep.candidates = o
            .candidates
            .iter()
            .map(|c| FixCandidate {
                position: c.place,
                similarity: c.hit.similarity,
                score: c.verified.as_ref().map(|m| m.score),
            })
            .collect();
        match o.result {
            Ok(fix) => {
                let c = fix.covariance;
                rep.answer = Some(FixAnswer {
                    position: fix.position,
                    cov_ne: nalgebra::Matrix2::new(c[0][0], c[0][1], c[1][0], c[1][1]),
                    score: fix.score,
                    peak_ratio: fix.refined.peak_ratio(),
                    needs_confirmation: false,
                    shares_bias: false,
                    heading: None,
                });
                rep
            }
            Err(why) => rep.refusing(FixRefusal::Refused(why.to_string())),
        }
    }
}
