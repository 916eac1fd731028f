//! Evaluation: experiments and their statistics.

pub mod correlation;
#[cfg(feature = "vision")]
pub mod cross_date;
#[cfg(all(feature = "vision", feature = "nn"))]
pub mod fixes;
#[cfg(feature = "vision")]
pub mod flight;
#[cfg(feature = "vision")]
pub mod fly;
#[cfg(feature = "vision")]
pub mod ncc;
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
            median: crate::stats::quantile_sorted(&v, 0.5),
            p95: crate::stats::quantile_sorted(&v, 0.95),
            max: v[n - 1],
        })
    }
}
