//! Monte-Carlo consistency on flights that match the filter's model (tests/sim).

mod sim;

use nalgebra::{Matrix3, Vector3};
use pilotage_filters::state::{P_E, P_N, YAW};
use pilotage_filters::{Ekf, FuseOutcome, wrap_pi};
use sim::{Flight, FlightSpec};

struct Run {
    /// NEES of (p_n, p_e, ψ) sampled every `stride` odometry steps.
    nees: Vec<f64>,
    fix_nis: Vec<f64>,
    odo_rejected: usize,
}

fn nees3(f: &Ekf, t: &sim::Truth) -> f64 {
    let x = f.state_vector();
    let e = Vector3::new(x[P_N] - t.p_n, x[P_E] - t.p_e, wrap_pi(x[YAW] - t.yaw));
    let p = f.covariance();
    let idx = [P_N, P_E, YAW];
    let s = Matrix3::from_fn(|i, j| p[(idx[i], idx[j])]);
    e.dot(&s.cholesky().unwrap().solve(&e))
}

fn run(flight: &Flight, spec: &FlightSpec, stride: usize) -> Run {
    let mut f: Ekf = Ekf::new(spec.cfg, flight.init).unwrap();
    let mut nees = Vec::new();
    let mut fix_nis = Vec::new();
    let mut next_fix = 0;
    let mut odo_rejected = 0;
    for (k, o) in flight.odometry.iter().enumerate() {
        match f.fuse_odometry(o) {
            FuseOutcome::Accepted { .. } => {}
            // A 5σ gate on a 3-dof NIS rejects χ²(3) > 25, p = 1.6e-5: a few in 300 000.
            FuseOutcome::Rejected { .. } => odo_rejected += 1,
            other => panic!("odometry {k}: {other:?}"),
        }
        if next_fix < flight.fixes.len() && flight.fix_after[next_fix] == k {
            match f.fuse_position(&flight.fixes[next_fix]) {
                FuseOutcome::Accepted { nis, .. } => fix_nis.push(nis),
                FuseOutcome::Rejected { test_ratio } => {
                    fix_nis.push(test_ratio * spec.cfg.position_gate.powi(2))
                }
                other => panic!("fix {next_fix}: {other:?}"),
            }
            next_fix += 1;
        }
        if (k + 1) % stride == 0 {
            nees.push(nees3(&f, &flight.truth[k + 1]));
        }
    }
    Run { nees, fix_nis, odo_rejected }
}

#[test]
fn nees_and_nis_are_consistent_over_50_seeds() {
    let spec = FlightSpec::default();
    // NEES samples 30 s apart: six fixes apart, so that the samples are close to independent
    // and the χ² band for their average applies (every step would give 6000 strongly
    // correlated samples, whose average spreads far wider than the band for 6000).
    let stride = 300;
    let mut inside = 0;
    let mut all_nis = Vec::new();
    let mut means = Vec::new();
    let mut odo_rejected = 0;
    for seed in 0..50 {
        let flight = sim::fly(&spec, 1000 + seed);
        let r = run(&flight, &spec, stride);
        let (lo, hi) = sim::chi2_mean_band(3, r.nees.len());
        let mean = r.nees.iter().sum::<f64>() / r.nees.len() as f64;
        means.push(mean);
        if (lo..=hi).contains(&mean) {
            inside += 1;
        }
        all_nis.extend(r.fix_nis);
        odo_rejected += r.odo_rejected;
    }
    let (lo, hi) = sim::chi2_mean_band(3, 20);
    let above = all_nis.iter().filter(|&&n| n > sim::CHI2_2_95).count() as f64 / all_nis.len() as f64;
    eprintln!(
        "NEES means {means:.2?}\nband [{lo:.3}, {hi:.3}], inside {inside}/50; fix NIS above the 95% gate: {:.2}% of {}",
        100.0 * above,
        all_nis.len()
    );
    eprintln!("odometry rejected: {odo_rejected} of {}", 50 * 6000);
    // p = 1.6e-5 per odometry measurement (above) gives 4.7 expected in 300 000; 30 would
    // mean the odometry model is off.
    assert!(odo_rejected < 30, "{odo_rejected} odometry measurements rejected");
    // Issue 4: inside the two-sided 95% band for at least 47 of 50 seeds.
    assert!(inside >= 47, "{inside} of 50 seeds inside the band");
    // Issue 4: the share of fix NIS above the χ²(2) 95% quantile lies in [3%, 7%].
    assert!((0.03..=0.07).contains(&above), "{above}");
}
