//! pymavlink 2.4.50 (PyPI, scripts/requirements.txt) receives the frames over UDP on
//! 127.0.0.1 as an autopilot would (tests/peer/pymavlink_autopilot.py): no CRC error, no
//! sequence gap, our system and component ids, the origin before any position, each profile's
//! frames, every float exactly what the encoder computed, and the positions' axes and signs
//! checked against geographiclib's geodesic from the origin.

use pilotage_link::mav::{Encoder, MavConfig, Origin, Pose, Profile, sigma_max};
use pilotage_link::{Quality, Solution};
use serde_json::Value;
use std::io::{BufRead, BufReader, Write};
use std::net::UdpSocket;
use std::path::PathBuf;
use std::process::{Command, Stdio};

const ORIGIN: Origin = Origin { lat_deg: 40.140846, lon_deg: -105.144393, alt_msl_m: 1510.0 };

fn venv_python() -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python");
    assert!(p.exists(), "{} is missing: run scripts/setup first", p.display());
    p
}

/// Forty poses up to 4 km from the origin in every direction, headings round the compass,
/// roll and pitch a few degrees, covariances of every orientation.
fn poses() -> Vec<Pose> {
    (0..40)
        .map(|i| {
            let f = i as f64;
            let (s, c) = (f * 0.61).sin_cos();
            let r = 100.0 * f;
            let lat = ORIGIN.lat_deg + r * c / 111_000.0;
            let lon = ORIGIN.lon_deg + r * s / 85_000.0;
            Pose {
                solution: Solution {
                    utc_s: 1_798_131_052.37 + 0.1 * f,
                    lat_deg: lat,
                    lon_deg: lon,
                    alt_msl_m: 1600.0 + f,
                    vel_n: 10.0 * c,
                    vel_e: 10.0 * s,
                    heading_rad: (f * 0.37).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI,
                    cov_ne: [[1.0 + f, 0.3 * f.sqrt()], [0.3 * f.sqrt(), 2.0 + 0.5 * f]],
                    var_alt: 4.0,
                    quality: if i % 9 == 8 { Quality::DeadReckoning } else { Quality::Valid },
                },
                exposure_us: 10_000_000 + 100_000 * i as u64,
                roll_rad: 0.05 * (f * 0.3).sin(),
                pitch_rad: -0.04 * (f * 0.2).cos(),
                var_heading: 1e-4 * (1.0 + f),
                cov_vel_ne: [[0.04, 0.0], [0.0, 0.09]],
                resets: i / 15,
            }
        })
        .collect()
}

struct Received {
    messages: Vec<Value>,
    counters: Value,
    geodesic: Vec<(f64, f64)>,
}

/// Sends the frames of `poses` over UDP to the peer (keyed by `peer_key`, signed by
/// `our_key`), and returns what it read.
fn fly(
    profile: Profile,
    our_key: Option<[u8; 32]>,
    peer_key: Option<[u8; 32]>,
) -> (Vec<Pose>, Received, usize) {
    let poses = poses();
    // PX4: ODOMETRY and GLOBAL_POSITION_SENSOR; ArduPilot: ODOMETRY and GPS_INPUT.
    let per_pose = 2;
    let sent = 1 + 2 + poses.len() * per_pose + poses.len() / 10;
    let mut cmd = Command::new(venv_python());
    cmd.arg(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/peer/pymavlink_autopilot.py"))
        .arg(sent.to_string());
    if let Some(k) = peer_key {
        cmd.arg(k.iter().map(|b| format!("{b:02x}")).collect::<String>());
    }
    let mut child = cmd.stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    {
        let mut stdin = child.stdin.take().unwrap();
        for p in &poses {
            writeln!(stdin, "{:.12} {:.12}", p.solution.lat_deg, p.solution.lon_deg).unwrap();
        }
    }
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    let port: u16 = line.trim().parse().unwrap_or_else(|_| panic!("peer said {line:?}"));

    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    let peer = ("127.0.0.1", port);
    let mut config = MavConfig::new(profile);
    config.signing = our_key.map(|k| (k, 1));
    let mut enc = Encoder::new(config);
    let send = |bytes: Vec<u8>| {
        sock.send_to(&bytes, peer).unwrap();
        std::thread::sleep(std::time::Duration::from_millis(1));
    };
    send(enc.heartbeat(false));
    for f in enc.origin(ORIGIN, 9_000_000).unwrap() {
        send(f);
    }
    for (i, p) in poses.iter().enumerate() {
        send(enc.odometry(p).unwrap());
        if profile == Profile::Px4 {
            send(enc.global_position(p, p.exposure_us + 60_000).unwrap());
        } else {
            send(enc.gps_input(p).unwrap());
        }
        if i % 10 == 9 {
            send(enc.heartbeat(false));
        }
    }
    let mut rx = Received { messages: Vec::new(), counters: Value::Null, geodesic: Vec::new() };
    for line in out.lines() {
        let v: Value = serde_json::from_str(&line.unwrap()).unwrap();
        match v["type"].as_str().unwrap() {
            "COUNTERS" => rx.counters = v,
            "GEODESIC" => rx.geodesic.push((v["north"].as_f64().unwrap(), v["east"].as_f64().unwrap())),
            _ => rx.messages.push(v),
        }
    }
    let status = child.wait_with_output().unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    (poses, rx, sent)
}

fn f32_of(v: &Value) -> f32 {
    f32::from_bits(v["f32"].as_u64().unwrap() as u32)
}

fn same(a: f32, b: f32) -> bool {
    a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())
}

/// Both profiles, unsigned: every frame arrives intact and in sequence, and says what the
/// encoder computed.
#[test]
fn pymavlink_reads_every_frame_of_both_profiles() {
    for profile in [Profile::Px4, Profile::ArduPilot] {
        let (poses, rx, sent) = fly(profile, None, None);
        let c = &rx.counters;
        assert_eq!(rx.messages.len(), sent, "{profile:?}: {c}");
        assert_eq!((c["bad_data"].as_u64(), c["crc_errors"].as_u64()), (Some(0), Some(0)), "{c}");
        for (i, m) in rx.messages.iter().enumerate() {
            assert_eq!(m["seq"].as_u64(), Some(i as u64 % 256), "a sequence gap at {i}: {m}");
            assert_eq!((m["sys"].as_u64(), m["comp"].as_u64()), (Some(1), Some(197)), "{m}");
        }
        let types: Vec<&str> = rx.messages.iter().map(|m| m["type"].as_str().unwrap()).collect();
        let first_position =
            types.iter().position(|t| *t == "ODOMETRY" || *t == "GLOBAL_POSITION_SENSOR").unwrap();
        let origin_at = types.iter().position(|t| *t == "SET_GPS_GLOBAL_ORIGIN").unwrap();
        assert!(origin_at < first_position && types[origin_at + 1] == "COMMAND_INT", "{types:?}");
        let command = &rx.messages[origin_at + 1]["fields"];
        assert_eq!(command["command"].as_u64(), Some(611), "MAV_CMD_DO_SET_GLOBAL_ORIGIN");
        let origin = &rx.messages[origin_at]["fields"];
        assert_eq!(origin["latitude"].as_i64(), Some(401_408_460));
        assert_eq!(origin["altitude"].as_i64(), Some(1_510_000), "mm");

        // The encoder's own answer for each pose, against what pymavlink decoded.
        let mut reference = Encoder::new(MavConfig::new(profile));
        reference.origin(ORIGIN, 0).unwrap();
        let odometry: Vec<&Value> = rx.messages.iter().filter(|m| m["type"] == "ODOMETRY").collect();
        assert_eq!(odometry.len(), poses.len());
        let (mut worst, mut ate2) = (0f64, 0f64);
        for ((m, p), (gn, ge)) in odometry.iter().zip(&poses).zip(&rx.geodesic) {
            let o = reference.odometry_message(p).unwrap();
            let f = &m["fields"];
            let (frame, child) = (f["frame_id"].as_u64().unwrap(), f["child_frame_id"].as_u64().unwrap());
            assert_eq!((frame, child), (if profile == Profile::Px4 { 1 } else { 20 }, 12));
            for (name, want) in [("x", o.x), ("y", o.y), ("z", o.z), ("vx", o.vx), ("vy", o.vy), ("vz", o.vz)]
            {
                assert!(same(f32_of(&f[name]), want), "{name}: {} vs {want}", f32_of(&f[name]));
            }
            for (k, want) in o.pose_covariance.iter().enumerate() {
                assert!(same(f32_of(&f["pose_covariance"][k]), *want), "pose_covariance[{k}]");
            }
            for (k, want) in o.velocity_covariance.iter().enumerate() {
                assert!(same(f32_of(&f["velocity_covariance"][k]), *want), "velocity_covariance[{k}]");
            }
            let q: Vec<f64> = (0..4).map(|k| f64::from(f32_of(&f["q"][k]))).collect();
            let yaw = (2.0 * (q[0] * q[3] + q[1] * q[2])).atan2(1.0 - 2.0 * (q[2] * q[2] + q[3] * q[3]));
            let dyaw = (yaw - p.solution.heading_rad + std::f64::consts::PI)
                .rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            assert!(dyaw.abs() < 1e-6, "yaw {yaw} for heading {}", p.solution.heading_rad);
            assert_eq!(f["time_usec"].as_u64(), Some(p.exposure_us));
            assert_eq!(f["reset_counter"].as_u64(), Some(u64::from(p.resets)));
            // The axes and signs against the WGS84 geodesic; the autopilots' spheres differ from
            // it by up to 0.6% of the distance.
            let (x, y) = (f64::from(f32_of(&f["x"])), f64::from(f32_of(&f["y"])));
            let d = gn.hypot(*ge);
            let err = (x - gn).hypot(y - ge);
            assert!(err <= 0.006 * d + 0.01, "{profile:?}: ({x}, {y}) vs geodesic ({gn}, {ge})");
            worst = worst.max(err / d.max(1.0));
            // The position back through the autopilot's own projection: the estimate.
            let (lat, lon) = profile.global(&ORIGIN, x, y);
            let (n, e) = profile.local_ne(&ORIGIN, lat, lon);
            let (pn, pe) = profile.local_ne(&ORIGIN, p.solution.lat_deg, p.solution.lon_deg);
            ate2 += (n - pn).powi(2) + (e - pe).powi(2);
        }
        let ate = (ate2 / poses.len() as f64).sqrt();
        assert!(ate < 0.002, "{profile:?}: float32 positions 4 km out carry ≤ 0.24 mm of rounding; {ate} m");
        eprintln!(
            "{profile:?}: worst sphere vs WGS84 {:.3}% of the distance, ATE back {ate:.2e} m",
            100.0 * worst
        );
        if profile == Profile::Px4 {
            let g: Vec<&Value> =
                rx.messages.iter().filter(|m| m["type"] == "GLOBAL_POSITION_SENSOR").collect();
            assert_eq!(g.len(), poses.len());
            for (m, p) in g.iter().zip(&poses) {
                let f = &m["fields"];
                let lat = f["lat"].as_i64().unwrap() as f64 * 1e-7;
                let lon = f["lon"].as_i64().unwrap() as f64 * 1e-7;
                assert!(
                    (lat - p.solution.lat_deg).abs() <= 0.5e-7 && (lon - p.solution.lon_deg).abs() <= 0.5e-7
                );
                assert_eq!(f["processing_time"].as_u64(), Some(60_000));
                assert_eq!((f["source"].as_u64(), f["id"].as_u64()), (Some(2), Some(1)));
            }
        } else {
            // GPS_INPUT as ArduPilot's AP_GPS_MAV reads it. The first pose is exposed at
            // 2026-12-24 16:50:52.37 UTC: GPS week 2450, 406 270 370 ms into it (Python's
            // datetime, 18 leap seconds); each next one 100 ms later.
            let g: Vec<&Value> = rx.messages.iter().filter(|m| m["type"] == "GPS_INPUT").collect();
            assert_eq!(g.len(), poses.len());
            for (i, (m, p)) in g.iter().zip(&poses).enumerate() {
                let f = &m["fields"];
                let s = &p.solution;
                let n = |k: &str| f[k].as_u64().unwrap();
                let lat = f["lat"].as_i64().unwrap() as f64 * 1e-7;
                let lon = f["lon"].as_i64().unwrap() as f64 * 1e-7;
                assert!((lat - s.lat_deg).abs() <= 0.5e-7 && (lon - s.lon_deg).abs() <= 0.5e-7, "{f}");
                assert_eq!((n("time_week"), n("time_week_ms")), (2450, 406_270_370 + 100 * i as u64), "{f}");
                assert_eq!((n("time_usec"), n("gps_id"), n("satellites_visible")), (p.exposure_us, 0, 10));
                // 3D fix; only the vertical velocity ignored (GPS_INPUT_IGNORE_FLAG_VEL_VERT).
                assert_eq!((n("fix_type"), n("ignore_flags")), (3, 16), "{f}");
                let sigma = sigma_max(&s.cov_ne) as f32;
                assert!(same(f32_of(&f["horiz_accuracy"]), sigma) && same(f32_of(&f["hdop"]), sigma));
                assert!(
                    same(f32_of(&f["vert_accuracy"]), 2.0) && same(f32_of(&f["alt"]), s.alt_msl_m as f32)
                );
                assert!(same(f32_of(&f["speed_accuracy"]), 0.3), "√λmax of diag(0.04, 0.09)");
                assert!(same(f32_of(&f["vn"]), s.vel_n as f32) && same(f32_of(&f["ve"]), s.vel_e as f32));
                let deg = s.heading_rad.rem_euclid(std::f64::consts::TAU).to_degrees();
                let yaw = n("yaw") as f64 * 0.01;
                let dyaw = (yaw - deg + 180.0).rem_euclid(360.0) - 180.0;
                assert!(
                    (1.0..=36000.0).contains(&(n("yaw") as f64)) && dyaw.abs() <= 0.005,
                    "{yaw} vs {deg}"
                );
            }
        }
    }
}

/// Signed with the peer's key: every frame passes its signature check. Signed with another
/// key, or unsigned, towards a peer that requires signing: none passes, each one counted
/// (pymavlink counts a wrong signature as bad and rejected, an unsigned frame as rejected).
#[test]
fn pymavlink_accepts_our_signature_and_rejects_a_wrong_key() {
    let key = *b"pilotage-link signing test key!!";
    let (_, rx, sent) = fly(Profile::ArduPilot, Some(key), Some(key));
    assert_eq!(rx.messages.len(), sent, "{}", rx.counters);
    assert!(rx.messages.iter().all(|m| m["signed"] == true));
    assert_eq!(rx.counters["goodsig"].as_u64(), Some(sent as u64), "{}", rx.counters);

    let (_, rx, sent) = fly(Profile::ArduPilot, Some([9u8; 32]), Some(key));
    assert!(rx.messages.is_empty(), "{:?}", rx.messages.first());
    let c = &rx.counters;
    assert_eq!((c["badsig"].as_u64(), c["reject"].as_u64()), (Some(sent as u64), Some(sent as u64)), "{c}");

    let (_, rx, sent) = fly(Profile::ArduPilot, None, Some(key));
    assert!(rx.messages.is_empty());
    let c = &rx.counters;
    assert_eq!((c["badsig"].as_u64(), c["reject"].as_u64()), (Some(0), Some(sent as u64)), "{c}");
}
