//! Routes: waypoints from a TOML file or a GeoJSON LineString, or generated patterns that stay
//! inside a map's bounds (lawnmower survey, loop, random walk).

use crate::geo::{Geodetic, LatLon, LocalFrame, Ned};
use crate::map::GeoBounds;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum RouteError {
    #[error("route {path}: {reason}")]
    File { path: PathBuf, reason: String },
    #[error("route {path}: waypoint {index}: {field} = {value} is invalid: {reason}")]
    Field { path: PathBuf, index: usize, field: &'static str, value: f64, reason: &'static str },
    #[error("route {path}: waypoint {index} at {at} lies outside the map {map}")]
    OutsideMap { path: PathBuf, index: usize, at: LatLon, map: String },
    #[error("route pattern: {field} = {value} is invalid: {reason}")]
    Pattern { field: &'static str, value: f64, reason: &'static str },
    #[error("simulator setting {field} = {value} is invalid: {reason}")]
    Setting { field: &'static str, value: f64, reason: &'static str },
}

/// A waypoint: where, how high above the ground, how fast towards the next.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Waypoint {
    pub lat_deg: f64,
    pub lon_deg: f64,
    /// Height above the ground, m.
    #[serde(default = "default_alt")]
    pub alt_m: f64,
    /// Ground speed on the leg that starts here, m/s.
    #[serde(default = "default_speed")]
    pub speed_mps: f64,
}

fn default_alt() -> f64 {
    120.0
}
fn default_speed() -> f64 {
    10.0
}

impl Waypoint {
    pub fn latlon(&self) -> LatLon {
        LatLon::from_deg(self.lat_deg, self.lon_deg)
    }
}

/// An ordered list of waypoints (at least two).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Route {
    #[serde(rename = "waypoint")]
    pub waypoints: Vec<Waypoint>,
}

#[derive(serde::Deserialize)]
struct GeoJson {
    #[serde(rename = "type")]
    kind: String,
    geometry: Option<Box<GeoJson>>,
    coordinates: Option<Vec<Vec<f64>>>,
    properties: Option<serde_json::Map<String, serde_json::Value>>,
}

impl Route {
    /// Reads a `.toml` (`[[waypoint]]` tables) or `.geojson`/`.json` (a LineString, or a
    /// Feature holding one; coordinates `[lon, lat]` or `[lon, lat, alt_m]`; properties
    /// `alt_m` and `speed_mps` as defaults) route and validates every field.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, RouteError> {
        let path = path.as_ref();
        let file = |reason: String| RouteError::File { path: path.to_path_buf(), reason };
        let text = std::fs::read_to_string(path).map_err(|e| file(e.to_string()))?;
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
        let route = match ext.as_str() {
            "toml" => toml::from_str::<Route>(&text).map_err(|e| file(e.to_string()))?,
            "geojson" | "json" => {
                let g: GeoJson = serde_json::from_str(&text).map_err(|e| file(e.to_string()))?;
                let props = g.properties.clone().unwrap_or_default();
                let line = match g.kind.as_str() {
                    "LineString" => g,
                    "Feature" => *g.geometry.ok_or_else(|| file("Feature without geometry".into()))?,
                    other => {
                        return Err(file(format!("GeoJSON type {other:?}: expected LineString or Feature")));
                    }
                };
                if line.kind != "LineString" {
                    return Err(file(format!("geometry type {:?}: expected LineString", line.kind)));
                }
                let num = |k: &str, d: f64| props.get(k).and_then(|v| v.as_f64()).unwrap_or(d);
                let (alt, speed) = (num("alt_m", default_alt()), num("speed_mps", default_speed()));
                let coords = line.coordinates.ok_or_else(|| file("LineString without coordinates".into()))?;
                let mut wps = Vec::with_capacity(coords.len());
                for (i, c) in coords.iter().enumerate() {
                    if c.len() < 2 {
                        return Err(file(format!(
                            "coordinate {i} has {} values, expected [lon, lat(, alt)]",
                            c.len()
                        )));
                    }
                    wps.push(Waypoint {
                        lat_deg: c[1],
                        lon_deg: c[0],
                        alt_m: c.get(2).copied().unwrap_or(alt),
                        speed_mps: speed,
                    });
                }
                Route { waypoints: wps }
            }
            _ => return Err(file(format!("unknown route format .{ext}: use .toml or .geojson"))),
        };
        route.validate(path)?;
        Ok(route)
    }

    /// Checks every waypoint; errors name the file, the waypoint, the field and the value.
    pub fn validate(&self, path: &Path) -> Result<(), RouteError> {
        if self.waypoints.len() < 2 {
            return Err(RouteError::File {
                path: path.to_path_buf(),
                reason: format!("{} waypoint(s): a route needs at least two", self.waypoints.len()),
            });
        }
        for (index, w) in self.waypoints.iter().enumerate() {
            let f = |field, value, reason| RouteError::Field {
                path: path.to_path_buf(),
                index,
                field,
                value,
                reason,
            };
            if !w.lat_deg.is_finite() || w.lat_deg.abs() > 85.0 {
                return Err(f("lat_deg", w.lat_deg, "must be finite, within ±85°"));
            }
            if !w.lon_deg.is_finite() || w.lon_deg.abs() > 180.0 {
                return Err(f("lon_deg", w.lon_deg, "must be finite, within ±180°"));
            }
            if !(w.alt_m.is_finite() && w.alt_m > 0.0) {
                return Err(f("alt_m", w.alt_m, "must be finite and > 0 (height above ground)"));
            }
            if !(w.speed_mps.is_finite() && w.speed_mps > 0.0 && w.speed_mps < 200.0) {
                return Err(f("speed_mps", w.speed_mps, "must be finite, in (0, 200) m/s"));
            }
        }
        Ok(())
    }

    /// Checks that every waypoint lies inside `bounds` (of the map called `map`).
    pub fn check_inside(&self, path: &Path, bounds: &GeoBounds, map: &str) -> Result<(), RouteError> {
        for (index, w) in self.waypoints.iter().enumerate() {
            if !bounds.contains(w.latlon()) {
                return Err(RouteError::OutsideMap {
                    path: path.to_path_buf(),
                    index,
                    at: w.latlon(),
                    map: map.into(),
                });
            }
        }
        Ok(())
    }

    /// Total length along the legs, m (ellipsoidal).
    pub fn length(&self) -> f64 {
        self.waypoints.windows(2).map(|p| crate::geo::geodesic_inverse(p[0].latlon(), p[1].latlon()).0).sum()
    }

    /// A lawnmower survey over `bounds` shrunk by `margin` m: lines running east–west,
    /// `spacing` m apart.
    pub fn lawnmower(
        bounds: &GeoBounds,
        margin: f64,
        spacing: f64,
        alt_m: f64,
        speed_mps: f64,
    ) -> Result<Self, RouteError> {
        if !(spacing.is_finite() && spacing > 0.0) {
            return Err(RouteError::Pattern {
                field: "spacing",
                value: spacing,
                reason: "must be finite and > 0",
            });
        }
        let (lf, n_half, e_half) = local_box(bounds, margin)?;
        let lines = ((2.0 * n_half) / spacing).floor() as usize + 1;
        let mut wps = Vec::new();
        for i in 0..lines {
            let n = -n_half + i as f64 * spacing;
            let (a, b) = if i % 2 == 0 { (-e_half, e_half) } else { (e_half, -e_half) };
            for e in [a, b] {
                wps.push(wp(&lf, n, e, alt_m, speed_mps));
            }
        }
        Ok(Route { waypoints: wps })
    }

    /// A closed rectangular loop inside `bounds` shrunk by `margin` m, flown `laps` times.
    pub fn loop_around(
        bounds: &GeoBounds,
        margin: f64,
        laps: usize,
        alt_m: f64,
        speed_mps: f64,
    ) -> Result<Self, RouteError> {
        let (lf, n_half, e_half) = local_box(bounds, margin)?;
        let corners = [(-n_half, -e_half), (n_half, -e_half), (n_half, e_half), (-n_half, e_half)];
        let mut wps = Vec::new();
        for _ in 0..laps.max(1) {
            for &(n, e) in &corners {
                wps.push(wp(&lf, n, e, alt_m, speed_mps));
            }
        }
        wps.push(wp(&lf, corners[0].0, corners[0].1, alt_m, speed_mps));
        Ok(Route { waypoints: wps })
    }

    /// A seeded random walk of `legs` legs of `leg` metres that stays inside `bounds` shrunk by
    /// `margin` m (a leg that would leave is drawn again).
    pub fn random_walk(
        bounds: &GeoBounds,
        margin: f64,
        legs: usize,
        leg: f64,
        alt_m: f64,
        speed_mps: f64,
        seed: u64,
    ) -> Result<Self, RouteError> {
        let (lf, n_half, e_half) = local_box(bounds, margin)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (mut n, mut e) = (0.0f64, 0.0f64);
        let mut wps = vec![wp(&lf, n, e, alt_m, speed_mps)];
        let mut heading: f64 = rng.random_range(0.0..std::f64::consts::TAU);
        while wps.len() <= legs {
            let h = heading + rng.random_range(-1.2..1.2);
            let (n2, e2) = (n + leg * h.cos(), e + leg * h.sin());
            if n2.abs() <= n_half && e2.abs() <= e_half {
                (n, e, heading) = (n2, e2, h);
                wps.push(wp(&lf, n, e, alt_m, speed_mps));
            } else {
                heading += std::f64::consts::FRAC_PI_2;
            }
        }
        Ok(Route { waypoints: wps })
    }
}

fn wp(lf: &LocalFrame, n: f64, e: f64, alt_m: f64, speed_mps: f64) -> Waypoint {
    let p = lf.to_geodetic(Ned::new(n, e, 0.0)).latlon();
    Waypoint { lat_deg: p.lat_deg(), lon_deg: p.lon_deg(), alt_m, speed_mps }
}

/// A local frame at the centre of `bounds`, and the half-extents (north, east) in metres after
/// shrinking by `margin`.
fn local_box(bounds: &GeoBounds, margin: f64) -> Result<(LocalFrame, f64, f64), RouteError> {
    let c = bounds.centre();
    let lf = LocalFrame::new(Geodetic::new(c.lat, c.lon, 0.0));
    let ne = lf.latlon_to_ned(LatLon::new(bounds.north, bounds.east));
    let (n_half, e_half) = (ne.n - margin, ne.e - margin);
    if !(n_half > 0.0 && e_half > 0.0) {
        return Err(RouteError::Pattern {
            field: "margin",
            value: margin,
            reason: "leaves no area inside the map",
        });
    }
    Ok((lf, n_half, e_half))
}
