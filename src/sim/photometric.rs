//! Photometric effects on rendered frames: brightness, contrast and gamma, Gaussian noise,
//! motion blur, haze, vignetting and cloud shadows. Seeded; every field defaults to "off".

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Photometric {
    /// Added to every value, grey levels (default 0).
    pub brightness: f64,
    /// Multiplies the deviation from mid-grey 128 (default 1).
    pub contrast: f64,
    /// Output = 255·(v/255)^gamma (default 1).
    pub gamma: f64,
    /// Gaussian noise σ, grey levels (default 0): the sensor's read (dark) noise.
    pub noise_std: f64,
    /// Shot noise: the noise variance grows by this many grey levels² per grey level of
    /// signal (default 0). With `noise_std` it is EMVA 1288's linear camera model,
    /// σ²(y) = σ_d² + K·y for a signal of y grey levels above dark, K the system gain in grey
    /// levels per electron: `noise_std` 1 and `shot_noise` 0.04 give σ 2.47 at mid-grey.
    pub shot_noise: f64,
    /// Linear motion blur length, px (default 0), along `blur_angle_deg` (image x = 0°).
    pub blur_px: f64,
    pub blur_angle_deg: f64,
    /// Haze: blend towards `haze_level` by this fraction, 0..1 (default 0).
    pub haze: f64,
    pub haze_level: f64,
    /// Vignetting: corner brightness drops by this fraction, 0..1 (cos⁴-like falloff; default 0).
    pub vignetting: f64,
    /// Cloud shadows: how many soft elliptic shadows (default 0), how dark (fraction), how
    /// large (fraction of the image diagonal).
    pub cloud_shadows: u32,
    pub cloud_darkness: f64,
    pub cloud_size: f64,
}

impl Default for Photometric {
    fn default() -> Self {
        Self {
            brightness: 0.0,
            contrast: 1.0,
            gamma: 1.0,
            noise_std: 0.0,
            shot_noise: 0.0,
            blur_px: 0.0,
            blur_angle_deg: 0.0,
            haze: 0.0,
            haze_level: 200.0,
            vignetting: 0.0,
            cloud_shadows: 0,
            cloud_darkness: 0.4,
            cloud_size: 0.25,
        }
    }
}

impl Photometric {
    /// Checks every field; the error names it and its value.
    pub fn validate(&self) -> Result<(), (&'static str, f64)> {
        let fin = [
            ("brightness", self.brightness),
            ("blur_angle_deg", self.blur_angle_deg),
            ("haze_level", self.haze_level),
        ];
        for (f, v) in fin {
            if !v.is_finite() {
                return Err((f, v));
            }
        }
        let pos = [("contrast", self.contrast), ("gamma", self.gamma)];
        for (f, v) in pos {
            if !(v.is_finite() && v > 0.0) {
                return Err((f, v));
            }
        }
        let nonneg = [
            ("noise_std", self.noise_std),
            ("shot_noise", self.shot_noise),
            ("blur_px", self.blur_px),
            ("cloud_size", self.cloud_size),
        ];
        for (f, v) in nonneg {
            if !(v.is_finite() && v >= 0.0) {
                return Err((f, v));
            }
        }
        let unit =
            [("haze", self.haze), ("vignetting", self.vignetting), ("cloud_darkness", self.cloud_darkness)];
        for (f, v) in unit {
            if !(0.0..=1.0).contains(&v) {
                return Err((f, v));
            }
        }
        Ok(())
    }

    /// Applies the effects in the order a camera would see them: scene (cloud shadows, haze),
    /// optics (blur, vignetting), sensor (gain/contrast, gamma, noise).
    pub fn apply(&self, img: &mut [u8], width: u32, height: u32, seed: u64) {
        let (w, h) = (width as usize, height as usize);
        if img.len() != w * h || w == 0 || h == 0 {
            return;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut f: Vec<f64> = img.iter().map(|&v| v as f64).collect();
        // Cloud shadows: soft ellipses.
        let diag = (w as f64).hypot(h as f64);
        for _ in 0..self.cloud_shadows {
            let (cx, cy) = (rng.random_range(0.0..w as f64), rng.random_range(0.0..h as f64));
            let r = (self.cloud_size * diag * rng.random_range(0.5..1.5)).max(1.0);
            let (a, b) = (r, r * rng.random_range(0.4..1.0));
            let th: f64 = rng.random_range(0.0..std::f64::consts::PI);
            let (s, c) = th.sin_cos();
            for y in 0..h {
                for x in 0..w {
                    let (dx, dy) = (x as f64 - cx, y as f64 - cy);
                    let (u, v) = ((c * dx + s * dy) / a, (-s * dx + c * dy) / b);
                    let d2 = u * u + v * v;
                    if d2 < 4.0 {
                        // Full shadow inside the ellipse, smooth edge to twice its size.
                        let k = if d2 <= 1.0 {
                            1.0
                        } else {
                            0.5 * (1.0 + (std::f64::consts::PI * (d2.sqrt() - 1.0)).cos())
                        };
                        f[y * w + x] *= 1.0 - self.cloud_darkness * k;
                    }
                }
            }
        }
        if self.haze > 0.0 {
            for v in f.iter_mut() {
                *v = (1.0 - self.haze) * *v + self.haze * self.haze_level;
            }
        }
        if self.blur_px >= 1.0 {
            let n = self.blur_px.round() as i64;
            let (s, c) = self.blur_angle_deg.to_radians().sin_cos();
            let src = f.clone();
            for y in 0..h as i64 {
                for x in 0..w as i64 {
                    let mut acc = 0.0;
                    let mut cnt = 0.0f64;
                    for k in 0..=n {
                        let t = k as f64 - 0.5 * n as f64;
                        let (xx, yy) = ((x as f64 + t * c).round() as i64, (y as f64 + t * s).round() as i64);
                        if xx >= 0 && yy >= 0 && xx < w as i64 && yy < h as i64 {
                            acc += src[yy as usize * w + xx as usize];
                            cnt += 1.0;
                        }
                    }
                    f[y as usize * w + x as usize] = acc / cnt.max(1.0);
                }
            }
        }
        if self.vignetting > 0.0 {
            for y in 0..h {
                for x in 0..w {
                    // The lens's law (cos⁴-like), scaled so the corner loses exactly `vignetting`.
                    let r = crate::camera::frame_radius(x, y, w, h);
                    let k = 1.0 - self.vignetting * crate::camera::vignetting_loss(r);
                    f[y * w + x] *= k;
                }
            }
        }
        let noisy = self.noise_std > 0.0 || self.shot_noise > 0.0;
        let read_var = self.noise_std * self.noise_std;
        for (o, v) in img.iter_mut().zip(f) {
            let mut x = 128.0 + (v - 128.0) * self.contrast + self.brightness;
            x = 255.0 * (x.clamp(0.0, 255.0) / 255.0).powf(self.gamma);
            if noisy {
                let z: f64 = StandardNormal.sample(&mut rng);
                x += (read_var + self.shot_noise * x).sqrt() * z;
            }
            *o = x.round().clamp(0.0, 255.0) as u8;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The variance of a flat frame's noise at two grey levels: EMVA 1288's σ_d² + K·y (and
    /// the 1/12 of rounding to whole grey levels).
    #[test]
    fn shot_noise_grows_with_the_signal() {
        let p = Photometric { noise_std: 1.0, shot_noise: 0.04, ..Default::default() };
        for level in [32u8, 200] {
            let mut img = vec![level; 320 * 240];
            p.apply(&mut img, 320, 240, 7);
            let n = img.len() as f64;
            let mean = img.iter().map(|&v| v as f64).sum::<f64>() / n;
            let var = img.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
            let want = 1.0 + 0.04 * level as f64 + 1.0 / 12.0;
            assert!((var / want - 1.0).abs() < 0.05, "level {level}: variance {var}, model {want}");
            assert!((mean - level as f64).abs() < 0.05, "level {level}: mean {mean}");
        }
    }
}
