//! Peer check against filterpy's ExtendedKalmanFilter (PyPI `filterpy`, run through the
//! project's venv): the same 1000-step measurement sequence, the same model written again in
//! Python from EQUATIONS.md, gating off.

mod sim;

use pilotage_filters::{Config, Ekf, FuseOutcome, PositionFix};
use std::fmt::Write as _;
use std::path::PathBuf;

fn venv_python() -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python");
    assert!(p.exists(), "{} is missing: run scripts/setup first", p.display());
    p
}

fn row(out: &mut String, vals: impl IntoIterator<Item = f64>) {
    for v in vals {
        write!(out, " {v:e}").unwrap();
    }
    out.push('\n');
}

#[test]
fn matches_filterpy_ekf_over_1000_steps() {
    let cfg = Config {
        odometry_gate: f64::INFINITY,
        position_gate: f64::INFINITY,
        heading_gate: f64::INFINITY,
        velocity_gate: f64::INFINITY,
        ..Config::default()
    };
    compare_with_filterpy(cfg, false);
}

/// The same with the fixes sharing a modelled offset (`Config::fix_bias_std` 3 m over 100 m,
/// EQUATIONS.md §2c and eq. 15b): the decay over the distance flown, the fixes' Jacobian on the
/// offset and the dense update all agree with the peer's own writing of them.
#[test]
fn matches_filterpy_ekf_with_a_shared_fix_bias() {
    let cfg = Config {
        odometry_gate: f64::INFINITY,
        position_gate: f64::INFINITY,
        heading_gate: f64::INFINITY,
        velocity_gate: f64::INFINITY,
        fix_bias_std: 3.0,
        fix_bias_length: 100.0,
        ..Config::default()
    };
    compare_with_filterpy(cfg, true);
}

fn compare_with_filterpy(cfg: Config, shares_bias: bool) {
    let n = pilotage_filters::N;
    let spec = sim::FlightSpec { seconds: 100.0, cfg, ..Default::default() };
    let flight = sim::fly(&spec, 42);
    let mut f: Ekf = Ekf::new(cfg, flight.init).unwrap();
    let mut script = String::new();
    write!(
        script,
        "config {:e} {:e} {:e} {:e} {:e}\ninit {:e}",
        cfg.accel_noise,
        cfg.yaw_noise,
        cfg.scale_noise,
        cfg.fix_bias_std,
        cfg.fix_bias_length,
        f.time()
    )
    .unwrap();
    row(&mut script, f.state_vector().iter().copied().chain(f.covariance().transpose().iter().copied()));
    let mut steps = 0;
    let mut next_fix = 0;
    for (k, o) in flight.odometry.iter().enumerate() {
        if steps == 1000 {
            break;
        }
        assert!(matches!(f.fuse_odometry(o), FuseOutcome::Accepted { .. }));
        write!(script, "odo").unwrap();
        row(
            &mut script,
            [o.t0, o.t1, o.dx, o.dy, o.dtheta].into_iter().chain(o.cov.transpose().iter().copied()),
        );
        steps += 1;
        if next_fix < flight.fixes.len() && flight.fix_after[next_fix] == k && steps < 1000 {
            // With the offset, each fix carries its own share of it (eq. 15b's loading a).
            let bias_loading = if shares_bias { 0.5 + 0.15 * (next_fix % 5) as f64 } else { 1.0 };
            let m = PositionFix { shares_bias, bias_loading, ..flight.fixes[next_fix] };
            assert!(matches!(f.fuse_position(&m), FuseOutcome::Accepted { .. }));
            write!(script, "pos").unwrap();
            row(
                &mut script,
                [m.t, m.north, m.east]
                    .into_iter()
                    .chain(m.cov.transpose().iter().copied())
                    .chain([if shares_bias { m.bias_loading } else { 0.0 }]),
            );
            steps += 1;
            next_fix += 1;
        }
    }
    assert_eq!(steps, 1000);
    let path = std::env::temp_dir().join(format!(
        "pilotage-filterpy-{}-{}.txt",
        std::process::id(),
        shares_bias as u8
    ));
    std::fs::write(&path, &script).unwrap();
    let peer = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/peer/filterpy_ekf.py");
    let out = std::process::Command::new(venv_python()).arg(&peer).arg(&path).output().unwrap();
    assert!(out.status.success(), "filterpy: {}", String::from_utf8_lossy(&out.stderr));
    let vals: Vec<f64> =
        String::from_utf8_lossy(&out.stdout).lines().map(|l| l.trim().parse().unwrap()).collect();
    assert_eq!(vals.len(), n + n * n);
    let x = f.state_vector();
    let p = f.covariance();
    let mut worst_x = 0.0f64;
    for i in 0..n {
        let rel = (x[i] - vals[i]).abs() / x[i].abs().max(1e-3);
        worst_x = worst_x.max(rel);
    }
    let pmax = p.abs().max();
    let mut worst_p = 0.0f64;
    for i in 0..n {
        for j in 0..n {
            // Relative to the entry, or to the largest entry for the near-zero cross terms.
            let rel = (p[(i, j)] - vals[n + i * n + j]).abs() / p[(i, j)].abs().max(1e-6 * pmax);
            worst_p = worst_p.max(rel);
        }
    }
    eprintln!("filterpy: worst relative difference state {worst_x:.2e}, covariance {worst_p:.2e}");
    if shares_bias {
        // The offset was estimated at all: its σ fell below its prior's.
        let (_, pb) = f.fix_bias();
        assert!(pb[(0, 0)].sqrt() < 0.99 * cfg.fix_bias_std, "{pb}");
    }
    // Issue 4: state and covariance agree to 1e-9 relative after 1000 steps.
    assert!(worst_x < 1e-9, "state differs by {worst_x:e}");
    assert!(worst_p < 1e-9, "covariance differs by {worst_p:e}");
    std::fs::remove_file(&path).ok();
}
