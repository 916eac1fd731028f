//! The MAVLink frames: what each field carries, read back by the `mavlink` crate's own parser.

use mavlink::dialects::common::{MavFrame, MavMessage};
use mavlink::{MAVLinkV2MessageRaw, Message, SigningConfig, SigningData};
use pilotage_link::mav::{self, Encoder, MavConfig, MavError, Origin, Pose, Profile, TimeSync, urt};
use pilotage_link::{Quality, Solution};

const ORIGIN: Origin = Origin { lat_deg: 40.140846, lon_deg: -105.144393, alt_msl_m: 1510.0 };

pub fn pose(lat_deg: f64, lon_deg: f64, heading_deg: f64) -> Pose {
    Pose {
        solution: Solution {
            utc_s: 1_798_131_052.37,
            lat_deg,
            lon_deg,
            alt_msl_m: 1610.0,
            vel_n: 3.0,
            vel_e: 11.0,
            heading_rad: heading_deg.to_radians(),
            cov_ne: [[4.0, 1.2], [1.2, 1.0]],
            var_alt: 2.25,
            quality: Quality::Valid,
        },
        exposure_us: 5_000_000,
        roll_rad: 0.0,
        pitch_rad: 0.0,
        var_heading: 0.01f64.powi(2),
        cov_vel_ne: [[0.04, 0.0], [0.0, 0.09]],
        resets: 0,
    }
}

/// The frame parsed back: header, message, and whether its CRC held.
fn parse(bytes: &[u8]) -> (u8, u8, u8, MavMessage) {
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.as_mut_slice()[..bytes.len()].copy_from_slice(bytes);
    assert_eq!(bytes[0], 0xFD, "MAVLink 2 frames start with 0xFD");
    assert!(raw.has_valid_crc::<MavMessage>(), "CRC");
    let msg = MavMessage::parse(mavlink::MavlinkVersion::V2, raw.message_id(), raw.payload()).unwrap();
    (raw.sequence(), raw.system_id() as u8, raw.component_id(), msg)
}

/// The upper triangle's indices of the diagonal: what ArduPilot sums and PX4 reads.
#[test]
fn the_covariance_diagonal_sits_where_the_autopilots_read_it() {
    assert_eq!([0, 1, 2, 3, 4, 5].map(|i| urt(i, i)), [0, 6, 11, 15, 18, 20]);
    assert_eq!(urt(0, 5), 5);
    assert_eq!(urt(4, 5), 19);
}

/// ArduPilot's 1e-7° is 0.011131884502145034 m (its LOCATION_SCALING_FACTOR); PX4's
/// azimuthal equidistant projection keeps the great-circle distance from the origin (the
/// haversine on its 6 371 km sphere) and its bearing; both invert to within 1e-9° over 20 km.
#[test]
fn each_profile_projects_as_its_autopilot_does() {
    let (n, e) = Profile::ArduPilot.local_ne(&ORIGIN, ORIGIN.lat_deg + 0.1, ORIGIN.lon_deg);
    assert!((n - 0.011131884502145034e6).abs() < 1e-6 && e == 0.0, "{n} {e}");
    let (lat, lon) = (40.21, -105.02);
    let (n, e) = Profile::Px4.local_ne(&ORIGIN, lat, lon);
    let (p1, p2) = (ORIGIN.lat_deg.to_radians(), lat.to_radians());
    let dl = (lon - ORIGIN.lon_deg).to_radians();
    let h = ((p2 - p1) / 2.0).sin().powi(2) + p1.cos() * p2.cos() * (dl / 2.0).sin().powi(2);
    let d = 2.0 * mav::PX4_EARTH_RADIUS_M * h.sqrt().asin();
    assert!((n.hypot(e) - d).abs() < 1e-6, "{} vs {d}", n.hypot(e));
    let bearing = (dl.sin() * p2.cos()).atan2(p1.cos() * p2.sin() - p1.sin() * p2.cos() * dl.cos());
    assert!((e.atan2(n) - bearing).abs() < 1e-12);
    for profile in [Profile::Px4, Profile::ArduPilot] {
        for (dn, de) in [(15_000.0, -12_000.0), (-3.0, 0.5), (0.0, 0.0), (-14_000.0, 14_000.0)] {
            let (lat, lon) = profile.global(&ORIGIN, dn, de);
            let (n, e) = profile.local_ne(&ORIGIN, lat, lon);
            assert!((n - dn).abs() < 1e-4 && (e - de).abs() < 1e-4, "{profile:?}: {n} {e} for {dn} {de}");
        }
    }
}

/// ODOMETRY for each profile: its frame pair, the unit quaternion whose yaw is the heading,
/// the body velocity that `q` rotates back to the estimate's NED velocity, the conservative
/// √λmax horizontal σ on both axes (λmax of [[4, 1.2], [1.2, 1]] is 4.4), the altitude and
/// heading variances, unknown entries NaN for PX4 and 0 for ArduPilot, and quality 100.
#[test]
fn odometry_carries_the_estimate_in_each_profiles_frames() {
    for profile in [Profile::Px4, Profile::ArduPilot] {
        let mut enc = Encoder::new(MavConfig::new(profile));
        assert_eq!(enc.odometry(&pose(40.15, -105.14, 95.0)).unwrap_err(), MavError::NoOrigin);
        enc.origin(ORIGIN, 1_000).unwrap();
        let mut p = pose(40.15, -105.14, 95.0);
        p.roll_rad = 0.05;
        p.pitch_rad = -0.03;
        let bytes = enc.odometry(&p).unwrap();
        let (seq, sys, comp, msg) = parse(&bytes);
        assert_eq!((seq, sys, comp), (2, 1, 197), "after the two origin frames");
        let MavMessage::ODOMETRY(o) = msg else { panic!("{msg:?}") };
        let want_frame = if profile == Profile::Px4 {
            MavFrame::MAV_FRAME_LOCAL_NED
        } else {
            MavFrame::MAV_FRAME_LOCAL_FRD
        };
        assert_eq!((o.frame_id, o.child_frame_id), (want_frame, MavFrame::MAV_FRAME_BODY_FRD));
        let q = o.q.map(f64::from);
        assert!((q.iter().map(|v| v * v).sum::<f64>() - 1.0).abs() < 1e-6);
        let [w, x, y, z] = q;
        let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
        let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
        assert!((yaw.to_degrees() - 95.0).abs() < 1e-4 && (roll - 0.05).abs() < 1e-6, "{yaw} {roll}");
        // q · v_body = v_NED, as ArduPilot rotates it.
        let r = |v: [f64; 3]| {
            let (vx, vy, vz) = (v[0], v[1], v[2]);
            [
                (1.0 - 2.0 * (y * y + z * z)) * vx + 2.0 * (x * y - w * z) * vy + 2.0 * (x * z + w * y) * vz,
                2.0 * (x * y + w * z) * vx + (1.0 - 2.0 * (x * x + z * z)) * vy + 2.0 * (y * z - w * x) * vz,
                2.0 * (x * z - w * y) * vx + 2.0 * (y * z + w * x) * vy + (1.0 - 2.0 * (x * x + y * y)) * vz,
            ]
        };
        let v = r([o.vx, o.vy, o.vz].map(f64::from));
        assert!((v[0] - 3.0).abs() < 1e-5 && (v[1] - 11.0).abs() < 1e-5 && v[2].abs() < 1e-5, "{v:?}");
        let (n, e) = profile.local_ne(&ORIGIN, 40.15, -105.14);
        assert_eq!((o.x, o.y, o.z), (n as f32, e as f32, -100.0));
        let c = o.pose_covariance;
        let lmax = 2.5 + (2.25f64 + 1.44).sqrt();
        assert_eq!((c[0], c[6], c[11], c[20]), (lmax as f32, lmax as f32, 2.25, 1e-4));
        let unknown = |v: f32| if profile == Profile::Px4 { v.is_nan() } else { v == 0.0 };
        assert!(unknown(c[15]) && unknown(c[18]), "{c:?}");
        assert!(
            [1, 2, 3, 4, 5, 7, 8, 9, 10, 12, 13, 14, 16, 17, 19].iter().all(|&i| c[i] == 0.0),
            "the cross terms are dropped: {c:?}"
        );
        assert_eq!((o.velocity_covariance[0], o.velocity_covariance[6]), (0.09, 0.09));
        assert!(o.rollspeed.is_nan() && o.pitchspeed.is_nan() && o.yawspeed.is_nan());
        assert_eq!((o.quality, o.reset_counter), (100, 0));
        assert_eq!(o.time_usec, 5_000_000, "the exposure, on our clock");
    }
}

/// The reset counter follows the filter's resets modulo 256, the quality its health.
#[test]
fn reset_counter_and_quality_follow_the_filter() {
    let mut enc = Encoder::new(MavConfig::new(Profile::Px4));
    enc.origin(ORIGIN, 0).unwrap();
    for (resets, quality, want) in
        [(0, Quality::Valid, 100), (1, Quality::DeadReckoning, 50), (257, Quality::Invalid, -1)]
    {
        let mut p = pose(40.15, -105.14, 10.0);
        p.resets = resets;
        p.solution.quality = quality;
        let o = enc.odometry_message(&p).unwrap();
        assert_eq!((o.reset_counter, o.quality), ((resets % 256) as u8, want));
    }
}

/// Bad poses are refused, naming the field: NaN position, NaN roll, a negative heading
/// variance; a bad origin names its field too. Nothing goes out, and the sequence does not
/// advance.
#[test]
fn bad_poses_are_refused_with_the_field() {
    let mut enc = Encoder::new(MavConfig::new(Profile::ArduPilot));
    let e = enc.origin(Origin { lat_deg: f64::NAN, ..ORIGIN }, 0).unwrap_err();
    assert!(e.to_string().contains("origin.lat_deg"), "{e}");
    enc.origin(ORIGIN, 0).unwrap();
    let mut p = pose(f64::NAN, -105.14, 10.0);
    assert!(enc.odometry(&p).unwrap_err().to_string().contains("lat_deg"));
    p = pose(40.15, -105.14, 10.0);
    p.roll_rad = f64::NAN;
    assert!(enc.odometry(&p).unwrap_err().to_string().contains("roll_rad"));
    p.roll_rad = 0.0;
    p.var_heading = -1.0;
    assert!(enc.odometry(&p).unwrap_err().to_string().contains("var_heading"));
    let (seq, ..) = parse(&enc.heartbeat(false));
    assert_eq!(seq, 2, "only the two origin frames went out before");
}

/// GLOBAL_POSITION_SENSOR: lat/lon in degE7 (within 1e-7°), `eph` the √λmax σ, `epv` the
/// altitude's σ, `processing_time` from the exposure to the transmission, source VISION, the
/// configured sensor id; unhealthy when lost.
#[test]
fn global_position_sensor_carries_the_fix_for_px4s_aux_global_position() {
    let mut enc = Encoder::new(MavConfig::new(Profile::Px4));
    let mut p = pose(40.123_456_78, -105.987_654_32, 10.0);
    let (_, _, _, msg) = parse(&enc.global_position(&p, 5_083_000).unwrap());
    let MavMessage::GLOBAL_POSITION_SENSOR(g) = msg else { panic!("{msg:?}") };
    assert_eq!((g.lat, g.lon), (401_234_568, -1_059_876_543));
    assert_eq!(g.processing_time, 83_000);
    assert_eq!(g.time_usec, 5_083_000);
    assert!((f64::from(g.eph) - (2.5 + 3.69f64.sqrt()).sqrt()).abs() < 1e-6 && g.epv == 1.5);
    assert_eq!((g.id, g.source as u8, g.flags.bits()), (1, 2, 0));
    p.solution.quality = Quality::Invalid;
    let (_, _, _, msg) = parse(&enc.global_position(&p, 5_083_000).unwrap());
    let MavMessage::GLOBAL_POSITION_SENSOR(g) = msg else { panic!() };
    assert_eq!(g.flags.bits(), 1, "GLOBAL_POSITION_UNHEALTHY");
}

/// GPS_INPUT for ArduPilot: a 3D fix; 2D with the altitude ignored when it is unknown; no fix
/// when lost; VDOP and the vertical accuracy ignored without an altitude variance; a heading
/// of north as 36000 cdeg (0 is "no yaw" to ArduPilot); a time before the GPS epoch refused
/// by name, nothing sent.
#[test]
fn gps_input_states_each_quality_and_what_is_unknown() {
    use mavlink::dialects::common::{GpsFixType, GpsInputIgnoreFlags as F};
    let mut enc = Encoder::new(MavConfig::new(Profile::ArduPilot));
    let read = |enc: &mut Encoder, p: &Pose| {
        let (_, _, _, msg) = parse(&enc.gps_input(p).unwrap());
        let MavMessage::GPS_INPUT(g) = msg else { panic!("{msg:?}") };
        g
    };
    let mut p = pose(40.123_456_78, -105.987_654_32, 0.0);
    let g = read(&mut enc, &p);
    assert_eq!(
        (g.lat, g.lon, g.fix_type, g.yaw),
        (401_234_568, -1_059_876_543, GpsFixType::GPS_FIX_TYPE_3D_FIX, 36000)
    );
    assert_eq!(g.ignore_flags, F::GPS_INPUT_IGNORE_FLAG_VEL_VERT);
    assert_eq!((g.alt, g.vert_accuracy, g.vn, g.ve), (1610.0, 1.5, 3.0, 11.0));
    p.solution.heading_rad = 270f64.to_radians();
    p.solution.alt_msl_m = f64::NAN;
    p.solution.var_alt = f64::NAN;
    let g = read(&mut enc, &p);
    assert_eq!((g.fix_type, g.yaw), (GpsFixType::GPS_FIX_TYPE_2D_FIX, 27000));
    let want = F::GPS_INPUT_IGNORE_FLAG_VEL_VERT
        | F::GPS_INPUT_IGNORE_FLAG_ALT
        | F::GPS_INPUT_IGNORE_FLAG_VDOP
        | F::GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY;
    assert_eq!(g.ignore_flags, want);
    p.solution.quality = Quality::Invalid;
    assert_eq!(read(&mut enc, &p).fix_type, GpsFixType::GPS_FIX_TYPE_NO_FIX);
    p.solution.utc_s = 315_964_800.0 - 100.0;
    let e = enc.gps_input(&p).unwrap_err();
    assert!(e.to_string().contains("solution.utc_s"), "{e}");
    let (seq, ..) = parse(&enc.heartbeat(false));
    assert_eq!(seq, 3, "only the three GPS_INPUT frames went out before");
}

/// Signed frames verify with the key and fail with another; the sequence wraps at 256.
#[test]
fn signed_frames_verify_with_the_key_only() {
    let key = [7u8; 32];
    let mut config = MavConfig::new(Profile::ArduPilot);
    config.signing = Some((key, 3));
    let mut enc = Encoder::new(config);
    let good = SigningData::from_config(SigningConfig::new(key, 0, false, false));
    let wrong = SigningData::from_config(SigningConfig::new([8u8; 32], 0, false, false));
    for i in 0..300u32 {
        let bytes = enc.heartbeat(false);
        let mut raw = MAVLinkV2MessageRaw::new();
        raw.as_mut_slice()[..bytes.len()].copy_from_slice(&bytes);
        assert_eq!(raw.sequence(), (i % 256) as u8);
        assert_eq!(raw.signature_link_id(), 3);
        assert!(good.verify_signature(&raw), "frame {i}");
        assert!(!wrong.verify_signature(&raw), "frame {i}");
    }
}

/// TIMESYNC against a simulated autopilot clock 3.2 s ahead, with 2 ms out and 2–40 ms back:
/// the shortest round trip's offset is held, within half its asymmetry (1 ms worst here).
#[test]
fn timesync_holds_the_offset_of_the_shortest_round_trip() {
    let mut ts = TimeSync::default();
    let offset = 3_200_000_000i64;
    let mut t = 1_000_000_000i64;
    for i in 0..40 {
        let back = 2_000_000 + (i * 7_919_000) % 38_000_000;
        let tc1 = t + 2_000_000 + offset;
        let now = t + 2_000_000 + back;
        ts.answer(t, tc1, now);
        t += 1_000_000_000;
    }
    let got = ts.offset_ns().unwrap();
    assert!((got - offset).abs() <= 1_000_000, "{got}");
    assert!(ts.round_trip_ns().unwrap() <= 4_000_000 + 7_919_000);
    assert_eq!(TimeSync::default().answer(10, 0, 20), None, "tc1 0 is a request, not an answer");
}

/// Every message id the encoder sends has the CRC extra of the common dialect's XML.
#[test]
fn crc_extras_are_the_common_dialects() {
    // pymavlink 2.4.50's mavlink_map has the same (HEARTBEAT 50, SET_GPS_GLOBAL_ORIGIN 41,
    // COMMAND_INT 158, TIMESYNC 34, GLOBAL_POSITION_SENSOR 158, ODOMETRY 91).
    for (id, extra) in [(0u32, 50u8), (48, 41), (75, 158), (111, 34), (296, 158), (331, 91)] {
        assert_eq!(MavMessage::extra_crc(id), extra, "message {id}");
    }
}
