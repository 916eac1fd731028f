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
