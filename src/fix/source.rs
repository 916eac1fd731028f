//! The one seam between the navigator and its absolute fix sources: a [`FixRequest`] (a
//! camera frame and what the navigator knows) in, a [`FixReport`] out. The navigator names no
//! source; each source implements [`FixSource`] in its own file.

use crate::geo::LatLon;
use nalgebra::Matrix2;

/// One camera frame and what the navigator knows when it asks for a fix.
#[derive(Debug, Clone, Copy)]
pub struct FixRequest<'f> {
    /// The frame's time, s (the fix is fused at it).
    pub t: f64,
    /// Grey levels, row-major, `width × height`.
    pub pixels: &'f [u8],
    pub width: u32,
    pub height: u32,
    /// Ground sampling at the frame's centre, m/px (the height above ground over fx).
    pub mpp: f64,
    /// The navigator's heading, rad clockwise from north: the frame's up.
    pub yaw: f64,
    /// The navigator's position estimate and its largest σ, m.
    pub prior: LatLon,
    pub prior_std_m: f64,
    /// The navigator has lost track (its odometry failing, or the filter dead-reckoning): a
    /// source may search wider.
    pub lost: bool,
}

/// A retrieval candidate, for the record and the rerun view.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FixCandidate {
    pub position: LatLon,
    /// Descriptor similarity (inner product of unit vectors).
    pub similarity: f32,
    /// The verification's NCC score, when it ran.
    pub score: Option<f64>,
}

/// A source's match.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FixAnswer {
    pub position: LatLon,
    /// Its covariance (north, east), m².
    pub cov_ne: Matrix2<f64>,
    /// The match's score and best/second peak ratio (NaN where the source has none).
    pub score: f64,
    pub peak_ratio: f64,
    /// Fuse it only once the next frame's answer agrees with it, while the filter is
    /// uncertain (`[nav] confirm_above_std`): a correlation peak can be a wrong place whose
    /// score is close to the right one's, and the filter's wide gate would let it through.
    pub needs_confirmation: bool,
    /// Its error is in part an offset shared with the source's other fixes, which the filter
    /// models when `[nav.filter] fix_bias_std` > 0 (EQUATIONS.md §2c).
    pub shares_bias: bool,
    /// The frame's up direction the match found, rad clockwise from north, and its 1σ, rad
    /// (`None` where the source measures none): the navigator fuses it as a heading fix.
    pub heading: Option<(f64, f64)>,
}

/// Why a request gave nothing to fuse. Not an error: the navigator carries on without it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub enum FixRefusal {
    /// The source could not match the frame (the search window left the map, for example).
    NoMatch(String),
    /// The match's peak score is below the source's least score.
    WeakPeak,
    /// The best/second peak ratio is below the source's least ratio.
    Ambiguous,
    /// The source refused the frame (too uncertain, outside its area; weak, indistinct or
    /// ambiguous candidates).
    Refused(String),
    /// A map tile the match needed could not be read (corrupt, truncated, unreadable): the
    /// file and why.
    MapUnreadable { path: std::path::PathBuf, reason: String },
}

impl FixRefusal {
    /// The refusal for a match that failed with `e`: an unreadable map tile by name, anything
    /// else as no match.
    pub fn from_error(e: &super::FixError) -> Self {
        use crate::map::MapError;
        match e {
            super::FixError::Map(MapError::CorruptTile { path, reason, .. }) => {
                Self::MapUnreadable { path: path.clone(), reason: reason.clone() }
            }
            super::FixError::Map(MapError::Io { path, source }) => {
                Self::MapUnreadable { path: path.clone(), reason: source.to_string() }
            }
            e => Self::NoMatch(e.to_string()),
        }
    }
}

/// What a source did with one request.
#[derive(Debug, Clone, PartialEq)]
pub struct FixReport {
    /// The source's name (`"ncc"`, `"retrieval"`, `"regression"`, …).
    pub source: &'static str,
    /// The match, when there is one: also when it is refused as weak or ambiguous, for the
    /// record.
    pub answer: Option<FixAnswer>,
    /// Why it is not to be fused; `None`: fuse it.
    pub refused: Option<FixRefusal>,
    /// The fix's nominal 1σ before an answer, m (NaN when the answer brings its own).
    pub sigma_m: f64,
    /// The search window's side, px (0 where the source searches none).
    pub search_px: u32,
    /// The radius searched around the prior, m (NaN where the source searches none; infinite:
    /// the whole map).
    pub search_m: f64,
    /// The candidates the source weighed.
    pub candidates: Vec<FixCandidate>,
}

impl FixReport {
    /// A report of `source` with nothing in it yet.
    pub fn new(source: &'static str) -> Self {
        Self {
            source,
            answer: None,
            refused: None,
            sigma_m: f64::NAN,
            search_px: 0,
            search_m: f64::NAN,
            candidates: Vec::new(),
        }
    }
    /// As it is, refused for `why`.
    pub fn refusing(mut self, why: FixRefusal) -> Self {
        self.refused = Some(why);
        self
    }
}

/// An absolute fix source the navigator asks.
pub trait FixSource {
    /// Locates `req`'s frame.
    fn fix(&self, req: &FixRequest) -> FixReport;
}

impl<T: FixSource + ?Sized> FixSource for &T {
    fn fix(&self, req: &FixRequest) -> FixReport {
        (**self).fix(req)
    }
}

impl<T: FixSource + ?Sized> FixSource for Box<T> {
    fn fix(&self, req: &FixRequest) -> FixReport {
        (**self).fix(req)
    }
}

/// `first`, and for a frame it gives nothing to fuse, `then` (its report keeps what `first`
/// searched: the radius and the candidates).
pub struct Fallback<A, B> {
    pub first: A,
    pub then: B,
}

impl<A: FixSource, B: FixSource> FixSource for Fallback<A, B> {
    fn fix(&self, req: &FixRequest) -> FixReport {
        let a = self.first.fix(req);
        if a.refused.is_none() && a.answer.is_some() {
            return a;
        }
        let mut b = self.then.fix(req);
        b.candidates = a.candidates;
        b.search_m = a.search_m;
        b
    }
}
