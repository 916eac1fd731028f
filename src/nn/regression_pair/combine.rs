use super::*;

/// A prediction with `cal`'s σ map folded into its σ (in ROI units): its covariance under
/// [`Calibration::IDENTITY`] is the calibrated covariance of `p`.
pub fn calibrated_prediction(p: &Prediction, roi: &Roi, cal: &Calibration) -> Prediction {
    Prediction {
        sigma_x: cal.sigma(p.sigma_x * roi.width_m, p.familiarity) / roi.width_m,
        sigma_y: cal.sigma(p.sigma_y * roi.height_m, p.familiarity) / roi.height_m,
        ..*p
    }
}

/// `picked` with `c` times the outer product of its mean's difference from `other`'s added to
/// its covariance (ROI units): where the members agree the picked ellipse stays, where they
/// disagree it grows along the line between them, so a view one member places confidently
/// and wrongly is not fused as sure. `c` = 0 leaves `picked` as it is.
pub fn with_disagreement(picked: &Prediction, other: &Prediction, c: f64) -> Prediction {
    let (dx, dy) = (picked.x - other.x, picked.y - other.y);
    if c == 0.0 || !(dx.is_finite() && dy.is_finite()) {
        return *picked;
    }
    let [vx, xy, vy] = roi_covariance(picked);
    with_roi_covariance(picked, [vx + c * dx * dx, xy + c * dx * dy, vy + c * dy * dy])
}

/// A prediction's covariance in ROI units: [σx², ρσxσy, σy²].
pub(super) fn roi_covariance(q: &Prediction) -> [f64; 3] {
    [q.sigma_x * q.sigma_x, q.rho * q.sigma_x * q.sigma_y, q.sigma_y * q.sigma_y]
}

/// `q` with the covariance [σx², cov, σy²] (ROI units), its mean and familiarity kept. The
/// correlation is below 1 in magnitude by Cauchy–Schwarz for a positive-definite covariance;
/// it is held off ±1 so that a degenerate input stays invertible.
pub(super) fn with_roi_covariance(q: &Prediction, [vx, xy, vy]: [f64; 3]) -> Prediction {
    let (nx, ny) = (vx.sqrt(), vy.sqrt());
    let rho = (xy / (nx * ny)).clamp(-0.999, 0.999);
    Prediction { sigma_x: nx, sigma_y: ny, rho, ..*q }
}

/// `picked` with the average of its covariance and `other`'s (ROI units), its mean and
/// familiarity kept. An `other` without a finite covariance leaves `picked` as it is.
pub fn mean_covariance(picked: &Prediction, other: &Prediction) -> Prediction {
    let (p, o) = (roi_covariance(picked), roi_covariance(other));
    if !o.iter().all(|v| v.is_finite()) {
        return *picked;
    }
    with_roi_covariance(picked, [0, 1, 2].map(|k| 0.5 * (p[k] + o[k])))
}

/// The pair's prediction from the picked member's and the other's calibrated predictions:
/// the picked mean, both members' average covariance ([`mean_covariance`]: the sharper member
/// picks the mean, but not alone how sure the fix is), `c` times the members' disagreement
/// added ([`with_disagreement`]).
pub fn combined(picked: &Prediction, other: &Prediction, c: f64) -> Prediction {
    with_disagreement(&mean_covariance(picked, other), other, c)
}

/// `q` with its mean replaced by the precision-weighted mean of `a`'s and `b`'s (each
/// member's calibrated prediction; their covariances' inverses weigh them) where the two
/// means lie within `within_m` metres of each other over `roi`: where the members agree on
/// the place, each refines the other's estimate of where in it. Elsewhere, or where either
/// covariance is not positive definite and finite, or `within_m` is 0, `q` as it is. The
/// weighted mean is the same in ROI units as in metres (it is equivariant under a scaling
/// of the axes).
pub fn fused_mean(q: &Prediction, a: &Prediction, b: &Prediction, within_m: f64, roi: &Roi) -> Prediction {
    let apart = ((a.x - b.x) * roi.width_m).hypot((a.y - b.y) * roi.height_m);
    if !(within_m > 0.0 && apart < within_m) {
        return *q;
    }
    // Each covariance's inverse, [vy, −xy; −xy, vx] over its determinant, as [xx, xy, yy].
    let inverse = |p: &Prediction| {
        let [vx, xy, vy] = roi_covariance(p);
        let det = vx * vy - xy * xy;
        (det > 0.0 && det.is_finite()).then(|| [vy / det, -xy / det, vx / det])
    };
    let (Some(ia), Some(ib)) = (inverse(a), inverse(b)) else { return *q };
    let [px, pxy, py] = [0, 1, 2].map(|k| ia[k] + ib[k]);
    let rx = ia[0] * a.x + ia[1] * a.y + ib[0] * b.x + ib[1] * b.y;
    let ry = ia[1] * a.x + ia[2] * a.y + ib[1] * b.x + ib[2] * b.y;
    let det = px * py - pxy * pxy;
    let (x, y) = ((py * rx - pxy * ry) / det, (px * ry - pxy * rx) / det);
    if !(x.is_finite() && y.is_finite()) {
        return *q;
    }
    Prediction { x, y, ..*q }
}

/// The area of a prediction's 1σ ellipse over π, in ROI units² (its covariance determinant's
/// square root): the pick's criterion.
pub fn ellipse_size(p: &Prediction) -> f64 {
    p.sigma_x * p.sigma_y * (1.0 - p.rho * p.rho).max(0.0).sqrt()
}

/// The member of the smaller ellipse (the first on a tie; a NaN size loses).
pub fn pick(a: &Prediction, b: &Prediction) -> usize {
    let (sa, sb) = (ellipse_size(a), ellipse_size(b));
    match (sa.is_nan(), sb.is_nan()) {
        (true, false) => 1,
        (false, false) if sb < sa => 1,
        _ => 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::GeoBounds;

    fn p(x: f64, y: f64, sx: f64, sy: f64, rho: f64, familiarity: f64) -> Prediction {
        Prediction { x, y, sigma_x: sx, sigma_y: sy, rho, familiarity }
    }

    /// The pick takes the smaller 1σ ellipse (σx σy √(1 − ρ²), its area over π), the first on a
    /// tie, and never a NaN one; a member's calibration folded into σ gives the covariance that
    /// calibration gives the raw prediction, to rounding.
    #[test]
    fn the_pick_and_the_folded_calibration() {
        // Ellipse sizes 0.01·0.02·√(1 − 0.09) = 1.908e-4 and 0.015² = 2.25e-4: the first, though its
        // larger σ is the larger of the four.
        let a = p(0.5, 0.5, 0.01, 0.02, 0.3, 0.8);
        let b = p(0.4, 0.6, 0.015, 0.015, 0.0, 0.8);
        assert!((ellipse_size(&a) - 0.01 * 0.02 * 0.91f64.sqrt()).abs() < 1e-15);
        assert_eq!(pick(&a, &b), 0);
        assert_eq!(pick(&b, &a), 1);
        assert_eq!(pick(&a, &a), 0);
        let nan = p(0.5, 0.5, f64::NAN, 0.01, 0.0, 0.8);
        assert_eq!(pick(&nan, &b), 1);
        assert_eq!(pick(&b, &nan), 0);
        // A calibration with every term: temperature, exponent, familiarity gain.
        let roi = Roi {
            bounds: GeoBounds { south: 39.66, west: -105.02, north: 39.71, east: -104.95 },
            width_m: 5990.0,
            height_m: 5560.0,
        };
        let cal =
            Calibration { temperature: 0.8, exponent: 1.3, familiarity_gain: 4.0, ..Calibration::IDENTITY };
        for q in [a, b, p(0.1, 0.9, 0.002, 0.03, -0.6, 0.55)] {
            let want = q.covariance_ne(&roi, &cal);
            let got = calibrated_prediction(&q, &roi, &cal).covariance_ne(&roi, &Calibration::IDENTITY);
            for k in 0..4 {
                assert!((got[k] - want[k]).abs() <= 1e-9 * want[k].abs().max(1.0), "{got} {want}");
            }
            let f = calibrated_prediction(&q, &roi, &cal);
            assert_eq!((f.x, f.y, f.rho, f.familiarity), (q.x, q.y, q.rho, q.familiarity));
        }
        // The disagreement: Σ + c·ΔΔᵀ, Δ = (0.1, −0.1) between a and b, against the closed form;
        // the mean and familiarity stay the picked one's; c = 0 and agreeing means change nothing.
        let c = 0.5;
        let d = with_disagreement(&a, &b, c);
        let cov = |q: &Prediction| {
            let xy = q.rho * q.sigma_x * q.sigma_y;
            [q.sigma_x * q.sigma_x, xy, q.sigma_y * q.sigma_y]
        };
        let (got, base) = (cov(&d), cov(&a));
        let want = [base[0] + c * 0.01, base[1] - c * 0.01, base[2] + c * 0.01];
        for k in 0..3 {
            assert!((got[k] - want[k]).abs() <= 1e-12, "{got:?} {want:?}");
        }
        assert_eq!((d.x, d.y, d.familiarity), (a.x, a.y, a.familiarity));
        // b's mean lies within √(1/c) σ of the widened ellipse (on its boundary for a point
        // ellipse): the other member's guess is covered, not ignored.
        assert!(d.mahalanobis2(b.x, b.y) <= 1.0 / c + 1e-9, "{}", d.mahalanobis2(b.x, b.y));
        assert_eq!(with_disagreement(&a, &b, 0.0), a);
        let same = Prediction { x: a.x, y: a.y, ..b };
        let s = with_disagreement(&a, &same, 2.0);
        assert!((s.sigma_x - a.sigma_x).abs() < 1e-15 && (s.rho - a.rho).abs() < 1e-15);
        // A NaN mean on the other side leaves the pick as it is.
        let lost = p(f64::NAN, 0.5, 0.01, 0.01, 0.0, 0.5);
        assert_eq!(with_disagreement(&a, &lost, 1.0), a);
        // The members' average covariance: ½(Σa + Σb) entry by entry, a's mean and familiarity
        // kept; then the disagreement on top of it (`combined`).
        let m = mean_covariance(&a, &b);
        let (ca, cb, cm) = (cov(&a), cov(&b), cov(&m));
        for k in 0..3 {
            assert!((cm[k] - 0.5 * (ca[k] + cb[k])).abs() <= 1e-15, "{cm:?} {ca:?} {cb:?}");
        }
        assert_eq!((m.x, m.y, m.familiarity), (a.x, a.y, a.familiarity));
        let both = cov(&combined(&a, &b, c));
        let want = [cm[0] + c * 0.01, cm[1] - c * 0.01, cm[2] + c * 0.01];
        for k in 0..3 {
            assert!((both[k] - want[k]).abs() <= 1e-12, "{both:?} {want:?}");
        }
        // Averaging with itself is the identity; an other without σ leaves the pick's.
        let same = mean_covariance(&a, &a);
        assert!((same.sigma_x - a.sigma_x).abs() < 1e-15 && (same.rho - a.rho).abs() < 1e-15);
        let blind = p(0.5, 0.5, f64::NAN, 0.01, 0.0, 0.5);
        assert_eq!(mean_covariance(&a, &blind), a);
    }

    /// Where the members' means lie within the card's distance, the pair's mean is their
    /// precision-weighted mean: (Σa⁻¹ + Σb⁻¹)⁻¹ (Σa⁻¹ μa + Σb⁻¹ μb), here against nalgebra's
    /// inverse, in ROI units and in metres alike; farther apart, at distance 0, or with a
    /// covariance that is not positive definite, the picked prediction stays.
    #[test]
    fn the_members_agreeing_means_are_fused_by_their_precisions() {
        use nalgebra::{Matrix2, Vector2};
        let roi = Roi {
            bounds: GeoBounds { south: 39.66, west: -105.02, north: 39.71, east: -104.95 },
            width_m: 1000.0,
            height_m: 1200.0,
        };
        // 0.004 × 1000 m east and 0.002 × 1200 m north apart: 4.66 m.
        let a = p(0.500, 0.500, 0.002, 0.004, 0.3, 0.7);
        let b = p(0.504, 0.498, 0.003, 0.002, -0.2, 0.6);
        let q = combined(&a, &b, 1.0);
        let cov = |r: &Prediction, sx: f64, sy: f64| {
            let (x, y) = (r.sigma_x * sx, r.sigma_y * sy);
            Matrix2::new(x * x, r.rho * x * y, r.rho * x * y, y * y)
        };
        for (sx, sy) in [(1.0, 1.0), (roi.width_m, roi.height_m)] {
            let (ia, ib) = (cov(&a, sx, sy).try_inverse().unwrap(), cov(&b, sx, sy).try_inverse().unwrap());
            let want = (ia + ib).try_inverse().unwrap()
                * (ia * Vector2::new(a.x * sx, a.y * sy) + ib * Vector2::new(b.x * sx, b.y * sy));
            let f = fused_mean(&q, &a, &b, 5.0, &roi);
            assert!(
                (f.x * sx - want.x).abs() <= 1e-12 * sx && (f.y * sy - want.y).abs() <= 1e-12 * sy,
                "{f:?} {want}"
            );
            // The covariance and familiarity are the combined prediction's.
            assert_eq!(
                (f.sigma_x, f.sigma_y, f.rho, f.familiarity),
                (q.sigma_x, q.sigma_y, q.rho, q.familiarity)
            );
            // The fused mean lies between the two (here, per axis).
            assert!(f.x > a.x && f.x < b.x && f.y < a.y && f.y > b.y, "{f:?}");
        }
        // 4.66 m apart: not within 4.5 m; at 0 never; the same member twice is itself.
        assert_eq!(fused_mean(&q, &a, &b, 4.5, &roi), q);
        assert_eq!(fused_mean(&q, &a, &b, 0.0, &roi), q);
        let s = fused_mean(&a, &a, &a, 5.0, &roi);
        assert!((s.x - a.x).abs() < 1e-15 && (s.y - a.y).abs() < 1e-15);
        // A member without a finite, positive-definite covariance leaves the pick.
        for bad in [p(0.504, 0.498, f64::NAN, 0.002, 0.0, 0.6), p(0.504, 0.498, 0.0, 0.002, 0.0, 0.6)] {
            assert_eq!(fused_mean(&q, &a, &bad, 5.0, &roi), q);
            assert_eq!(fused_mean(&q, &bad, &a, 5.0, &roi), q);
        }
        // Equal covariances: the plain midpoint.
        let c = p(0.502, 0.500, 0.002, 0.004, 0.3, 0.7);
        let m = fused_mean(&a, &a, &c, 5.0, &roi);
        assert!((m.x - 0.501).abs() < 1e-12 && (m.y - 0.5).abs() < 1e-12, "{m:?}");
    }
}
