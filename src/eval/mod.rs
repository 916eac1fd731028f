//! Evaluation: experiments and their statistics.

#[cfg(feature = "vision")]
pub mod cross_date;
#[cfg(all(feature = "vision", feature = "nn"))]
pub mod fixes;
#[cfg(feature = "vision")]
pub mod flight;
#[cfg(feature = "nn")]
pub mod regress;
pub mod traj;
#[cfg(all(feature = "vision", feature = "nn"))]
pub mod vo;

/// Summary statistics of a sample of errors.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ErrorStats {
    pub count: usize,
    pub mean: f64,
    pub median: f64,
    pub p95: f64,
    pub max: f64,
}

impl ErrorStats {
    /// Statistics of finite values; `None` when there are none.
    pub fn of(values: &[f64]) -> Option<Self> {
        let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(|a, b| a.total_cmp(b));
        let n = v.len();
        Some(Self {
            count: n,
            mean: v.iter().sum::<f64>() / n as f64,
            median: quantile_sorted(&v, 0.5),
            p95: quantile_sorted(&v, 0.95),
            max: v[n - 1],
        })
    }
}

/// Linear-interpolated quantile of sorted data (numpy's default, "linear").
pub fn quantile_sorted(v: &[f64], q: f64) -> f64 {
    let n = v.len();
    if n == 1 {
        return v[0];
    }
    let pos = q.clamp(0.0, 1.0) * (n - 1) as f64;
    let i = pos.floor() as usize;
    let f = pos - i as f64;
    if i + 1 < n { v[i] + (v[i + 1] - v[i]) * f } else { v[n - 1] }
}
