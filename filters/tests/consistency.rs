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

/// Fixes whose errors share a slowly varying offset (a Gauss–Markov process over the distance
/// flown, σ 4 m per axis, 1/e over 100 m, on top of a white 3 m: consecutive fixes 25 m apart
/// are correlated 0.78·16/25 = 0.50, about what docs/regression.md measured for the regression
/// fixes). Fused as independent fixes with their whole, honest marginal covariance (5 m), the
/// filter reads their agreement as evidence: its NIS falls below 2 and its position NEES rises
/// above its χ²; with the offset modelled (`Config::fix_bias_std`, `PositionFix::shares_bias`,
/// the white 3 m as the fix's covariance) both come back to their χ² means. 20 seeds × 120
/// fixes. Bounds: the mean NIS of the modelled filter inside the two-sided 95% χ²₂ band for
/// 2 400 independent samples; the unmodelled one below that band's low end, and its NEES
/// mean above the modelled one's by a third.
#[test]
fn a_modelled_fix_bias_keeps_correlated_fixes_consistent() {
    use pilotage_filters::{Config, PositionFix};
    let (white, shared, length) = (3.0, 4.0, 100.0);
    let mut out = Vec::new();
    for modelled in [false, true] {
        let cfg = if modelled {
            Config { fix_bias_std: shared, fix_bias_length: length, ..Config::default() }
        } else {
            Config::default()
        };
        let spec = FlightSpec {
            fix_sigma: white,
            fix_bias_std: shared,
            fix_bias_length: length,
            cfg,
            ..FlightSpec::default()
        };
        let (mut nis, mut nees) = (Vec::new(), Vec::new());
        for seed in 0..20 {
            let mut flight = sim::fly(&spec, 5000 + seed);
            for m in &mut flight.fixes {
                *m = if modelled {
                    PositionFix { shares_bias: true, ..*m }
                } else {
                    // The fix's whole error: white and shared, as independent.
                    PositionFix { cov: m.cov * ((white * white + shared * shared) / (white * white)), ..*m }
                };
            }
            let r = run(&flight, &spec, 300);
            nis.extend(r.fix_nis);
            nees.extend(r.nees);
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        eprintln!(
            "modelled {modelled}: mean fix NIS {:.3} over {}, mean NEES (p_n, p_e, ψ) {:.3} over {}",
            mean(&nis),
            nis.len(),
            mean(&nees),
            nees.len()
        );
        out.push((mean(&nis), mean(&nees), nis.len()));
    }
    let (lo, hi) = sim::chi2_mean_band(2, out[1].2);
    assert!((lo..=hi).contains(&out[1].0), "modelled: mean NIS {} outside [{lo:.3}, {hi:.3}]", out[1].0);
    assert!(out[0].0 < lo, "unmodelled: mean NIS {} not below {lo:.3}", out[0].0);
    assert!(out[0].1 > 1.33 * out[1].1, "NEES unmodelled {} against modelled {}", out[0].1, out[1].1);
}
