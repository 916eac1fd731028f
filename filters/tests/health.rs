//! Health states and per-source diagnostics.

mod sim;

use pilotage_filters::{Config, Ekf, FuseOutcome, Health, Source};

#[test]
fn health_follows_aligning_healthy_dead_reckoning_degraded() {
    let spec = sim::FlightSpec { seconds: 200.0, ..Default::default() };
    let flight = sim::fly(&spec, 21);
    let mut f: Ekf = Ekf::new(spec.cfg, flight.init).unwrap();
    assert_eq!(f.health(), Health::Aligning);
    let mut next_fix = 0;
    let mut seen = Vec::new();
    for (k, o) in flight.odometry.iter().enumerate() {
        f.fuse_odometry(o);
        let t = o.t1;
        // Fixes during the first 60 s only, then dead reckoning.
        if next_fix < flight.fixes.len() && flight.fix_after[next_fix] == k {
            if t <= 60.0 + 1e-6 {
                f.fuse_position(&flight.fixes[next_fix]);
            }
            next_fix += 1;
        }
        let h = f.health();
        if seen.last() != Some(&h) {
            seen.push(h);
            eprintln!("t = {t:.1} s: {h:?}, position σ {:.1} m", f.position_std());
        }
    }
    // No fix for 15 s (Config::dead_reckoning_after) after the last one at 60 s.
    assert_eq!(&seen[..3], &[Health::Aligning, Health::Healthy, Health::DeadReckoning]);
    // Dead reckoning with 5 cm VO noise per 0.1 s and a heading random walk does not reach the
    // 100 m degraded threshold in 140 s; a long prediction without any input does.
    assert!(f.position_std() < Config::default().degraded_position_std);
    f.predict(f.time() + 600.0);
    assert_eq!(f.health(), Health::Degraded);
}

#[test]
fn per_source_counters_and_mean_nis() {
    let spec = sim::FlightSpec::default();
    let flight = sim::fly(&spec, 33);
    let mut f: Ekf = Ekf::new(spec.cfg, flight.init).unwrap();
    let mut next_fix = 0;
    for (k, o) in flight.odometry.iter().enumerate() {
        f.fuse_odometry(o);
        if next_fix < flight.fixes.len() && flight.fix_after[next_fix] == k {
            f.fuse_position(&flight.fixes[next_fix]);
            next_fix += 1;
        }
    }
    // One far-off fix and one stale one.
    let mut bad = flight.fixes[0];
    bad.t = f.time();
    bad.north += 1000.0;
    assert!(matches!(f.fuse_position(&bad), FuseOutcome::Rejected { .. }));
    bad.t = f.time() - 10.0;
    assert!(matches!(f.fuse_position(&bad), FuseOutcome::TooOld { .. }));
    let odo = f.stats(Source::Odometry);
    let pos = f.stats(Source::Position);
    eprintln!("odometry {odo:?}\nposition {pos:?}");
    assert_eq!(odo.fused + odo.rejected, 6000);
    assert_eq!(pos.fused + pos.rejected + pos.too_old, 122);
    assert_eq!(pos.rejected, 1);
    assert_eq!(pos.too_old, 1);
    // Mean NIS of a consistent filter is the measurement dimension (the χ² mean): 3 for
    // odometry, over 6000 samples (σ of the mean √(2·3/6000) = 0.03; bound 5σ).
    assert!((odo.mean_nis() - 3.0).abs() < 0.15, "{}", odo.mean_nis());
}
