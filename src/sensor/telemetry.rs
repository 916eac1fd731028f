//! The vehicle's telemetry on the camera's clock: `telemetry.csv`, and each reading at any time.
//!
//! `telemetry.csv`: a header naming its columns, `t` first, then any of `roll_deg`,
//! `pitch_deg`, `heading_deg` (compass, clockwise from north), `height_m` (above the ground)
//! or `baro_alt_m` with `ground_elev_m`, and `lat_deg`, `lon_deg` (a GNSS reading: the first is
//! the start position; each is handed on with the first frame at or after it, to be compared
//! with the estimate, never fused), `heading_sigma_deg` (the compass reading's σ; without it the
//! navigator's `compass_sigma_deg`), and `roll_sigma_deg`, `pitch_sigma_deg` (the AHRS's σ: the
//! odometry levelled with its roll and pitch carries their error). Each row is one sample; an empty cell is no reading. Times
//! strictly increase. `heading_deg` and a height are required columns; roll and pitch are 0
//! without theirs.
//!
//! Each frame gets the telemetry at its exposure: each reading interpolated between the samples
//! around it (the heading the short way round), or, where the samples around it are more than
//! [`MAX_GAP_S`] apart or it lies outside them, the nearest earlier one held (the frame is then
//! counted as read on stale telemetry).

use super::table::{check_increasing, number, read_table};
use super::{SourceError, Telemetry};
use crate::geo::LatLon;
use std::path::Path;

/// Samples further apart than this are not interpolated between, s.
pub const MAX_GAP_S: f64 = 0.5;

/// One telemetry sample; each reading is optional.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TelemetrySample {
    pub t: f64,
    /// rad
    pub roll: Option<f64>,
    pub pitch: Option<f64>,
    /// Compass heading, rad clockwise from north, and its σ, rad.
    pub heading: Option<f64>,
    pub heading_sigma: Option<f64>,
    /// σ of the roll and pitch readings, rad.
    pub roll_sigma: Option<f64>,
    pub pitch_sigma: Option<f64>,
    /// Height of the camera above the ground, m.
    pub height_m: Option<f64>,
    pub gnss: Option<LatLon>,
}

/// One reading's samples, by time.
#[derive(Debug, Clone, Default)]
struct Series {
    t: Vec<f64>,
    v: Vec<f64>,
}

impl Series {
    /// The value at `t` and whether it is stale (held, not interpolated).
    fn at(&self, t: f64, angle: bool) -> Option<(f64, bool)> {
        let i = self.t.partition_point(|&x| x < t);
        if i < self.t.len() && self.t[i] == t {
            return Some((self.v[i], false));
        }
        if i == 0 {
            return self.v.first().map(|&v| (v, true));
        }
        let (t0, v0) = (self.t[i - 1], self.v[i - 1]);
        match (self.t.get(i), self.v.get(i)) {
            (Some(&t1), Some(&v1)) if t1 - t0 <= MAX_GAP_S => {
                let w = (t - t0) / (t1 - t0);
                let d = if angle { crate::geo::wrap_pi(v1 - v0) } else { v1 - v0 };
                let v = v0 + w * d;
                Some((if angle { crate::geo::wrap_pi(v) } else { v }, false))
            }
            _ => Some((v0, true)),
        }
    }
}

/// The telemetry of a recording, read at any time.
#[derive(Debug, Clone, Default)]
pub struct TelemetryTrack {
    roll: Series,
    pitch: Series,
    heading: Series,
    heading_sigma: Series,
    roll_sigma: Series,
    pitch_sigma: Series,
    height: Series,
    gnss: Vec<(f64, LatLon)>,
}

impl TelemetryTrack {
    /// The track of `samples` (in increasing time).
    pub fn new(samples: &[TelemetrySample]) -> Self {
        let mut k = TelemetryTrack::default();
        for s in samples {
            for (series, v) in [
                (&mut k.roll, s.roll),
                (&mut k.pitch, s.pitch),
                (&mut k.heading, s.heading),
                (&mut k.heading_sigma, s.heading_sigma),
                (&mut k.roll_sigma, s.roll_sigma),
                (&mut k.pitch_sigma, s.pitch_sigma),
                (&mut k.height, s.height_m),
            ] {
                if let Some(v) = v {
                    series.t.push(s.t);
                    series.v.push(v);
                }
            }
            if let Some(g) = s.gnss {
                k.gnss.push((s.t, g));
            }
        }
        k
    }

    /// The telemetry at `t`, and whether a reading of it was held over a gap. `None` where the
    /// track has no heading or no height at all.
    pub fn at(&self, t: f64) -> Option<(Telemetry, bool)> {
        let (heading, s1) = self.heading.at(t, true)?;
        let (height_m, s2) = self.height.at(t, false)?;
        let (roll, s3) = self.roll.at(t, true).unwrap_or((0.0, false));
        let (pitch, s4) = self.pitch.at(t, true).unwrap_or((0.0, false));
        let sigma = |s: &Series| s.at(t, false).map(|(v, _)| v);
        let tel = Telemetry {
            roll,
            pitch,
            roll_sigma: sigma(&self.roll_sigma),
            pitch_sigma: sigma(&self.pitch_sigma),
            height_m,
            heading,
            heading_sigma: sigma(&self.heading_sigma),
            heading_fresh: !s1,
            gnss: None,
        };
        Some((tel, s1 || s2 || s3 || s4))
    }

    /// The first GNSS reading, and its time.
    pub fn first_gnss(&self) -> Option<(f64, LatLon)> {
        self.gnss.first().copied()
    }

    /// The latest GNSS reading taken after `after` (exclusive; `None`: at most [`MAX_GAP_S`]
    /// before `t`) and at or before `t`, as read at `t`.
    pub fn gnss_since(&self, after: Option<f64>, t: f64) -> Option<super::GnssReading> {
        let i = self.gnss.partition_point(|(x, _)| *x <= t);
        let &(tg, position) = self.gnss.get(i.checked_sub(1)?)?;
        let fresh = match after {
            Some(a) => tg > a,
            None => t - tg <= MAX_GAP_S,
        };
        fresh.then_some(super::GnssReading { position, age_s: t - tg, sigma_m: None })
    }
}

/// Reads `telemetry.csv` ([the layout](self)).
pub fn read_telemetry(path: &Path) -> Result<Vec<TelemetrySample>, SourceError> {
    const KNOWN: [&str; 12] = [
        "t",
        "roll_deg",
        "pitch_deg",
        "roll_sigma_deg",
        "pitch_sigma_deg",
        "heading_deg",
        "heading_sigma_deg",
        "height_m",
        "baro_alt_m",
        "ground_elev_m",
        "lat_deg",
        "lon_deg",
    ];
    let (names, rows) = read_table(path)?;
    let header_err = |why: String| SourceError::Line { path: path.to_path_buf(), line: 1, why };
    if let Some(n) = names.iter().find(|n| !KNOWN.contains(&n.as_str())) {
        return Err(header_err(format!("unknown column `{n}` (known: {})", KNOWN.join(", "))));
    }
    let col = |n: &str| names.iter().position(|x| x == n);
    if col("t") != Some(0) {
        return Err(header_err("the first column must be `t`".into()));
    }
    if col("heading_deg").is_none() {
        return Err(header_err("no `heading_deg` column: the odometry needs the compass".into()));
    }
    let baro = match (col("height_m"), col("baro_alt_m"), col("ground_elev_m")) {
        (Some(_), None, None) => false,
        (None, Some(_), Some(_)) => true,
        _ => return Err(header_err("give `height_m`, or `baro_alt_m` and `ground_elev_m`".into())),
    };
    if col("lat_deg").is_some() != col("lon_deg").is_some() {
        return Err(header_err("`lat_deg` and `lon_deg` come together".into()));
    }
    let mut out: Vec<TelemetrySample> = Vec::with_capacity(rows.len());
    for (line, cells) in &rows {
        let get = |n: &str| -> Result<Option<f64>, SourceError> {
            match col(n) {
                Some(k) => number(path, *line, n, &cells[k]),
                None => Ok(None),
            }
        };
        let Some(t) = get("t")? else {
            return Err(SourceError::Field {
                path: path.to_path_buf(),
                line: *line,
                field: "t".into(),
                value: String::new(),
                why: "every sample needs its time".into(),
            });
        };
        check_increasing(path, *line, out.last().map(|s| s.t), t)?;
        let height_m = if baro {
            match (get("baro_alt_m")?, get("ground_elev_m")?) {
                (Some(a), Some(g)) => Some(a - g),
                _ => None,
            }
        } else {
            get("height_m")?
        };
        if let Some(h) = height_m.filter(|h| *h <= 0.0) {
            return Err(SourceError::Field {
                path: path.to_path_buf(),
                line: *line,
                field: if baro { "baro_alt_m".into() } else { "height_m".into() },
                value: h.to_string(),
                why: "the camera must be above the ground".into(),
            });
        }
        // A σ column, degrees: > 0 where given; in radians.
        let sigma = |n: &str| -> Result<Option<f64>, SourceError> {
            match get(n)? {
                Some(v) if v <= 0.0 => Err(SourceError::Field {
                    path: path.to_path_buf(),
                    line: *line,
                    field: n.into(),
                    value: v.to_string(),
                    why: "a σ must be > 0".into(),
                }),
                v => Ok(v.map(f64::to_radians)),
            }
        };
        let gnss = match (get("lat_deg")?, get("lon_deg")?) {
            (Some(la), Some(lo)) if la.abs() <= 90.0 && lo.abs() <= 180.0 => Some(LatLon::from_deg(la, lo)),
            (Some(la), Some(lo)) => {
                return Err(SourceError::Field {
                    path: path.to_path_buf(),
                    line: *line,
                    field: "lat_deg/lon_deg".into(),
                    value: format!("{la},{lo}"),
                    why: "outside ±90° / ±180°".into(),
                });
            }
            _ => None,
        };
        out.push(TelemetrySample {
            t,
            roll: get("roll_deg")?.map(f64::to_radians),
            pitch: get("pitch_deg")?.map(f64::to_radians),
            heading: get("heading_deg")?.map(f64::to_radians),
            heading_sigma: sigma("heading_sigma_deg")?,
            roll_sigma: sigma("roll_sigma_deg")?,
            pitch_sigma: sigma("pitch_sigma_deg")?,
            height_m,
            gnss,
        });
    }
    if !out.iter().any(|s| s.heading.is_some()) || !out.iter().any(|s| s.height_m.is_some()) {
        return Err(SourceError::File {
            path: path.to_path_buf(),
            why: "no sample has a heading and a height".into(),
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(t: f64, heading_deg: f64, h: f64) -> TelemetrySample {
        TelemetrySample {
            t,
            roll: None,
            pitch: None,
            heading: Some(heading_deg.to_radians()),
            heading_sigma: None,
            roll_sigma: None,
            pitch_sigma: None,
            height_m: Some(h),
            gnss: None,
        }
    }

    #[test]
    fn telemetry_is_interpolated_the_short_way_and_held_over_gaps() {
        let k = TelemetryTrack::new(&[
            sample(0.0, 350.0, 100.0),
            sample(0.2, 10.0, 110.0),
            sample(2.2, 20.0, 90.0),
        ]);
        // At a sample: its value exactly.
        let (a, stale) = k.at(0.2).unwrap();
        assert_eq!((a.heading, a.height_m, stale), (10f64.to_radians(), 110.0, false));
        // Between: 350° → 10° through north, not through 180°.
        let (m, stale) = k.at(0.1).unwrap();
        assert!((m.heading - 0.0).abs() < 1e-12 && (m.height_m - 105.0).abs() < 1e-9 && !stale, "{m:?}");
        // Across the 2 s gap: the earlier sample held, and marked.
        let (g, stale) = k.at(1.0).unwrap();
        assert_eq!((g.height_m, stale), (110.0, true));
        // Before the first and after the last: held, marked.
        assert!(k.at(-1.0).unwrap().1 && k.at(3.0).unwrap().1);
        // No roll or pitch readings: level. A held heading is not fresh; no σ read, none given.
        assert_eq!((a.roll, a.pitch), (0.0, 0.0));
        assert!(a.heading_fresh && m.heading_fresh && !g.heading_fresh && g.heading_sigma.is_none());
    }

    #[test]
    fn a_gnss_reading_goes_to_the_first_frame_at_or_after_it() {
        let at = |t: f64, lat: f64| TelemetrySample {
            gnss: Some(LatLon::from_deg(lat, 0.0)),
            ..sample(t, 0.0, 100.0)
        };
        let k = TelemetryTrack::new(&[at(0.0, 1.0), sample(0.5, 0.0, 100.0), at(1.05, 2.0), at(1.08, 3.0)]);
        // The first frame takes a reading up to MAX_GAP_S old; later frames only newer ones.
        assert_eq!(k.gnss_since(None, 0.3).map(|g| g.age_s), Some(0.3));
        assert!(k.gnss_since(None, 0.6).is_none());
        assert!(k.gnss_since(Some(0.3), 1.0).is_none());
        // Two readings since the last frame: the latest, its age.
        let g = k.gnss_since(Some(1.0), 1.1).unwrap();
        assert!((g.position.lat_deg() - 3.0).abs() < 1e-12 && (g.age_s - 0.02).abs() < 1e-12, "{g:?}");
        assert!(k.gnss_since(Some(1.1), 1.2).is_none());
        assert_eq!(k.first_gnss().map(|g| g.0), Some(0.0));
    }
}
