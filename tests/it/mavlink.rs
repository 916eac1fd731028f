//! `pilotage run --mavlink` (issue 40) against pymavlink 2.4.50 playing the autopilot of the
//! same recording (link/tests/peer/vehicle.py) over UDP on 127.0.0.1: what it receives, at what rate,
//! in which frames, and whether its positions score as pilotage's own estimates do.

use crate::run::{pilotage, record};
use pilotage_link::mav::{Origin, Profile, sigma_max};
use serde_json::Value;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

struct Flight {
    /// What the vehicle received, in order.
    messages: Vec<Value>,
    counters: Value,
    /// pilotage's own estimates (jsonl) and its report.
    estimates: Vec<Value>,
    report: Value,
}

/// Flies `rec` with `pilotage run --realtime --mavlink` to the vehicle playing `profile`;
/// `vehicle_args` go to vehicle.py, `run_args` to pilotage.
fn fly(root: &Path, rec: &Path, profile: &str, vehicle_args: &[&str], run_args: &[&str]) -> Flight {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("link/tests/peer/vehicle.py");
    let mut vehicle = Command::new(crate::common::venv_bin("python"))
        .arg(script)
        .args(["--profile", profile, "--duration", "60", "--recording"])
        .arg(rec)
        .args(vehicle_args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut out = BufReader::new(vehicle.stdout.take().unwrap());
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    let port: u16 = line.trim().parse().unwrap_or_else(|_| panic!("vehicle said {line:?}"));
    let (config, report, est) = (root.join("fixed.toml"), root.join("report.json"), root.join("est.jsonl"));
    std::fs::write(&config, "[nav]\nfix_latency = \"fixed\"\nfix_latency_s = 0.05\n").unwrap();
    let o = pilotage()
        .args(["run", "--realtime", "--format", "jsonl", "--mavlink", &format!("udpout:127.0.0.1:{port}")])
        .args(run_args)
        .arg("--input")
        .arg(rec)
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(&est)
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut f =
        Flight { messages: Vec::new(), counters: Value::Null, estimates: Vec::new(), report: Value::Null };
    for line in out.lines() {
        let v: Value = serde_json::from_str(&line.unwrap()).unwrap();
        if v["type"] == "COUNTERS" {
            f.counters = v;
        } else {
            f.messages.push(v);
        }
    }
    let status = vehicle.wait_with_output().unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    f.estimates =
        std::fs::read_to_string(&est).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    f.report = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    f
}

fn f32_of(v: &Value) -> f32 {
    f32::from_bits(v["f32"].as_u64().unwrap() as u32)
}

fn of_type<'a>(f: &'a Flight, t: &str) -> Vec<&'a Value> {
    f.messages.iter().filter(|m| m["type"] == t).collect()
}

/// The truth at time `t` (groundtruth.csv, linear between rows): lat, lon in degrees.
fn truth(rec: &Path) -> Vec<(f64, f64, f64)> {
    let text = std::fs::read_to_string(rec.join("groundtruth.csv")).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l.split(',').take(3).map(|x| x.parse().unwrap()).collect();
            (v[0], v[1], v[2])
        })
        .collect()
}

fn truth_at(tr: &[(f64, f64, f64)], t: f64) -> (f64, f64) {
    let i = tr.partition_point(|r| r.0 < t).clamp(1, tr.len() - 1);
    let (a, b) = (tr[i - 1], tr[i]);
    let w = ((t - a.0) / (b.0 - a.0)).clamp(0.0, 1.0);
    (a.1 + w * (b.1 - a.1), a.2 + w * (b.2 - a.2))
}

/// RMS horizontal distance of (lat, lon) points from the truth at their times, m.
fn ate(points: &[(f64, f64, f64)], tr: &[(f64, f64, f64)]) -> f64 {
    let o = Origin { lat_deg: tr[0].1, lon_deg: tr[0].2, alt_msl_m: 0.0 };
    let s: f64 = points
        .iter()
        .map(|&(t, lat, lon)| {
            let (tl, tn) = truth_at(tr, t);
            let (a, b) = Profile::Px4.local_ne(&o, lat, lon);
            let (c, d) = Profile::Px4.local_ne(&o, tl, tn);
            (a - c).powi(2) + (b - d).powi(2)
        })
        .sum();
    (s / points.len() as f64).sqrt()
}

/// Both profiles, each picked from the vehicle's HEARTBEAT (`--mavlink-profile auto`), over
/// 25 s of the loop: MAVLink 2 frames from system 1 component 197 with no CRC error and no
/// sequence gap; ODOMETRY at 10 Hz ± 10% over the middle 20 s with `time_usec` increasing;
/// the profile's frame ids; the origin before any position; `q`'s yaw the estimate's heading,
/// the covariance the estimate's in float32, `reset_counter` its resets and `quality` its health; the positions received, put back through the
/// profile's projection, on pilotage's own estimates within 1 cm and scoring the same ATE
/// against the truth; the frames' attitude and height from the vehicle; its GNSS, 25 m off,
/// judged by the σ its receiver states (GPS_RAW_INT `h_acc`).
#[test]
fn the_autopilot_receives_the_estimates_at_10_hz_in_its_frames() {
    let root = std::env::temp_dir().join(format!("pilotage-mavlink-{}", std::process::id()));
    std::fs::remove_dir_all(&root).ok();
    let rec = root.join("rec");
    record(&rec, 250);
    let tr = truth(&rec);
    // The vehicle's GNSS 25 m north of the truth throughout: a receiver stating 1.5 m (as PX4)
    // is judged by its own σ and disagrees on every reading; one stating 30 m (as ArduPilot)
    // agrees on every one.
    for (profile, want, hacc) in [("px4", Profile::Px4, 1.5), ("ardupilot", Profile::ArduPilot, 30.0)] {
        let gps = ["--gps", "--gps-offset", "0:25", "--gps-hacc", &hacc.to_string()];
        let f = fly(&root, &rec, profile, &gps, &[]);
        assert_eq!(f.counters["crc_errors"].as_u64(), Some(0), "{}", f.counters);
        let ours: Vec<&Value> = f.messages.iter().filter(|m| m["comp"] == 197).collect();
        assert!(ours.iter().all(|m| m["sys"] == 1 && m["mavlink2"] == true), "{profile}");
        for w in ours.windows(2) {
            let (a, b) = (w[0]["seq"].as_u64().unwrap(), w[1]["seq"].as_u64().unwrap());
            assert_eq!(b, (a + 1) % 256, "{profile}: a sequence gap after {}", w[0]);
        }
        let m = &f.report["mavlink"];
        assert_eq!(m["profile"].as_str(), Some(format!("{want:?}").as_str()), "{m}");
        let odo = of_type(&f, "ODOMETRY");
        let first_pos = f.messages.iter().position(|m| m["type"] == "ODOMETRY").unwrap();
        let origin_at = f.messages.iter().position(|m| m["type"] == "SET_GPS_GLOBAL_ORIGIN").unwrap();
        assert!(origin_at < first_pos);
        let og = &f.messages[origin_at]["fields"];
        let origin = Origin {
            lat_deg: og["latitude"].as_i64().unwrap() as f64 * 1e-7,
            lon_deg: og["longitude"].as_i64().unwrap() as f64 * 1e-7,
            alt_msl_m: og["altitude"].as_i64().unwrap() as f64 * 1e-3,
        };
        // The rate over the middle 20 s of reception.
        let rx: Vec<f64> = odo.iter().map(|m| m["rx_s"].as_f64().unwrap()).collect();
        let (t0, t1) = (rx[0] + 2.0, rx[0] + 22.0);
        let n = rx.iter().filter(|&&t| t >= t0 && t < t1).count();
        assert!((180..=220).contains(&n), "{profile}: {n} ODOMETRY in 20 s");
        let stamps: Vec<u64> = odo.iter().map(|m| m["fields"]["time_usec"].as_u64().unwrap()).collect();
        assert!(stamps.windows(2).all(|w| w[1] > w[0]), "{profile}: time_usec not increasing");
        // Each ODOMETRY is one estimate: the same count once the profile was known.
        let held = m["poses_held"].as_u64().unwrap() as usize;
        assert_eq!(odo.len() + held, f.estimates.len(), "{m}");
        let frame = if want == Profile::Px4 { 1 } else { 20 };
        let (mut ours_pts, mut sent_pts) = (Vec::new(), Vec::new());
        for (o, e) in odo.iter().zip(&f.estimates[held..]) {
            let x = &o["fields"];
            assert_eq!((x["frame_id"].as_u64(), x["child_frame_id"].as_u64()), (Some(frame), Some(12)));
            let q: Vec<f64> = (0..4).map(|k| f64::from(f32_of(&x["q"][k]))).collect();
            let yaw = (2.0 * (q[0] * q[3] + q[1] * q[2])).atan2(1.0 - 2.0 * (q[2] * q[2] + q[3] * q[3]));
            let d = (yaw - e["yaw"].as_f64().unwrap() + std::f64::consts::PI)
                .rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            assert!(d.abs() < 1e-5, "{profile}: yaw {yaw} vs {}", e["yaw"]);
            let pc = &e["position_cov"];
            let cov = [
                [pc[0][0].as_f64().unwrap(), pc[0][1].as_f64().unwrap()],
                [pc[1][0].as_f64().unwrap(), pc[1][1].as_f64().unwrap()],
            ];
            let s = sigma_max(&cov);
            assert_eq!(f32_of(&x["pose_covariance"][0]), (s * s) as f32);
            assert_eq!(f32_of(&x["pose_covariance"][6]), (s * s) as f32);
            let ys = e["yaw_std"].as_f64().unwrap();
            assert_eq!(f32_of(&x["pose_covariance"][20]), (ys * ys) as f32);
            // The filter's resets and health.
            assert_eq!(x["reset_counter"].as_u64(), Some(e["resets"].as_u64().unwrap() % 256));
            let quality = match (e["lost"].as_bool().unwrap(), e["health"].as_str().unwrap()) {
                (true, _) => -1,
                (false, "Healthy") => 100,
                _ => 50,
            };
            assert_eq!(x["quality"].as_i64(), Some(quality), "{}", e["health"]);
            let (lat, lon) = want.global(&origin, f64::from(f32_of(&x["x"])), f64::from(f32_of(&x["y"])));
            let t = e["t"].as_f64().unwrap();
            let (el, eo) = (
                e["estimate"]["lat"].as_f64().unwrap().to_degrees(),
                e["estimate"]["lon"].as_f64().unwrap().to_degrees(),
            );
            let (a, b) = want.local_ne(&origin, lat, lon);
            let (c, d) = want.local_ne(&origin, el, eo);
            assert!((a - c).hypot(b - d) < 0.01, "{profile}: received ({a}, {b}) vs estimate ({c}, {d})");
            sent_pts.push((t, lat, lon));
            ours_pts.push((t, el, eo));
        }
        let (a_sent, a_ours) = (ate(&sent_pts, &tr), ate(&ours_pts, &tr));
        assert!((a_sent - a_ours).abs() < 0.01, "{profile}: ATE {a_sent} received vs {a_ours} estimated");
        assert!(a_ours < 10.0, "{profile}: ATE {a_ours} m");
        let on_att = m["frames_on_link_attitude"].as_u64().unwrap() as f64;
        assert!(on_att >= 0.95 * f.estimates.len() as f64, "{m}");
        assert!(m["frames_on_link_height"].as_u64().unwrap() as f64 >= 0.95 * f.estimates.len() as f64);
        assert!(m["timesync_answers_sent"].as_u64().unwrap() >= 20, "{m}");
        // The link's readings (the recording's own is its first row's, at t = 0), once the
        // estimate's σ is below 5 m (the start's 10 m alone would cover 25 m).
        let checks: Vec<&Value> = f
            .estimates
            .iter()
            .filter(|e| e["t"].as_f64() > Some(0.0) && e["position_std"].as_f64() < Some(5.0))
            .map(|e| &e["gnss"])
            .filter(|g| g.is_object())
            .collect();
        assert!(checks.len() >= 100, "{profile}: {} GNSS readings checked", checks.len());
        assert!(checks.iter().all(|g| g["sigma_m"].as_f64() == Some(hacc)), "{profile}: {:?}", checks[0]);
        let disagreed = checks.iter().filter(|g| g["agrees"] == false).count();
        assert_eq!(disagreed, if hacc < 2.0 { checks.len() } else { 0 }, "{profile}: σ {hacc} m");
        eprintln!("{profile}: {} ODOMETRY, {n} in 20 s, ATE {a_ours:.2} m; {m}", odo.len());
    }
}

/// The closed loop, one flight as PX4 with four events from the vehicle: its GNSS 300 m north
/// from 5 s, the height 10 m up from 8 s, roll 5° more from 12 s, its HEARTBEAT stopped at 16 s.
/// The GNSS reading is flagged as disagreeing within 2 s and never fused (the estimate stays
/// within 20 m of the truth); the VO scale follows the height (the VO-only track's speed over
/// the truth's grows by (h + 10)/h within 3%); ODOMETRY's `q` takes the roll step within 0.2 s;
/// the link loss is reported 3 s after the last heartbeat, within 3 s of the stop, and the
/// estimates go on.
#[test]
fn the_estimator_follows_the_autopilots_telemetry_and_flags_its_gnss() {
    let root = std::env::temp_dir().join(format!("pilotage-mavlink-loop-{}", std::process::id()));
    std::fs::remove_dir_all(&root).ok();
    let rec = root.join("rec");
    record(&rec, 250);
    let tr = truth(&rec);
    let events = [
        "--gps",
        "--gps-offset",
        "5:300",
        "--altitude-step",
        "8:10",
        "--roll-step",
        "12:5",
        "--heartbeat-stop",
        "16",
    ];
    let f = fly(&root, &rec, "px4", &events, &["--mavlink-profile", "px4"]);
    let (m, r) = (&f.report["mavlink"], &f.report);
    // GNSS: flagged within 2 s of the 300 m jump (the recording's clock starts with the link's).
    let first = r["gnss_first_disagreement_t"].as_f64().unwrap_or(f64::NAN);
    assert!((5.0..=7.0).contains(&first), "first disagreement at {first} s: {r}");
    assert!(m["frames_with_link_gnss"].as_u64().unwrap() >= 100, "{m}");
    for e in &f.estimates {
        let t = e["t"].as_f64().unwrap();
        let (lat, lon) = (
            e["estimate"]["lat"].as_f64().unwrap().to_degrees(),
            e["estimate"]["lon"].as_f64().unwrap().to_degrees(),
        );
        let err = ate(&[(t, lat, lon)], &tr);
        assert!(err < 20.0, "at {t} s the estimate is {err} m off: the GNSS was fused?");
    }
    // The VO scale: speed of the VO-only track over the truth's, before and after the step.
    let speed_ratio = |from: f64, to: f64| {
        let pts: Vec<(f64, f64, f64)> = f
            .estimates
            .iter()
            .map(|e| {
                let v = &e["vo_only_ne"];
                (e["t"].as_f64().unwrap(), v[0].as_f64().unwrap(), v[1].as_f64().unwrap())
            })
            .filter(|p| p.0 >= from && p.0 <= to)
            .collect();
        let vo: f64 = pts.windows(2).map(|w| (w[1].1 - w[0].1).hypot(w[1].2 - w[0].2)).sum();
        let o = Origin { lat_deg: tr[0].1, lon_deg: tr[0].2, alt_msl_m: 0.0 };
        let truth_len: f64 = pts
            .windows(2)
            .map(|w| {
                let (a, b) = (truth_at(&tr, w[0].0), truth_at(&tr, w[1].0));
                let (an, ae) = Profile::Px4.local_ne(&o, a.0, a.1);
                let (bn, be) = Profile::Px4.local_ne(&o, b.0, b.1);
                (bn - an).hypot(be - ae)
            })
            .sum();
        vo / truth_len
    };
    let h: f64 = {
        let text = std::fs::read_to_string(rec.join("telemetry.csv")).unwrap();
        let hs: Vec<f64> =
            text.lines().skip(1).map(|l| l.split(',').nth(4).unwrap().parse().unwrap()).collect();
        hs.iter().sum::<f64>() / hs.len() as f64
    };
    let (before, after) = (speed_ratio(2.0, 7.5), speed_ratio(9.0, 11.5));
    let want = (h + 10.0) / h;
    assert!(((after / before) / want - 1.0).abs() < 0.03, "VO scale {before} → {after}, want ×{want}");
    // The roll step in q: roll of the ODOMETRY sent for each estimate against the telemetry's.
    let tel: Vec<(f64, f64)> = std::fs::read_to_string(rec.join("telemetry.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| {
            let v: Vec<&str> = l.split(',').collect();
            (v[0].parse().unwrap(), v[1].parse::<f64>().unwrap())
        })
        .collect();
    let odo = of_type(&f, "ODOMETRY");
    let mut checked = 0;
    for (o, e) in odo.iter().zip(&f.estimates) {
        let t = e["t"].as_f64().unwrap();
        let x = &o["fields"];
        let q: Vec<f64> = (0..4).map(|k| f64::from(f32_of(&x["q"][k]))).collect();
        let roll =
            (2.0 * (q[0] * q[1] + q[2] * q[3])).atan2(1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2])).to_degrees();
        let i = tel.partition_point(|p| p.0 < t).min(tel.len() - 1);
        let step = if t >= 12.2 {
            5.0
        } else if t < 11.8 {
            0.0
        } else {
            continue;
        };
        assert!(
            (roll - tel[i].1 - step).abs() < 0.5,
            "at {t} s: q's roll {roll}°, telemetry {}° + {step}°",
            tel[i].1
        );
        checked += 1;
    }
    assert!(checked > 200);
    // The link loss: 3 s after the last heartbeat, and the estimates go on.
    assert_eq!(m["link_losses"].as_u64(), Some(1), "{m}");
    let lost_at = m["first_link_loss_s"].as_f64().unwrap();
    // The last heartbeat went out at 15 s (1 Hz): lost 3 s later, within 3 s of the stop.
    assert!(lost_at > 17.9 && lost_at <= 19.0, "link loss reported at {lost_at} s");
    let after_loss = odo.iter().filter(|o| o["rx_s"].as_f64().unwrap() > lost_at + 1.0).count();
    assert!(after_loss >= 30, "{after_loss} ODOMETRY after the loss");
    eprintln!(
        "VO scale ×{:.3} (want ×{want:.3}); first disagreement {first:.2} s; loss at {lost_at:.2} s",
        after / before
    );
}

/// An operator's position fix forces a filter reset, end to end (ArduPilot profile). The run
/// starts 100 m north of where the vehicle is (a wrong `--start`: the map matcher then finds
/// look-alike ground near the wrong start, and the estimate stays about 100 m off). A ground
/// station (system 255, component 190, through the vehicle) sends
/// MAV_CMD_EXTERNAL_POSITION_ESTIMATE at 5 s with accuracy NaN, refused (COMMAND_ACK DENIED, no
/// reset), and at 8 s with the truth's position and σ 3 m: acknowledged ACCEPTED, the filter
/// reset once (the estimates' `resets` 0 → 1), ODOMETRY's `reset_counter` 0 before and 1 from
/// within 0.6 s after (never 2), and the estimate within 10 m of the truth from 1 s after on.
/// The flight (`--profile ardupilot`, the issue's spelling of `--mavlink-profile`) also sends
/// GPS_INPUT (`--mavlink-gps-input`): one per ODOMETRY, each on its estimate within 1e-7°, a
/// 3D fix, `horiz_accuracy` the estimate's √λmax, and its GPS week time 100 ms ± 50 ms after
/// the one before and within 5 s of this computer's UTC + 18 s.
#[test]
fn an_operators_position_fix_resets_the_filter_once() {
    let root = std::env::temp_dir().join(format!("pilotage-mavlink-reset-{}", std::process::id()));
    std::fs::remove_dir_all(&root).ok();
    let rec = root.join("rec");
    record(&rec, 250);
    let tr = truth(&rec);
    let start = format!("{:.9},{:.9}", tr[0].1 + 100.0 / 111_132.0, tr[0].2);
    let events = ["--position-estimate", "5:nan", "--position-estimate", "8:3"];
    let run = ["--profile", "ardupilot", "--mavlink-gps-input", "--start", &start];
    let f = fly(&root, &rec, "ardupilot", &events, &run);
    let m = &f.report["mavlink"];
    assert_eq!(
        (m["external_positions_accepted"].as_u64(), m["external_positions_refused"].as_u64()),
        (Some(1), Some(1)),
        "{m}"
    );
    assert_eq!(m["external_positions_applied"].as_u64(), Some(1), "{m}");
    let acks: Vec<(u64, u64, u64, u64)> = of_type(&f, "COMMAND_ACK")
        .iter()
        .map(|a| {
            let x = &a["fields"];
            let n = |k: &str| x[k].as_u64().unwrap();
            (n("command"), n("result"), n("target_system"), n("target_component"))
        })
        .collect();
    // MAV_RESULT_DENIED is 2, MAV_RESULT_ACCEPTED 0.
    assert_eq!(acks, [(43003, 2, 255, 190), (43003, 0, 255, 190)]);
    let err = |e: &Value| {
        let t = e["t"].as_f64().unwrap();
        let (lat, lon) = (
            e["estimate"]["lat"].as_f64().unwrap().to_degrees(),
            e["estimate"]["lon"].as_f64().unwrap().to_degrees(),
        );
        (t, ate(&[(t, lat, lon)], &tr), e["resets"].as_u64().unwrap())
    };
    let errs: Vec<(f64, f64, u64)> = f.estimates.iter().map(err).collect();
    let before: Vec<_> = errs.iter().filter(|e| (2.0..5.0).contains(&e.0)).collect();
    assert!(before.iter().all(|e| e.1 > 50.0 && e.2 == 0), "the wrong start held: {before:?}");
    let first_reset = errs.iter().find(|e| e.2 > 0).expect("no reset");
    // The frame after the command's arrival: 8.0 s, or one before it if the navigator lags.
    assert!((7.8..8.6).contains(&first_reset.0), "reset at {first_reset:?}");
    let after: Vec<_> = errs.iter().filter(|e| e.0 >= first_reset.0 + 1.0).collect();
    assert!(after.len() > 100 && after.iter().all(|e| e.1 < 10.0 && e.2 == 1), "after the reset: {after:?}");
    let counters: Vec<(f64, u64)> = of_type(&f, "ODOMETRY")
        .iter()
        .map(|o| (o["rx_s"].as_f64().unwrap(), o["fields"]["reset_counter"].as_u64().unwrap()))
        .collect();
    let step = counters.iter().position(|c| c.1 == 1).expect("reset_counter never 1");
    assert!(
        counters[..step].iter().all(|c| c.1 == 0) && counters[step..].iter().all(|c| c.1 == 1),
        "{counters:?}"
    );
    assert!((8.0..8.6).contains(&counters[step].0), "reset_counter 1 first at {} s", counters[step].0);
    let gps = of_type(&f, "GPS_INPUT");
    let held = m["poses_held"].as_u64().unwrap() as usize;
    assert_eq!(gps.len(), counters.len(), "one GPS_INPUT per ODOMETRY");
    let week_s = |g: &Value| {
        g["fields"]["time_week"].as_f64().unwrap() * 604_800.0
            + g["fields"]["time_week_ms"].as_f64().unwrap() * 1e-3
    };
    let now_gps = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs_f64()
        - 315_964_800.0
        + 18.0;
    assert!((week_s(gps.last().unwrap()) - now_gps).abs() < 5.0, "GPS time {} vs {now_gps}", week_s(gps[0]));
    for (i, (g, e)) in gps.iter().zip(&f.estimates[held..]).enumerate() {
        let x = &g["fields"];
        let (lat, lon) = (x["lat"].as_f64().unwrap() * 1e-7, x["lon"].as_f64().unwrap() * 1e-7);
        let (el, eo) = (
            e["estimate"]["lat"].as_f64().unwrap().to_degrees(),
            e["estimate"]["lon"].as_f64().unwrap().to_degrees(),
        );
        assert!(
            (lat - el).abs() <= 1e-7 && (lon - eo).abs() <= 1e-7,
            "GPS_INPUT {i}: {lat} {lon} vs {el} {eo}"
        );
        assert_eq!(x["fix_type"].as_u64(), Some(3), "{x}");
        let pc = &e["position_cov"];
        let cov = [
            [pc[0][0].as_f64().unwrap(), pc[0][1].as_f64().unwrap()],
            [pc[1][0].as_f64().unwrap(), pc[1][1].as_f64().unwrap()],
        ];
        assert_eq!(f32_of(&x["horiz_accuracy"]), sigma_max(&cov) as f32, "GPS_INPUT {i}");
        if i > 0 {
            let dt = week_s(g) - week_s(gps[i - 1]);
            assert!((dt - 0.1).abs() <= 0.05, "GPS_INPUT {i}: {dt} s after the one before");
        }
    }
    eprintln!(
        "kidnapped: error {:.1}–{:.1} m before; reset at {:.2} s (ODOMETRY {:.2} s); after: max {:.2} m",
        before.iter().map(|e| e.1).fold(f64::INFINITY, f64::min),
        before.iter().map(|e| e.1).fold(0.0, f64::max),
        first_reset.0,
        counters[step].0,
        after.iter().map(|e| e.1).fold(0.0, f64::max)
    );
}

/// A wrong endpoint, a missing key file, a non-finite start altitude or an NMEA path that
/// cannot be opened stops `run` before it navigates, naming the flag and the value.
#[test]
fn bad_link_arguments_are_named() {
    let root = std::env::temp_dir().join(format!("pilotage-mavlink-bad-{}", std::process::id()));
    std::fs::remove_dir_all(&root).ok();
    let rec = root.join("rec");
    record(&rec, 3);
    for (args, want) in [
        (vec!["--mavlink", "udpout:127.0.0.1"], "no port"),
        (vec!["--mavlink", "smoke:signals"], "unknown kind"),
        (
            vec!["--mavlink", "udpout:127.0.0.1:14550", "--mavlink-key", "/nonexistent/key"],
            "/nonexistent/key",
        ),
        (vec!["--mavlink", "udpout:127.0.0.1:14550", "--start-alt-msl", "nan"], "--start-alt-msl NaN"),
        (vec!["--nmea", "/nonexistent/dir/out.nmea"], "--nmea /nonexistent/dir/out.nmea"),
        (
            vec!["--mavlink", "udpout:127.0.0.1:14550", "--mavlink-profile", "px4", "--mavlink-gps-input"],
            "PX4 does not read GPS_INPUT",
        ),
    ] {
        let o = pilotage().arg("run").arg("--input").arg(&rec).args(&args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(want), "{args:?}: {err}");
    }
}

/// `pilotage run --nmea FILE`: one epoch per estimate, every sentence read by pynmea2 1.19.0
/// with its checksum checked; GGA's position on the estimate's within 1e-7°, its altitude the
/// start's plus the height gained, RMC at GGA's time, and GST's semi-major axis the estimate's
/// √λmax to the 3 decimals written.
#[test]
fn nmea_epochs_carry_the_estimates() {
    let root = std::env::temp_dir().join(format!("pilotage-nmea-run-{}", std::process::id()));
    std::fs::remove_dir_all(&root).ok();
    let rec = root.join("rec");
    record(&rec, 60);
    let (config, est, nmea, report) =
        (root.join("fixed.toml"), root.join("est.jsonl"), root.join("out.nmea"), root.join("report.json"));
    std::fs::write(&config, "[nav]\nfix_latency = \"fixed\"\nfix_latency_s = 0.05\n").unwrap();
    let o = pilotage()
        .args(["run", "--format", "jsonl", "--start-alt-msl", "1600", "--input"])
        .arg(&rec)
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(&est)
        .arg("--nmea")
        .arg(&nmea)
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!((r["nmea_epochs"].as_u64(), r["nmea_dropped"].as_u64()), (Some(60), Some(0)), "{r}");
    let script = r#"
import sys, pynmea2
for line in open(sys.argv[1], newline=''):
    m = pynmea2.parse(line.strip(), check=True)
    t = m.sentence_type
    if t == 'GGA':
        gga = m.timestamp
        print(repr(m.latitude), repr(m.longitude), m.altitude)
    elif t == 'RMC':
        print((m.timestamp == gga) * 1)
    elif t == 'GST':
        print(m.std_dev_major)
"#;
    let v = crate::common::python_numbers(script, &[nmea.as_os_str()]);
    assert_eq!(v.len(), 60 * 5);
    let estimates: Vec<Value> =
        std::fs::read_to_string(&est).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let h: Vec<f64> = std::fs::read_to_string(rec.join("telemetry.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(4).unwrap().parse().unwrap())
        .collect();
    for (i, (n, e)) in v.chunks(5).zip(&estimates).enumerate() {
        let (lat, lon) = (
            e["estimate"]["lat"].as_f64().unwrap().to_degrees(),
            e["estimate"]["lon"].as_f64().unwrap().to_degrees(),
        );
        assert!((n[0] - lat).abs() < 1e-7 && (n[1] - lon).abs() < 1e-7, "epoch {i}: {n:?} vs {lat} {lon}");
        assert!((n[2] - (1600.0 + h[i] - h[0])).abs() < 0.006, "epoch {i}: altitude {}", n[2]);
        assert_eq!(n[3], 1.0, "epoch {i}: RMC's time is GGA's");
        let pc = &e["position_cov"];
        let cov = [
            [pc[0][0].as_f64().unwrap(), pc[0][1].as_f64().unwrap()],
            [pc[1][0].as_f64().unwrap(), pc[1][1].as_f64().unwrap()],
        ];
        assert!((n[4] - sigma_max(&cov)).abs() < 0.0006, "epoch {i}: GST {} vs {}", n[4], sigma_max(&cov));
    }
}

/// Children killed when the test ends, whichever way it ends.
struct Reaped(Vec<std::process::Child>);

impl Drop for Reaped {
    fn drop(&mut self) {
        for c in &mut self.0 {
            c.kill().ok();
            c.wait().ok();
        }
    }
}

/// Debian's gpsd 3.22, read-only (`-b`), reads `pilotage run --realtime --nmea` through a socat
/// PTY pair as it reads a receiver's serial port. Each TPV it reports is in mode 3 at an
/// estimate's position within 1e-7° (gpsd prints 9 decimals); its `epx`/`epy` (gpsd's
/// driver_nmea0183.c takes them from GBS, 1σ) are the estimate's √P_ee and √P_nn, which GST
/// states too, to the 3 decimals written; and gpsd's GST report is the estimate's ellipse.
/// gpsd may miss the epochs before it has synchronised to the stream, at most 10 of the 60.
#[test]
fn gpsd_reads_the_nmea_stream_as_a_receiver() {
    let root = std::env::temp_dir().join(format!("pilotage-gpsd-{}", std::process::id()));
    std::fs::remove_dir_all(&root).ok();
    let rec = root.join("rec");
    record(&rec, 60);
    let (ours, theirs) = (root.join("pty-pilotage"), root.join("pty-gpsd"));
    let mut kids = Reaped(Vec::new());
    kids.0.push(
        Command::new("socat")
            .arg(format!("pty,raw,echo=0,link={}", ours.display()))
            .arg(format!("pty,raw,echo=0,link={}", theirs.display()))
            .stderr(Stdio::null())
            .spawn()
            .expect("socat (Debian's, scripts/setup)"),
    );
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    while !(ours.exists() && theirs.exists()) {
        assert!(std::time::Instant::now() < deadline, "socat made no PTY pair in 10 s");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    kids.0.push(
        Command::new("gpsd")
            .args(["-N", "-n", "-b", "-S", &port.to_string()])
            .arg(&theirs)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("gpsd (Debian's, scripts/setup)"),
    );
    let stream = loop {
        match std::net::TcpStream::connect(("127.0.0.1", port)) {
            Ok(s) => break s,
            Err(e) => {
                assert!(std::time::Instant::now() < deadline, "gpsd on port {port}: {e}");
                std::thread::sleep(std::time::Duration::from_millis(50));
            }
        }
    };
    use std::io::Write;
    (&stream).write_all(b"?WATCH={\"enable\":true,\"json\":true};\n").unwrap();
    stream.set_read_timeout(Some(std::time::Duration::from_secs(3))).unwrap();
    let reader = std::thread::spawn(move || {
        // Until gpsd has been silent for 3 s after the run.
        let mut reports = Vec::new();
        for line in BufReader::new(stream).lines() {
            let Ok(line) = line else { break };
            match serde_json::from_str::<Value>(&line) {
                Ok(v) => reports.push(v),
                // gpsd 3.22 prints the attitude it takes from HDT as broken JSON (",,", a missing
                // comma, fields it never set): its own bug, in a report this test does not read.
                Err(_) if line.starts_with("{\"class\":\"ATT\"") => {}
                Err(e) => panic!("gpsd: {e}: {line}"),
            }
        }
        reports
    });
    let est = root.join("est.jsonl");
    let o = pilotage()
        .args(["run", "--realtime", "--format", "jsonl", "--start-alt-msl", "1600", "--input"])
        .arg(&rec)
        .arg("--out")
        .arg(&est)
        .arg("--nmea")
        .arg(&ours)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let reports = reader.join().unwrap();
    let text: String = reports.iter().map(|r| format!("{r}\n")).collect();
    std::fs::write(root.join("gpsd.jsonl"), text).unwrap();
    let estimates: Vec<Value> =
        std::fs::read_to_string(&est).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let f = |v: &Value| v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"));
    let mut matched = std::collections::BTreeSet::new();
    let mut last = std::collections::BTreeMap::new();
    for tpv in reports.iter().filter(|r| r["class"] == "TPV" && r["lat"].is_number()) {
        assert_eq!(tpv["mode"], 3, "{tpv}");
        let (lat, lon) = (f(&tpv["lat"]), f(&tpv["lon"]));
        let (i, e) = estimates
            .iter()
            .enumerate()
            .min_by(|a, b| {
                let d = |e: &Value| {
                    (f(&e["estimate"]["lat"]).to_degrees() - lat).abs()
                        + (f(&e["estimate"]["lon"]).to_degrees() - lon).abs()
                };
                d(a.1).total_cmp(&d(b.1))
            })
            .unwrap();
        let (elat, elon) = (f(&e["estimate"]["lat"]).to_degrees(), f(&e["estimate"]["lon"]).to_degrees());
        assert!(
            (lat - elat).abs() < 1e-7 && (lon - elon).abs() < 1e-7,
            "{tpv} vs estimate {i}: {elat} {elon}"
        );
        matched.insert(i);
        // gpsd reports a TPV as each sentence of an epoch adds to it; the epoch's last one
        // carries GBS's errors.
        if let Some(t) = tpv["time"].as_str() {
            last.insert(t.to_string(), (i, tpv));
        }
    }
    assert!(matched.len() >= 50 && last.len() >= 50, "gpsd reported {} of the 60 epochs", last.len());
    for (i, tpv) in last.values() {
        let pc = &estimates[*i]["position_cov"];
        let (sn, se) = (f(&pc[0][0]).sqrt(), f(&pc[1][1]).sqrt());
        assert!(
            (f(&tpv["epy"]) - sn).abs() < 0.0006 && (f(&tpv["epx"]) - se).abs() < 0.0006,
            "{tpv} vs estimate {i}: σ north {sn}, σ east {se}"
        );
    }
    let mut gst_seen = 0;
    for gst in reports.iter().filter(|r| r["class"] == "GST") {
        let Some(&(i, _)) = gst["time"].as_str().and_then(|t| last.get(t)) else { continue };
        let pc = &estimates[i]["position_cov"];
        let cov = [[f(&pc[0][0]), f(&pc[0][1])], [f(&pc[1][0]), f(&pc[1][1])]];
        assert!((f(&gst["major"]) - sigma_max(&cov)).abs() < 0.0006, "{gst} vs estimate {i}");
        assert!((f(&gst["lat"]) - cov[0][0].sqrt()).abs() < 0.0006, "{gst} vs estimate {i}");
        gst_seen += 1;
    }
    assert!(gst_seen >= 50, "gpsd's GST matched {gst_seen} epochs");
}

/// A flood on the inbound link: 10 000 datagrams/s for 5 s (valid frames, wrong CRCs, unknown
/// ids, frames cut short and random bytes, in turn) while the flight goes on. `run` neither
/// fails nor stalls: ODOMETRY keeps 10 Hz ± 10% through the flood, and each kind of bad input
/// is counted (at least 95% of what was sent: the kernel may drop datagrams under the flood).
#[test]
fn a_flood_of_bad_input_neither_stalls_nor_goes_uncounted() {
    let root = std::env::temp_dir().join(format!("pilotage-mavlink-flood-{}", std::process::id()));
    std::fs::remove_dir_all(&root).ok();
    let rec = root.join("rec");
    record(&rec, 200);
    let f = fly(&root, &rec, "px4", &["--flood", "6:5"], &["--mavlink-profile", "px4"]);
    let m = &f.report["mavlink"];
    let sent = &f.counters["flood"];
    let n = |v: &Value| v.as_u64().unwrap() as f64;
    assert!(n(&sent["valid"]) >= 45_000.0 / 5.0, "the flood was short: {sent}");
    let odo: Vec<f64> = of_type(&f, "ODOMETRY").iter().map(|o| o["rx_s"].as_f64().unwrap()).collect();
    let during = odo.iter().filter(|&&t| (6.5..10.5).contains(&t)).count();
    assert!((36..=44).contains(&during), "{during} ODOMETRY in the 4 s of the flood");
    assert!(n(&m["inbound_crc_errors"]) >= 0.95 * n(&sent["bad_crc"]), "{m} {sent}");
    assert!(n(&m["inbound_unknown_ids"]) >= 0.95 * n(&sent["unknown_id"]), "{m} {sent}");
    assert!(n(&m["inbound_truncated"]) >= 0.95 * n(&sent["truncated"]), "{m} {sent}");
    assert!(n(&m["inbound_frames"]) >= 0.95 * n(&sent["valid"]), "{m} {sent}");
    assert!(n(&m["inbound_garbage_bytes"]) >= 0.95 * 40.0 * n(&sent["random"]), "{m} {sent}");
    eprintln!("flood: {sent}; during it {during} ODOMETRY in 4 s; {m}");
}
