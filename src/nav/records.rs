use super::*;

/// What a navigator flies on besides its defaults.
#[derive(Default)]
pub struct Plugins<'a> {
    /// Frame-to-frame odometry (default: ORB features).
    pub vo: Option<Box<dyn crate::vo::OdometrySource + 'a>>,
    /// The absolute fix source (default: the map matcher over the reference map, set from the
    /// config: [`NavConfig::ncc_fix`]).
    pub fixes: Option<Box<dyn crate::fix::FixSource + 'a>>,
}

/// A GNSS reading compared with the estimate of its frame (never fused).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct GnssCheck {
    pub reading: LatLon,
    /// How long before the frame the reading was taken, s.
    pub age_s: f64,
    /// The reading less the estimate, north and east, m, and its length.
    pub offset_ne: (f64, f64),
    pub distance_m: f64,
    /// The reading's σ each axis, m: the receiver's own where it states one, else
    /// `gnss_sigma_m`.
    pub sigma_m: f64,
    /// The offset's squared Mahalanobis distance under the estimate's position covariance plus
    /// the reading's (`sigma_m`, and the speed times its age, each axis).
    pub d2: f64,
    /// `d2` within `gnss_gate`.
    pub agrees: bool,
}

/// Why a requested fix was not fused.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub enum FixSkip {
    /// The matcher gave no answer (the search window left the map, for example).
    NoMatch(String),
    /// Peak score below `min_fix_score`.
    WeakPeak,
    /// Best/second peak ratio below `min_peak_ratio`.
    Ambiguous,
    /// Held until the next frame's match confirms it.
    Pending,
    /// The next frame's match disagreed with the held one.
    Disagreed,
    /// The fix source refused the frame (too uncertain, outside its area; weak, indistinct or
    /// ambiguous candidates).
    Refused(String),
    /// A map tile the match needed could not be read: the file and why.
    MapUnreadable { path: std::path::PathBuf, reason: String },
}

impl From<crate::fix::FixRefusal> for FixSkip {
    fn from(r: crate::fix::FixRefusal) -> Self {
        use crate::fix::FixRefusal as R;
        match r {
            R::NoMatch(e) => Self::NoMatch(e),
            R::WeakPeak => Self::WeakPeak,
            R::Ambiguous => Self::Ambiguous,
            R::Refused(why) => Self::Refused(why),
            R::MapUnreadable { path, reason } => Self::MapUnreadable { path, reason },
        }
    }
}

/// One requested fix and what became of it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FixRecord {
    /// The time of the frame the fix came from (and at which it is fused).
    pub t: f64,
    /// The fix source's name ([`crate::fix::FixReport::source`]).
    pub source: &'static str,
    /// The match's position (when the matcher answered).
    pub position: Option<LatLon>,
    pub score: f64,
    pub peak_ratio: f64,
    /// Search window side, px (0 for a source that searches none).
    pub search_px: u32,
    /// Retrieval: the radius searched around the estimate, m (infinite: the whole map).
    pub search_m: f64,
    /// Retrieval: the candidates and their verification.
    pub candidates: Vec<FixCandidate>,
    /// Seconds from the request to the answer reaching the filter (see [`FixLatency`]).
    pub latency_s: f64,
    /// When the answer reached the filter (the step's time; `None` when nothing was fused).
    pub delivered_t: Option<f64>,
    /// The fix's 1σ (major semi-axis), m: `fix_sigma` for a map match, the answer's own for
    /// the other sources.
    pub sigma_m: f64,
    /// The fix's own covariance (north, east), m², once the matcher answered: `fix_sigma`² I
    /// for a map match, the source's for a regression or retrieval fix.
    pub cov_ne: Option<[[f64; 2]; 2]>,
    /// The filter's outcome, when it was fused.
    pub outcome: Option<FuseOutcome>,
    pub skipped: Option<FixSkip>,
    /// The heading the match found and its 1σ, rad (where the source measures one), and the
    /// filter's outcome for it (fused just after the position, when that was taken).
    pub heading: Option<(f64, f64)>,
    pub heading_outcome: Option<FuseOutcome>,
}

impl FixRecord {
    /// A fix requested at `t`, before the matcher has answered.
    pub(super) fn requested(t: f64, source: &'static str, search_px: u32, sigma_m: f64) -> Self {
        Self {
            t,
            source,
            position: None,
            score: f64::NAN,
            peak_ratio: f64::NAN,
            search_px,
            search_m: f64::NAN,
            candidates: Vec::new(),
            latency_s: 0.0,
            delivered_t: None,
            sigma_m,
            cov_ne: None,
            outcome: None,
            skipped: None,
            heading: None,
            heading_outcome: None,
        }
    }
}

/// Time spent in each stage for one step, s.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct StageTimes {
    pub vo: f64,
    pub filter: f64,
    pub fix: f64,
}

/// What the navigator made of one camera frame: the estimate at the frame's time, its
/// covariance and health, the baselines beside it, and what happened to each measurement.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Estimate {
    /// The frame's time, s (the estimate's time of validity).
    pub t: f64,
    pub estimate: LatLon,
    /// The estimate in the local frame of the start, m.
    pub estimate_ne: (f64, f64),
    /// Largest horizontal position σ, m.
    pub position_std: f64,
    /// Position covariance (north, east), m².
    pub position_cov: [[f64; 2]; 2],
    /// Velocity (north, east), m/s, and its covariance, (m/s)².
    pub velocity_ne: (f64, f64),
    pub velocity_cov: [[f64; 2]; 2],
    /// Heading, rad clockwise from north, and its σ.
    pub yaw: f64,
    pub yaw_std: f64,
    /// The filter's whole state covariance, row-major, N × N in the order of
    /// `pilotage_filters::state::NAMES` (position, velocity, heading, VO scale, the clone, the
    /// fixes' shared offset): the blocks above are parts of it.
    pub covariance: Vec<f64>,
    /// The filter's whole state vector in the same order (the VO scale factor and the fixes'
    /// shared offset among it; the velocity entries are in the filter's own frame).
    pub state: Vec<f64>,
    /// The odometry's fuse outcome; `None` on the first frame and when VO failed.
    pub odometry: Option<FuseOutcome>,
    /// The odometry found no usable motion between this frame and its reference (the previous
    /// frame, or while a gap is bridged the last frame VO answered for).
    pub vo_failed: bool,
    /// VO-only dead reckoning (baseline), local frame.
    pub vo_only_ne: (f64, f64),
    pub vo_only_yaw: f64,
    /// VO + compass dead reckoning (baseline), local frame.
    pub vo_compass_ne: (f64, f64),
    pub vo_compass_yaw: f64,
    /// Fixes-only baseline: the last usable fix, held; `None` before the first.
    pub fix_only_ne: Option<(f64, f64)>,
    /// The fix requested at this frame, if any, as it stood when requested (its filter
    /// outcome is set here only when it was fused in the same step).
    pub fix: Option<FixRecord>,
    /// Fix records whose answer reached the filter in this step (outcomes set).
    pub delivered: Vec<FixRecord>,
    /// The odometry's inlier correspondences (previous frame x, y → this frame x, y, px), when
    /// the source reports them; a flight keeps them only until the step is observed.
    pub vo_matches: Vec<[f32; 4]>,
    pub health: Health,
    /// How many times the filter has reset its state (a jump in the estimate).
    pub resets: u32,
    /// The factor the odometry's covariance is fused with, after the accepted fixes' NIS
    /// (`[nav] vo_noise_adapt_fixes`; 1: as VO states it).
    pub vo_noise_factor: f64,
    pub lost: bool,
    /// The frame's GNSS reading against this estimate, when it came with one.
    pub gnss: Option<GnssCheck>,
    pub times: StageTimes,
}
