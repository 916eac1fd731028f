//! pynmea2 (PyPI, scripts/requirements.txt) reads what the NMEA writer writes: every checksum
//! checked, the position, the speed and course, the heading and the error ellipse as sent.

use pilotage_link::nmea::Nmea;
use pilotage_link::{Quality, Solution};
use std::path::PathBuf;

fn venv_python() -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python");
    assert!(p.exists(), "{} is missing: run scripts/setup first", p.display());
    p
}

const SCRIPT: &str = r#"
import sys, pynmea2
for line in open(sys.argv[1], newline=''):
    m = pynmea2.parse(line.strip(), check=True)
    t = m.sentence_type
    if t in ('GGA', 'RMC'):
        print(t, repr(m.latitude), repr(m.longitude))
    if t == 'RMC':
        print('SPD', m.spd_over_grnd, m.true_course, m.datestamp.isoformat(), m.timestamp.isoformat())
    if t == 'GST':
        print('GST', m.std_dev_major, m.std_dev_minor, m.orientation, m.std_dev_latitude, m.std_dev_longitude)
    if t == 'GBS':
        print('GBS', m.lat_err, m.lon_err, m.alt_err)
    if t == 'HDT':
        print('HDT', m.heading)
"#;

/// Twenty solutions over both hemispheres, each with its own velocity, heading and ellipse:
/// pynmea2 accepts all 140 sentences with their checksums and reads the positions back within
/// 1e-7° (the issue's bound), speed, course and heading to the digits written (±0.005) and the
/// ellipse to ±0.0005 m and ±0.005°.
#[test]
fn pynmea2_reads_every_sentence_as_sent() {
    let w = Nmea::default();
    let mut text = String::new();
    let mut sols = Vec::new();
    for i in 0..20 {
        let f = i as f64;
        let (s, c) = (f * 0.4).sin_cos();
        let s = Solution {
            utc_s: 1_798_131_052.37 + 3600.0 * f,
            lat_deg: -80.0 + 8.3 * f + 0.000_000_123 * f,
            lon_deg: -179.5 + 18.7 * f + 0.000_000_456 * f,
            alt_msl_m: 100.0 + f,
            vel_n: 10.0 * c,
            vel_e: 10.0 * s,
            heading_rad: f * 0.3,
            cov_ne: [[1.0 + f, 0.3 * f.sqrt()], [0.3 * f.sqrt(), 2.0 + 0.5 * f]],
            var_alt: 4.0,
            quality: if i % 7 == 6 { Quality::DeadReckoning } else { Quality::Valid },
        };
        text += &w.epoch(&s).unwrap();
        sols.push(s);
    }
    let path = std::env::temp_dir().join(format!("pilotage-nmea-{}.txt", std::process::id()));
    std::fs::write(&path, &text).unwrap();
    let o = std::process::Command::new(venv_python()).arg("-c").arg(SCRIPT).arg(&path).output().unwrap();
    std::fs::remove_file(&path).ok();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = String::from_utf8(o.stdout).unwrap();
    let lines: Vec<Vec<&str>> = out.lines().map(|l| l.split_whitespace().collect()).collect();
    assert_eq!(lines.len(), 20 * 6, "{out}");
    for (s, l) in sols.iter().zip(lines.chunks(6)) {
        for p in &l[0..2] {
            let (lat, lon): (f64, f64) = (p[1].parse().unwrap(), p[2].parse().unwrap());
            assert!((lat - s.lat_deg).abs() < 1e-7 && (lon - s.lon_deg).abs() < 1e-7, "{p:?} for {s:?}");
        }
        let (speed, course) = s.speed_course();
        let num = |v: &str| v.parse::<f64>().unwrap();
        assert_eq!(l[2][0], "SPD");
        assert!((num(l[2][1]) - speed * 3600.0 / 1852.0).abs() < 0.0005, "{:?}", l[2]);
        assert!((num(l[2][2]) - course.to_degrees()).abs() < 0.005, "{:?}", l[2]);
        let e = s.ellipse();
        assert_eq!(l[3][0], "GST");
        assert!(
            (num(l[3][1]) - e.major).abs() < 0.0005 && (num(l[3][2]) - e.minor).abs() < 0.0005,
            "{:?}",
            l[3]
        );
        assert!((num(l[3][3]) - e.orientation_rad.to_degrees()).abs() < 0.005, "{:?}", l[3]);
        assert!((num(l[3][4]) - s.cov_ne[0][0].sqrt()).abs() < 0.0005);
        assert!((num(l[3][5]) - s.cov_ne[1][1].sqrt()).abs() < 0.0005);
        assert_eq!(l[4][0], "GBS");
        let sigma = [s.cov_ne[0][0].sqrt(), s.cov_ne[1][1].sqrt(), s.var_alt.sqrt()];
        for (v, want) in l[4][1..].iter().zip(sigma) {
            assert!((num(v) - want).abs() < 0.0005, "{:?}", l[4]);
        }
        assert_eq!(l[5][0], "HDT");
        assert!((num(l[5][1]) - s.heading_rad.rem_euclid(std::f64::consts::TAU).to_degrees()).abs() < 0.005);
    }
    // The first epoch's date and time as pynmea2 reads them, in UTC.
    assert_eq!(
        &lines[0..6].iter().find(|l| l[0] == "SPD").unwrap()[3..5],
        ["2026-12-24", "16:50:52.370000+00:00"]
    );
}
