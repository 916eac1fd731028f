//! Feature homographies on real photographs (Debian opencv-doc samples), not simulated frames.
#![cfg(feature = "vision")]

mod common;

use nalgebra::{Matrix3, Vector3};
use pilotage::vo::feature::{OrbConfig, estimate_homography};

fn grey(name: &str) -> (Vec<u8>, u32, u32) {
    let img = image::open(common::data().join("opencv").join(name)).unwrap().to_luma8();
    let (w, h) = img.dimensions();
    (img.into_raw(), w, h)
}

#[test]
fn graf1_to_graf3_matches_the_ground_truth_homography() {
    let xml = std::fs::read_to_string(common::data().join("opencv/H1to3p.xml")).unwrap();
    let data = &xml[xml.find("<data>").unwrap() + 6..xml.find("</data>").unwrap()];
    let v: Vec<f64> = data.split_whitespace().map(|s| s.parse().unwrap()).collect();
    let gt = Matrix3::from_row_slice(&v);
    let (a, w, h) = grey("graf1.png");
    let (b, _, _) = grey("graf3.png");
    for sift in [false, true] {
        let est =
            estimate_homography(&a, &b, w, h, &OrbConfig { features: 4000, sift, ..OrbConfig::default() })
                .unwrap();
        // Reprojection error of the estimate against H1to3p over a grid of graf1.
        let mut worst = 0.0f64;
        let mut sum = 0.0;
        let mut n = 0;
        for i in 0..=10 {
            for j in 0..=10 {
                let x =
                    Vector3::new(w as f64 * (0.1 + 0.08 * i as f64), h as f64 * (0.1 + 0.08 * j as f64), 1.0);
                let (p, q) = (est.h * x, gt * x);
                let e = (p.x / p.z - q.x / q.z).hypot(p.y / p.z - q.y / q.z);
                worst = worst.max(e);
                sum += e;
                n += 1;
            }
        }
        let mean = sum / n as f64;
        eprintln!(
            "graf1→graf3 ({}): {} inliers of {} matches; reprojection vs H1to3p mean {mean:.2} px, max {worst:.2} px",
            if sift { "SIFT" } else { "ORB" },
            est.inliers,
            est.matches
        );
        // Issue 5: within 2 px of reprojection error.
        assert!(mean <= 2.0, "mean {mean}");
    }
}
