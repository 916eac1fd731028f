//! The filter: [`Ekf`].

use crate::config::{Config, ConfigError};
use crate::fuse::{self, Update};
use crate::history::{History, Record};
use crate::math::sqrt;
use crate::measurement::*;
use crate::outcome::*;
use crate::predict::{clone_pose, propagate};
use crate::reset::{RejectedFix, RejectedFixes};
use crate::state::*;
use nalgebra::{Matrix2, Vector2};

/// Initial state and its standard deviations.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct InitialState {
    pub t: f64,
    pub p_n: f64,
    pub p_e: f64,
    pub v_n: f64,
    pub v_e: f64,
    /// rad
    pub yaw: f64,
    pub vo_scale: f64,
    /// σ of position (m), velocity (m/s), heading (rad), VO scale.
    pub std_position: f64,
    pub std_velocity: f64,
    pub std_yaw: f64,
    pub std_scale: f64,
}

impl Default for InitialState {
    fn default() -> Self {
        Self {
            t: 0.0,
            p_n: 0.0,
            p_e: 0.0,
            v_n: 0.0,
            v_e: 0.0,
            yaw: 0.0,
            vo_scale: 1.0,
            std_position: 10.0,
            std_velocity: 1.0,
            std_yaw: 0.1,
            std_scale: 0.05,
        }
    }
}

/// The navigation EKF: constant-velocity model, stochastic cloning for odometry, gated updates,
/// a replay buffer of `H` records for delayed and out-of-order measurements, and a rebase to
/// agreeing fixes when it is lost. Allocation-free: everything lives in this struct.
#[derive(Debug, Clone)]
pub struct Ekf<const H: usize = 64> {
    cfg: Config,
    live: Snapshot,
    /// The state after the newest record that left the history (or the initial state).
    base: Snapshot,
    history: History<H>,
    stats: [SourceStats; SOURCES],
}

impl<const H: usize> Ekf<H> {
    /// A filter with a checked configuration and initial state.
    pub fn new(cfg: Config, init: InitialState) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let vals = [
            ("init.t", init.t),
            ("init.p_n", init.p_n),
            ("init.p_e", init.p_e),
            ("init.v_n", init.v_n),
            ("init.v_e", init.v_e),
            ("init.yaw", init.yaw),
            ("init.vo_scale", init.vo_scale),
        ];
        for (field, value) in vals {
            if !value.is_finite() {
                return Err(ConfigError { field, value, reason: "must be finite" });
            }
        }
        let stds = [
            ("init.std_position", init.std_position),
            ("init.std_velocity", init.std_velocity),
            ("init.std_yaw", init.std_yaw),
            ("init.std_scale", init.std_scale),
        ];
        for (field, value) in stds {
            if !(value.is_finite() && value > 0.0) {
                return Err(ConfigError { field, value, reason: "must be finite and > 0" });
            }
        }
        if init.vo_scale <= 0.0 {
            return Err(ConfigError { field: "init.vo_scale", value: init.vo_scale, reason: "must be > 0" });
        }
        let mut x = StateVector::zeros();
        x[P_N] = init.p_n;
        x[P_E] = init.p_e;
        x[YAW] = crate::math::wrap_pi(init.yaw);
        if cfg.body_frame_velocity {
            // Into the body frame: forward = (cos ψ, sin ψ)·v, right = (−sin ψ, cos ψ)·v.
            let (sn, cs) = crate::math::sin_cos(x[YAW]);
            x[V_N] = cs * init.v_n + sn * init.v_e;
            x[V_E] = -sn * init.v_n + cs * init.v_e;
        } else {
            x[V_N] = init.v_n;
            x[V_E] = init.v_e;
        }
        x[SCALE] = init.vo_scale;
        let mut p = Covariance::zeros();
        let d = [
            init.std_position,
            init.std_position,
            init.std_velocity,
            init.std_velocity,
            init.std_yaw,
            init.std_scale,
        ];
        for (i, s) in d.iter().enumerate() {
            p[(i, i)] = s * s;
        }
        // The shared fix offset starts at zero with its steady-state variance (§2c).
        p[(B_N, B_N)] = cfg.fix_bias_std * cfg.fix_bias_std;
        p[(B_E, B_E)] = cfg.fix_bias_std * cfg.fix_bias_std;
        let mut live = Snapshot {
            t: init.t,
            x,
            p,
            clone_t: f64::NAN,
            last_fix_t: f64::NAN,
            last_aid_t: f64::NAN,
            reset_counter: 0,
            rejected: RejectedFixes::default(),
        };
        clone_pose(&mut live);
        live.clone_t = f64::NAN; // a clone exists in the vector but not yet for an interval
        fuse::condition(&mut live.p, &cfg);
        // The history's unused slots need some record; it is never read.
        let filler =
            Record { input: Input::Heading(HeadingFix { t: init.t, heading: 0.0, var: 1.0 }), after: live };
        Ok(Self {
            cfg,
            live,
            base: live,
            history: History::new(filler),
            stats: [SourceStats::new(); SOURCES],
        })
    }

    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// Time of validity of the estimate, s.
    pub fn time(&self) -> f64 {
        self.live.t
    }

    /// The estimate in named fields.
    pub fn state(&self) -> NavState {
        self.live.nav(self.cfg.body_frame_velocity)
    }

    /// The full state vector, clone included (indices in [`crate::state`]).
    pub fn state_vector(&self) -> &StateVector {
        &self.live.x
    }

    pub fn covariance(&self) -> &Covariance {
        &self.live.p
    }

    /// Horizontal position covariance (north, east), m².
    pub fn position_covariance(&self) -> Matrix2<f64> {
        self.live.p.fixed_view::<2, 2>(P_N, P_N).into_owned()
    }

    /// Horizontal velocity covariance, north/east, (m/s)²: with a body-frame velocity state
    /// ([`Config::body_frame_velocity`]) its block turned to north/east at the estimated
    /// heading, as [`Ekf::state`] turns the velocity (the heading's own uncertainty not
    /// included).
    pub fn velocity_covariance_ne(&self) -> Matrix2<f64> {
        let v = self.live.p.fixed_view::<2, 2>(V_N, V_N).into_owned();
        if !self.cfg.body_frame_velocity {
            return v;
        }
        let (sn, cs) = crate::math::sin_cos(self.live.x[YAW]);
        let r = Matrix2::new(cs, -sn, sn, cs);
        r * v * r.transpose()
    }

    /// The offset shared by the fixes marked [`PositionFix::shares_bias`] (north, east, m) and
    /// its covariance; zero when [`Config::fix_bias_std`] is 0.
    pub fn fix_bias(&self) -> (Vector2<f64>, Matrix2<f64>) {
        let x = &self.live.x;
        (Vector2::new(x[B_N], x[B_E]), self.live.p.fixed_view::<2, 2>(B_N, B_N).into_owned())
    }

    /// Largest horizontal position standard deviation, m (square root of the larger eigenvalue).
    pub fn position_std(&self) -> f64 {
        max_std(&self.position_covariance())
    }

    pub fn reset_counter(&self) -> u32 {
        self.live.reset_counter
    }

    pub fn stats(&self, source: Source) -> &SourceStats {
        &self.stats[source as usize]
    }

    /// Records held for replay.
    pub fn history_len(&self) -> usize {
        self.history.len()
    }

    pub fn health(&self) -> Health {
        if self.live.last_fix_t.is_nan() {
            return Health::Aligning;
        }
        if self.position_std() > self.cfg.degraded_position_std
            || self.live.rejected.len() >= self.cfg.reset_min_fixes as usize
        {
            return Health::Degraded;
        }
        if self.live.t - self.live.last_fix_t > self.cfg.dead_reckoning_after {
            return Health::DeadReckoning;
        }
        Health::Healthy
    }

    /// Time update to `t` (eqs. 2–5). The filter never runs backwards.
    pub fn predict(&mut self, t: f64) -> PredictOutcome {
        if !t.is_finite() {
            return PredictOutcome::NotFinite;
        }
        if t < self.live.t {
            return PredictOutcome::InPast { by: self.live.t - t };
        }
        let dt = t - self.live.t;
        let mut s = self.live;
        propagate(&mut s, t, &self.cfg);
        if !fuse::condition(&mut s.p, &self.cfg) || !s.x.iter().all(|v| v.is_finite()) {
            return PredictOutcome::Overflow { dt };
        }
        self.live = s;
        PredictOutcome::Propagated { dt }
    }

    pub fn fuse_odometry(&mut self, m: &Odometry) -> FuseOutcome {
        self.fuse(Input::Odometry(*m))
    }

    pub fn fuse_position(&mut self, m: &PositionFix) -> FuseOutcome {
        self.fuse(Input::Position(*m))
    }

    /// A position fix given as latitude/longitude (radians) through a local projection.
    pub fn fuse_position_lat_lon(
        &mut self,
        t: f64,
        lat: f64,
        lon: f64,
        cov: Matrix2<f64>,
        proj: &impl LocalProjection,
    ) -> FuseOutcome {
        if !(lat.is_finite() && lon.is_finite()) {
            self.stats[Source::Position as usize].record(&FuseOutcome::NotFinite, None, t);
            return FuseOutcome::NotFinite;
        }
        self.fuse(Input::Position(PositionFix::from_lat_lon(t, lat, lon, cov, proj)))
    }

    pub fn fuse_heading(&mut self, m: &HeadingFix) -> FuseOutcome {
        self.fuse(Input::Heading(*m))
    }

    pub fn fuse_velocity(&mut self, m: &VelocityFix) -> FuseOutcome {
        self.fuse(Input::Velocity(*m))
    }

    /// Explicit reset of the horizontal position and its covariance at time `t` (or at the
    /// filter's time, if `t` is older). Increments the reset counter. The history is cleared:
    /// nothing older than a reset is replayed across it.
    pub fn reset_to(&mut self, t: f64, north: f64, east: f64, cov: Matrix2<f64>) -> FuseOutcome {
        let probe =
            Input::Position(PositionFix { t, north, east, cov, shares_bias: false, bias_loading: 1.0 });
        if !probe.is_valid() {
            return FuseOutcome::NotFinite;
        }
        let mut s = self.live;
        if t > s.t {
            propagate(&mut s, t, &self.cfg);
        }
        let counter = reset_position(&mut s, Vector2::new(north, east), cov, false, &self.cfg);
        if !fuse::condition(&mut s.p, &self.cfg) {
            return FuseOutcome::NotPositiveDefinite;
        }
        self.live = s;
        self.base = s;
        while self.history.pop_front().is_some() {}
        FuseOutcome::Reset { counter }
    }

    fn fuse(&mut self, input: Input) -> FuseOutcome {
        let source = input.source();
        let t = input.t();
        if !input.is_valid() {
            let o = FuseOutcome::NotFinite;
            self.stats[source as usize].record(&o, None, if t.is_finite() { t } else { f64::NAN });
            return o;
        }
        let now = self.live.t;
        let restore_key = match input {
            Input::Odometry(o) => o.t0,
            _ => t,
        };
        if now - t > self.cfg.delay_horizon || restore_key < self.base.t {
            let o = FuseOutcome::TooOld { age: now - restore_key.min(t) };
            self.stats[source as usize].record(&o, None, t);
            return o;
        }
        let direct = match input {
            Input::Odometry(o) => o.t1 >= now && (o.t0 == self.live.clone_t || o.t0 >= now),
            _ => t >= now,
        };
        let (outcome, nis) =
            if direct { self.fuse_direct(input) } else { self.fuse_replay(input, restore_key) };
        self.stats[source as usize].record(&outcome, nis, t);
        outcome
    }

    fn make_room(&mut self) {
        if self.history.is_full()
            && let Some(r) = self.history.pop_front()
        {
            self.base = r.after;
        }
    }

    /// In time order: apply to a copy of the live state and keep it when the state changed.
    fn fuse_direct(&mut self, input: Input) -> (FuseOutcome, Option<f64>) {
        // `s` is a copy already, so the raw form (no rollback copy of its own) is enough.
        let mut s = self.live;
        let (o, nis) = apply_raw(&mut s, &input, &self.cfg);
        if o.changed_state() {
            self.make_room();
            self.live = s;
            self.history.insert(self.history.len(), Record { input, after: s });
        } else if let FuseOutcome::Rejected { .. } = o {
            // The navigation state stays as it was; only the reset bookkeeping remembers the
            // rejected fix (eq. 18).
            self.live.rejected = s.rejected;
        }
        (o, nis)
    }

    /// Delayed or out of order (eq. 19): restore the newest state at or before the
    /// measurement, apply it in time order among the recorded inputs, replay the newer ones and
    /// propagate back to the filter's time. Nothing changes unless the new measurement is
    /// accepted.
    fn fuse_replay(&mut self, input: Input, restore_key: f64) -> (FuseOutcome, Option<f64>) {
        self.make_room();
        if restore_key < self.base.t {
            return (FuseOutcome::TooOld { age: self.live.t - restore_key }, None);
        }
        let k = self.history.last_at_or_before(restore_key);
        let mut s = match k {
            Some(i) => self.history.get(i).after,
            None => self.base,
        };
        let from = k.map_or(0, |i| i + 1);
        let ins = self.history.insertion_point(from, input.t());
        if let Input::Odometry(o) = input {
            // Restored to at or before t0: start the interval's clone there.
            if s.clone_t != o.t0 {
                propagate(&mut s, o.t0, &self.cfg);
                clone_pose(&mut s);
            }
        }
        for i in from..ins {
            let rec = self.history.get(i).input;
            apply(&mut s, &rec, &self.cfg);
        }
        if let Input::Position(_) = input {
            // Rejected fixes change no state and so are not in the history: the live memory
            // holds every one since the last accepted fix (eq. 18), delayed ones included.
            s.rejected = self.live.rejected;
        }
        let (o, nis) = apply(&mut s, &input, &self.cfg);
        if !o.changed_state() {
            if let FuseOutcome::Rejected { .. } = o {
                self.live.rejected = s.rejected;
            }
            return (o, nis);
        }
        self.history.insert(ins, Record { input, after: s });
        for i in ins + 1..self.history.len() {
            let rec = self.history.get(i).input;
            apply(&mut s, &rec, &self.cfg);
            self.history.get_mut(i).after = s;
        }
        if s.t < self.live.t {
            propagate(&mut s, self.live.t, &self.cfg);
            if !fuse::condition(&mut s.p, &self.cfg) {
                return (FuseOutcome::NotPositiveDefinite, nis);
            }
        }
        self.live = s;
        (o, nis)
    }
}

fn max_std(c: &Matrix2<f64>) -> f64 {
    let (a, b, d) = (c[(0, 0)], c[(0, 1)], c[(1, 1)]);
    let tr = 0.5 * (a + d);
    let disc = sqrt((0.25 * (a - d) * (a - d) + b * b).max(0.0));
    sqrt((tr + disc).max(0.0))
}

/// Applies one input to a snapshot (the snapshot is changed only when the outcome says so, or
/// for a rejected fix's bookkeeping). Returns the outcome and the NIS when it was gated.
fn apply(s: &mut Snapshot, input: &Input, cfg: &Config) -> (FuseOutcome, Option<f64>) {
    let before = *s;
    let r = apply_raw(s, input, cfg);
    if !r.0.changed_state() {
        let rejected = s.rejected;
        *s = before;
        if let FuseOutcome::Rejected { .. } = r.0 {
            s.rejected = rejected;
        }
    }
    r
}

/// [`apply`] without the rollback: when the outcome does not change the state, `s` is left
/// unspecified except for `s.rejected`, the rejected-fix memory (eq. 18). For callers that work
/// on a copy anyway.
fn apply_raw(s: &mut Snapshot, input: &Input, cfg: &Config) -> (FuseOutcome, Option<f64>) {
    let result = match input {
        Input::Odometry(o) => {
            if s.clone_t != o.t0 {
                if s.t <= o.t0 {
                    propagate(s, o.t0, cfg);
                }
                // Else the interval started before the state's time without a clone there
                // (only when inputs overlap); the clone is taken now (EQUATIONS.md §7, note).
                clone_pose(s);
                s.clone_t = o.t0;
            }
            propagate(s, o.t1, cfg);
            let lin = fuse::odometry::linearize(s, o);
            let u = fuse::update(s, &lin, cfg.odometry_gate, cfg);
            if let Update::Applied { .. } = u {
                clone_pose(s);
                s.last_aid_t = o.t1;
            }
            u
        }
        Input::Position(m) => {
            propagate(s, m.t, cfg);
            let lin = fuse::position::linearize(s, m, cfg);
            let u = fuse::update(s, &lin, cfg.position_gate, cfg);
            match u {
                Update::Applied { .. } => {
                    s.rejected.clear();
                    s.last_fix_t = m.t;
                    s.last_aid_t = m.t;
                }
                Update::Gated { test_ratio, nis } => {
                    s.rejected.push(RejectedFix { t: m.t, nu: lin.nu, r: m.cov });
                    // Never confirmed by a fix counts as unconfirmed for ever.
                    let since = if s.last_fix_t.is_nan() { f64::INFINITY } else { m.t - s.last_fix_t };
                    let lost = since >= cfg.reset_after
                        || max_std(&s.p.fixed_view::<2, 2>(P_N, P_N).into_owned()) > cfg.lost_position_std;
                    let agree =
                        s.rejected.agreeing_tail(cfg.reset_min_fixes as usize, cfg.position_gate).is_some();
                    if lost && agree {
                        let biased = fuse::position::biased(m, cfg);
                        let counter = reset_position(s, Vector2::new(m.north, m.east), m.cov, biased, cfg);
                        if fuse::condition(&mut s.p, cfg) {
                            s.last_aid_t = m.t;
                            return (FuseOutcome::Reset { counter }, Some(nis));
                        }
                        return (FuseOutcome::NotPositiveDefinite, Some(nis));
                    }
                    return (FuseOutcome::Rejected { test_ratio }, Some(nis));
                }
                Update::NotPositiveDefinite => {}
            }
            u
        }
        Input::Heading(m) => {
            propagate(s, m.t, cfg);
            let lin = fuse::heading::linearize(s, m);
            let u = fuse::update(s, &lin, cfg.heading_gate, cfg);
            if let Update::Applied { .. } = u {
                s.last_aid_t = m.t;
            }
            u
        }
        Input::Velocity(m) => {
            propagate(s, m.t, cfg);
            let lin = fuse::velocity::linearize(s, m, cfg.body_frame_velocity);
            let u = fuse::update(s, &lin, cfg.velocity_gate, cfg);
            if let Update::Applied { .. } = u {
                s.last_aid_t = m.t;
            }
            u
        }
    };
    match result {
        Update::Applied { nis, test_ratio } => (FuseOutcome::Accepted { test_ratio, nis }, Some(nis)),
        Update::Gated { nis, test_ratio } => (FuseOutcome::Rejected { test_ratio }, Some(nis)),
        Update::NotPositiveDefinite => (FuseOutcome::NotPositiveDefinite, None),
    }
}

/// Rebase (eq. 18b): position to `z` with covariance `r`; the clone moves by the same shift so
/// that the odometry interval in progress keeps its relative displacement. Cross-covariances of
/// position and clone with the other states are dropped. A fix that carries the shared offset
/// (`biased`) rebases to z − b̂ with covariance r + P_bb and cross-covariance −P_bb with the
/// offset (eq. 18c). Returns the new reset counter.
fn reset_position(s: &mut Snapshot, z: Vector2<f64>, r: Matrix2<f64>, biased: bool, cfg: &Config) -> u32 {
    let (z, r, pb) = if biased {
        let pb = s.p.fixed_view::<2, 2>(B_N, B_N).into_owned();
        (z - Vector2::new(s.x[B_N], s.x[B_E]), r + pb, Some(pb))
    } else {
        (z, r, None)
    };
    let dn = z.x - s.x[P_N];
    let de = z.y - s.x[P_E];
    s.x[P_N] = z.x;
    s.x[P_E] = z.y;
    s.x[C_N] += dn;
    s.x[C_E] += de;
    for &i in &[P_N, P_E, C_N, C_E] {
        for j in 0..N {
            s.p[(i, j)] = 0.0;
            s.p[(j, i)] = 0.0;
        }
    }
    let idx = [P_N, P_E];
    let cdx = [C_N, C_E];
    for a in 0..2 {
        for b in 0..2 {
            s.p[(idx[a], idx[b])] = r[(a, b)];
            s.p[(cdx[a], cdx[b])] = r[(a, b)];
            s.p[(idx[a], cdx[b])] = r[(a, b)];
            s.p[(cdx[a], idx[b])] = r[(a, b)];
        }
        // The relative displacement since the clone is kept, not re-measured: give it the
        // variance floor so that P stays positive definite.
        s.p[(cdx[a], cdx[a])] += cfg.variance_floor[cdx[a]].max(cfg.variance_floor[idx[a]]);
    }
    if let Some(pb) = pb {
        let bdx = [B_N, B_E];
        for a in 0..2 {
            for b in 0..2 {
                for i in [idx[a], cdx[a]] {
                    s.p[(i, bdx[b])] = -pb[(a, b)];
                    s.p[(bdx[b], i)] = -pb[(b, a)];
                }
            }
        }
    }
    s.rejected.clear();
    s.last_fix_t = s.t;
    s.reset_counter += 1;
    s.reset_counter
}
