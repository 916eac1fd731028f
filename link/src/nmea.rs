//! NMEA 0183 sentences from a [`Solution`]: GGA (fix), RMC (recommended minimum, within the
//! same epoch as GGA), GST (error statistics from the covariance's eigen-decomposition), GBS
//! (the expected 1σ errors in latitude, longitude and altitude, which gpsd reports as TPV's
//! `epy`, `epx` and `epv`), GSA (DOP and fix type), VTG (course and speed) and HDT (true
//! heading). Each sentence is `$`, talker and body, `*`, the XOR of the characters between `$`
//! and `*` as two hex digits, and CR LF (NMEA 0183 v4.11 §5.3). Latitude and longitude carry
//! 7 decimals of arc minutes (1.7e-9°); times and dates are UTC.
//!
//! A vision estimate has no satellites. The fields that describe them carry stand-ins that
//! autopilots' GPS checks read ([`NmeaConfig::satellites`]; the DOPs as σ over
//! [`NmeaConfig::uere_m`]), and GST carries the real uncertainty.

use crate::solution::{Quality, Solution, SolutionError};
use std::fmt::Write;

/// How the sentences are written.
#[derive(Debug, Clone, PartialEq)]
pub struct NmeaConfig {
    /// Talker id (default `GP`; `GN` for a combined solution).
    pub talker: String,
    /// Satellites in use as GGA reports them (default 10): a stand-in for the receivers'
    /// count, which autopilots' arming checks read.
    pub satellites: u8,
    /// User-equivalent range error, m (default 1): HDOP = horizontal σ / UERE, VDOP alike.
    pub uere_m: f64,
}

impl Default for NmeaConfig {
    fn default() -> Self {
        Self { talker: "GP".into(), satellites: 10, uere_m: 1.0 }
    }
}

const KNOTS_PER_MPS: f64 = 3600.0 / 1852.0;

/// XOR of the bytes of `body` (the characters between `$` and `*`).
pub fn checksum(body: &str) -> u8 {
    body.bytes().fold(0, |a, b| a ^ b)
}

/// `$body*CS\r\n`.
pub fn sentence(body: &str) -> String {
    format!("${body}*{:02X}\r\n", checksum(body))
}

/// Civil date (year, month, day) of a day count since 1970-01-01 (proleptic Gregorian).
pub fn civil_from_days(days: i64) -> (i64, u32, u32) {
    // Eras of 400 years (146 097 days) starting on 0000-03-01.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097); // [0, 146096]
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365; // [0, 399]
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100); // [0, 365], from March 1st
    let mp = (5 * doy + 2) / 153; // [0, 11], March = 0
    let day = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let month = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let year = yoe + era * 400 + i64::from(month <= 2);
    (year, month, day)
}

/// `hhmmss.ss` and `ddmmyy` of a UTC time, s since the Unix epoch (hundredths rounded).
fn time_date(utc_s: f64) -> (String, String) {
    let cs = (utc_s * 100.0).round() as i64;
    let (days, rest) = (cs.div_euclid(8_640_000), cs.rem_euclid(8_640_000));
    let (h, m, s, c) = (rest / 360_000, rest / 6000 % 60, rest / 100 % 60, rest % 100);
    let (y, mo, d) = civil_from_days(days);
    (format!("{h:02}{m:02}{s:02}.{c:02}"), format!("{d:02}{mo:02}{:02}", y.rem_euclid(100)))
}

/// `ddmm.mmmmmmm,N` or `dddmm.mmmmmmm,E` (`deg_digits` 2 or 3).
fn angle(v: f64, deg_digits: usize, pos: char, neg: char) -> String {
    let units = (v.abs() * 60.0 * 1e7).round() as i64; // 1e-7 arc minutes
    let (deg, min_units) = (units / (60 * 10_000_000), units % (60 * 10_000_000));
    format!(
        "{deg:0deg_digits$}{:02}.{:07},{}",
        min_units / 10_000_000,
        min_units % 10_000_000,
        if v < 0.0 { neg } else { pos }
    )
}

fn opt(v: f64, decimals: usize) -> String {
    if v.is_finite() { format!("{v:.decimals$}") } else { String::new() }
}

/// A setting of [`NmeaConfig`] that cannot be written: the field and its value.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("nmea setting {field} = {value}: {reason}")]
pub struct NmeaConfigError {
    pub field: &'static str,
    pub value: String,
    pub reason: &'static str,
}

impl NmeaConfig {
    pub fn validate(&self) -> Result<(), NmeaConfigError> {
        if self.talker.len() != 2 || !self.talker.bytes().all(|b| b.is_ascii_uppercase()) {
            return Err(NmeaConfigError {
                field: "talker",
                value: format!("{:?}", self.talker),
                reason: "must be two letters A–Z (GP, GN, …)",
            });
        }
        if !(self.uere_m.is_finite() && self.uere_m > 0.0) {
            return Err(NmeaConfigError {
                field: "uere_m",
                value: self.uere_m.to_string(),
                reason: "must be finite and > 0",
            });
        }
        Ok(())
    }
}

/// The writer of one solution's sentences.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Nmea {
    cfg: NmeaConfig,
}

impl Nmea {
    pub fn new(cfg: NmeaConfig) -> Result<Self, NmeaConfigError> {
        cfg.validate()?;
        Ok(Self { cfg })
    }

    pub fn config(&self) -> &NmeaConfig {
        &self.cfg
    }

    fn head(&self, kind: &str) -> String {
        format!("{}{kind}", self.cfg.talker)
    }

    /// GGA: time, position, fix quality (1 GPS fix, 6 estimated/dead reckoning, 0 invalid),
    /// satellites, HDOP, altitude above MSL (empty when unknown).
    pub fn gga(&self, s: &Solution) -> Result<String, SolutionError> {
        s.validate()?;
        let (time, _) = time_date(s.utc_s);
        let q = match s.quality {
            Quality::Valid => 1,
            Quality::DeadReckoning => 6,
            Quality::Invalid => 0,
        };
        let mut b = self.head("GGA");
        write!(
            b,
            ",{time},{},{},{q},{:02},{},{},M,,M,,",
            angle(s.lat_deg, 2, 'N', 'S'),
            angle(s.lon_deg, 3, 'E', 'W'),
            self.cfg.satellites,
            opt(self.hdop(s), 2),
            opt(s.alt_msl_m, 2),
        )
        .expect("writing to a String");
        Ok(sentence(&b))
    }

    /// RMC (NMEA 2.3, with the mode indicator): status A/V, position, speed in knots, course
    /// over ground, date, mode A (autonomous), E (estimated) or N (not valid).
    pub fn rmc(&self, s: &Solution) -> Result<String, SolutionError> {
        s.validate()?;
        let (time, date) = time_date(s.utc_s);
        let (speed, course) = s.speed_course();
        let (status, mode) = match s.quality {
            Quality::Valid => ('A', 'A'),
            Quality::DeadReckoning => ('A', 'E'),
            Quality::Invalid => ('V', 'N'),
        };
        let mut b = self.head("RMC");
        write!(
            b,
            ",{time},{status},{},{},{:.3},{:.2},{date},,,{mode}",
            angle(s.lat_deg, 2, 'N', 'S'),
            angle(s.lon_deg, 3, 'E', 'W'),
            speed * KNOTS_PER_MPS,
            course.to_degrees(),
        )
        .expect("writing to a String");
        Ok(sentence(&b))
    }

    /// GST: the RMS of the range residuals (empty: there are none), the error ellipse's
    /// semi-major and semi-minor σ and the major axis's orientation (degrees from true north),
    /// then σ latitude, σ longitude and σ altitude (empty when unknown), m.
    pub fn gst(&self, s: &Solution) -> Result<String, SolutionError> {
        s.validate()?;
        let (time, _) = time_date(s.utc_s);
        let e = s.ellipse();
        let mut b = self.head("GST");
        write!(
            b,
            ",{time},,{:.3},{:.3},{:.2},{:.3},{:.3},{}",
            e.major,
            e.minor,
            e.orientation_rad.to_degrees(),
            s.cov_ne[0][0].sqrt(),
            s.cov_ne[1][1].sqrt(),
            opt(s.var_alt.sqrt(), 3),
        )
        .expect("writing to a String");
        Ok(sentence(&b))
    }

    /// GBS (NMEA 3.0, the integrity sentence): UTC of the GGA fix, the expected error (1σ, m) in
    /// latitude, longitude and altitude (empty when unknown), then the four fields on a failed
    /// satellite left empty: a vision estimate has none. The σ are GST's.
    pub fn gbs(&self, s: &Solution) -> Result<String, SolutionError> {
        s.validate()?;
        let (time, _) = time_date(s.utc_s);
        let mut b = self.head("GBS");
        write!(
            b,
            ",{time},{:.3},{:.3},{},,,,",
            s.cov_ne[0][0].sqrt(),
            s.cov_ne[1][1].sqrt(),
            opt(s.var_alt.sqrt(), 3),
        )
        .expect("writing to a String");
        Ok(sentence(&b))
    }

    /// GSA: automatic mode, fix type 3 (3D: altitude known), 2 (2D) or 1 (no fix), twelve empty
    /// satellite fields, PDOP, HDOP, VDOP.
    pub fn gsa(&self, s: &Solution) -> Result<String, SolutionError> {
        s.validate()?;
        let fix = match (s.quality, s.alt_msl_m.is_finite()) {
            (Quality::Invalid, _) => 1,
            (_, true) => 3,
            (_, false) => 2,
        };
        let (h, v) = (self.hdop(s), s.var_alt.sqrt() / self.cfg.uere_m);
        let p = if v.is_finite() { h.hypot(v) } else { h };
        let mut b = self.head("GSA");
        write!(b, ",A,{fix},,,,,,,,,,,,,{},{},{}", opt(p, 2), opt(h, 2), opt(v, 2))
            .expect("writing to a String");
        Ok(sentence(&b))
    }

    /// VTG (NMEA 2.3): course over ground true (magnetic empty), speed in knots and km/h, mode.
    pub fn vtg(&self, s: &Solution) -> Result<String, SolutionError> {
        s.validate()?;
        let (speed, course) = s.speed_course();
        let mode = match s.quality {
            Quality::Valid => 'A',
            Quality::DeadReckoning => 'E',
            Quality::Invalid => 'N',
        };
        let mut b = self.head("VTG");
        write!(
            b,
            ",{:.2},T,,M,{:.3},N,{:.3},K,{mode}",
            course.to_degrees(),
            speed * KNOTS_PER_MPS,
            speed * 3.6
        )
        .expect("writing to a String");
        Ok(sentence(&b))
    }

    /// HDT: true heading, degrees in [0, 360).
    pub fn hdt(&self, s: &Solution) -> Result<String, SolutionError> {
        s.validate()?;
        let h = s.heading_rad.rem_euclid(std::f64::consts::TAU).to_degrees();
        Ok(sentence(&format!("{},{h:.2},T", self.head("HDT"))))
    }

    /// One epoch's sentences in the order receivers send them: GGA, RMC, GST, GBS, GSA, VTG,
    /// HDT.
    pub fn epoch(&self, s: &Solution) -> Result<String, SolutionError> {
        Ok([self.gga(s)?, self.rmc(s)?, self.gst(s)?, self.gbs(s)?, self.gsa(s)?, self.vtg(s)?, self.hdt(s)?]
            .concat())
    }

    fn hdop(&self, s: &Solution) -> f64 {
        s.horizontal_sigma() / self.cfg.uere_m
    }
}
