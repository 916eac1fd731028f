//! The navigator (first increment of issue 8): camera frames → feature VO → the EKF, with
//! absolute fixes from cross-date map matching on a schedule and whenever the position
//! uncertainty grows past a threshold. Each fix is fused at the time of the frame it came from.

use crate::camera::Camera;
use crate::filters::{Ekf, FuseOutcome, InitialState, PositionFix};
use crate::fix::ncc::{NccConfig, match_frame};
use crate::geo::{Geodetic, LatLon, LocalFrame};
use crate::map::MapSource;
use crate::sim::Frame;
use crate::vo::feature::FeatureOdometry;
use nalgebra::Matrix2;

/// Navigator settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavConfig {
    /// Request a map fix every this many seconds (default 5).
    pub fix_every: f64,
    /// ... and whenever the position σ exceeds this, m (default 8).
    pub fix_when_std_above: f64,
    /// σ given to a map fix, m (default 2: DATA.md's cross-date p95 is 2.5 m).
    pub fix_sigma: f64,
    pub ncc: NccConfig,
    pub filter: crate::filters::Config,
}

impl Default for NavConfig {
    fn default() -> Self {
        Self {
            fix_every: 5.0,
            fix_when_std_above: 8.0,
            fix_sigma: 2.0,
            ncc: NccConfig::default(),
            // A drone turns at up to 30°/s and pulls ~5 m/s² in a turn. The filter's random-walk
            // heading and white-noise acceleration must allow that, or each frame keeps a share
            // of the turn unexplained: with the filter's defaults (0.05 rad/s/√Hz) the heading
            // lagged 5–7° after a 90° corner (tests/nav.rs), although VO measured the turn to
            // 0.07°.
            filter: crate::filters::Config {
                yaw_noise: 0.5,
                accel_noise: 3.0,
                ..crate::filters::Config::default()
            },
        }
    }
}

/// One navigator step, with the truth beside it for evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    pub t: f64,
    pub estimate: LatLon,
    pub truth: LatLon,
    /// Horizontal error, m.
    pub error: f64,
    pub position_std: f64,
    pub heading_error: f64,
    /// The odometry's fuse outcome; `None` on the first frame and when VO failed.
    pub odometry: Option<FuseOutcome>,
    /// Feature VO found no usable homography between this frame and the previous one.
    pub vo_failed: bool,
    pub fix: Option<FuseOutcome>,
}

/// A navigator flying one camera over frames, fixing against a reference map.
pub struct Navigator<'a> {
    cfg: NavConfig,
    vo: FeatureOdometry,
    reference: &'a dyn MapSource,
    origin: LocalFrame,
    ekf: Ekf,
    last: Option<Frame>,
    last_fix_t: f64,
}

impl<'a> Navigator<'a> {
    /// Starts at `start` (north/east 0 of the local frame) with heading `yaw` (rad), both
    /// uncertain by the initial state's σ.
    pub fn new(
        cfg: NavConfig,
        camera: Camera,
        reference: &'a dyn MapSource,
        start: LatLon,
        yaw: f64,
        t0: f64,
    ) -> Result<Self, crate::filters::ConfigError> {
        let origin = LocalFrame::new(Geodetic::new(start.lat, start.lon, 0.0));
        // The speed is unknown at the start: a wide velocity σ lets the first odometry set it.
        let init = InitialState {
            t: t0,
            yaw,
            std_yaw: 3f64.to_radians(),
            std_velocity: 20.0,
            ..InitialState::default()
        };
        Ok(Self {
            cfg,
            vo: FeatureOdometry::new(camera),
            reference,
            origin,
            ekf: Ekf::new(cfg.filter, init)?,
            last: None,
            last_fix_t: t0,
        })
    }

    pub fn filter(&self) -> &Ekf {
        &self.ekf
    }

    fn estimate(&self) -> LatLon {
        let s = self.ekf.state();
        self.origin.to_geodetic(crate::geo::Ned::new(s.p_n, s.p_e, 0.0)).latlon()
    }

    /// Processes one frame: odometry from the previous frame, then a fix when due.
    pub fn step(&mut self, frame: Frame) -> Step {
        let alt = frame.sensors.baro_alt;
        let mut odometry = None;
        let mut vo_failed = false;
        if let Some(prev) = &self.last {
            match self.vo.measure(&prev.image.data, prev.truth.t, &frame.image.data, frame.truth.t, alt) {
                Ok(m) => odometry = Some(self.ekf.fuse_odometry(&m)),
                Err(_) => vo_failed = true,
            }
        }
        self.ekf.predict(frame.truth.t);
        let t = frame.truth.t;
        let mut fix = None;
        if t - self.last_fix_t >= self.cfg.fix_every || self.ekf.position_std() > self.cfg.fix_when_std_above
        {
            let k = self.vo.camera.intrinsics;
            let mpp = alt / k.fx;
            let yaw = self.ekf.state().yaw;
            if let Ok(m) = match_frame(
                &frame.image.data,
                k.width,
                k.height,
                mpp,
                yaw,
                self.estimate(),
                self.reference,
                &self.cfg.ncc,
            ) {
                let ne = self.origin.latlon_to_ned(m.position);
                let cov = Matrix2::identity() * self.cfg.fix_sigma.powi(2);
                fix = Some(self.ekf.fuse_position(&PositionFix { t, north: ne.n, east: ne.e, cov }));
            }
            self.last_fix_t = t;
        }
        let estimate = self.estimate();
        let truth = frame.truth.position;
        let e = self.origin.latlon_to_ned(estimate);
        let g = self.origin.latlon_to_ned(truth);
        let step = Step {
            t,
            estimate,
            truth,
            error: (e.n - g.n).hypot(e.e - g.e),
            position_std: self.ekf.position_std(),
            heading_error: crate::geo::wrap_pi(self.ekf.state().yaw - frame.truth.yaw),
            odometry,
            vo_failed,
            fix,
        };
        self.last = Some(frame);
        step
    }
}
