//! Delayed and out-of-order measurements are fused at their own time (EQUATIONS.md eq. 19).

mod sim;

use pilotage_filters::{Ekf, FuseOutcome};

fn max_rel_diff(a: &Ekf, b: &Ekf) -> f64 {
    let mut worst = 0.0f64;
    for (x, y) in a.state_vector().iter().zip(b.state_vector().iter()) {
        worst = worst.max((x - y).abs() / x.abs().max(1e-3));
    }
    let pm = a.covariance().abs().max();
    for (x, y) in a.covariance().iter().zip(b.covariance().iter()) {
        worst = worst.max((x - y).abs() / x.abs().max(1e-6 * pm));
    }
    worst
}

#[test]
fn a_fix_delivered_1_5_s_late_gives_the_same_state_as_on_time() {
    let spec = sim::FlightSpec { seconds: 60.0, ..Default::default() };
    let flight = sim::fly(&spec, 9);
    let mut on_time: Ekf = Ekf::new(spec.cfg, flight.init).unwrap();
    let mut late: Ekf = Ekf::new(spec.cfg, flight.init).unwrap();
    let delay_steps = 15; // 1.5 s at 10 Hz
    let mut pending: Vec<(usize, usize)> = Vec::new(); // (deliver after step, fix index)
    let mut next_fix = 0;
    let mut late_outcomes = Vec::new();
    for (k, o) in flight.odometry.iter().enumerate() {
        assert!(on_time.fuse_odometry(o).changed_state());
        assert!(late.fuse_odometry(o).changed_state());
        // The last fix (at the very end) would arrive after the flight: neither filter gets it.
        if next_fix < flight.fixes.len()
            && flight.fix_after[next_fix] == k
            && k + delay_steps < flight.odometry.len()
        {
            on_time.fuse_position(&flight.fixes[next_fix]);
            pending.push((k + delay_steps, next_fix));
            next_fix += 1;
        }
        while let Some(&(at, i)) = pending.first() {
            if at != k {
                break;
            }
            late_outcomes.push(late.fuse_position(&flight.fixes[i]));
            pending.remove(0);
        }
    }
    assert!(late_outcomes.len() >= 10);
    assert!(late_outcomes.iter().all(|o| matches!(o, FuseOutcome::Accepted { .. })), "{late_outcomes:?}");
    let d = max_rel_diff(&on_time, &late);
    eprintln!("1.5 s late vs on time: worst relative difference {d:.2e}");
    // Issue 4: the same state within 1e-9.
    assert!(d < 1e-9, "{d}");
    assert_eq!(on_time.time(), late.time());
}

#[test]
fn odometry_out_of_order_gives_the_same_state_as_in_order() {
    let spec = sim::FlightSpec { seconds: 30.0, ..Default::default() };
    let flight = sim::fly(&spec, 11);
    let mut in_order: Ekf = Ekf::new(spec.cfg, flight.init).unwrap();
    let mut shuffled: Ekf = Ekf::new(spec.cfg, flight.init).unwrap();
    for o in &flight.odometry {
        in_order.fuse_odometry(o);
    }
    // Swap every 4th pair and, once, hold one interval back by five frames.
    let mut order: Vec<usize> = (0..flight.odometry.len()).collect();
    for k in (10..order.len() - 1).step_by(4) {
        order.swap(k, k + 1);
    }
    let held = order.remove(101);
    order.insert(106, held);
    for &i in &order {
        let out = shuffled.fuse_odometry(&flight.odometry[i]);
        assert!(out.changed_state(), "interval {i}: {out:?}");
    }
    let d = max_rel_diff(&in_order, &shuffled);
    eprintln!("odometry out of order vs in order: worst relative difference {d:.2e}");
    assert!(d < 1e-9, "{d}");
}

#[test]
fn measurements_older_than_the_horizon_are_too_old_and_change_nothing() {
    let spec = sim::FlightSpec { seconds: 10.0, ..Default::default() };
    let flight = sim::fly(&spec, 3);
    let mut f: Ekf = Ekf::new(spec.cfg, flight.init).unwrap();
    for o in &flight.odometry {
        f.fuse_odometry(o);
    }
    let before = (*f.state_vector(), *f.covariance());
    let mut fix = flight.fixes[0]; // at t = 5 s; the filter is at 10 s, horizon 2 s
    fix.t = f.time() - 2.5;
    match f.fuse_position(&fix) {
        FuseOutcome::TooOld { age } => assert!((age - 2.5).abs() < 1e-9, "{age}"),
        other => panic!("{other:?}"),
    }
    assert_eq!((*f.state_vector(), *f.covariance()), before);
    assert_eq!(f.stats(pilotage_filters::Source::Position).too_old, 1);
}
