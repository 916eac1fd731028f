//! The smoke job: a frame rendered from one date's tiles, found on the other date's tiles.
#![cfg(feature = "vision")]

use crate::common;

use pilotage::eval::cross_date::{self, CrossDateConfig};

#[test]
fn cross_date_frames_are_found_within_a_few_metres() {
    let (wv3, wv2) = (common::wv3(), common::wv2());
    let cfg = CrossDateConfig::default();
    let trials = cross_date::run_trials(&wv3, &wv2, 24, 7, &cfg, |_| {}).unwrap();
    let s = cross_date::stats(&trials).unwrap();
    let prior = pilotage::eval::ErrorStats::of(
        &trials.iter().map(|t| t.prior_error.horizontal_norm()).collect::<Vec<_>>(),
    )
    .unwrap();
    eprintln!("cross-date: {s:?}; prior error {prior:?}");
    // ../shared/DATA.md, measured with Python OpenCV on 100 frames of the same pair, same
    // window and prior: median 1.2 m, p95 2.5 m, none beyond 5 m. The two dates' own
    // georeferencing disagrees by ~0.8 m on average, so nothing can do much better than 1 m.
    assert!(s.median < 2.0, "median {:.2} m", s.median);
    assert!(s.max < 5.0, "max {:.2} m", s.max);
    // And the fix must beat the prior it started from by a wide margin.
    assert!(s.median < 0.2 * prior.median, "median {:.2} m vs prior {:.2} m", s.median, prior.median);
}

#[test]
fn same_date_frames_are_found_to_a_fraction_of_a_pixel() {
    // Frame and reference from the same tiles: what remains is the resampling of two windows
    // at different sub-pixel phases and the bias of a parabolic peak fit, well under half a
    // pixel (0.25 m at 0.5 m/px).
    let wv3 = common::wv3();
    let cfg = CrossDateConfig::default();
    let trials = cross_date::run_trials(&wv3, &wv3, 12, 3, &cfg, |_| {}).unwrap();
    let s = cross_date::stats(&trials).unwrap();
    eprintln!("same-date: {s:?}");
    assert!(s.max < 0.5 * cfg.mpp, "max {:.3} m", s.max);
    assert!(trials.iter().all(|t| t.matched.score > 0.9), "same-date NCC should be near 1");
}

/// `pilotage eval ncc` on a walk the navigator's defaults were not fitted on (seed 11; they
/// come from seed 7's: 1.41 m² shared over 113 m, 0.35 of the fix's 4 m²). The fixes the source
/// accepts are not overconfident under its 2 m σ (z68 ≤ 1 and at least 98.9 − 5 % inside 3σ,
/// the regression fixes' coverage rule; measured z68 0.46, 99.9%), their mean offset is the two
/// dates' registration (DATA.md: about 0.8 m; measured 0.7 m), nearly all of an error is
/// shared with the fixes of the next frames (the first bin's correlation: measured 0.95), and
/// the walk's fit agrees with the shipped fix offset: the share within 0.12, the length within
/// a factor 1.6 and σ_b within 25% (seeds 7 and 11: 0.35 and 0.28, 113 and 148 m, 1.19 and
/// 1.05 m).
#[test]
fn the_ncc_fixes_share_the_offset_the_navigator_models() {
    use pilotage::eval::ncc::{self, NccEvalConfig};
    let nav = pilotage::nav::NavConfig::default();
    let camera = pilotage::camera::Camera::nadir(
        pilotage::camera::Intrinsics::from_hfov(320, 240, 60f64.to_radians()).unwrap(),
    );
    let cfg = NccEvalConfig { seed: 11, ..Default::default() };
    let r = ncc::evaluate(
        &common::wv3(),
        &common::wv2(),
        camera,
        pilotage::sim::Photometric::realistic(),
        &pilotage::sim::TrajectoryConfig::default(),
        nav.ncc_fix(),
        &cfg,
    )
    .unwrap();
    let fit = r.correlation.fit.expect("a fit");
    let share = r.share_of_sigma.unwrap();
    eprintln!(
        "{} of {} accepted, {:?}, offset {:?}, z68 {:.2}, coverage {:?}, first bin {:.2}; fit {fit:?}, share {share:.2}",
        r.accepted,
        r.requests,
        r.error,
        r.mean_error_ne,
        r.z68,
        r.coverage,
        r.correlation.bins[0].correlation
    );
    assert!(r.accepted as f64 >= 0.9 * r.requests as f64, "{} of {}", r.accepted, r.requests);
    assert!(r.z68 <= 1.0, "z68 {}", r.z68);
    assert!(r.coverage[2] >= 0.989 - 0.05, "3σ coverage {}", r.coverage[2]);
    assert!(r.mean_error_ne.0.hypot(r.mean_error_ne.1) <= 1.5, "offset {:?}", r.mean_error_ne);
    assert!(r.correlation.bins[0].correlation >= 0.8, "{:?}", r.correlation.bins[0]);
    assert!((share - nav.fix_bias_share).abs() <= 0.12, "share {share} against {}", nav.fix_bias_share);
    let (l, sb) = (nav.filter.fix_bias_length, nav.filter.fix_bias_std);
    assert!(fit.length_m >= l / 1.6 && fit.length_m <= l * 1.6, "length {} against {l}", fit.length_m);
    assert!((fit.bias_std_m - sb).abs() <= 0.25 * sb, "σ_b {} against {sb}", fit.bias_std_m);
}

/// A frame turned 3° from the filter's heading, the other date's map searched: the NCC fix
/// source finds the frame's own heading (the search of `[nav] fix_heading_search_deg`) and
/// matches it there. Bounds: each heading within 3σ of its own stated σ and within half the
/// turn (measured: 0.02–1.14°, σ 0.36–4°); the median position error below the 2 m
/// `fix_sigma` and no worse than the same fixes' at the prior's heading (measured 1.07 m
/// against 2.15 m; the worst 4.7 m against 8.4 m).
#[test]
fn a_frame_turned_off_the_prior_heading_is_matched_at_its_own() {
    use pilotage::fix::{FixRequest, FixSource, ncc::NccFixSource};
    use pilotage::geo::{Geodetic, LatLon, LocalFrame, Ned};
    use pilotage::map::{MapSource, RenderRequest};
    let (wv3, wv2) = (common::wv3(), common::wv2());
    let nav = pilotage::nav::NavConfig::default();
    let on = nav.ncc_fix();
    let off = pilotage::fix::ncc::NccFixConfig { heading_search_deg: 0.0, ..on };
    let area = cross_date::common_area(&wv3, &wv2, 300.0);
    let (mpp, (w, h)) = (0.45, (320u32, 240u32));
    let (mut err_on, mut err_off, mut found) = (Vec::new(), Vec::new(), 0);
    for i in 0..12 {
        let (a, b) = ((i as f64 * 0.618_034 + 0.1) % 1.0, (i as f64 * 0.381_966 + 0.3) % 1.0);
        let truth =
            LatLon::new(area.south + a * (area.north - area.south), area.west + b * (area.east - area.west));
        let yaw = (i as f64 * 31.0).to_radians();
        let turn = if i % 2 == 0 { 3f64 } else { -3.0 }.to_radians();
        let frame = wv3.render(&RenderRequest::north_up(truth, w, h, mpp).with_rotation(yaw)).unwrap();
        let lf = LocalFrame::new(Geodetic::new(truth.lat, truth.lon, 0.0));
        let prior = lf.to_geodetic(Ned::new(6.0, -8.0, 0.0)).latlon();
        let req = FixRequest {
            t: 0.0,
            pixels: &frame.data,
            width: w,
            height: h,
            mpp,
            yaw: yaw - turn,
            prior,
            prior_std_m: 5.0,
            lost: false,
        };
        let dist = |p: LatLon| {
            let d = lf.latlon_to_ned(p);
            d.n.hypot(d.e)
        };
        let a_on = NccFixSource { reference: &wv2, cfg: on }.fix(&req).answer.expect("a match");
        let a_off = NccFixSource { reference: &wv2, cfg: off }.fix(&req).answer.expect("a match");
        assert!(a_off.heading.is_none());
        let (e_on, e_off) = (dist(a_on.position), dist(a_off.position));
        let dh = a_on.heading.map(|(h, s)| (pilotage::geo::wrap_pi(h - yaw).to_degrees(), s.to_degrees()));
        eprintln!(
            "frame {i}: heading error, σ {dh:.2?}°, position {e_on:.2} m (at the prior's heading {e_off:.2} m)"
        );
        if let Some((hd, s)) = a_on.heading {
            found += 1;
            let e = pilotage::geo::wrap_pi(hd - yaw).abs();
            assert!(
                e <= 3.0 * s && e < 0.5 * turn.abs(),
                "frame {i}: heading {:.2}° off, σ {:.2}°",
                e.to_degrees(),
                s.to_degrees()
            );
        }
        err_on.push(e_on);
        err_off.push(e_off);
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (m_on, m_off) = (median(&mut err_on), median(&mut err_off));
    eprintln!("headings found {found}/12; median error {m_on:.2} m, at the prior's heading {m_off:.2} m");
    assert!(found >= 10, "{found} of 12 frames gave a heading");
    assert!(
        m_on < nav.fix_sigma && m_on <= m_off,
        "median {m_on:.2} m against {m_off:.2} m at the prior's heading"
    );
}
