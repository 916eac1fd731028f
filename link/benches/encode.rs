//! The outbound path per estimate: ODOMETRY and GLOBAL_POSITION_SENSOR encoded (PX4's two
//! messages), unsigned and signed, and the same sent over UDP to 127.0.0.1; ArduPilot's ODOMETRY
//! with GPS_INPUT; the NMEA epoch
//! beside them; and the inbound path: an autopilot's stream of 10 000 ATTITUDE frames parsed,
//! unsigned and signed. `cargo bench -p pilotage-link --bench encode` (figures in
//! docs/integration.md; the goal is < 20 µs per estimate).

use criterion::{Criterion, criterion_group, criterion_main};
use pilotage_link::mav::{Encoder, MavConfig, Origin, Pose, Profile};
use pilotage_link::nmea::Nmea;
use pilotage_link::{Quality, Solution};
use std::hint::black_box;
use std::net::UdpSocket;

const ORIGIN: Origin = Origin { lat_deg: 40.140846, lon_deg: -105.144393, alt_msl_m: 1510.0 };

fn pose() -> Pose {
    Pose {
        solution: Solution {
            utc_s: 1_798_131_052.37,
            lat_deg: 40.15,
            lon_deg: -105.13,
            alt_msl_m: 1610.0,
            vel_n: 3.0,
            vel_e: 11.0,
            heading_rad: 1.2,
            cov_ne: [[4.0, 1.2], [1.2, 1.0]],
            var_alt: 2.25,
            quality: Quality::Valid,
        },
        exposure_us: 5_000_000,
        roll_rad: 0.02,
        pitch_rad: -0.01,
        var_heading: 1e-4,
        cov_vel_ne: [[0.04, 0.0], [0.0, 0.09]],
        resets: 0,
    }
}

fn bench(c: &mut Criterion) {
    let p = pose();
    for (name, signing) in [("unsigned", None), ("signed", Some(([7u8; 32], 1)))] {
        let mut config = MavConfig::new(Profile::Px4);
        config.signing = signing;
        let mut enc = Encoder::new(config);
        enc.origin(ORIGIN, 0).unwrap();
        c.bench_function(&format!("px4 estimate encode, {name}"), |b| {
            b.iter(|| {
                let o = enc.odometry(black_box(&p)).unwrap();
                let g = enc.global_position(black_box(&p), 5_060_000).unwrap();
                black_box((o, g))
            })
        });
    }
    let mut enc = Encoder::new(MavConfig::new(Profile::ArduPilot));
    enc.origin(ORIGIN, 0).unwrap();
    c.bench_function("ardupilot estimate encode with GPS_INPUT, unsigned", |b| {
        b.iter(|| {
            let o = enc.odometry(black_box(&p)).unwrap();
            let g = enc.gps_input(black_box(&p)).unwrap();
            black_box((o, g))
        })
    });
    let rx = UdpSocket::bind("127.0.0.1:0").unwrap();
    let to = rx.local_addr().unwrap();
    let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
    tx.connect(to).unwrap();
    let mut enc = Encoder::new(MavConfig::new(Profile::Px4));
    enc.origin(ORIGIN, 0).unwrap();
    let mut sink = [0u8; 512];
    rx.set_nonblocking(true).unwrap();
    c.bench_function("px4 estimate encode + UDP send, unsigned", |b| {
        b.iter(|| {
            tx.send(&enc.odometry(&p).unwrap()).unwrap();
            tx.send(&enc.global_position(&p, 5_060_000).unwrap()).unwrap();
            while rx.recv(&mut sink).is_ok() {}
        })
    });
    for (name, key) in [("unsigned", None), ("signed", Some([7u8; 32]))] {
        use mavlink::dialects::common::{ATTITUDE_DATA, MavMessage};
        let mut config = MavConfig::new(Profile::Px4);
        config.signing = key.map(|k| (k, 1));
        let mut sender = Encoder::new(config);
        let mut stream = Vec::new();
        for i in 0..10_000u32 {
            stream.extend(sender.frame(&MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: 20 * i,
                roll: 0.01,
                pitch: -0.02,
                yaw: 1.0,
                rollspeed: 0.0,
                pitchspeed: 0.0,
                yawspeed: 0.0,
            })));
        }
        let mut out = Vec::with_capacity(10_000);
        c.bench_function(&format!("inbound parse of 10 000 ATTITUDE frames, {name}"), |b| {
            b.iter(|| {
                let mut p = pilotage_link::inbound::Parser::new(key);
                out.clear();
                for chunk in stream.chunks(1500) {
                    p.push(chunk, &mut out);
                }
                assert_eq!(out.len(), 10_000);
            })
        });
    }
    let nmea = Nmea::default();
    c.bench_function("nmea epoch (seven sentences)", |b| {
        b.iter(|| black_box(nmea.epoch(black_box(&p.solution))))
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
