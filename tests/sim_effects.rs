//! Photometric effects and sensor noise do what they say, measured on a real frame.

mod common;

use pilotage::map::{MapSource, RenderRequest};
use pilotage::sim::{Photometric, SensorConfig, Sensors};

fn frame() -> Vec<u8> {
    let m = common::wv3();
    m.render(&RenderRequest::north_up(m.bounds().centre(), 320, 240, 0.5)).unwrap().data
}

fn mean_std(v: &[u8]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().map(|&x| x as f64).sum::<f64>() / n;
    (m, (v.iter().map(|&x| (x as f64 - m).powi(2)).sum::<f64>() / n).sqrt())
}

fn apply(p: Photometric, img: &[u8], seed: u64) -> Vec<u8> {
    p.validate().unwrap();
    let mut o = img.to_vec();
    p.apply(&mut o, 320, 240, seed);
    o
}

#[test]
fn each_effect_moves_the_statistic_it_should() {
    let img = frame();
    let (m0, s0) = mean_std(&img);
    // Brightness: the mean moves by the offset (a few pixels clip at 255).
    let (m, _) = mean_std(&apply(Photometric { brightness: 20.0, ..Default::default() }, &img, 1));
    assert!((m - m0 - 20.0).abs() < 1.5, "{m} vs {m0}");
    // Contrast 0.5 halves the spread.
    let (_, s) = mean_std(&apply(Photometric { contrast: 0.5, ..Default::default() }, &img, 1));
    assert!((s / s0 - 0.5).abs() < 0.03, "{s} vs {s0}");
    // Gamma 2 darkens (v/255 < 1).
    let (m, _) = mean_std(&apply(Photometric { gamma: 2.0, ..Default::default() }, &img, 1));
    assert!(m < 0.8 * m0, "{m} vs {m0}");
    // Noise: the difference has the configured σ (plus rounding, 1/12 grey level²).
    let noisy = apply(Photometric { noise_std: 8.0, ..Default::default() }, &img, 7);
    let d: Vec<f64> = noisy.iter().zip(&img).map(|(a, b)| *a as f64 - *b as f64).collect();
    let sd = (d.iter().map(|x| x * x).sum::<f64>() / d.len() as f64).sqrt();
    assert!((sd - 8.0).abs() < 0.4, "{sd}");
    // Horizontal motion blur removes horizontal detail much more than vertical.
    let grad = |v: &[u8], dx: usize, dy: usize| -> f64 {
        let mut g = 0.0;
        for y in 0..240 - dy {
            for x in 0..320 - dx {
                g += (v[(y + dy) * 320 + x + dx] as f64 - v[y * 320 + x] as f64).powi(2);
            }
        }
        g
    };
    let blurred = apply(Photometric { blur_px: 9.0, ..Default::default() }, &img, 1);
    let (gx, gy) = (grad(&blurred, 1, 0) / grad(&img, 1, 0), grad(&blurred, 0, 1) / grad(&img, 0, 1));
    assert!(gx < 0.2 && gy > 2.0 * gx, "x {gx:.3}, y {gy:.3}");
    // Haze 0.5 halves the spread and pulls the mean half-way to the haze level.
    let (m, s) =
        mean_std(&apply(Photometric { haze: 0.5, haze_level: 200.0, ..Default::default() }, &img, 1));
    assert!((s / s0 - 0.5).abs() < 0.03 && (m - 0.5 * (m0 + 200.0)).abs() < 1.0, "{m} {s}");
    // Cloud shadows darken part of the frame.
    let cloudy = apply(Photometric { cloud_shadows: 2, cloud_darkness: 0.5, ..Default::default() }, &img, 3);
    let darker = cloudy.iter().zip(&img).filter(|(a, b)| (**a as f64) < 0.8 * **b as f64).count() as f64
        / img.len() as f64;
    assert!(darker > 0.05, "{darker}");
}

#[test]
fn vignetting_darkens_the_corners_by_the_stated_fraction() {
    let flat = vec![128u8; 320 * 240];
    let v = apply(Photometric { vignetting: 0.4, ..Default::default() }, &flat, 1);
    let centre = v[120 * 320 + 160] as f64;
    let corner = v[0] as f64;
    assert!((centre - 128.0).abs() <= 1.0, "{centre}");
    assert!((corner / 128.0 - 0.6).abs() < 0.02, "{corner}");
}

#[test]
fn effects_are_deterministic_per_seed_and_bad_values_are_named() {
    let img = frame();
    let p = Photometric { noise_std: 5.0, cloud_shadows: 1, ..Default::default() };
    assert_eq!(apply(p, &img, 11), apply(p, &img, 11));
    assert_ne!(apply(p, &img, 11), apply(p, &img, 12));
    assert_eq!(Photometric { haze: 1.5, ..Default::default() }.validate(), Err(("haze", 1.5)));
    assert!(matches!(Photometric { gamma: f64::NAN, ..Default::default() }.validate(), Err(("gamma", _))));
}

#[test]
fn sensor_noise_and_bias_have_the_configured_statistics() {
    let route = pilotage::sim::Route::load(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/routes/loop.toml"),
    )
    .unwrap();
    let samples = pilotage::sim::fly(&route, &Default::default()).unwrap();
    let cfg = SensorConfig {
        baro_std_m: 0.8,
        baro_bias_m: 2.0,
        compass_std_deg: 3.0,
        compass_bias_deg: -1.0,
        ..Default::default()
    };
    let mut s = Sensors::new(cfg, 9).unwrap();
    let (mut db, mut dc) = (Vec::new(), Vec::new());
    for x in &samples {
        let r = s.read(x);
        db.push(r.baro_alt - x.alt_agl);
        dc.push(pilotage::geo::wrap_pi(r.compass_heading - x.yaw).to_degrees());
    }
    let ms = |v: &[f64]| {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        (m, (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt())
    };
    let ((mb, sb), (mc, sc)) = (ms(&db), ms(&dc));
    let n = samples.len() as f64;
    eprintln!("{n} readings: baro bias {mb:.3} σ {sb:.3}; compass bias {mc:.3} σ {sc:.3}");
    // Bounds: 4 standard errors of the mean (σ/√n) and of the σ estimate (σ/√(2n)).
    assert!((mb - 2.0).abs() < 4.0 * 0.8 / n.sqrt() && (sb - 0.8).abs() < 4.0 * 0.8 / (2.0 * n).sqrt());
    assert!((mc + 1.0).abs() < 4.0 * 3.0 / n.sqrt() && (sc - 3.0).abs() < 4.0 * 3.0 / (2.0 * n).sqrt());
    assert!(Sensors::new(SensorConfig { baro_std_m: -1.0, ..Default::default() }, 0).is_err());
}
