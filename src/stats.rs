//! Order statistics: the one implementation of each quantile convention the crate uses.
//!
//! Two conventions, each for a reason:
//! - [`quantile_sorted`] / [`quantile`] / [`median`]: linear interpolation between the two
//!   nearest ranks (numpy's default, "linear"; evo's statistics, which `eval` must agree with).
//!   Reports of flights, trajectories and VO pairs use it.
//! - [`nearest_rank`]: the sample at rank round(q (n − 1)), a value the sample holds. The fits
//!   that pick a threshold or a scale from samples (the Siamese read-out gate) and the training
//!   metrics the cards record (the Siamese network's best epoch is its median's) use it, so that
//!   a fitted threshold is a sample. At q = 0.5 it is the upper median `v[n / 2]`.
//!
//! Every function returns NaN for no values. NaNs sort last ([`f64::total_cmp`]).

/// The `q` quantile (0..=1, clamped) of sorted values, linear between the nearest ranks.
pub fn quantile_sorted(v: &[f64], q: f64) -> f64 {
    let n = v.len();
    match n {
        0 => return f64::NAN,
        1 => return v[0],
        _ => {}
    }
    let pos = q.clamp(0.0, 1.0) * (n - 1) as f64;
    let i = pos.floor() as usize;
    let f = pos - i as f64;
    if i + 1 < n { v[i] + (v[i + 1] - v[i]) * f } else { v[n - 1] }
}

/// [`quantile_sorted`] of unsorted values (a sorted copy).
pub fn quantile(values: &[f64], q: f64) -> f64 {
    quantile_sorted(&sorted(values), q)
}

/// The median of unsorted values, linear between the two middle ones ([`quantile`] at 0.5).
pub fn median(values: &[f64]) -> f64 {
    quantile(values, 0.5)
}

/// The nearest-rank `q` quantile (0..=1, clamped) of unsorted values: the sample at rank
/// round(q (n − 1)).
pub fn nearest_rank(values: &[f64], q: f64) -> f64 {
    nearest_rank_sorted(&sorted(values), q)
}

/// [`nearest_rank`] of sorted values.
pub fn nearest_rank_sorted(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v[((q.clamp(0.0, 1.0) * (v.len() - 1) as f64).round() as usize).min(v.len() - 1)]
}

fn sorted(values: &[f64]) -> Vec<f64> {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    /// numpy.quantile(v, q) (method "linear") and the nearest ranks, by hand.
    #[test]
    fn the_conventions_agree_with_their_definitions() {
        let v = [4.0, 1.0, 3.0, 2.0];
        // numpy.quantile([1, 2, 3, 4], [0, 0.25, 0.5, 0.9, 1]) = 1, 1.75, 2.5, 3.7, 4.
        for (q, want) in [(0.0, 1.0), (0.25, 1.75), (0.5, 2.5), (0.9, 3.7), (1.0, 4.0)] {
            assert!((quantile(&v, q) - want).abs() < 1e-12, "{q}: {}", quantile(&v, q));
        }
        assert_eq!(median(&v), 2.5);
        assert_eq!(median(&[5.0, 1.0, 3.0]), 3.0);
        // Ranks round(q · 3): 0, 1 (0.75), 2 (1.5 rounds up), 3 (2.7), 3.
        for (q, want) in [(0.0, 1.0), (0.25, 2.0), (0.5, 3.0), (0.9, 4.0), (1.0, 4.0)] {
            assert_eq!(nearest_rank(&v, q), want, "{q}");
        }
        // The upper median, as v[n / 2] of the sorted values, for odd and even counts.
        for n in 1..12 {
            let v: Vec<f64> = (0..n).map(|i| ((i * 7) % n) as f64).collect();
            let mut s = v.clone();
            s.sort_by(f64::total_cmp);
            assert_eq!(nearest_rank(&v, 0.5), s[n / 2], "{n}");
        }
        // Out-of-range q is clamped; no values give NaN; one value is every quantile.
        assert_eq!(quantile(&v, 1.5), 4.0);
        assert_eq!(nearest_rank(&v, -1.0), 1.0);
        assert!(quantile(&[], 0.5).is_nan() && nearest_rank(&[], 0.5).is_nan() && median(&[]).is_nan());
        assert_eq!((quantile(&[7.0], 0.3), nearest_rank(&[7.0], 0.3)), (7.0, 7.0));
    }
}
