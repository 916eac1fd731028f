use super::*;

/// The reference σ of the power-law calibration, m.
pub const SIGMA_REF_M: f64 = 10.0;
/// The reference familiarity of the calibration (about the median of camera-date views).
pub const FAMILIARITY_REF: f64 = 0.75;

/// A recalibration of σ fitted on validation views: each axis's σ (in metres) becomes
/// `temperature · σ_ref · (σ / σ_ref)^exponent`, σ_ref = 10 m, ρ kept. With exponent 1 it is
/// a plain temperature. The second parameter is there because the network's errors are a
/// mixture: views it recognises, whose σ it overstates, and views it mistakes for another
/// place, where σ is large but not large enough: one factor cannot shrink the first and widen
/// the second (measured: the best single temperature left the 1σ/2σ/3σ coverage 12, 9 and 12
/// points off on the validation views; see docs/regression.md).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Calibration {
    pub temperature: f64,
    pub exponent: f64,
    /// σ is also multiplied by exp(gain · (0.75 − familiarity)): views unlike any trained
    /// place get wider ellipses (0: none).
    pub familiarity_gain: f64,
    /// The anchors head's covariance is the second moment, about the trained posterior's mean,
    /// of the posterior with its logits multiplied by this (1: the trained moments). It is
    /// the classifier's temperature scaling, applied to the spread only: below 1 a view that
    /// a distant place could also explain gets a σ reaching it, while the mean stays the
    /// trained posterior's (softening the mean too pulls it towards the area's centre). The
    /// date change makes such views common; the same-date training never showed them.
    pub logit_scale: f64,
    /// Views it was fitted on.
    pub views: usize,
    /// Coverage of the 1σ/2σ/3σ ellipses on those views before and after.
    pub coverage_before: [f64; 3],
    pub coverage_after: [f64; 3],
    /// Quantile recalibration of the ellipses' size ([`RadialMap`], `--calibration-mode
    /// quantile`): None keeps the normal's kσ ellipses.
    pub radial: Option<RadialMap>,
}

/// Radii ρ (in σ of the χ²(2) normal) of the knots of a [`RadialMap`]: 0.25, 0.5, … 3.5.
pub const RADIAL_KNOTS: usize = 14;

/// The knot radius j (0-based), in σ.
pub fn radial_knot(j: usize) -> f64 {
    0.25 * (j + 1) as f64
}

/// Quantile recalibration of a bivariate normal's ellipses (Kuleshov et al. 2018's recipe,
/// in its radial form for two dimensions): the ellipse that holds a normal's kσ probability,
/// 1 − exp(−k²/2), is the calibrated covariance's ellipse of Mahalanobis radius
/// `radius(k)`, the validation views' quantile of that probability. The normal's shape (ρ,
/// σx/σy) and centre stay; only the radial profile follows the errors' own: a narrow core of
/// recognised views and a heavy tail of mistaken ones, which no single σ scale fits at 1σ,
/// 2σ and 3σ together (docs/regression.md).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RadialMap {
    /// Mahalanobis radius under the calibrated covariance at each knot ρ_j = 0.25 (j + 1),
    /// strictly increasing.
    pub radius: [f64; RADIAL_KNOTS],
}

pub(super) fn knot_radii() -> [f64; RADIAL_KNOTS] {
    std::array::from_fn(radial_knot)
}

/// The piecewise-linear map through (0, 0) and the increasing knots (xs, ys), the last
/// knot's ratio ys/xs beyond it.
pub(super) fn piecewise(x: f64, xs: &[f64; RADIAL_KNOTS], ys: &[f64; RADIAL_KNOTS]) -> f64 {
    let mut prev = (0.0, 0.0);
    for (&xj, &yj) in xs.iter().zip(ys) {
        if x <= xj {
            return prev.1 + (yj - prev.1) * (x - prev.0) / (xj - prev.0);
        }
        prev = (xj, yj);
    }
    prev.1 * x / prev.0
}

impl RadialMap {
    /// The map fitted on `d2` (squared Mahalanobis distances under the calibrated covariance
    /// of the validation views): knot j at the empirical quantile of probability
    /// 1 − exp(−ρ_j²/2) (Hazen plotting positions, linear between order statistics). None for
    /// fewer than 20 finite values. Knots past the largest value extend its radius ratio.
    pub fn fit(d2: &[f64]) -> Option<Self> {
        let mut r: Vec<f64> = d2.iter().filter(|d| d.is_finite() && **d >= 0.0).map(|d| d.sqrt()).collect();
        if r.len() < 20 {
            return None;
        }
        r.sort_by(f64::total_cmp);
        let n = r.len() as f64;
        let mut radius = [0.0; RADIAL_KNOTS];
        let mut last = 0.0f64;
        for j in 0..RADIAL_KNOTS {
            let rho = radial_knot(j);
            let p = 1.0 - (-0.5 * rho * rho).exp();
            // Position of p among the order statistics: (i + 0.5) / n for the i-th (0-based).
            let x = p * n - 0.5;
            let q = if x <= 0.0 {
                // Below the first order statistic: linear from (0, 0).
                r[0] * p * n / 0.5
            } else if x >= n - 1.0 {
                // Beyond the sample: the previous knot's ratio carries on.
                if j > 0 { radius[j - 1] * rho / radial_knot(j - 1) } else { r[r.len() - 1] }
            } else {
                let i = x.floor() as usize;
                let f = x - i as f64;
                r[i] * (1.0 - f) + r[i + 1] * f
            };
            let q = q.max(last * (1.0 + 1e-9) + 1e-12);
            radius[j] = q;
            last = q;
        }
        Some(Self { radius })
    }

    /// The calibrated radius, in σ, of a Mahalanobis radius `r` under the calibrated
    /// covariance: linear between (0, 0) and the knots, the last knots' ratio beyond.
    pub fn rho(&self, r: f64) -> f64 {
        piecewise(r, &self.radius, &knot_radii())
    }

    /// The Mahalanobis radius (under the calibrated covariance) of the calibrated kσ
    /// ellipse: the inverse of [`rho`](Self::rho).
    pub fn radius(&self, k: f64) -> f64 {
        piecewise(k, &knot_radii(), &self.radius)
    }

    /// Checks a map read from a card: finite, positive, strictly increasing radii.
    pub fn validate(&self) -> Result<(), String> {
        let mut last = 0.0;
        for (j, &r) in self.radius.iter().enumerate() {
            if !(r.is_finite() && r > last) {
                return Err(format!(
                    "radius[{j}] = {r}: the radii must be finite and strictly increasing from 0"
                ));
            }
            last = r;
        }
        Ok(())
    }
}

impl Calibration {
    /// No change.
    pub const IDENTITY: Calibration = Calibration {
        temperature: 1.0,
        exponent: 1.0,
        familiarity_gain: 0.0,
        logit_scale: 1.0,
        views: 0,
        coverage_before: [0.0; 3],
        coverage_after: [0.0; 3],
        radial: None,
    };
    /// A calibrated σ, m, of a raw one of a view of this familiarity.
    pub fn sigma(&self, sigma_m: f64, familiarity: f64) -> f64 {
        let g = if self.familiarity_gain == 0.0 {
            1.0
        } else {
            (self.familiarity_gain * (FAMILIARITY_REF - familiarity)).exp()
        };
        self.temperature * SIGMA_REF_M * (sigma_m / SIGMA_REF_M).powf(self.exponent) * g
    }

    /// The squared calibrated radius of a squared Mahalanobis distance `d2` under the
    /// calibrated covariance: `d2` itself without a [`RadialMap`]. A truth lies in the
    /// calibrated kσ ellipse when this is ≤ k².
    pub fn radial_d2(&self, d2: f64) -> f64 {
        match &self.radial {
            Some(m) => m.rho(d2.max(0.0).sqrt()).powi(2),
            None => d2,
        }
    }

    /// The factor on the calibrated covariance's σ (its Mahalanobis radius) of the ellipse
    /// that holds the normal's kσ probability: k without a [`RadialMap`].
    pub fn ellipse_radius(&self, k: f64) -> f64 {
        match &self.radial {
            Some(m) => m.radius(k),
            None => k,
        }
    }
}

/// Coverage of the 1σ/2σ/3σ ellipses: the share of squared Mahalanobis distances ≤ k².
pub fn coverage(d2: &[f64], temperature: f64) -> [f64; 3] {
    let n = d2.len().max(1) as f64;
    let t2 = temperature * temperature;
    let mut out = [0.0; 3];
    for (k, o) in out.iter_mut().enumerate() {
        let lim = ((k + 1) * (k + 1)) as f64;
        *o = d2.iter().filter(|&&d| d / t2 <= lim).count() as f64 / n;
    }
    out
}

/// Mean NLL (m, with ln 2π) of the truth under the recalibrated normals.
pub fn calibrated_nll(scored: &[Scored], roi: &Roi, cal: &Calibration) -> f64 {
    scored
        .iter()
        .map(|s| {
            let m = s.prediction.covariance_ne(roi, cal);
            (2.0 * std::f64::consts::PI).ln()
                + 0.5 * m.determinant().max(1e-300).ln()
                + 0.5 * s.d2_calibrated(roi, cal)
        })
        .sum::<f64>()
        / scored.len().max(1) as f64
}

/// The (temperature, exponent, familiarity gain) of least NLL on `scored` (exponents 0.5–4 in
/// steps of 0.1, gains 0–32 in steps of 4 for the anchors head): a proper score, which rewards covering the gross errors and sharp
/// ellipses around the good ones together.
pub fn fit_calibration_nll(scored: &[Scored], roi: &Roi) -> Calibration {
    fit_calibration_nll_at(scored, roi, None)
}

/// [`fit_calibration_nll`] with the familiarity gain held at `gain` (`None`: fitted on its
/// grid like the temperature and exponent).
pub fn fit_calibration_nll_at(scored: &[Scored], roi: &Roi, gain: Option<f64>) -> Calibration {
    let mut best = (f64::INFINITY, Calibration::IDENTITY);
    let grid = shapes(scored);
    // A held gain: the grid's exponents at that gain (on the grid or off it).
    let grid: Vec<Calibration> = match gain {
        None => grid,
        Some(g) => grid
            .into_iter()
            .filter(|c| c.familiarity_gain == 0.0)
            .map(|c| Calibration { familiarity_gain: g, ..c })
            .collect(),
    };
    let n = scored.len().max(1) as f64;
    let ln_2pi = (2.0 * std::f64::consts::PI).ln();
    for base in grid {
        // At one shape every calibrated σ is the temperature t times its σ at t = 1, so the
        // covariance is t² times, its determinant t⁴ times and d² 1/t² times: the mean NLL
        // ([`calibrated_nll`]) is ln 2π + 2 ln t + a + b / 2t², with a the mean ½ ln det and b
        // the mean d² at t = 1, read off once per shape.
        let unit = Calibration { temperature: 1.0, ..base };
        let (mut a, mut b) = (0.0, 0.0);
        for s in scored {
            a += 0.5 * s.prediction.covariance_ne(roi, &unit).determinant().max(1e-300).ln();
            b += s.d2_calibrated(roi, &unit);
        }
        let (a, b) = (a / n, b / n);
        let mut t: f64 = 0.05;
        while t <= 50.0 {
            let nll = ln_2pi + 2.0 * t.ln() + a + 0.5 * b / (t * t);
            if nll < best.0 {
                best = (nll, Calibration { temperature: t, ..base });
            }
            t *= 1.03;
        }
    }
    with_coverage(scored, roi, best.1)
}

/// `cal` with its view count and its coverage before and after on `scored`.
pub(super) fn with_coverage(scored: &[Scored], roi: &Roi, cal: Calibration) -> Calibration {
    let raw: Vec<f64> = scored.iter().map(|s| s.d2).collect();
    let after: Vec<f64> = scored.iter().map(|s| s.d2_calibrated(roi, &cal)).collect();
    Calibration {
        views: scored.len(),
        coverage_before: coverage(&raw, 1.0),
        coverage_after: coverage(&after, 1.0),
        ..cal
    }
}

/// The (familiarity gain, exponent) shapes of the calibration grids: gains 0–32 in steps of 4
/// (anchors head only), exponents 0.5–4 in steps of 0.1.
pub(super) fn shapes(scored: &[Scored]) -> Vec<Calibration> {
    let anchors = scored.iter().any(|s| s.prediction.familiarity != 1.0);
    let gains: Vec<f64> = if anchors { (0..=8).map(|g| 4.0 * g as f64).collect() } else { vec![0.0] };
    let mut out = Vec::new();
    for &gain in &gains {
        for bi in 0..=35 {
            out.push(Calibration {
                exponent: 0.5 + 0.1 * bi as f64,
                familiarity_gain: gain,
                ..Calibration::IDENTITY
            });
        }
    }
    out
}

/// How a network's σ is recalibrated on its validation views. Both keep the trained
/// posterior's mean and fit the spread only: a logit scale and a σ map of least validation NLL
/// ([`fit_calibration_nll`]).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum CalibrationMode {
    /// The normal of least NLL alone: the training's own calibration, before the looks are
    /// fitted.
    Spread,
    /// [`Spread`](Self::Spread)'s normal, then a quantile recalibration of its ellipses' size
    /// ([`RadialMap`]) on the same views: what the shipped cards carry.
    #[default]
    Quantile,
}

/// The full recalibration of a network on a view set: for each logit scale 0.1–1.5 on the
/// spread, the σ map of least NLL ([`fit_calibration_nll`]) on the predictions at that scale;
/// the scale of least NLL wins, and [`CalibrationMode::Quantile`] then fits the quantile map of
/// its Mahalanobis radii. Leaves the network at logit scale 1.
pub fn fit_full_calibration(
    net: &mut RegressionNet,
    set: &ViewSet,
    mode: CalibrationMode,
) -> Result<Calibration, NnError> {
    let input = head_input(net, set)?;
    fit_full_calibration_of(net, &input, set, mode)
}

/// [`fit_full_calibration`] from the head's input of the set, computed once by the caller.
pub(super) fn fit_full_calibration_of(
    net: &mut RegressionNet,
    input: &HeadInput,
    set: &ViewSet,
    mode: CalibrationMode,
) -> Result<Calibration, NnError> {
    let raw = score_input(net, input, set)?;
    let scales: Vec<f64> = (1..=15).map(|k| 0.1 * k as f64).collect();
    // (NLL, calibration) of each scale on the spread.
    let mut best: Option<(f64, Calibration)> = None;
    for &k in &scales {
        net.set_logit_scale(k);
        let sc = score_input(net, input, set);
        let sc = match sc {
            Ok(sc) => sc,
            Err(e) => {
                net.set_logit_scale(1.0);
                return Err(e);
            }
        };
        let c = Calibration { logit_scale: k, ..fit_calibration_nll(&sc, &net.roi) };
        let nll = calibrated_nll(&sc, &net.roi, &c);
        if best.as_ref().is_none_or(|b| nll.total_cmp(&b.0).is_lt()) {
            best = Some((nll, c));
        }
    }
    let mut c = best.expect("at least one scale").1;
    if mode == CalibrationMode::Quantile {
        net.set_logit_scale(c.logit_scale);
        let sc = score_input(net, input, set);
        net.set_logit_scale(1.0);
        let d2: Vec<f64> = sc?.iter().map(|s| s.d2_calibrated(&net.roi, &c)).collect();
        let map = RadialMap::fit(&d2).ok_or_else(|| NnError::BadConfig {
            field: "val_views",
            value: d2.len().to_string(),
            reason: "a quantile recalibration needs at least 20 validation views with a finite distance",
        })?;
        c.radial = Some(map);
        let after: Vec<f64> = d2.iter().map(|&d| c.radial_d2(d)).collect();
        c.coverage_after = coverage(&after, 1.0);
    }
    net.set_logit_scale(1.0);
    let raw_d2: Vec<f64> = raw.iter().map(|s| s.d2).collect();
    Ok(Calibration { coverage_before: coverage(&raw_d2, 1.0), ..c })
}

/// The major semi-axis of a 2×2 covariance's 1σ ellipse (square root of its larger
/// eigenvalue).
pub fn major_sigma(c: &nalgebra::Matrix2<f64>) -> f64 {
    let (a, b, d) = (c[(0, 0)], 0.5 * (c[(0, 1)] + c[(1, 0)]), c[(1, 1)]);
    let mid = 0.5 * (a + d);
    (mid + (0.25 * (a - d).powi(2) + b * b).sqrt()).max(0.0).sqrt()
}

/// A second calibration stage, for the fix source only: one factor on the calibrated σ,
/// fitted on validation views rendered like the deployed camera (`effects`), so that the
/// fixes the source returns and a filter would take (σ within `max_sigma_m`, inside a
/// `gate_sigma` innovation gate) have a mean squared Mahalanobis distance of 2, the χ²(2)
/// mean a filter's NIS test expects.
///
/// Why a second stage: the card's [`Calibration`] is fitted on the validation camera's
/// photometric mix (blur, haze, clouds) over all views, where the population of errors has a
/// heavy tail; a clean camera's returned fixes are much better than their σ says (measured on
/// the shipped model: 83% inside the 1σ ellipse against the nominal 39%, and a flight's mean
/// NIS of 0.57).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeployedScale {
    /// Multiplies the calibrated σ of every fix.
    pub scale: f64,
    /// The photometric effects of the views it was fitted on.
    pub effects: crate::nn::pairs::Effects,
    /// The fix source's limit and the filter's gate it was fitted for.
    pub max_sigma_m: f64,
    pub gate_sigma: f64,
    /// Validation views, how many of them the fit kept (returned and inside the gate), and how
    /// many were returned but fell outside the gate (a filter would reject them).
    pub views: usize,
    pub kept: usize,
    pub gated: usize,
    /// Mean squared Mahalanobis distance of all returned fixes after, gated ones included
    /// (the heavy tail a Gaussian cannot carry: views mistaken for another place).
    pub mean_d2_returned: f64,
    /// Mean squared Mahalanobis distance of the kept fixes before (scale 1, the views the
    /// source returns at scale 1) and after.
    pub mean_d2_before: f64,
    pub mean_d2_after: f64,
    /// Coverage of the 1σ/2σ/3σ ellipses of the kept fixes after.
    pub coverage_after: [f64; 3],
}

/// Fits [`DeployedScale::scale`] on scored views: `major` is each view's calibrated 1σ major
/// semi-axis (m) and `d2` its squared Mahalanobis distance under the calibrated covariance.
/// The kept set depends on the scale (a smaller σ lets more views pass `max_sigma_m`, and
/// moves the gate), so the fit is a fixed point: s ← s·√(mean d²(s) / 2), from s = 1.
/// Returns None when no view is kept.
pub fn fit_deployed_scale(
    major: &[f64],
    d2: &[f64],
    max_sigma_m: f64,
    gate_sigma: f64,
    effects: crate::nn::pairs::Effects,
) -> Option<DeployedScale> {
    // d² at scale s of the fixes the source returns (σ within the limit), and of those the
    // filter's gate keeps.
    let returned = |s: f64| -> Vec<f64> {
        major
            .iter()
            .zip(d2)
            .filter(|(m, d)| m.is_finite() && d.is_finite() && **m * s <= max_sigma_m)
            .map(|(_, d)| d / (s * s))
            .collect()
    };
    let kept =
        |s: f64| -> Vec<f64> { returned(s).into_iter().filter(|d| *d <= gate_sigma * gate_sigma).collect() };
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let before = kept(1.0);
    let mut s = 1.0f64;
    let mut k = before.clone();
    for _ in 0..200 {
        if k.is_empty() {
            return None;
        }
        let next = s * (mean(&k) / 2.0).sqrt();
        let done = (next / s - 1.0).abs() < 1e-6;
        s = next;
        k = kept(s);
        if done {
            break;
        }
    }
    if k.is_empty() {
        return None;
    }
    let returned = returned(s);
    Some(DeployedScale {
        scale: s,
        effects,
        max_sigma_m,
        gate_sigma,
        views: major.len(),
        kept: k.len(),
        gated: returned.len() - k.len(),
        mean_d2_returned: mean(&returned),
        mean_d2_before: mean(&before),
        mean_d2_after: mean(&k),
        coverage_after: coverage(&k, 1.0),
    })
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;
    use crate::fix::regression::RegressionFixConfig;
    use crate::nn::pairs::Effects;
    use rand::SeedableRng;
    use rand_distr::Distribution;

    /// A single temperature, the foil of the tests below: the one whose 1σ/2σ/3σ coverage is
    /// closest to the nominal (the least worst of the three absolute gaps, on a log grid from
    /// 0.05 to 50 with 0.5% steps). Exponent 1.
    fn fit_temperature(d2: &[f64]) -> Calibration {
        let mut best = (f64::INFINITY, 1.0);
        let mut t = 0.05;
        while t <= 50.0 {
            let c = coverage(d2, t);
            let g = (0..3).map(|k| (c[k] - NOMINAL_COVERAGE[k]).abs()).fold(0.0, f64::max);
            if g < best.0 - 1e-12 {
                best = (g, t);
            }
            t *= 1.005;
        }
        Calibration {
            temperature: best.1,
            exponent: 1.0,
            familiarity_gain: 0.0,
            logit_scale: 1.0,
            views: d2.len(),
            coverage_before: coverage(d2, 1.0),
            coverage_after: coverage(d2, best.1),
            radial: None,
        }
    }

    /// The temperature scan in closed form picks what evaluating [`calibrated_nll`] at every
    /// grid point picks: on 300 synthetic predictions of spread σ, correlation and
    /// familiarity, with errors drawn from a normal 1.7× as wide, the same temperature,
    /// exponent and gain, and a least NLL within 1e-9 of the brute force's.
    #[test]
    fn the_closed_form_temperature_scan_is_the_brute_force_one() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let n = rand_distr::StandardNormal;
        let d = f64::to_radians;
        let b = crate::map::GeoBounds { south: d(40.15), north: d(40.16), west: d(-105.1), east: d(-105.09) };
        let roi = Roi::new(b);
        let scored: Vec<Scored> = (0..300)
            .map(|_| {
                let u = |r: &mut rand_chacha::ChaCha8Rng| rand::Rng::random_range(r, 0.0..1.0f64);
                let (sx, sy) = (0.005 + 0.05 * u(&mut rng), 0.005 + 0.05 * u(&mut rng));
                let p = Prediction {
                    x: 0.5,
                    y: 0.5,
                    sigma_x: sx,
                    sigma_y: sy,
                    rho: 0.6 * (u(&mut rng) - 0.5),
                    familiarity: 0.5 + 0.5 * u(&mut rng),
                };
                let (a, c): (f64, f64) = (n.sample(&mut rng), n.sample(&mut rng));
                let truth = roi.denormalise(0.5 + 1.7 * sx * a, 0.5 + 1.7 * sy * c);
                Scored::at(&roi, p, truth)
            })
            .collect();
        let fast = fit_calibration_nll(&scored, &roi);
        let mut brute = (f64::INFINITY, Calibration::IDENTITY);
        for base in shapes(&scored) {
            let mut t = 0.05;
            while t <= 50.0 {
                let c = Calibration { temperature: t, ..base };
                let nll = calibrated_nll(&scored, &roi, &c);
                if nll < brute.0 {
                    brute = (nll, c);
                }
                t *= 1.03;
            }
        }
        let b = brute.1;
        assert_eq!(
            (fast.temperature, fast.exponent, fast.familiarity_gain),
            (b.temperature, b.exponent, b.familiarity_gain)
        );
        assert!((calibrated_nll(&scored, &roi, &fast) - brute.0).abs() < 1e-9);
    }

    /// Coverage of samples drawn from the model itself is nominal, and a temperature recovers the
    /// scale of a normal whose σ was understated by 2.5×.
    #[test]
    fn the_temperature_recovers_a_known_miscalibration() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let n = rand_distr::StandardNormal;
        // d² of a bivariate normal is χ²₂; scaled by 2.5² when σ was 2.5× too small.
        let d2: Vec<f64> = (0..20_000)
            .map(|_| {
                let (a, b): (f64, f64) = (n.sample(&mut rng), n.sample(&mut rng));
                6.25 * (a * a + b * b)
            })
            .collect();
        let honest: Vec<f64> = d2.iter().map(|d| d / 6.25).collect();
        let c = coverage(&honest, 1.0);
        for k in 0..3 {
            assert!((c[k] - NOMINAL_COVERAGE[k]).abs() < 0.01, "{k}: {} vs {}", c[k], NOMINAL_COVERAGE[k]);
        }
        let cal = fit_temperature(&d2);
        assert!((cal.temperature - 2.5).abs() < 0.05, "T = {}", cal.temperature);
        for k in 0..3 {
            assert!((cal.coverage_after[k] - NOMINAL_COVERAGE[k]).abs() < 0.01);
        }
        assert!(cal.coverage_before[0] < 0.1, "{:?}", cal.coverage_before);
    }

    /// The quantile recalibration on a known heavy tail: 85% of errors a normal whose σ was
    /// overstated 2× and 15% one understated 4× (what the regression's recognised and mistaken
    /// views look like; no single σ scale fits that at 1σ, 2σ and 3σ). Fitted on 4 000 draws,
    /// then judged on 20 000 fresh ones: within 2.5 points of nominal at every level (the fit's
    /// sampling error is 0.8 points at 1σ, so the bound is 3 of those; on 400 draws, as the
    /// shipped map is fitted, it is 2.4). The map and its inverse agree, and a map that is not
    /// increasing is refused.
    #[test]
    fn the_quantile_recalibration_fits_a_heavy_tail() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let n = rand_distr::StandardNormal;
        let mut draw = |count: usize| -> Vec<f64> {
            (0..count)
                .map(|i| {
                    let (a, b): (f64, f64) = (n.sample(&mut rng), n.sample(&mut rng));
                    let s2 = if i % 20 < 17 { 0.25 } else { 16.0 };
                    s2 * (a * a + b * b)
                })
                .collect()
        };
        let (fit_on, judged) = (draw(4000), draw(20_000));
        let best_t = fit_temperature(&judged);
        let worst =
            (0..3).map(|k| (best_t.coverage_after[k] - NOMINAL_COVERAGE[k]).abs()).fold(0.0, f64::max);
        assert!(worst > 0.05, "one temperature fits this tail ({worst}): the case proves nothing");
        let m = RadialMap::fit(&fit_on).expect("400 values fit a map");
        m.validate().unwrap();
        let cal = Calibration { radial: Some(m), ..Calibration::IDENTITY };
        let after: Vec<f64> = judged.iter().map(|&d| cal.radial_d2(d)).collect();
        let c = coverage(&after, 1.0);
        for k in 0..3 {
            assert!(
                (c[k] - NOMINAL_COVERAGE[k]).abs() < 0.025,
                "{}σ: {} vs {}",
                k + 1,
                c[k],
                NOMINAL_COVERAGE[k]
            );
        }
        for k in [0.1, 0.8, 1.0, 2.0, 2.9, 3.0, 5.0] {
            let r = cal.ellipse_radius(k);
            assert!((m.rho(r) - k).abs() < 1e-9, "{k}: radius {r}, back {}", m.rho(r));
        }
        assert_eq!(Calibration::IDENTITY.ellipse_radius(2.0), 2.0);
        assert_eq!(Calibration::IDENTITY.radial_d2(3.5), 3.5);
        assert!(RadialMap::fit(&fit_on[..19]).is_none());
        let mut bad = m;
        bad.radius[5] = bad.radius[4];
        assert!(bad.validate().unwrap_err().contains("radius[5]"));
    }

    /// The deployed stage's fixed point on a known case: σ overstated 2× (d² = χ²₂ / 4), σ of
    /// 20–100 m against a 60 m limit. The fit must find 0.5, let the views whose σ shrinks under the
    /// limit in, and give the kept ones a mean d² of 2; with nothing under the limit it fits nothing.
    #[test]
    fn the_deployed_scale_recovers_a_known_overstatement() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let n = rand_distr::StandardNormal;
        let (mut major, mut d2) = (Vec::new(), Vec::new());
        for i in 0..20_000 {
            let (a, b): (f64, f64) = (n.sample(&mut rng), n.sample(&mut rng));
            major.push(20.0 + 80.0 * (i as f64 / 20_000.0));
            d2.push((a * a + b * b) / 4.0);
        }
        let d = fit_deployed_scale(&major, &d2, 60.0, 5.0, Effects::Clean).unwrap();
        assert!((d.scale - 0.5).abs() < 0.01, "{d:?}");
        assert!((d.mean_d2_after - 2.0).abs() < 0.02 && (d.mean_d2_before - 0.5).abs() < 0.02, "{d:?}");
        // At scale 1 half the views pass 60 m (σ 20–60 of 20–100); at 0.5 all of them do (≤ 50 m).
        assert!(d.kept + d.gated == 20_000 && d.gated < 10, "{d:?}");
        for k in 0..3 {
            assert!((d.coverage_after[k] - NOMINAL_COVERAGE[k]).abs() < 0.015, "{d:?}");
        }
        assert!(fit_deployed_scale(&[100.0; 10], &[1.0; 10], 60.0, 5.0, Effects::Clean).is_none());
        assert!(fit_deployed_scale(&[], &[], 60.0, 5.0, Effects::Clean).is_none());
        // Training fits it for the fix source's and the filter's defaults.
        let f = DeployedFit::default();
        assert_eq!(f.max_sigma_m, RegressionFixConfig::default().max_sigma_m);
        assert_eq!(f.gate_sigma, crate::filters::Config::default().position_gate);
        assert_eq!(f.effects, Effects::Clean);
    }
}
