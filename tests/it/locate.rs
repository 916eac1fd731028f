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

/// One frame of [`turned_frames`]: the heading error and σ (rad), the peak ratio, and the
/// position errors with and without the heading search, m.
type TurnedFrame = (Option<(f64, f64)>, f64, f64, f64);

/// Frames of `camera` at `mpp`, turned 3° from the prior's heading (alternately each way), each
/// searched on `reference` by the default NCC fix source with and without the heading search,
/// the prior 10 m off: per frame, the heading found and its σ (error against the truth, rad),
/// the peak ratio, and the position errors with and without the search, m.
fn turned_frames(
    camera: &dyn pilotage::map::MapSource,
    reference: &dyn pilotage::map::MapSource,
    mpp: f64,
) -> Vec<TurnedFrame> {
    use pilotage::fix::{FixRequest, FixSource, ncc::NccFixSource};
    use pilotage::geo::{Geodetic, LatLon, LocalFrame, Ned};
    use pilotage::map::RenderRequest;
    let on = pilotage::nav::NavConfig::default().ncc_fix();
    let off = pilotage::fix::ncc::NccFixConfig { heading_search_deg: 0.0, ..on };
    let (w, h) = (320u32, 240u32);
    let margin = 0.5 * (on.ncc.search_width as f64).hypot(on.ncc.search_height as f64) * mpp + 20.0;
    let area = cross_date::common_area(camera, reference, margin);
    (0..12)
        .filter_map(|i| {
            let (a, b) = ((i as f64 * 0.618_034 + 0.1) % 1.0, (i as f64 * 0.381_966 + 0.3) % 1.0);
            let truth = LatLon::new(
                area.south + a * (area.north - area.south),
                area.west + b * (area.east - area.west),
            );
            let yaw = (i as f64 * 31.0).to_radians();
            let turn = if i % 2 == 0 { 3f64 } else { -3.0 }.to_radians();
            let frame = camera.render(&RenderRequest::north_up(truth, w, h, mpp).with_rotation(yaw)).unwrap();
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
            // A frame over water or a flat roof has no match to give (refused as texture-less).
            let a_on = NccFixSource { reference, cfg: on }.fix(&req).answer?;
            let a_off = NccFixSource { reference, cfg: off }.fix(&req).answer?;
            assert!(a_off.heading.is_none());
            let heading = a_on.heading.map(|(hd, s)| (pilotage::geo::wrap_pi(hd - yaw), s));
            eprintln!(
                "frame {i}: r {:.2}, heading error, σ {:.2?}°, position {:.2} m (at the prior's heading {:.2} m)",
                a_on.peak_ratio,
                heading.map(|(e, s)| (e.to_degrees(), s.to_degrees())),
                dist(a_on.position),
                dist(a_off.position)
            );
            Some((heading, a_on.peak_ratio, dist(a_on.position), dist(a_off.position)))
        })
        .collect()
}

/// A frame turned 3° from the filter's heading is matched at its own heading (the search of
/// `[nav] fix_heading_search_deg`). On the Chicago raster at 2800 m (10 m pixels, the frames
/// from the same raster), the range the heading's σ was calibrated on: of the frames not over
/// the lake (at least 10 of 12), all but one give a heading within 0.5° (those flights' worst:
/// 0.19°), each within 3σ at a peak ratio of at least 2, and the places are 0.06–1.8 m off
/// against 17–57 m at the prior's heading. Across the two Longmont dates (0.45 m pixels) the
/// search does not run: the 2 m `fix_sigma` over the pixel would make its heading 5° uncertain
/// at best, coarser than its 1° step. There every fix is the one at the prior's heading.
#[test]
fn a_frame_turned_off_the_prior_heading_is_matched_at_its_own() {
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let longmont = turned_frames(&common::wv3(), &common::wv2(), 0.45);
    assert_eq!(longmont.len(), 12);
    for (i, f) in longmont.iter().enumerate() {
        assert!(f.0.is_none() && f.2 == f.3, "Longmont frame {i}: {f:?}");
    }
    let chicago = pilotage::map::GeoTiff::open(common::data().join("rasters/chicago_10m.tif")).unwrap();
    let coarse = turned_frames(&chicago, &chicago, 2800.0 / (160.0 / 30f64.to_radians().tan()));
    for (i, f) in coarse.iter().enumerate() {
        if let Some((e, s)) = f.0 {
            assert!(
                f.1 >= 2.0 && e.abs() <= 3.0 * s,
                "frame {i}: r {:.2}, {:.2}° off at σ {:.2}°",
                f.1,
                e.to_degrees(),
                s.to_degrees()
            );
        }
    }
    let given = coarse.iter().filter(|f| f.0.is_some_and(|(e, _)| e.abs().to_degrees() < 0.5)).count();
    assert!(coarse.len() >= 10, "{} Chicago frames matched", coarse.len());
    let (m_on, m_off) =
        (median(coarse.iter().map(|f| f.2).collect()), median(coarse.iter().map(|f| f.3).collect()));
    assert!(m_on < 0.1 * m_off, "median {m_on:.2} m against {m_off:.2} m at the prior's heading");
    assert!(
        given + 1 >= coarse.len(),
        "{given} of {} Chicago frames gave a heading within 0.5°",
        coarse.len()
    );
}
