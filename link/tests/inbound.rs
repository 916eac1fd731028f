//! The inbound parser and the autopilot's state: frames back in any chunking, and every kind
//! of bad input skipped and counted, never a panic; the messages pilotage reads.

use mavlink::dialects::common::*;
use mavlink::{MAVLinkV1MessageRaw, MAVLinkV2MessageRaw, MavHeader, SigningConfig, SigningData};
use pilotage_link::autopilot::{AutopilotState, HeightSource, Reply};
use pilotage_link::inbound::{Parser, Received};
use pilotage_link::mav::Profile;
use proptest::prelude::*;

/// A frame as the autopilot (system 1, component 1) sends it.
fn frame(seq: u8, msg: &MavMessage) -> Vec<u8> {
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.serialize_message(MavHeader { system_id: 1, component_id: 1, sequence: seq }, msg);
    raw.raw_bytes().to_vec()
}

fn signed_frame(s: &SigningData, seq: u8, msg: &MavMessage) -> Vec<u8> {
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.serialize_message_for_signing(MavHeader { system_id: 1, component_id: 1, sequence: seq }, msg);
    s.sign_message(&mut raw);
    raw.raw_bytes().to_vec()
}

fn heartbeat(autopilot: MavAutopilot) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn attitude(i: u32) -> MavMessage {
    MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms: 20 * i,
        roll: 0.01 * i as f32,
        pitch: -0.02,
        yaw: 1.0,
        rollspeed: 0.0,
        pitchspeed: 0.0,
        yawspeed: 0.0,
    })
}

fn altitude(relative: f32, terrain: f32, clearance: f32) -> MavMessage {
    MavMessage::ALTITUDE(ALTITUDE_DATA {
        time_usec: 0,
        altitude_monotonic: 1600.0,
        altitude_amsl: 1600.0,
        altitude_local: relative,
        altitude_relative: relative,
        altitude_terrain: terrain,
        bottom_clearance: clearance,
    })
}

/// The stream of an autopilot: a heartbeat, then attitude at 50 Hz and altitude at 10 Hz.
fn stream(n: u32) -> (Vec<u8>, usize) {
    let mut bytes = frame(0, &heartbeat(MavAutopilot::MAV_AUTOPILOT_PX4));
    let mut count = 1;
    for i in 0..n {
        bytes.extend(frame((count % 256) as u8, &attitude(i)));
        count += 1;
        if i % 5 == 0 {
            bytes.extend(frame((count % 256) as u8, &altitude(100.0, f32::NAN, f32::NAN)));
            count += 1;
        }
    }
    (bytes, count)
}

/// A xorshift generator: the tests' bytes are the same on every machine.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
}

/// Every frame back, whatever the chunking of the stream (1 to 63 bytes at a time) and as
/// datagrams of whole frames; no gap, nothing skipped.
#[test]
fn every_frame_comes_back_in_any_chunking() {
    let (bytes, count) = stream(500);
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    let mut p = Parser::new(None);
    let mut out = Vec::new();
    let mut at = 0;
    while at < bytes.len() {
        let n = (1 + rng.next() % 63) as usize;
        p.push(&bytes[at..(at + n).min(bytes.len())], &mut out);
        at += n;
    }
    assert_eq!(out.len(), count);
    let c = p.counters();
    assert_eq!((c.frames, c.garbage_bytes, c.crc_errors, c.sequence_gaps), (count as u64, 0, 0, 0), "{c:?}");
    assert_eq!(c.bytes, bytes.len() as u64);
    assert!(matches!(out[1].message, MavMessage::ATTITUDE(_)));
    assert_eq!((out[1].system_id, out[1].component_id, out[1].sequence), (1, 1, 1));
}

/// Random bytes between the frames, a flipped byte in some (a CRC error), an unknown message
/// id (ArduPilot's dialect: 11000..), a MAVLink 1 frame, a frame cut off at the end of a
/// datagram: each counted as what it is; every intact frame of a known id is read. (A
/// flipped frame's bytes are skipped one by one; a start marker among them that the datagram
/// cuts off counts as truncated too, so only the cut datagram's own count is exact.)
#[test]
fn bad_input_is_skipped_and_counted() {
    let mut rng = Rng(42);
    let mut p = Parser::new(None);
    let mut out = Vec::new();
    let (mut sent, mut flipped) = (0, 0);
    let mut garbage = 0u64;
    for i in 0..400u32 {
        // Noise without start markers: exactly countable.
        let noise: Vec<u8> = (0..rng.next() % 40).map(|_| (rng.next() % 0xFD) as u8).collect();
        garbage += noise.len() as u64;
        let mut f = frame(i as u8, &attitude(i));
        if i % 37 == 5 {
            f[12] ^= 0x40; // inside the payload
            flipped += 1;
        } else {
            sent += 1;
        }
        let mut d = noise;
        d.extend(f);
        p.datagram(&d, &mut out);
    }
    // An unknown id, its CRC arbitrary, followed by a known frame in the same datagram.
    let mut unknown = frame(0, &heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA));
    unknown[7..10].copy_from_slice(&11_000u32.to_le_bytes()[..3]);
    unknown.extend(frame(1, &attitude(1)));
    p.datagram(&unknown, &mut out);
    // MAVLink 1.
    let mut v1 = MAVLinkV1MessageRaw::new();
    v1.serialize_message(MavHeader { system_id: 1, component_id: 1, sequence: 2 }, &attitude(2));
    p.datagram(v1.raw_bytes(), &mut out);
    // Cut off, and then the next datagram whole.
    let before = p.counters().truncated;
    let f = frame(3, &attitude(3));
    p.datagram(&f[..f.len() - 5], &mut out);
    assert_eq!(p.counters().truncated, before + 1);
    p.datagram(&frame(4, &attitude(4)), &mut out);
    let c = p.counters();
    assert_eq!(out.len(), sent + 3, "{c:?}");
    assert_eq!((c.crc_errors, c.unknown_ids, c.v1_frames), (flipped, 1, 1), "{c:?}");
    // A flipped frame is skipped a byte at a time: its bytes count as garbage.
    assert!(c.garbage_bytes >= garbage, "{c:?}");
}

/// One megabyte of random bytes in chunks of up to 4 KiB: no panic, nothing held beyond one
/// frame, and at most a chance frame (a start marker, a known id and a matching 16-bit CRC:
/// about 0.02 expected here).
#[test]
fn random_bytes_never_panic() {
    let mut rng = Rng(7);
    let mut p = Parser::new(None);
    let mut out = Vec::new();
    for _ in 0..256 {
        let chunk: Vec<u8> = (0..4096).map(|_| rng.next() as u8).collect();
        p.push(&chunk, &mut out);
    }
    p.datagram(&[], &mut out);
    let c = p.counters();
    assert!(out.len() <= 1, "{c:?}");
    assert_eq!(c.bytes, 256 * 4096);
}

/// With a key: frames signed with it are read, others (wrong key, unsigned, MAVLink 1) are
/// rejected and counted.
#[test]
fn signing_required_rejects_wrong_keys_and_unsigned_frames() {
    let key = [5u8; 32];
    let mut p = Parser::new(Some(key));
    let mut out = Vec::new();
    let good = SigningData::from_config(SigningConfig::new(key, 2, true, false));
    let wrong = SigningData::from_config(SigningConfig::new([6u8; 32], 2, true, false));
    for i in 0..10u8 {
        p.datagram(&signed_frame(&good, i, &attitude(u32::from(i))), &mut out);
    }
    for i in 10..15u8 {
        p.datagram(&signed_frame(&wrong, i, &attitude(0)), &mut out);
    }
    for i in 15..18u8 {
        p.datagram(&frame(i, &attitude(0)), &mut out);
    }
    let c = p.counters();
    assert_eq!(out.len(), 10);
    assert!(out.iter().all(|r| r.signed));
    assert_eq!((c.bad_signatures, c.unsigned_rejected), (5, 3), "{c:?}");
}

/// Three frames missing from a sender's sequence (and the wrap at 255) count three gaps.
#[test]
fn sequence_gaps_are_counted_per_sender() {
    let mut p = Parser::new(None);
    let mut out = Vec::new();
    for seq in (250..=255).chain(0..5).filter(|s| ![253u8, 1, 2].contains(s)) {
        p.datagram(&frame(seq, &attitude(0)), &mut out);
    }
    assert_eq!(p.counters().sequence_gaps, 3);
}

/// A flood of 50 000 messages (10 000/s for 5 s) in one go: all read, in order, nothing
/// dropped (the rate the parser sustains is in the benchmark).
#[test]
fn a_flood_is_read_whole() {
    let (bytes, count) = stream(45_000);
    assert!(count >= 50_000);
    let mut p = Parser::new(None);
    let mut out = Vec::with_capacity(count);
    for chunk in bytes.chunks(1500) {
        p.push(chunk, &mut out);
    }
    assert_eq!(out.len(), count);
    assert_eq!(p.counters().sequence_gaps, 0);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, failure_persistence: None, ..ProptestConfig::default() })]

    /// Any bytes, any chunking: no panic; every byte counted; frames never more than bytes
    /// allow.
    #[test]
    fn any_bytes_any_chunks(data in proptest::collection::vec(any::<u8>(), 0..3000), cuts in proptest::collection::vec(1usize..300, 1..40)) {
        let mut p = Parser::new(None);
        let mut out = Vec::new();
        let (mut at, mut k) = (0, 0);
        while at < data.len() {
            let n = cuts[k % cuts.len()];
            k += 1;
            p.push(&data[at..(at + n).min(data.len())], &mut out);
            at += n;
        }
        p.datagram(&[], &mut out);
        prop_assert_eq!(p.counters().bytes, data.len() as u64);
        prop_assert!(out.len() * 8 <= data.len());
    }

    /// A valid stream with random bytes spliced in anywhere: no panic, and every frame the
    /// splice did not land in is read (a false start in the junk never swallows one).
    #[test]
    fn spliced_streams(at in 0usize..2000, junk in proptest::collection::vec(any::<u8>(), 1..64)) {
        let (bytes, count) = stream(40);
        let at = at.min(bytes.len());
        let mut spliced = bytes[..at].to_vec();
        spliced.extend(&junk);
        spliced.extend(&bytes[at..]);
        let mut p = Parser::new(None);
        let mut out = Vec::new();
        p.datagram(&spliced, &mut out);
        // The splice breaks at most the frame it lands in.
        prop_assert!(out.len() + 1 >= count, "{} of {}", out.len(), count);
    }
}

fn received(message: MavMessage, system_id: u8, component_id: u8) -> Received {
    Received {
        system_id,
        component_id,
        sequence: 0,
        signed: false,
        version: mavlink::MavlinkVersion::V2,
        message,
    }
}

/// The autopilot's HEARTBEAT picks the profile and keeps the link alive for 3 s; a GCS's
/// heartbeat or another system's messages do not.
#[test]
fn the_heartbeat_picks_the_profile_and_times_the_link() {
    for (ap, want) in [
        (MavAutopilot::MAV_AUTOPILOT_PX4, Some(Profile::Px4)),
        (MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, Some(Profile::ArduPilot)),
        (MavAutopilot::MAV_AUTOPILOT_GENERIC, None),
    ] {
        let mut s = AutopilotState::default();
        let mut gcs = heartbeat(MavAutopilot::MAV_AUTOPILOT_INVALID);
        if let MavMessage::HEARTBEAT(h) = &mut gcs {
            h.mavtype = MavType::MAV_TYPE_GCS;
        }
        s.handle(&received(gcs, 255, 190), 0);
        assert_eq!(s.system_id, None);
        s.handle(&received(heartbeat(ap), 1, 1), 1_000_000);
        assert_eq!(s.profile(), want);
        assert!(s.alive(3_900_000) && !s.alive(4_100_000));
        s.handle(&received(attitude(3), 2, 1), 1_000_000);
        assert_eq!((s.attitude, s.others), (None, 1));
    }
}

/// The height: bottom clearance first, then above terrain, then above home; GLOBAL_POSITION_INT
/// only while ALTITUDE has been silent for 3 s.
#[test]
fn the_height_comes_from_the_best_source() {
    let mut s = AutopilotState::default();
    s.handle(&received(heartbeat(MavAutopilot::MAV_AUTOPILOT_PX4), 1, 1), 0);
    let gpi = |rel: i32| {
        MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
            time_boot_ms: 0,
            lat: 0,
            lon: 0,
            alt: 0,
            relative_alt: rel,
            vx: 0,
            vy: 0,
            vz: 0,
            hdg: 0,
        })
    };
    s.handle(&received(gpi(95_000), 1, 1), 10);
    assert_eq!(s.height.map(|h| (h.m, h.source)), Some((95.0, HeightSource::GlobalPositionRelative)));
    s.handle(&received(altitude(100.0, f32::NAN, f32::NAN), 1, 1), 20);
    assert_eq!(s.height.map(|h| (h.m, h.source)), Some((100.0, HeightSource::Relative)));
    s.handle(&received(gpi(90_000), 1, 1), 30);
    assert_eq!(s.height.map(|h| h.source), Some(HeightSource::Relative), "ALTITUDE is fresh");
    s.handle(&received(altitude(100.0, 97.0, f32::NAN), 1, 1), 40);
    assert_eq!(s.height.map(|h| (h.m, h.source)), Some((97.0, HeightSource::Terrain)));
    s.handle(&received(altitude(100.0, 97.0, 96.5), 1, 1), 50);
    assert_eq!(s.height.map(|h| (h.m, h.source)), Some((96.5, HeightSource::BottomClearance)));
    s.handle(&received(gpi(90_000), 1, 1), 5_000_000);
    assert_eq!(s.height.map(|h| (h.m, h.source)), Some((90.0, HeightSource::GlobalPositionRelative)));
}

/// A TIMESYNC request is answered with our clock in ns and its `ts1` echoed, to its sender;
/// an answer to ours gives the offset.
#[test]
fn timesync_requests_are_answered_and_answers_measured() {
    let mut s = AutopilotState::default();
    s.handle(&received(heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA), 1, 1), 0);
    let req = MavMessage::TIMESYNC(TIMESYNC_DATA { tc1: 0, ts1: 777, target_system: 0, target_component: 0 });
    let Some(Reply::Timesync(a)) = s.handle(&received(req, 1, 1), 2_000_000) else { panic!("no answer") };
    assert_eq!((a.tc1, a.ts1, a.target_system, a.target_component), (2_000_000_000, 777, 1, 1));
    // Ours sent at 3.0 s, answered with their 10.0 s, back at 3.004 s: offset 6.998 s.
    let ans = MavMessage::TIMESYNC(TIMESYNC_DATA {
        tc1: 10_000_000_000,
        ts1: 3_000_000_000,
        target_system: 1,
        target_component: 197,
    });
    assert!(s.handle(&received(ans, 1, 1), 3_004_000).is_none());
    assert_eq!(s.timesync.offset_ns(), Some(6_998_000_000));
}

/// MAV_CMD_EXTERNAL_POSITION_ESTIMATE from a ground station (system 255, component 190), in
/// COMMAND_INT (degE7) and COMMAND_LONG (degrees): taken and acknowledged ACCEPTED when it is
/// addressed to us (system 1, component 197, or either as 0); a position out of range or a σ
/// that is NaN, zero or negative is DENIED and not taken; another command addressed to us is
/// UNSUPPORTED; a command for another component, or a broadcast we do not take, gets no answer.
#[test]
fn an_operators_position_fix_is_taken_or_refused_and_acknowledged() {
    let cmd = MavCmd::MAV_CMD_EXTERNAL_POSITION_ESTIMATE;
    let int = |command: MavCmd, tc: u8, lat: f64, sigma: f32| {
        MavMessage::COMMAND_INT(COMMAND_INT_DATA {
            param1: 12.5,
            param2: 0.0,
            param3: sigma,
            param4: f32::NAN,
            x: (lat * 1e7).round() as i32,
            y: -1_051_437_939,
            z: f32::NAN,
            command,
            target_system: 1,
            target_component: tc,
            frame: MavFrame::MAV_FRAME_GLOBAL,
            current: 0,
            autocontinue: 0,
        })
    };
    let long = |lat: f32, lon: f32, sigma: f32| {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: 12.5,
            param2: 0.0,
            param3: sigma,
            param4: f32::NAN,
            param5: lat,
            param6: lon,
            param7: f32::NAN,
            command: cmd,
            target_system: 0,
            target_component: 197,
            confirmation: 0,
        })
    };
    let ack = |result: MavResult| {
        Some(Reply::Ack { command: cmd, result, target_system: 255, target_component: 190 })
    };
    let mut s = AutopilotState::new(1, 197);
    s.handle(&received(heartbeat(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA), 1, 1), 0);
    assert_eq!(
        s.handle(&received(int(cmd, 197, 40.1349912, 5.0), 255, 190), 10),
        ack(MavResult::MAV_RESULT_ACCEPTED)
    );
    let x = s.external_position.unwrap();
    assert!((x.lat_deg - 40.1349912).abs() < 1e-9 && (x.lon_deg + 105.1437939).abs() < 1e-9, "{x:?}");
    assert_eq!((x.at_us, x.sigma_m, x.system_id, x.component_id), (10, 5.0, 255, 190));
    assert_eq!(
        s.handle(&received(int(cmd, 0, 40.2, 3.0), 255, 190), 20),
        ack(MavResult::MAV_RESULT_ACCEPTED)
    );
    assert_eq!(s.external_position.map(|x| (x.at_us, x.sigma_m)), Some((20, 3.0)));
    assert_eq!(
        s.handle(&received(long(40.3, -105.1, 2.0), 255, 190), 30),
        ack(MavResult::MAV_RESULT_ACCEPTED)
    );
    assert!(s.external_position.is_some_and(|x| (x.lat_deg - 40.3).abs() < 1e-5 && x.at_us == 30));
    for bad in [
        int(cmd, 197, 40.1, f32::NAN),
        int(cmd, 197, 40.1, 0.0),
        int(cmd, 197, 40.1, -1.0),
        int(cmd, 197, 91.0, 5.0),
        long(40.3, f32::INFINITY, 2.0),
        long(f32::NAN, -105.1, 2.0),
    ] {
        assert_eq!(s.handle(&received(bad, 255, 190), 40), ack(MavResult::MAV_RESULT_DENIED));
    }
    assert_eq!((s.external_positions, s.external_positions_refused), (3, 6));
    assert_eq!(s.external_position.map(|x| x.at_us), Some(30), "a refused fix replaces nothing");
    let other = int(MavCmd::MAV_CMD_DO_SET_MODE, 197, 0.0, 0.0);
    assert_eq!(
        s.handle(&received(other, 255, 190), 50),
        Some(Reply::Ack {
            command: MavCmd::MAV_CMD_DO_SET_MODE,
            result: MavResult::MAV_RESULT_UNSUPPORTED,
            target_system: 255,
            target_component: 190
        })
    );
    assert_eq!(s.handle(&received(int(MavCmd::MAV_CMD_DO_SET_MODE, 0, 0.0, 0.0), 255, 190), 60), None);
    assert_eq!(s.handle(&received(int(cmd, 1, 40.1, 5.0), 255, 190), 70), None, "the autopilot's own");
    assert_eq!(s.external_positions, 3);
}

/// GPS_RAW_INT: position from degE7, σ from `h_acc` (mm), else HDOP × 3 m, else none; the fix
/// type kept for the monitor (the navigator's, tests/it/mavlink.rs, judges it).
#[test]
fn a_gnss_reading_is_taken_with_its_sigma() {
    let mut s = AutopilotState::default();
    s.handle(&received(heartbeat(MavAutopilot::MAV_AUTOPILOT_PX4), 1, 1), 0);
    let gps = |h_acc: u32, eph: u16, fix: GpsFixType| {
        MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
            time_usec: 0,
            lat: 401_400_000,
            lon: -1_051_400_000,
            alt: 0,
            eph,
            epv: 120,
            vel: 0,
            cog: 0,
            fix_type: fix,
            satellites_visible: 12,
            alt_ellipsoid: 0,
            h_acc,
            v_acc: 2500,
            vel_acc: 0,
            hdg_acc: 0,
            yaw: 0,
        })
    };
    for (h_acc, eph, fix, sigma) in [
        (1500, 80, GpsFixType::GPS_FIX_TYPE_3D_FIX, Some(1.5)),
        (0, 80, GpsFixType::GPS_FIX_TYPE_3D_FIX, Some(2.4)),
        (0, u16::MAX, GpsFixType::GPS_FIX_TYPE_NO_FIX, None),
    ] {
        s.handle(&received(gps(h_acc, eph, fix), 1, 1), 100);
        let g = s.gnss.unwrap();
        assert_eq!((g.lat_deg, g.lon_deg, g.fix_type), (40.14, -105.14, fix));
        match (g.sigma_m, sigma) {
            (Some(a), Some(b)) => assert!((a - b).abs() < 1e-9, "{a} vs {b}"),
            (a, b) => assert_eq!(a, b),
        }
    }
}
