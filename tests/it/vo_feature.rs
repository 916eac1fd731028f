//! Feature VO on frames the simulator renders along a real route over the real tiles.
#![cfg(feature = "vision")]

use crate::common;

use pilotage::camera::{Camera, Intrinsics};
use pilotage::sim::Photometric;
use pilotage::vo::feature::FeatureOdometry;

#[test]
fn feature_odometry_matches_the_true_motion_frame_to_frame() {
    let map = common::wv3();
    let (cam, frames) = common::survey_frames(&map, 540, 60);
    let vo = FeatureOdometry::new(cam);
    let (mut worst_d, mut worst_th, mut sum_d) = (0.0f64, 0.0f64, 0.0);
    let mut max_turn = 0.0f64;
    for w in frames.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        let o = vo.measure(&a.image.data, a.truth.t, &b.image.data, b.truth.t, a.truth.alt_agl).unwrap();
        // True displacement in the body frame of the first frame, and the heading change.
        let (dn, de) = (b.truth.ned.n - a.truth.ned.n, b.truth.ned.e - a.truth.ned.e);
        let (s, c) = a.truth.yaw.sin_cos();
        let (fx, fy) = (c * dn + s * de, -s * dn + c * de);
        let dth = pilotage::geo::wrap_pi(b.truth.yaw - a.truth.yaw);
        let ed = (o.dx - fx).hypot(o.dy - fy);
        worst_d = worst_d.max(ed);
        sum_d += ed;
        worst_th = worst_th.max(pilotage::geo::wrap_pi(o.dtheta - dth).abs());
        max_turn = max_turn.max(dth.abs());
    }
    let n = (frames.len() - 1) as f64;
    let gsd = frames[0].truth.alt_agl / cam.intrinsics.fx;
    eprintln!(
        "{n} pairs, turns up to {:.2}°/frame: displacement error mean {:.2} cm, max {:.2} cm (gsd {:.2} m); heading error max {:.4}°",
        max_turn.to_degrees(),
        100.0 * sum_d / n,
        100.0 * worst_d,
        gsd,
        worst_th.to_degrees()
    );
    assert!(max_turn.to_degrees() > 1.0, "the window should include the turn");
    // Bound: 0.15 px of the refined homography at this GSD (tests/it/view.rs measures 0.02–0.06 px)
    // in each of the two frames, 3σ.
    assert!(worst_d < 3.0 * 0.15 * gsd * std::f64::consts::SQRT_2, "{worst_d} m");
    assert!(worst_th < 3.0 * (vo.sigma_px * std::f64::consts::SQRT_2 / 60.0), "{worst_th} rad");
}

#[test]
fn texture_less_pairs_are_a_typed_failure_not_a_wrong_answer() {
    use pilotage::camera::Pose;
    use pilotage::geo::{Geodetic, LocalFrame, Ned};
    use pilotage::sim::render_view;
    use pilotage::vo::feature::FeatureError;
    let map = common::wv3();
    let cam = Camera::nadir(Intrinsics::from_hfov(320, 240, 60f64.to_radians()).unwrap());
    let vo = FeatureOdometry::new(cam);
    // Over the south-east fields (UTM 13N E 488330, N 4442800), 1.2 m forward between frames.
    let p = pilotage::geo::Utm {
        zone: 13,
        hemisphere: pilotage::geo::Hemisphere::North,
        easting: 488_330.0,
        northing: 4_442_800.0,
    }
    .to_latlon();
    let q = LocalFrame::new(Geodetic::new(p.lat, p.lon, 0.0)).to_geodetic(Ned::new(1.2, 0.0, 0.0)).latlon();
    let pose = |position| Pose { position, altitude_agl: 100.0, roll: 0.0, pitch: 0.0, yaw: 0.0 };
    let a = render_view(&map, &cam, &pose(p), None).unwrap();
    let b = render_view(&map, &cam, &pose(q), None).unwrap();
    // The fields still hold enough texture at 0.35 m/px for a centimetre answer...
    let o = vo.measure(&a.data, 0.0, &b.data, 0.1, 100.0).unwrap();
    assert!((o.dx - 1.2).abs() < 0.03 && o.dy.abs() < 0.03, "{o:?}");
    // ...but under heavy haze and sensor noise there is nothing to match: a typed failure.
    for (haze, noise) in [(0.8, 4.0), (0.95, 3.0)] {
        let ph = Photometric { haze, noise_std: noise, ..Photometric::perfect() };
        let (mut a2, mut b2) = (a.data.clone(), b.data.clone());
        ph.apply(&mut a2, 320, 240, 1);
        ph.apply(&mut b2, 320, 240, 2);
        match vo.measure(&a2, 0.0, &b2, 0.1, 100.0) {
            Err(FeatureError::TooFewInliers { .. }) => {}
            other => panic!("haze {haze}, noise {noise}: {other:?}"),
        }
    }
}

/// The matching options (issue 5): cross-checked matches and an affine or similarity RANSAC
/// model instead of the homography. On 40 clean held-out pairs (≥ 50% overlap, turn ±30°) each
/// variant stays sub-pixel (the 0.3 px median) and never wrong (every answer within
/// 2 px; measured worst 1.7 px, affine). Measured medians 0.025–0.026 px; the similarity model
/// also removed the default's two 0.6 px answers on this set (0.04–0.08 px there).
#[cfg(feature = "nn")]
#[test]
fn cross_check_and_affine_or_similarity_models() {
    use pilotage::eval::vo::{answer, set_pairs, standard_sets};
    use pilotage::vo::feature::MotionModel;
    let map = common::wv3();
    let base = pilotage::nn::PairConfig::default();
    let clean = standard_sets().into_iter().find(|s| s.name == "clean").unwrap();
    let pairs = set_pairs(&map, base, &clean, 40, 3).unwrap();
    // The options on the detector they were measured with, 2000 features on the frames' own
    // grey levels (the default detector, 1000 on stretched frames, is covered by
    // tests/it/vo_hybrid.rs on 200 pairs; under it, cross-checking answered one pair 2.25 px
    // off).
    let mut default = FeatureOdometry::new(base.camera().unwrap());
    default.orb.features = 2000;
    default.orb.stretch_percent = 0.0;
    let mut variants = Vec::new();
    for (cross_check, model) in [
        (true, MotionModel::Homography),
        (false, MotionModel::Affine),
        (false, MotionModel::Similarity),
        (true, MotionModel::Similarity),
    ] {
        let mut v = default.clone();
        v.orb.cross_check = cross_check;
        v.orb.model = model;
        variants.push(v);
    }
    for v in &variants {
        let mut px = Vec::new();
        let mut answered = 0;
        for p in &pairs {
            let gsd = p.footprint / p.width as f64;
            let Ok(o) = v.measure(&p.f1, 0.0, &p.f2, 0.1, p.altitude) else { continue };
            answered += 1;
            let e = answer(p, &o).err_m / gsd;
            px.push(e);
        }
        px.sort_by(f64::total_cmp);
        let median = px.get(px.len() / 2).copied().unwrap_or(f64::NAN);
        eprintln!(
            "cross_check {} model {:?}: answered {answered}/40, median {median:.3} px",
            v.orb.cross_check, v.orb.model
        );
        // Most pairs answered (the default answers 93% of this set, docs/results.md).
        assert!(answered >= 30, "{:?}: answered {answered} of 40", v.orb);
        assert!(median <= 0.3, "{:?}: median {median} px", v.orb);
        assert!(px.last().is_some_and(|&w| w <= 2.0), "{:?}: worst {:?} px", v.orb, px.last());
    }
}

/// The covariance from the inlier geometry (`geometry_gain` κ = 3, fitted on development pairs,
/// seed 3: the pooled 68th percentile of |error| / (r/√n) over the clean, mixed, blur and haze
/// sets). On the evaluation pairs (held-out east, seed 7) the geometric σ alone covers
/// 84.5 / 63.1 / 57.6 / 77.7% of the translation errors within 1σ (clean / mixed / blur /
/// haze), and it ranks the pairs: those it calls uncertain are the ones that are off.
#[cfg(feature = "nn")]
#[test]
fn the_covariance_follows_the_inlier_geometry() {
    use pilotage::eval::vo::{answer, set_pairs, standard_sets};
    let map = common::wv3();
    let base = pilotage::nn::PairConfig::default();
    let mut geometric = FeatureOdometry::new(base.camera().unwrap());
    assert_eq!(geometric.geometry_gain, 3.0);
    geometric.sigma_px = 0.0; // the geometry alone, no floor
    let (mut z, mut by_sigma) = (Vec::new(), Vec::new());
    for set in standard_sets().into_iter().filter(|s| ["clean", "mixed"].contains(&s.name)) {
        for p in set_pairs(&map, base, &set, 80, 7).unwrap() {
            let Ok(o) = geometric.measure(&p.f1, 0.0, &p.f2, 0.1, p.altitude) else { continue };
            let a = answer(&p, &o);
            z.extend([a.z[0], a.z[1]]);
            by_sigma.push((o.cov[(0, 0)].sqrt(), a.err_m));
        }
    }
    let within = z.iter().filter(|z| **z <= 1.0).count() as f64 / z.len() as f64;
    by_sigma.sort_by(|a, b| a.0.total_cmp(&b.0));
    let half = by_sigma.len() / 2;
    let median = |v: &[(f64, f64)]| {
        let mut e: Vec<f64> = v.iter().map(|x| x.1).collect();
        e.sort_by(|a, b| a.total_cmp(b));
        e[e.len() / 2]
    };
    let (low, high) = (median(&by_sigma[..half]), median(&by_sigma[half..]));
    eprintln!(
        "{} answers: {:.1}% of the errors within the geometric 1σ; median error {:.4} m where σ is in the lower half, {:.4} m in the upper",
        by_sigma.len(),
        100.0 * within,
        low,
        high
    );
    // Calibrated to within the band the issue asks of the network (60–76%), widened by 6 points
    // for the fit on other pairs; the upper half of σ holds the larger errors.
    assert!((0.54..=0.82).contains(&within), "{within}");
    assert!(high > 1.5 * low, "median error {high} (uncertain half) vs {low}");
    // With the default floor (`sigma_px`) nothing is tighter than the floor.
    let floored = FeatureOdometry::new(base.camera().unwrap());
    let p = &set_pairs(&map, base, &standard_sets()[0], 1, 7).unwrap()[0];
    let o = floored.measure(&p.f1, 0.0, &p.f2, 0.1, p.altitude).unwrap();
    let gsd = p.footprint / p.width as f64;
    assert!(o.cov[(0, 0)].sqrt() >= floored.sigma_px * gsd - 1e-12);
}

/// The VO σ's floor (`sigma_px`) is calibrated on the held-out pairs through the realistic
/// camera's noise and vignetting (`eval vo --by-effect`'s `camera` set, seed 7): the 68.3%
/// quantile of |error| / σ per translation axis is 0.54 / 0.60 on 200 pairs, twice the
/// measured noise (docs/camera.md). Bounds: never overconfident (≤ 1), and not more than about
/// 3× conservative (≥ 0.3; the old 0.15 px floor gave about 0.2).
#[cfg(feature = "nn")]
#[test]
fn the_vo_sigma_is_calibrated_on_the_realistic_camera() {
    use pilotage::eval::vo::{answer, effect_sets, set_pairs};
    let map = common::wv3();
    let base = pilotage::nn::PairConfig::default();
    let vo = FeatureOdometry::new(base.camera().unwrap());
    let set = effect_sets().into_iter().find(|s| s.name == "camera").unwrap();
    let mut z: [Vec<f64>; 2] = Default::default();
    for p in set_pairs(&map, base, &set, 80, 7).unwrap() {
        let Ok(o) = vo.measure(&p.f1, 0.0, &p.f2, 0.1, p.altitude) else { continue };
        let a = answer(&p, &o);
        z[0].push(a.z[0]);
        z[1].push(a.z[1]);
    }
    for (axis, mut v) in z.into_iter().enumerate() {
        assert!(v.len() >= 76, "{} of 80 pairs answered", v.len());
        v.sort_by(f64::total_cmp);
        let z68 = pilotage::stats::quantile_sorted(&v, 0.683);
        eprintln!("axis {axis}: z68 {z68:.3} over {} answers", v.len());
        assert!((0.3..=1.0).contains(&z68), "axis {axis}: z68 {z68}");
    }
}

/// Levelling by the attitude: frames rendered through the camera model at one place and one
/// heading but different roll and pitch look shifted by h·tan(tilt); the levelled odometry
/// (`measure_into` with each frame's attitude) finds no motion, the raw one the shift.
#[test]
fn roll_and_pitch_are_taken_out_of_the_motion() {
    use pilotage::camera::Pose;
    use pilotage::vo::Attitude;
    let map = common::wv3();
    let cam = Camera::nadir(Intrinsics::from_hfov(320, 240, 60f64.to_radians()).unwrap());
    let vo = FeatureOdometry::new(cam);
    let at = |roll_deg: f64, pitch_deg: f64, north_m: f64| {
        let lf = pilotage::geo::LocalFrame::new(pilotage::geo::Geodetic::new(
            40.1385f64.to_radians(),
            (-105.1405f64).to_radians(),
            0.0,
        ));
        let pose = Pose {
            position: lf.to_geodetic(pilotage::geo::Ned::new(north_m, 0.0, 0.0)).latlon(),
            altitude_agl: 120.0,
            roll: roll_deg.to_radians(),
            pitch: pitch_deg.to_radians(),
            yaw: 0.3,
        };
        let w = pilotage::sim::view::render_view(&map, &cam, &pose, Some(0)).unwrap();
        (w.data, Attitude { roll: pose.roll, pitch: pose.pitch })
    };
    for (r1, p1, r2, p2, moved) in
        [(0.0, 0.0, 2.0, 0.0, 0.0), (0.0, 0.0, 0.0, -2.0, 0.0), (1.0, -1.0, -1.5, 2.0, 1.2)]
    {
        let ((f1, a1), (f2, a2)) = (at(r1, p1, 0.0), at(r2, p2, moved));
        let raw = vo.measure_into(&f1, 0.0, &f2, 0.1, 120.0, None, None).unwrap().0;
        let lev = vo.measure_into(&f1, 0.0, &f2, 0.1, 120.0, Some([a1, a2]), None).unwrap().0;
        // The true motion in the body frame at yaw 0.3: `moved` metres north.
        let (tx, ty) = (moved * 0.3f64.cos(), -moved * 0.3f64.sin());
        let err = |o: &pilotage::filters::Odometry| (o.dx - tx).hypot(o.dy - ty);
        let tilt_shift = 120.0 * (r2 - r1).abs().max((p2 - p1).abs()).to_radians().tan();
        eprintln!(
            "roll {r1}→{r2}°, pitch {p1}→{p2}°, moved {moved} m: raw error {:.3} m, levelled {:.3} m (dθ {:.4}°); tilt shift ~{tilt_shift:.2} m",
            err(&raw),
            err(&lev),
            lev.dtheta.to_degrees()
        );
        assert!(err(&lev) < 0.05, "levelled error {} m", err(&lev));
        // The inliers the rerun view shows: frame 1 → frame 2 positions inside the 2 px RANSAC
        // threshold of the ORB model, which the sub-pixel refinement then moves by up to a
        // pixel or so (keypoints of coarse pyramid levels are coarse): within twice the
        // threshold of the refined homography; at least `min_inliers`; the same through the trait.
        let mut matches = Vec::new();
        let (_, est) = vo.measure_into(&f1, 0.0, &f2, 0.1, 120.0, None, Some(&mut matches)).unwrap();
        assert!(matches.len() >= vo.orb.min_inliers, "{} inliers", matches.len());
        for m in &matches {
            let q = est.h * nalgebra::Vector3::new(m[0] as f64, m[1] as f64, 1.0);
            let e = (q.x / q.z - m[2] as f64).hypot(q.y / q.z - m[3] as f64);
            assert!(e < 2.0 * vo.orb.ransac_px, "inlier {m:?} off by {e} px");
        }
        let (o, through_trait) =
            pilotage::vo::OdometrySource::odometry_detailed(&vo, &f1, 0.0, &f2, 0.1, 120.0, Some([a1, a2]));
        assert!(o.is_ok() && through_trait == matches);
        assert!(err(&raw) > 0.5 * tilt_shift, "raw error {} m", err(&raw));
        assert!(lev.dtheta.abs() < 0.05f64.to_radians());
    }
    // A non-finite attitude is a typed error that names it, not a wrong answer.
    let ((f1, _), (f2, _)) = (at(0.0, 0.0, 0.0), at(0.0, 0.0, 1.0));
    let nan = Attitude { roll: f64::NAN, pitch: 0.0 };
    let e = vo.measure_into(&f1, 0.0, &f2, 0.1, 120.0, Some([nan, Attitude::default()]), None).unwrap_err();
    assert!(e.to_string().contains("attitude roll NaN"), "{e}");
}

/// The frame cache: a stream measured through one `FeatureOdometry` (each frame detected once)
/// answers bit for bit what fresh odometries answer pair by pair; a buffer reused for another
/// image is measured again, not taken from the cache; features detected with other settings
/// are refused by the matcher with both settings named.
#[test]
fn the_frame_cache_changes_no_answer() {
    use pilotage::vo::feature::{OrbConfig, detect_features, match_features};
    let map = common::wv3();
    let (cam, frames) = common::survey_frames(&map, 540, 12);
    let streamed = FeatureOdometry::new(cam);
    for w in frames.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        let alt = a.truth.alt_agl;
        let s = streamed.measure(&a.image.data, a.truth.t, &b.image.data, b.truth.t, alt).unwrap();
        let f = FeatureOdometry::new(cam)
            .measure(&a.image.data, a.truth.t, &b.image.data, b.truth.t, alt)
            .unwrap();
        assert_eq!(
            (s.dx.to_bits(), s.dy.to_bits(), s.dtheta.to_bits()),
            (f.dx.to_bits(), f.dy.to_bits(), f.dtheta.to_bits())
        );
        assert_eq!(s.cov, f.cov);
    }
    // One buffer, rewritten with another frame between two calls.
    let (a, b, c) = (&frames[0], &frames[1], &frames[6]);
    let mut buf = b.image.data.clone();
    let alt = a.truth.alt_agl;
    let first = streamed.measure(&a.image.data, 0.0, &buf, 0.1, alt).unwrap();
    buf.copy_from_slice(&c.image.data);
    let second = streamed.measure(&a.image.data, 0.0, &buf, 0.1, alt).unwrap();
    let want = FeatureOdometry::new(cam).measure(&a.image.data, 0.0, &c.image.data, 0.1, alt).unwrap();
    assert_eq!(second.dx.to_bits(), want.dx.to_bits());
    assert!(
        (second.dx - first.dx).abs() > 0.5,
        "{} then {}: the cache answered for the old image",
        first.dx,
        second.dx
    );
    // Features of one detector cannot be matched under another's settings.
    let orb = OrbConfig::default();
    let d1 = detect_features(&a.image.data, 320, 240, &orb).unwrap();
    let d2 = detect_features(&b.image.data, 320, 240, &OrbConfig { features: 500, ..orb }).unwrap();
    let e = match_features(&d1, &d2, &orb, None, None).expect_err("mixed settings matched").to_string();
    assert!(e.contains("features 500") && e.contains(&format!("features {}", orb.features)), "{e}");
    assert!(d1.len() > 100 && !d2.is_empty());
}

/// `pilotage eval vo --by-effect` (issue 46's table): one effect at a time on the same held-out
/// pairs. Six cloud shadows, drawn anew on each view, break feature VO far more often than no
/// effect at all (measured on 200 pairs: 60.5% against 8.5% failed; on these 40, 65% against
/// 10%), the hybrid answers every pair, and the report states each set's camera effects.
#[test]
fn eval_vo_by_effect_reports_failures_per_effect() {
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .env("PILOTAGE_DATA", common::data())
        .args(["eval", "vo", "--by-effect", "--sets", "none,clouds-6", "--pairs", "40", "--json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let sets = v["sets"].as_array().unwrap();
    let failed = |i: usize, m: &str| 1.0 - common::num(&sets[i], &[m, "answered"]);
    eprintln!("features failed: none {:.3}, clouds-6 {:.3}", failed(0, "features"), failed(1, "features"));
    assert_eq!(sets[1]["set"]["photometric"]["cloud_shadows"], 6, "{}", sets[1]["set"]);
    assert!(failed(1, "features") >= failed(0, "features") + 0.3, "{v}");
    assert!(failed(0, "hybrid") == 0.0 && failed(1, "hybrid") == 0.0, "{v}");
}
