//! The NMEA sentences against published examples and their own fields read back.

use pilotage_link::nmea::{self, Nmea, NmeaConfig};
use pilotage_link::{Quality, Solution};

fn solution() -> Solution {
    Solution {
        utc_s: 1_798_131_052.37, // 2026-12-24 16:50:52.37 UTC
        lat_deg: 40.140846,
        lon_deg: -105.144393,
        alt_msl_m: 1510.25,
        vel_n: 0.0,
        vel_e: 12.0,
        heading_rad: 95f64.to_radians(),
        cov_ne: [[4.0, 0.0], [0.0, 1.0]],
        var_alt: 2.25,
        quality: Quality::Valid,
    }
}

/// Splits `$BODY*CS\r\n`, checks the checksum and returns the body's fields.
fn fields(s: &str) -> Vec<String> {
    assert!(s.starts_with('$') && s.ends_with("\r\n"), "{s:?}");
    assert!(s.len() <= 82, "{} characters (NMEA 0183's longest is 82): {s:?}", s.len());
    let (body, cs) = s[1..s.len() - 2].split_once('*').unwrap();
    assert_eq!(u8::from_str_radix(cs, 16).unwrap(), nmea::checksum(body), "{s:?}");
    body.split(',').map(str::to_owned).collect()
}

/// `ddmm.mmmm` + hemisphere back to signed degrees.
fn degrees(v: &str, hemi: &str, deg_digits: usize) -> f64 {
    let d: f64 = v[..deg_digits].parse().unwrap();
    let m: f64 = v[deg_digits..].parse().unwrap();
    let x = d + m / 60.0;
    if hemi == "S" || hemi == "W" { -x } else { x }
}

/// The checksum of published sentences: the GGA and RMC examples that NMEA references have
/// carried for decades (*47, *6A) and NovAtel's GST example (OEM7 logs reference, *6A).
#[test]
fn the_checksum_of_published_sentences() {
    for (body, cs) in [
        ("GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,", 0x47),
        ("GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W", 0x6A),
        ("GPGST,172814.0,0.006,0.023,0.020,273.6,0.023,0.020,0.031", 0x6A),
    ] {
        assert_eq!(nmea::checksum(body), cs, "{body}");
        assert_eq!(nmea::sentence(body), format!("${body}*{cs:02X}\r\n"));
    }
}

/// Days since 1970 to dates, against Python's datetime: 2000-02-29 (a leap day of a century
/// leap year), 2000-03-01, 2100-03-01 (2100 is no leap year), 1969-12-31.
#[test]
fn days_become_civil_dates() {
    for (days, date) in [
        (0, (1970, 1, 1)),
        (11016, (2000, 2, 29)),
        (11017, (2000, 3, 1)),
        (20811, (2026, 12, 24)),
        (47541, (2100, 3, 1)),
        (-1, (1969, 12, 31)),
    ] {
        assert_eq!(nmea::civil_from_days(days), date, "{days}");
    }
}

/// GGA and RMC carry the position to 1e-7° (the bound for gpsd's report), over both
/// hemispheres, the equator, the antimeridian and the poles.
#[test]
fn positions_read_back_within_1e7_degrees() {
    let w = Nmea::default();
    for (lat, lon) in [
        (40.140846123, -105.144393456),
        (-33.8567844, 151.2152967),
        (0.0, 0.0),
        (-0.00000004, 179.99999999),
        (89.99999995, -180.0),
        (-90.0, 0.5),
    ] {
        let s = Solution { lat_deg: lat, lon_deg: lon, ..solution() };
        let g = fields(&w.gga(&s).unwrap());
        assert_eq!(g[0], "GPGGA");
        let (la, lo) = (degrees(&g[2], &g[3], 2), degrees(&g[4], &g[5], 3));
        assert!((la - lat).abs() < 1e-7 && (lo - lon).abs() < 1e-7, "{lat} {lon}: {g:?}");
        let r = fields(&w.rmc(&s).unwrap());
        assert!(
            (degrees(&r[3], &r[4], 2) - lat).abs() < 1e-7 && (degrees(&r[5], &r[6], 3) - lon).abs() < 1e-7
        );
    }
}

/// The epoch: time, date, speed and course of a vehicle flying east at 12 m/s (23.326 kn,
/// 43.2 km/h, course 90°), heading 95°, the fix valid.
#[test]
fn one_epoch_states_time_motion_and_quality() {
    let w = Nmea::new(NmeaConfig { satellites: 12, ..Default::default() }).unwrap();
    let s = solution();
    let all = w.epoch(&s).unwrap();
    let lines: Vec<String> = all.split_inclusive("\r\n").map(str::to_owned).collect();
    let kinds: Vec<String> = lines.iter().map(|l| fields(l)[0].clone()).collect();
    assert_eq!(kinds, ["GPGGA", "GPRMC", "GPGST", "GPGBS", "GPGSA", "GPVTG", "GPHDT"]);
    let gga = fields(&lines[0]);
    assert_eq!((gga[1].as_str(), gga[6].as_str(), gga[7].as_str()), ("165052.37", "1", "12"));
    assert_eq!((gga[8].as_str(), gga[9].as_str(), gga[10].as_str()), ("2.00", "1510.25", "M"));
    let rmc = fields(&lines[1]);
    assert_eq!(
        (rmc[1].as_str(), rmc[2].as_str(), rmc[9].as_str(), rmc[12].as_str()),
        ("165052.37", "A", "241226", "A")
    );
    assert_eq!((rmc[7].as_str(), rmc[8].as_str()), ("23.326", "90.00"));
    let vtg = fields(&lines[5]);
    assert_eq!(
        (vtg[1].as_str(), vtg[5].as_str(), vtg[7].as_str(), vtg[9].as_str()),
        ("90.00", "23.326", "43.200", "A")
    );
    assert_eq!(fields(&lines[6])[1], "95.00");
    let gsa = fields(&lines[4]);
    assert_eq!((gsa[1].as_str(), gsa[2].as_str()), ("A", "3"));
    assert_eq!((gsa[15].as_str(), gsa[16].as_str(), gsa[17].as_str()), ("2.50", "2.00", "1.50"));
}

/// GST from the covariance's eigen-decomposition: an ellipse of σ 3 m along 30° and 1 m
/// across, built as R diag(9, 1) Rᵀ, reads back as 3.000 / 1.000 / 30.00°, with σ lat and
/// σ lon the square roots of the diagonal; the orientation stays in [0°, 180°). GBS repeats
/// the three σ.
#[test]
fn gst_states_the_error_ellipse() {
    let w = Nmea::default();
    for deg in [30.0f64, 120.0, 0.0, 179.0] {
        let (s, c) = deg.to_radians().sin_cos();
        let cov = [[9.0 * c * c + s * s, 8.0 * c * s], [8.0 * c * s, 9.0 * s * s + c * c]];
        let sol = Solution { cov_ne: cov, ..solution() };
        let g = fields(&w.gst(&sol).unwrap());
        assert_eq!(g[0], "GPGST");
        assert_eq!((g[2].as_str(), g[3].as_str(), g[4].as_str()), ("", "3.000", "1.000"));
        assert!((g[5].parse::<f64>().unwrap() - deg).abs() < 0.01, "{deg}: {g:?}");
        assert!((g[6].parse::<f64>().unwrap() - cov[0][0].sqrt()).abs() < 1e-3);
        assert!((g[7].parse::<f64>().unwrap() - cov[1][1].sqrt()).abs() < 1e-3);
        assert_eq!(g[8], "1.500");
        assert!((sol.horizontal_sigma() - 3.0).abs() < 1e-12);
        // GBS carries GST's σ latitude, longitude and altitude, and no failed satellite.
        let b = fields(&w.gbs(&sol).unwrap());
        assert_eq!((b[0].as_str(), b[1].as_str()), ("GPGBS", g[1].as_str()));
        assert_eq!(b[2..5], g[6..9]);
        assert!(b.len() == 9 && b[5..].iter().all(String::is_empty), "{b:?}");
    }
}

/// Dead reckoning and lost: GGA quality 6 and 0, RMC status A/E and V/N, GSA fix 1 when lost,
/// and without an altitude GSA says 2D and GGA leaves the altitude empty.
#[test]
fn quality_and_unknowns_follow_the_filter() {
    let w = Nmea::default();
    let dr = Solution { quality: Quality::DeadReckoning, ..solution() };
    assert_eq!(fields(&w.gga(&dr).unwrap())[6], "6");
    let r = fields(&w.rmc(&dr).unwrap());
    assert_eq!((r[2].as_str(), r[12].as_str()), ("A", "E"));
    let lost = Solution { quality: Quality::Invalid, ..solution() };
    assert_eq!(fields(&w.gga(&lost).unwrap())[6], "0");
    let r = fields(&w.rmc(&lost).unwrap());
    assert_eq!((r[2].as_str(), r[12].as_str()), ("V", "N"));
    assert_eq!(fields(&w.gsa(&lost).unwrap())[2], "1");
    let flat = Solution { alt_msl_m: f64::NAN, var_alt: f64::NAN, ..solution() };
    assert_eq!(fields(&w.gga(&flat).unwrap())[9], "");
    let g = fields(&w.gsa(&flat).unwrap());
    assert_eq!((g[2].as_str(), g[15].as_str(), g[17].as_str()), ("2", "2.00", ""));
    assert_eq!(fields(&w.gst(&flat).unwrap())[8], "");
    // 23:59:59.996 on 2026-12-23 rounds to the hundredth into the next day, date included.
    let midnight = Solution { utc_s: 20811.0 * 86400.0 - 0.004, ..solution() };
    let r = fields(&w.rmc(&midnight).unwrap());
    assert_eq!((r[1].as_str(), r[9].as_str()), ("000000.00", "241226"));
}

/// Bad solutions are refused by the field and value, never written: NaN, out-of-range
/// coordinates, an asymmetric or indefinite covariance.
#[test]
fn bad_solutions_name_their_field() {
    let w = Nmea::default();
    for (s, field) in [
        (Solution { lat_deg: f64::NAN, ..solution() }, "lat_deg"),
        (Solution { lon_deg: 180.5, ..solution() }, "lon_deg"),
        (Solution { utc_s: f64::INFINITY, ..solution() }, "utc_s"),
        (Solution { cov_ne: [[4.0, 1.0], [0.0, 1.0]], ..solution() }, "cov_ne[0][1]"),
        (Solution { cov_ne: [[1.0, 3.0], [3.0, 1.0]], ..solution() }, "cov_ne"),
        (Solution { var_alt: -1.0, ..solution() }, "var_alt"),
        (Solution { alt_msl_m: f64::NEG_INFINITY, ..solution() }, "alt_msl_m"),
    ] {
        let e = w.epoch(&s).unwrap_err();
        assert_eq!(e.field, field, "{e}");
        assert!(e.to_string().contains(field), "{e}");
    }
}

/// A talker that is not two letters, or a UERE that is not a positive number, is refused by name.
#[test]
fn bad_settings_name_their_field() {
    for (c, field) in [
        (NmeaConfig { talker: "G".into(), ..Default::default() }, "talker"),
        (NmeaConfig { talker: "gp".into(), ..Default::default() }, "talker"),
        (NmeaConfig { uere_m: 0.0, ..Default::default() }, "uere_m"),
        (NmeaConfig { uere_m: f64::NAN, ..Default::default() }, "uere_m"),
    ] {
        assert_eq!(Nmea::new(c).unwrap_err().field, field);
    }
    assert!(Nmea::new(NmeaConfig { talker: "GN".into(), ..Default::default() }).is_ok());
}
