#![allow(deprecated)] // SET_GPS_GLOBAL_ORIGIN, superseded but what the stacks still handle
//! The link: endpoints and keys read or refused with the reason, and one session over UDP on
//! 127.0.0.1 against a socket playing the autopilot.

use mavlink::dialects::common::*;
use mavlink::{MAVLinkV2MessageRaw, MavHeader};
use pilotage_link::inbound::Parser;
use pilotage_link::mav::{Pose, Profile};
use pilotage_link::session::{Endpoint, LinkConfig, MavLink, ProfileChoice, read_key};
use pilotage_link::{Quality, Solution};
use std::net::UdpSocket;
use std::time::{Duration, Instant};

#[test]
fn endpoints_are_read_or_refused_with_the_reason() {
    assert_eq!("udpout:127.0.0.1:14550".parse(), Ok(Endpoint::UdpOut("127.0.0.1:14550".into())));
    assert_eq!("udpin:0.0.0.0:14550".parse(), Ok(Endpoint::UdpIn("0.0.0.0:14550".into())));
    assert_eq!("tcp:localhost:5760".parse(), Ok(Endpoint::Tcp("localhost:5760".into())));
    assert_eq!("serial:/dev/ttyACM0:921600".parse(), Ok(Endpoint::Serial("/dev/ttyACM0".into(), 921_600)));
    assert_eq!("/dev/ttyS1".parse(), Ok(Endpoint::Serial("/dev/ttyS1".into(), 57_600)));
    for (bad, why) in [
        ("udpout:127.0.0.1", "no port"),
        ("udpout:127.0.0.1:99999", "port"),
        ("tcp::5760", "no host"),
        ("serial:/dev/ttyS1:fast", "baud"),
        ("serial:/dev/ttyS1:0", "baud rate is 0"),
        ("http://x", "unknown kind"),
    ] {
        let e = bad.parse::<Endpoint>().unwrap_err();
        assert!(e.contains(why) && e.contains(bad), "{bad}: {e}");
    }
}

#[test]
fn keys_are_hex_raw_or_a_passphrase() {
    let dir = std::env::temp_dir().join(format!("pilotage-keys-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let hex = dir.join("hex");
    std::fs::write(&hex, format!("{}\n", "ab".repeat(32))).unwrap();
    assert_eq!(read_key(&hex), Ok([0xAB; 32]));
    let raw = dir.join("raw");
    std::fs::write(&raw, [3u8; 32]).unwrap();
    assert_eq!(read_key(&raw), Ok([3u8; 32]));
    // MAVProxy's `signing setup PASSPHRASE`: SHA-256 of the passphrase.
    let pass = dir.join("pass");
    std::fs::write(&pass, "correct horse\n").unwrap();
    let want: [u8; 32] = {
        use sha2::Digest;
        sha2::Sha256::digest(b"correct horse").into()
    };
    assert_eq!(read_key(&pass), Ok(want));
    let empty = dir.join("empty");
    std::fs::write(&empty, "").unwrap();
    assert!(read_key(&empty).unwrap_err().contains("empty"));
    assert!(read_key(&dir.join("missing")).unwrap_err().contains("missing"));
}

fn autopilot_frame(seq: u8, msg: &MavMessage) -> Vec<u8> {
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.serialize_message(MavHeader { system_id: 7, component_id: 1, sequence: seq }, msg);
    raw.raw_bytes().to_vec()
}

fn pose() -> Pose {
    Pose {
        solution: Solution {
            utc_s: 1_798_131_052.0,
            lat_deg: 40.14,
            lon_deg: -105.14,
            alt_msl_m: 1600.0,
            vel_n: 1.0,
            vel_e: 2.0,
            heading_rad: 0.3,
            cov_ne: [[4.0, 0.0], [0.0, 1.0]],
            var_alt: f64::NAN,
            quality: Quality::Valid,
        },
        exposure_us: 1_000,
        roll_rad: 0.0,
        pitch_rad: 0.0,
        var_heading: 1e-4,
        cov_vel_ne: [[0.01, 0.0], [0.0, 0.01]],
        resets: 0,
    }
}

/// `auto` against an ArduPilot on system 7: before its HEARTBEAT, our HEARTBEAT goes out and
/// poses are held; after it, the profile is ArduPilot, the streams are requested of system 7,
/// its TIMESYNC request is answered with our clock, and poses go out with the origin first.
#[test]
fn a_session_learns_the_autopilot_and_answers_it() {
    let ap = UdpSocket::bind("127.0.0.1:0").unwrap();
    ap.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
    let ep = Endpoint::UdpOut(ap.local_addr().unwrap().to_string());
    let mut link = MavLink::open(LinkConfig::new(ep, ProfileChoice::Auto)).unwrap();
    link.poll().unwrap();
    link.send_pose(&pose()).unwrap();
    assert_eq!((link.profile(), link.stats().poses_held), (None, 1));
    let mut buf = [0u8; 2048];
    let (n, us) = ap.recv_from(&mut buf).unwrap();
    let mut parser = Parser::new(None);
    let mut got = Vec::new();
    parser.datagram(&buf[..n], &mut got);
    assert!(
        matches!(&got[0].message, MavMessage::HEARTBEAT(h) if h.mavtype == MavType::MAV_TYPE_ONBOARD_CONTROLLER)
    );
    let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    });
    ap.send_to(&autopilot_frame(0, &hb), us).unwrap();
    let req =
        MavMessage::TIMESYNC(TIMESYNC_DATA { tc1: 0, ts1: 123_456, target_system: 0, target_component: 0 });
    ap.send_to(&autopilot_frame(1, &req), us).unwrap();
    let deadline = Instant::now() + Duration::from_secs(2);
    while link.profile().is_none() && Instant::now() < deadline {
        link.poll().unwrap();
        std::thread::sleep(Duration::from_millis(2));
    }
    assert_eq!(link.profile(), Some(Profile::ArduPilot));
    link.send_pose(&pose()).unwrap();
    let mut seen = Vec::new();
    while let Ok((n, _)) = ap.recv_from(&mut buf) {
        parser.datagram(&buf[..n], &mut got);
    }
    for r in &got {
        seen.push(match &r.message {
            MavMessage::TIMESYNC(t) => {
                if t.ts1 == 123_456 {
                    assert!(t.tc1 > 0 && t.target_system == 7, "{t:?}");
                    "answer"
                } else {
                    "request"
                }
            }
            MavMessage::COMMAND_LONG(c) => {
                assert_eq!((c.command, c.target_system), (MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, 7));
                "interval"
            }
            MavMessage::SET_GPS_GLOBAL_ORIGIN(_) => "origin",
            MavMessage::ODOMETRY(o) => {
                assert_eq!(o.frame_id, MavFrame::MAV_FRAME_LOCAL_FRD);
                "odometry"
            }
            _ => "other",
        });
    }
    for want in ["answer", "interval", "origin", "odometry"] {
        assert!(seen.contains(&want), "{want} missing from {seen:?}");
    }
    let origin = seen.iter().position(|s| *s == "origin").unwrap();
    assert!(origin < seen.iter().position(|s| *s == "odometry").unwrap());
    assert_eq!(link.stats().poses_sent, 1);
    assert!(link.alive());
}
