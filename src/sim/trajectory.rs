//! Smooth trajectories along a route, sampled at the camera rate: pure-pursuit steering towards
//! a point `lookahead` metres ahead on the path, turn rate limited, heading along track, with an
//! optional wind crab angle and attitude oscillation.

use super::route::{Route, RouteError};
use crate::geo::{Geodetic, LatLon, LocalFrame, Ned, wrap_pi};

/// Trajectory settings (degrees at this edge, as config files write them).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrajectoryConfig {
    /// Samples per second (the camera rate), default 10.
    pub rate_hz: f64,
    /// Largest turn rate, °/s (default 30).
    pub max_turn_rate_deg_s: f64,
    /// Pure-pursuit look-ahead distance along the path, m (default 25).
    pub lookahead_m: f64,
    /// Wind crab: yaw minus course, ° (default 0).
    pub crab_deg: f64,
    /// Roll and pitch oscillation amplitude, ° (default 0).
    pub oscillation_deg: f64,
    /// Oscillation frequency, Hz (default 0.3).
    pub oscillation_hz: f64,
}

impl Default for TrajectoryConfig {
    fn default() -> Self {
        Self {
            rate_hz: 10.0,
            max_turn_rate_deg_s: 30.0,
            lookahead_m: 25.0,
            crab_deg: 0.0,
            oscillation_deg: 0.0,
            oscillation_hz: 0.3,
        }
    }
}

/// One sample of the true trajectory.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Sample {
    /// s
    pub t: f64,
    pub position: LatLon,
    /// Height above the ground, m.
    pub alt_agl: f64,
    /// Attitude, rad (ZYX).
    pub roll: f64,
    pub pitch: f64,
    pub yaw: f64,
    /// Direction of motion, rad clockwise from north.
    pub course: f64,
    /// m/s
    pub speed: f64,
    /// Position in the local frame of the first waypoint, m.
    pub ned: Ned,
}

fn check(field: &'static str, value: f64, ok: bool) -> Result<(), RouteError> {
    if ok { Ok(()) } else { Err(RouteError::Setting { field, value, reason: "out of range" }) }
}

/// Flies a route. The local frame of the samples has its origin at the first waypoint.
pub fn fly(route: &Route, cfg: &TrajectoryConfig) -> Result<Vec<Sample>, RouteError> {
    check("rate_hz", cfg.rate_hz, cfg.rate_hz.is_finite() && cfg.rate_hz > 0.0 && cfg.rate_hz <= 1000.0)?;
    check(
        "max_turn_rate_deg_s",
        cfg.max_turn_rate_deg_s,
        cfg.max_turn_rate_deg_s.is_finite() && cfg.max_turn_rate_deg_s > 0.0,
    )?;
    check("lookahead_m", cfg.lookahead_m, cfg.lookahead_m.is_finite() && cfg.lookahead_m > 0.0)?;
    check("crab_deg", cfg.crab_deg, cfg.crab_deg.is_finite() && cfg.crab_deg.abs() < 90.0)?;
    check(
        "oscillation_deg",
        cfg.oscillation_deg,
        cfg.oscillation_deg.is_finite() && cfg.oscillation_deg.abs() < 45.0,
    )?;
    check("oscillation_hz", cfg.oscillation_hz, cfg.oscillation_hz.is_finite() && cfg.oscillation_hz >= 0.0)?;
    route.validate(std::path::Path::new("<route>"))?;
    let w0 = route.waypoints[0].latlon();
    let lf = LocalFrame::new(Geodetic::new(w0.lat, w0.lon, 0.0));
    let pts: Vec<(f64, f64)> = route
        .waypoints
        .iter()
        .map(|w| {
            let p = lf.latlon_to_ned(w.latlon());
            (p.n, p.e)
        })
        .collect();
    // Cumulative distance along the polyline.
    let mut cum = vec![0.0];
    for k in 1..pts.len() {
        let d = (pts[k].0 - pts[k - 1].0).hypot(pts[k].1 - pts[k - 1].1);
        cum.push(cum[k - 1] + d);
    }
    let total = *cum.last().unwrap();
    let at_s = |s: f64| -> (f64, f64, usize, f64) {
        let s = s.clamp(0.0, total);
        let k = cum.partition_point(|&c| c <= s).clamp(1, pts.len() - 1);
        let len = (cum[k] - cum[k - 1]).max(1e-9);
        let f = ((s - cum[k - 1]) / len).clamp(0.0, 1.0);
        (pts[k - 1].0 + f * (pts[k].0 - pts[k - 1].0), pts[k - 1].1 + f * (pts[k].1 - pts[k - 1].1), k - 1, f)
    };
    let dt = 1.0 / cfg.rate_hz;
    let max_turn = cfg.max_turn_rate_deg_s.to_radians() * dt;
    let (mut n, mut e) = pts[0];
    let mut course = (pts[1].1 - pts[0].1).atan2(pts[1].0 - pts[0].0);
    let mut s_proj = 0.0f64;
    let mut out = Vec::new();
    let min_speed = route.waypoints.iter().map(|w| w.speed_mps).fold(f64::INFINITY, f64::min);
    let max_steps = ((3.0 * total / min_speed + 600.0) * cfg.rate_hz) as usize;
    for step in 0..max_steps {
        let t = step as f64 * dt;
        // Progress along the path: the nearest point to the vehicle within 2 look-aheads of the
        // last one (never backwards), found by sampling.
        let mut best = (f64::INFINITY, s_proj);
        let mut s = s_proj;
        while s <= (s_proj + 2.0 * cfg.lookahead_m).min(total) {
            let (pn, pe, _, _) = at_s(s);
            let d = (pn - n).hypot(pe - e);
            if d < best.0 {
                best = (d, s);
            }
            s += 0.5;
        }
        s_proj = best.1;
        let (_, _, leg, f) = at_s(s_proj);
        let (w_a, w_b) = (&route.waypoints[leg], &route.waypoints[(leg + 1).min(route.waypoints.len() - 1)]);
        let speed = w_a.speed_mps;
        let alt = w_a.alt_m + f * (w_b.alt_m - w_a.alt_m);
        let phase = std::f64::consts::TAU * cfg.oscillation_hz * t;
        let osc = cfg.oscillation_deg.to_radians();
        let position = lf.to_geodetic(Ned::new(n, e, 0.0)).latlon();
        out.push(Sample {
            t,
            position,
            alt_agl: alt,
            roll: osc * phase.sin(),
            pitch: 0.5 * osc * (0.7 * phase + 1.0).sin(),
            yaw: wrap_pi(course + cfg.crab_deg.to_radians()),
            course,
            speed,
            ned: Ned::new(n, e, -alt),
        });
        let (ln, le) = (pts[pts.len() - 1].0 - n, pts[pts.len() - 1].1 - e);
        if total - s_proj < speed * dt && ln.hypot(le) < 2.0 * speed * dt + 1.0 {
            break;
        }
        // Steer towards the carrot, turn rate limited, then move.
        let (cn, ce, _, _) = at_s(s_proj + cfg.lookahead_m);
        let want = (ce - e).atan2(cn - n);
        course = wrap_pi(course + wrap_pi(want - course).clamp(-max_turn, max_turn));
        n += speed * dt * course.cos();
        e += speed * dt * course.sin();
    }
    Ok(out)
}
