//! A pose straight from `pilotage-filters`: what a companion computer running the filter
//! alone puts on the wire.

use pilotage_filters::state::{V_N, YAW};
use pilotage_filters::{Config, Ekf, FuseOutcome, InitialState, PositionFix};
use pilotage_link::Quality;
use pilotage_link::filter::{FrameInfo, pose};
use pilotage_link::mav::{Encoder, MavConfig, Origin, Profile};

/// North/east metres to degrees about 40.14° N, 105.14° W (an equirectangular stand-in for the
/// caller's projection: `pose` only has to apply it).
fn to_lat_lon(n: f64, e: f64) -> (f64, f64) {
    (40.14 + n / 111_000.0, -105.14 + e / 85_000.0)
}

fn frame(lost: bool) -> FrameInfo {
    FrameInfo {
        exposure_us: 7_000_000,
        utc_s: 1_798_131_052.37,
        roll_rad: 0.02,
        pitch_rad: -0.01,
        alt_msl_m: 1610.0,
        var_alt: 4.0,
        lost,
    }
}

/// The filter's state and covariance blocks go into the pose unchanged (position through the
/// caller's projection, the body-frame velocity's covariance turned to north/east at the
/// heading, the heading's variance, the reset counter), and the quality follows the filter's
/// health: aligning is dead reckoning, healthy after an accepted fix is valid, lost is invalid.
/// The pose encodes as ODOMETRY.
#[test]
fn the_pose_is_the_filters_estimate() {
    let cfg = Config { body_frame_velocity: true, ..Config::default() };
    let init =
        InitialState { v_n: 10.0, yaw: 30f64.to_radians(), std_velocity: 2.0, ..InitialState::default() };
    let mut ekf = Ekf::new(cfg, init).unwrap();
    ekf.predict(1.0);
    let p0 = pose(&ekf, to_lat_lon, &frame(false));
    assert_eq!(p0.solution.quality, Quality::DeadReckoning, "aligning: no fix yet");
    let fix = PositionFix {
        t: 1.0,
        north: 9.0,
        east: 5.5,
        cov: nalgebra::Matrix2::new(4.0, 0.5, 0.5, 2.0),
        shares_bias: false,
        bias_loading: 1.0,
    };
    assert!(matches!(ekf.fuse_position(&fix), FuseOutcome::Accepted { .. }));
    let p = pose(&ekf, to_lat_lon, &frame(false));
    let s = ekf.state();
    assert_eq!(p.solution.quality, Quality::Valid);
    assert_eq!((p.solution.lat_deg, p.solution.lon_deg), to_lat_lon(s.p_n, s.p_e));
    assert_eq!((p.solution.vel_n, p.solution.vel_e, p.solution.heading_rad), (s.v_n, s.v_e, s.yaw));
    let pc = ekf.position_covariance();
    assert_eq!(p.solution.cov_ne, [[pc[(0, 0)], pc[(0, 1)]], [pc[(1, 0)], pc[(1, 1)]]]);
    assert_eq!(p.var_heading, ekf.covariance()[(YAW, YAW)]);
    let v = ekf.covariance().fixed_view::<2, 2>(V_N, V_N).into_owned();
    let (sn, cs) = s.yaw.sin_cos();
    let r = nalgebra::Matrix2::new(cs, -sn, sn, cs);
    let want = r * v * r.transpose();
    for (i, j) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
        assert!(
            (p.cov_vel_ne[i][j] - want[(i, j)]).abs() < 1e-12,
            "({i}, {j}): {:?} vs {want}",
            p.cov_vel_ne
        );
    }
    assert_eq!((p.exposure_us, p.roll_rad, p.pitch_rad, p.resets), (7_000_000, 0.02, -0.01, 0));
    assert_eq!((p.solution.alt_msl_m, p.solution.var_alt), (1610.0, 4.0));
    assert_eq!(pose(&ekf, to_lat_lon, &frame(true)).solution.quality, Quality::Invalid);
    ekf.reset_to(1.0, 40.0, -20.0, nalgebra::Matrix2::identity() * 9.0);
    let p = pose(&ekf, to_lat_lon, &frame(false));
    assert_eq!((p.resets, p.solution.lat_deg), (1, to_lat_lon(40.0, -20.0).0));
    let mut enc = Encoder::new(MavConfig::new(Profile::ArduPilot));
    enc.origin(Origin { lat_deg: 40.14, lon_deg: -105.14, alt_msl_m: 1500.0 }, 0).unwrap();
    let o = enc.odometry_message(&p).unwrap();
    assert_eq!(o.reset_counter, 1);
}
