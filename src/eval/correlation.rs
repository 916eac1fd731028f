//! How the errors of a fix source are shared between fixes by their separation, and the
//! settings of the filter's fix offset (EQUATIONS.md §2c) that model it. `eval regress` and
//! `eval ncc` fit them.

/// Fixes [`error_correlation`] cannot use: what it got and what it wants.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("error correlation: got {got}, want {want}")]
pub struct BadFixes {
    pub got: String,
    pub want: &'static str,
}

/// The separation bins of [`error_correlation`], m: each bin is `[edge i, edge i+1)`.
pub const CORRELATION_EDGES_M: [f64; 10] = [0.0, 15.0, 30.0, 50.0, 75.0, 100.0, 150.0, 200.0, 300.0, 500.0];

/// The fewest pairs a bin needs to enter the fit of [`error_correlation`].
pub const CORRELATION_MIN_PAIRS: usize = 30;

/// The shortest length [`error_correlation`] fits, m: the first bin's far edge. A shorter one
/// would put a shared part below the closest pairs' separation, where no pair measures it (on
/// independent errors such fits found 25 m² at 5 m from noise).
pub const CORRELATION_MIN_LENGTH_M: f64 = 15.0;

/// One separation bin of [`ErrorCorrelation`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CorrelationBin {
    pub from_m: f64,
    pub to_m: f64,
    pub pairs: usize,
    /// The pairs' mean separation, m (NaN without pairs).
    pub mean_separation_m: f64,
    /// The mean over the pairs of ½(e_e·e_e' + e_n·e_n'), m² (NaN without pairs).
    pub covariance_m2: f64,
    /// That over [`ErrorCorrelation::variance_m2`].
    pub correlation: f64,
}

/// An exponential fit C(d) = shared · exp(−d / length) of the binned covariance.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct CorrelationFit {
    /// C(0⁺), m² per axis: the part of a fix's error variance that nearby fixes share.
    pub shared_m2: f64,
    pub length_m: f64,
    /// `shared_m2` over the fixes' per-axis variance, clamped to [0, 0.95]: `[nav]
    /// fix_bias_share` (ρ₀).
    pub share: f64,
    /// √`shared_m2`: `[nav.filter] fix_bias_std`, the offset state's unit.
    pub bias_std_m: f64,
    /// Root mean square of the fit's residuals over the bins it used, m².
    pub rms_residual_m2: f64,
    /// How many bins it used (those with at least [`CORRELATION_MIN_PAIRS`] pairs).
    pub bins_used: usize,
}

/// The fixes' errors shared between views, by separation ([`error_correlation`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ErrorCorrelation {
    /// How many fixes (views) the pairs come from.
    pub fixes: usize,
    /// Their per-axis second moment, the mean of ½(e_e² + e_n²), m².
    pub variance_m2: f64,
    pub bins: Vec<CorrelationBin>,
    /// None where fewer than two bins have enough pairs or nothing is shared.
    pub fit: Option<CorrelationFit>,
}

/// How the errors of fixes at `points` (east, north, m; any origin) with errors `errors`
/// (east, north, m) are shared by separation: over every pair of fixes in each bin of
/// [`CORRELATION_EDGES_M`], the mean of ½(e_e·e_e' + e_n·e_n') (the errors as they are, not
/// centred: an offset common to the whole area is shared too), over the fixes' per-axis
/// second moment; then C(d) = shared · exp(−d / length) fitted by least squares over the bins'
/// mean separations (each bin with [`CORRELATION_MIN_PAIRS`] pairs or more counts once; the
/// length from [`CORRELATION_MIN_LENGTH_M`] to 2 000 m on a log grid, the shared part in
/// closed form for each). This is
/// what `[nav] fix_bias_share` and `[nav.filter] fix_bias_std` / `fix_bias_length` model
/// (EQUATIONS.md §2c): fixes taken `d` apart share `shared · exp(−d / length)`.
pub fn error_correlation(points: &[(f64, f64)], errors: &[(f64, f64)]) -> Result<ErrorCorrelation, BadFixes> {
    if points.len() != errors.len() {
        return Err(BadFixes {
            got: format!("{} points and {} errors", points.len(), errors.len()),
            want: "one error per point",
        });
    }
    if let Some(i) =
        points.iter().zip(errors).position(|(p, e)| ![p.0, p.1, e.0, e.1].iter().all(|v| v.is_finite()))
    {
        return Err(BadFixes {
            got: format!("fix {i}: point {:?}, error {:?}", points[i], errors[i]),
            want: "finite points and errors",
        });
    }
    let n = points.len();
    let nb = CORRELATION_EDGES_M.len() - 1;
    let (mut cnt, mut sep, mut cov) = (vec![0usize; nb], vec![0f64; nb], vec![0f64; nb]);
    for i in 0..n {
        for j in i + 1..n {
            let d = (points[i].0 - points[j].0).hypot(points[i].1 - points[j].1);
            let Some(b) = (0..nb).find(|&b| d >= CORRELATION_EDGES_M[b] && d < CORRELATION_EDGES_M[b + 1])
            else {
                continue;
            };
            cnt[b] += 1;
            sep[b] += d;
            cov[b] += 0.5 * (errors[i].0 * errors[j].0 + errors[i].1 * errors[j].1);
        }
    }
    let variance = errors.iter().map(|e| 0.5 * (e.0 * e.0 + e.1 * e.1)).sum::<f64>() / n.max(1) as f64;
    let bins: Vec<CorrelationBin> = (0..nb)
        .map(|b| {
            let k = cnt[b] as f64;
            let (s, c) = if cnt[b] > 0 { (sep[b] / k, cov[b] / k) } else { (f64::NAN, f64::NAN) };
            CorrelationBin {
                from_m: CORRELATION_EDGES_M[b],
                to_m: CORRELATION_EDGES_M[b + 1],
                pairs: cnt[b],
                mean_separation_m: s,
                covariance_m2: c,
                correlation: c / variance,
            }
        })
        .collect();
    let used: Vec<&CorrelationBin> = bins.iter().filter(|b| b.pairs >= CORRELATION_MIN_PAIRS).collect();
    let mut fit: Option<CorrelationFit> = None;
    if used.len() >= 2 && variance > 0.0 {
        let mut best = (f64::INFINITY, 0.0, 0.0);
        for k in 0..=600 {
            let length =
                CORRELATION_MIN_LENGTH_M * (2000.0 / CORRELATION_MIN_LENGTH_M).powf(k as f64 / 600.0);
            let f: Vec<f64> = used.iter().map(|b| (-b.mean_separation_m / length).exp()).collect();
            let num: f64 = used.iter().zip(&f).map(|(b, f)| b.covariance_m2 * f).sum();
            let den: f64 = f.iter().map(|f| f * f).sum();
            let shared = (num / den).max(0.0);
            let sse: f64 = used.iter().zip(&f).map(|(b, f)| (b.covariance_m2 - shared * f).powi(2)).sum();
            if sse < best.0 {
                best = (sse, shared, length);
            }
        }
        let (sse, shared, length) = best;
        if shared > 0.0 {
            fit = Some(CorrelationFit {
                shared_m2: shared,
                length_m: length,
                share: (shared / variance).clamp(0.0, 0.95),
                bias_std_m: shared.sqrt(),
                rms_residual_m2: (sse / used.len() as f64).sqrt(),
                bins_used: used.len(),
            });
        }
    }
    Ok(ErrorCorrelation { fixes: n, variance_m2: variance, bins, fit })
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;
    use rand_distr::Distribution;

    /// [`error_correlation`] recovers a known exponential sharing. Twenty separate
    /// fields of 200 fixes each over 1 km² (5 km apart, so no pair crosses between them; the bins
    /// end at 500 m), each axis a Gaussian field with covariance 20 m² · exp(−d / 80 m) plus 15 m²
    /// of the fix's own (variance 35 m², share 0.57: the clean validation views' figures,
    /// docs/regression.md). Bounds: the share within 0.12 and the length within 30% (the spread of
    /// the twenty fields' fit measured over seeds 1–10: share 0.52–0.69, length 61–88 m).
    /// Independent errors of the same variance share next to nothing (share under 0.2; seeds
    /// 1–12: no fit or at most 0.14, from the closest bin's 280 pairs), and a non-finite error is
    /// refused by its index.
    #[test]
    fn the_error_correlation_recovers_a_known_sharing() {
        use super::error_correlation;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let normal = rand_distr::StandardNormal;
        let (shared, length, own) = (20.0, 80.0, 15.0);
        let (mut pts, mut errs, mut indep) = (Vec::new(), Vec::new(), Vec::new());
        for field in 0..20 {
            let n = 200;
            let at: Vec<(f64, f64)> = (0..n)
                .map(|_| {
                    let u = rand_distr::Uniform::new(0.0, 1000.0).unwrap();
                    (5000.0 * field as f64 + u.sample(&mut rng), u.sample(&mut rng))
                })
                .collect();
            let c = nalgebra::DMatrix::from_fn(n, n, |i, j| {
                let d = (at[i].0 - at[j].0).hypot(at[i].1 - at[j].1);
                shared * (-d / length).exp() + if i == j { own } else { 0.0 }
            });
            let l = c.cholesky().unwrap().l();
            let draw = |rng: &mut rand_chacha::ChaCha8Rng| {
                let z = nalgebra::DVector::from_fn(n, |_, _| normal.sample(rng));
                &l * z
            };
            let (e, nn) = (draw(&mut rng), draw(&mut rng));
            for i in 0..n {
                pts.push(at[i]);
                errs.push((e[i], nn[i]));
                let s: f64 = normal.sample(&mut rng);
                let t: f64 = normal.sample(&mut rng);
                indep.push((s * 35f64.sqrt(), t * 35f64.sqrt()));
            }
        }
        let c = error_correlation(&pts, &errs).unwrap();
        let f = c.fit.expect("a fit");
        eprintln!("{c:#?}");
        assert_eq!(c.fixes, 4000);
        assert!((c.variance_m2 - 35.0).abs() < 3.0, "{}", c.variance_m2);
        assert!((f.share - shared / (shared + own)).abs() < 0.12, "{f:?}");
        assert!((f.length_m - length).abs() < 0.3 * length, "{f:?}");
        assert!((f.bias_std_m - f.shared_m2.sqrt()).abs() < 1e-12);
        assert!(
            c.bins[0].correlation > c.bins[4].correlation && c.bins[4].correlation > c.bins[8].correlation
        );
        let i = error_correlation(&pts, &indep).unwrap();
        assert!(i.fit.is_none_or(|f| f.share < 0.2), "{:?}", i.fit);
        errs[7].1 = f64::NAN;
        let e = error_correlation(&pts, &errs).unwrap_err().to_string();
        assert!(e.contains("fix 7"), "{e}");
        assert!(error_correlation(&pts[..3], &errs[..2]).is_err());
    }
}
