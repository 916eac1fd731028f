//! The navigation filter on its own: fuse visual odometry at 10 Hz and a position fix every
//! 5 s, and print the estimate, its uncertainty and each source's diagnostics.
//!
//! `cargo run --example fuse_vo_and_fixes`

use nalgebra::{Matrix2, Matrix3, Vector3};
use pilotage::filters::{Config, Ekf, FuseOutcome, InitialState, Odometry, PositionFix, Source};

fn main() {
    // Start at the origin heading north-east at 5 m/s, 10 m (1σ) unsure of the position.
    let init = InitialState { v_n: 3.5, v_e: 3.5, yaw: 45f64.to_radians(), ..InitialState::default() };
    let mut f: Ekf = Ekf::new(Config::default(), init).expect("valid configuration");
    let vo_cov =
        Matrix3::from_diagonal(&Vector3::new(0.05f64.powi(2), 0.05f64.powi(2), 0.2f64.to_radians().powi(2)));
    let dt = 0.1;
    for k in 0..600 {
        let t0 = k as f64 * dt;
        // The camera sees 0.5 m forward per frame pair (5 m/s), no turn.
        let o = Odometry { t0, t1: t0 + dt, dx: 0.5, dy: 0.0, dtheta: 0.0, cov: vo_cov };
        if let out @ (FuseOutcome::Rejected { .. } | FuseOutcome::NotFinite) = f.fuse_odometry(&o) {
            println!("t = {:.1} s: odometry {out:?}", o.t1);
        }
        // A map fix every 5 s where the vehicle really is (on the 45° line at 5 m/s).
        if (k + 1) % 50 == 0 {
            let t = t0 + dt;
            let d = 5.0 * t / 2f64.sqrt();
            let out = f.fuse_position(&PositionFix {
                t,
                north: d,
                east: d,
                cov: Matrix2::identity() * 25.0,
                shares_bias: false,
                bias_loading: 1.0,
            });
            println!("t = {t:5.1} s: fix {out:?}");
        }
    }
    let s = f.state();
    println!(
        "\nafter {:.0} s: n {:.1} m, e {:.1} m, heading {:.1}°, VO scale {:.3}, position σ {:.2} m, health {:?}",
        s.t,
        s.p_n,
        s.p_e,
        s.yaw.to_degrees(),
        s.vo_scale,
        f.position_std(),
        f.health()
    );
    // Noise-free measurements here, so the NIS is ~0; filters/tests/sim flies noisy ones.
    for src in [Source::Odometry, Source::Position] {
        let st = f.stats(src);
        println!("{src:?}: fused {}, rejected {}, mean NIS {:.2}", st.fused, st.rejected, st.mean_nis());
    }
}
