//! Spoofed fixes, a lost start, bad numbers, and random abuse.

mod sim;

use nalgebra::{Matrix2, Matrix3};
use pilotage_filters::{
    Config, Ekf, FuseOutcome, HeadingFix, Health, InitialState, Odometry, PositionFix, PredictOutcome,
    Source, VelocityFix,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[test]
fn spoofed_fixes_are_never_accepted_and_true_ones_are() {
    let spec = sim::FlightSpec::default();
    let mut spoofed_accepted = 0;
    let mut spoofed = 0;
    let mut true_accepted = 0;
    let mut true_total = 0;
    for seed in 0..10 {
        let flight = sim::fly(&spec, 500 + seed);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut f: Ekf = Ekf::new(spec.cfg, flight.init).unwrap();
        let mut next_fix = 0;
        for (k, o) in flight.odometry.iter().enumerate() {
            f.fuse_odometry(o);
            if next_fix < flight.fixes.len() && flight.fix_after[next_fix] == k {
                let mut m = flight.fixes[next_fix];
                // 20% of the fixes, after the first two, are displaced 50–2000 m.
                let spoof = next_fix >= 2 && rng.random_bool(0.2);
                if spoof {
                    let d = rng.random_range(50.0..2000.0);
                    let a = rng.random_range(0.0..std::f64::consts::TAU);
                    m.north += d * a.cos();
                    m.east += d * a.sin();
                }
                let out = f.fuse_position(&m);
                if spoof {
                    spoofed += 1;
                    if out.changed_state() {
                        spoofed_accepted += 1;
                    }
                } else {
                    true_total += 1;
                    if matches!(out, FuseOutcome::Accepted { .. }) {
                        true_accepted += 1;
                    }
                }
                next_fix += 1;
            }
        }
        assert_eq!(f.reset_counter(), 0, "seed {seed}: a spoofer that disagrees with itself caused a reset");
    }
    let share = true_accepted as f64 / true_total as f64;
    eprintln!(
        "spoofed {spoofed}, accepted {spoofed_accepted}; true {true_total}, accepted {:.1}%",
        100.0 * share
    );
    // Issue 4: none of the spoofed fixes accepted, at least 95% of the true ones.
    assert_eq!(spoofed_accepted, 0);
    assert!(share >= 0.95, "{share}");
}

/// The filter believes it is within 10 m (σ) but is 500 m off; the seed-77 flight's fixes
/// reach it `delay` odometry steps after their own (0: at once). Returns the fix count at the
/// first reset, the error after 120 s and the filter.
fn lost_start(delay: usize) -> (Option<usize>, f64, Ekf) {
    let spec = sim::FlightSpec::default();
    let flight = sim::fly(&spec, 77);
    let init = InitialState { p_n: flight.init.p_n + 400.0, p_e: flight.init.p_e - 300.0, ..flight.init };
    let mut f: Ekf = Ekf::new(spec.cfg, init).unwrap();
    let (mut fixes_seen, mut reset_at, mut next_fix) = (0, None, 0);
    let mut queue: Vec<(usize, PositionFix)> = Vec::new();
    for (k, o) in flight.odometry.iter().enumerate().take(1200) {
        f.fuse_odometry(o);
        if next_fix < flight.fixes.len() && flight.fix_after[next_fix] == k {
            queue.push((k + delay, flight.fixes[next_fix]));
            next_fix += 1;
        }
        while let Some(&(due, m)) = queue.first()
            && due <= k
        {
            queue.remove(0);
            assert!(delay == 0 || m.t < f.time(), "a late fix must reach the filter after its time");
            fixes_seen += 1;
            if let FuseOutcome::Reset { counter } = f.fuse_position(&m) {
                assert_eq!(counter, 1);
                reset_at.get_or_insert(fixes_seen);
            }
        }
    }
    let t = flight.truth[1200];
    let s = f.state();
    let err = (s.p_n - t.p_n).hypot(s.p_e - t.p_e);
    eprintln!(
        "delay {delay}: reset at fix {reset_at:?}; error after 120 s {err:.2} m; health {:?}",
        f.health()
    );
    (reset_at, err, f)
}

#[test]
fn a_filter_started_500_m_off_is_reset_within_5_fixes() {
    let (reset_at, err, f) = lost_start(0);
    // Issue 4: a reset brings it back within 5 fixes.
    assert!(reset_at.is_some_and(|n| n <= 5), "{reset_at:?}");
    // And it stays back: within 3σ of a 5 m fix after the fixes that followed.
    assert!(err < 15.0, "{err}");
    assert_eq!(f.reset_counter(), 1);
    assert_eq!(f.health(), Health::Healthy);
}

/// The same lost start with every fix delivered 0.3 s late (three odometry steps), as a fix
/// worker's answers are: they are fused at their own time through the history (eq. 19), and
/// their rejections must count towards the rebase (eq. 18) as on-time ones do. Without that
/// the filter never reset and was 623 m off after 120 s.
#[test]
fn a_filter_started_500_m_off_is_reset_by_late_fixes_too() {
    let (reset_at, err, f) = lost_start(3);
    assert!(reset_at.is_some_and(|n| n <= 5), "{reset_at:?}");
    assert!(err < 15.0, "{err}");
    assert_eq!(f.reset_counter(), 1);
}

fn bits(f: &Ekf) -> Vec<u64> {
    let mut v: Vec<u64> = f.state_vector().iter().map(|x| x.to_bits()).collect();
    v.extend(f.covariance().iter().map(|x| x.to_bits()));
    v.push(f.time().to_bits());
    v
}

fn warmed_up() -> Ekf {
    let spec = sim::FlightSpec { seconds: 20.0, ..Default::default() };
    let flight = sim::fly(&spec, 5);
    let mut f: Ekf = Ekf::new(spec.cfg, flight.init).unwrap();
    for o in &flight.odometry {
        f.fuse_odometry(o);
    }
    f
}

#[test]
fn non_finite_inputs_give_not_finite_and_leave_the_state_bit_identical() {
    let mut f = warmed_up();
    let t = f.time();
    let before = bits(&f);
    let cov3 = Matrix3::identity() * 0.01;
    let cov2 = Matrix2::identity() * 25.0;
    let bad = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY];
    let mut calls = 0;
    for b in bad {
        let odo = Odometry { t0: t, t1: t + 0.1, dx: 1.0, dy: 0.0, dtheta: 0.0, cov: cov3 };
        let mut variants = vec![
            Odometry { t0: b, ..odo },
            Odometry { t1: b, ..odo },
            Odometry { dx: b, ..odo },
            Odometry { dy: b, ..odo },
            Odometry { dtheta: b, ..odo },
        ];
        for i in 0..9 {
            let mut c = cov3;
            c[i] = b;
            variants.push(Odometry { cov: c, ..odo });
        }
        for v in variants {
            assert_eq!(f.fuse_odometry(&v), FuseOutcome::NotFinite, "{v:?}");
            calls += 1;
        }
        let fix = PositionFix {
            t: t + 0.05,
            north: 1.0,
            east: 2.0,
            cov: cov2,
            shares_bias: false,
            bias_loading: 1.0,
        };
        let mut fixes = vec![
            PositionFix { t: b, ..fix },
            PositionFix { north: b, ..fix },
            PositionFix { east: b, ..fix },
        ];
        for i in 0..4 {
            let mut c = cov2;
            c[i] = b;
            fixes.push(PositionFix { cov: c, ..fix });
        }
        for v in fixes {
            assert_eq!(f.fuse_position(&v), FuseOutcome::NotFinite, "{v:?}");
            calls += 1;
        }
        for v in [
            HeadingFix { t: b, heading: 0.1, var: 0.01 },
            HeadingFix { t, heading: b, var: 0.01 },
            HeadingFix { t, heading: 0.1, var: b },
        ] {
            assert_eq!(f.fuse_heading(&v), FuseOutcome::NotFinite);
            calls += 1;
        }
        let vel = VelocityFix { t, v_n: 1.0, v_e: 1.0, cov: cov2 };
        for v in [VelocityFix { t: b, ..vel }, VelocityFix { v_n: b, ..vel }, VelocityFix { v_e: b, ..vel }] {
            assert_eq!(f.fuse_velocity(&v), FuseOutcome::NotFinite);
            calls += 1;
        }
        assert_eq!(f.predict(b), PredictOutcome::NotFinite);
        assert_eq!(f.fuse_position_lat_lon(t, b, 0.0, cov2, &Flat), FuseOutcome::NotFinite);
        calls += 1;
        assert_eq!(f.reset_to(t, b, 0.0, cov2), FuseOutcome::NotFinite);
    }
    // A fix that shares the offset with a loading that is not a positive number is refused
    // the same way (eq. 15b's a).
    for a in [f64::NAN, f64::INFINITY, 0.0, -1.0] {
        let m = PositionFix { t, north: 0.0, east: 0.0, cov: cov2, shares_bias: true, bias_loading: a };
        assert_eq!(f.fuse_position(&m), FuseOutcome::NotFinite, "{a}");
        calls += 1;
    }
    // Not positive definite or not symmetric is refused the same way.
    let asym = Matrix2::new(25.0, 30.0, 0.0, 25.0);
    assert_eq!(
        f.fuse_position(&PositionFix {
            t,
            north: 0.0,
            east: 0.0,
            cov: asym,
            shares_bias: false,
            bias_loading: 1.0
        }),
        FuseOutcome::NotFinite
    );
    let neg = Matrix2::new(-1.0, 0.0, 0.0, 25.0);
    assert_eq!(
        f.fuse_position(&PositionFix {
            t,
            north: 0.0,
            east: 0.0,
            cov: neg,
            shares_bias: false,
            bias_loading: 1.0
        }),
        FuseOutcome::NotFinite
    );
    calls += 2;
    assert_eq!(bits(&f), before, "state changed");
    let total: u64 = [Source::Odometry, Source::Position, Source::Heading, Source::Velocity]
        .iter()
        .map(|s| f.stats(*s).not_finite)
        .sum();
    assert_eq!(total, calls);
}

struct Flat;
impl pilotage_filters::LocalProjection for Flat {
    fn to_north_east(&self, lat: f64, lon: f64) -> nalgebra::Vector2<f64> {
        nalgebra::Vector2::new(lat * 6.4e6, lon * 4.9e6)
    }
}

mod abuse {
    use super::*;
    use proptest::prelude::*;

    fn any_f64() -> impl Strategy<Value = f64> {
        prop_oneof![
            4 => -1e3f64..1e3,
            1 => proptest::num::f64::ANY,
            1 => Just(f64::NAN),
            1 => Just(f64::INFINITY),
            1 => -1e12f64..1e12,
        ]
    }

    #[derive(Debug, Clone)]
    enum Op {
        Predict(f64),
        Odo(f64, f64, f64, f64, f64, f64),
        Pos(f64, f64, f64, f64, f64),
        Heading(f64, f64, f64),
        Vel(f64, f64, f64, f64),
        Reset(f64, f64, f64),
    }

    fn op() -> impl Strategy<Value = Op> {
        prop_oneof![
            (any_f64()).prop_map(Op::Predict),
            (any_f64(), 0.0f64..1.0, any_f64(), any_f64(), any_f64(), any_f64())
                .prop_map(|(a, b, c, d, e, g)| Op::Odo(a, b, c, d, e, g)),
            (any_f64(), any_f64(), any_f64(), any_f64(), any_f64())
                .prop_map(|(a, b, c, d, e)| Op::Pos(a, b, c, d, e)),
            (any_f64(), any_f64(), any_f64()).prop_map(|(a, b, c)| Op::Heading(a, b, c)),
            (any_f64(), any_f64(), any_f64(), any_f64()).prop_map(|(a, b, c, d)| Op::Vel(a, b, c, d)),
            (any_f64(), any_f64(), any_f64()).prop_map(|(a, b, c)| Op::Reset(a, b, c)),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 512, failure_persistence: None, ..ProptestConfig::default() })]
        #[test]
        fn no_input_sequence_panics_or_breaks_the_covariance(ops in proptest::collection::vec(op(), 1..60)) {
            let mut f: Ekf<16> = Ekf::new(Config::default(), InitialState::default()).unwrap();
            for op in ops {
                let t = f.time();
                match op {
                    Op::Predict(dt) => { f.predict(t + dt); }
                    Op::Odo(t0, dur, dx, dy, dth, v) => {
                        let cov = Matrix3::identity() * v.abs();
                        f.fuse_odometry(&Odometry { t0: t + t0 * 1e-3, t1: t + t0 * 1e-3 + dur, dx, dy, dtheta: dth, cov });
                    }
                    Op::Pos(dt, n, e, v, c) => {
                        let cov = Matrix2::new(v.abs(), c, c, v.abs());
                        f.fuse_position(&PositionFix { t: t + dt * 1e-3, north: n, east: e, cov, shares_bias: false, bias_loading: 1.0 });
                    }
                    Op::Heading(dt, h, v) => { f.fuse_heading(&HeadingFix { t: t + dt * 1e-3, heading: h, var: v }); }
                    Op::Vel(dt, a, b, v) => {
                        f.fuse_velocity(&VelocityFix { t: t + dt * 1e-3, v_n: a, v_e: b, cov: Matrix2::identity() * v.abs() });
                    }
                    Op::Reset(n, e, v) => { f.reset_to(t, n, e, Matrix2::identity() * v.abs()); }
                }
                let p = f.covariance();
                prop_assert!(p == &p.transpose(), "covariance lost symmetry");
                prop_assert!(p.iter().all(|v| v.is_finite()), "covariance not finite");
                prop_assert!((0..9).all(|i| p[(i, i)] > 0.0), "non-positive variance");
                prop_assert!(f.state_vector().iter().all(|v| v.is_finite()), "state not finite");
                prop_assert!(f.time().is_finite());
            }
        }
    }
}

#[test]
fn a_fixes_only_flight_leaves_no_subnormal_covariance() {
    // Without odometry the clone's cross-covariances decay by a constant factor per fix; without
    // the flush of eq. 14, 8 entries are subnormal after these 50 000 fixes and every update
    // runs ~2.4× slower (fuse_position 1.2 µs → 0.5 µs with the flush, docs/benchmarks.md).
    let mut f: Ekf =
        Ekf::new(Config::default(), InitialState { v_n: 5.0, ..InitialState::default() }).unwrap();
    for k in 1..=50_000 {
        let t = k as f64 * 0.1;
        let out = f.fuse_position(&PositionFix {
            t,
            north: 5.0 * t,
            east: 0.0,
            cov: Matrix2::identity() * 25.0,
            shares_bias: false,
            bias_loading: 1.0,
        });
        assert!(matches!(out, FuseOutcome::Accepted { .. }), "fix {k}: {out:?}");
    }
    let subnormal = f.covariance().iter().filter(|v| v.is_subnormal()).count();
    assert_eq!(subnormal, 0);
}
