//! PCA whitening of descriptors: the one fit that the retrieval index (`fix::index`, on its
//! reference views) and the regression head (`nn::regression`, on its bank's views of the
//! carried map) both use. A leaf module: plain numbers in, plain numbers out, nalgebra only, so
//! that the index works without the `nn` feature and `nn` needs nothing of `fix`.
//!
//! x ↦ W (x − μ), with W = V diag((λ + s·λ̄)^(−1/2)) Vᵀ from the eigen-decomposition
//! C = V diag(λ) Vᵀ of the rows' covariance; the shrinkage s keeps the near-empty directions of
//! C (a unit descriptor has at least one) from being blown up into noise.

/// Why a whitening cannot be fitted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WhitenError {
    #[error("the shrinkage must be a positive number (0 would blow up the empty directions)")]
    Shrinkage,
    #[error("a whitening needs more rows than D: {rows} rows of D {dim}")]
    TooFewRows { rows: usize, dim: usize },
    #[error("the rows are not all finite and of one D")]
    BadRows,
    #[error("the rows do not vary")]
    NoVariance,
}

/// A fitted whitening: mean (D) and matrix (D×D), row-major, f32.
#[derive(Debug, Clone, PartialEq)]
pub struct WhiteningFit {
    pub dim: usize,
    pub mean: Vec<f32>,
    pub matrix: Vec<f32>,
}

/// Whether `shrinkage` is one a whitening can be fitted with (finite, positive).
pub fn check_shrinkage(shrinkage: f64) -> Result<(), WhitenError> {
    if shrinkage.is_finite() && shrinkage > 0.0 { Ok(()) } else { Err(WhitenError::Shrinkage) }
}

/// Fits the whitening of `rows` (`rows.len() / dim` rows of `dim` values, row-major) with
/// shrinkage `shrinkage`, in f64.
pub fn fit(rows: &[f32], dim: usize, shrinkage: f64) -> Result<WhiteningFit, WhitenError> {
    check_shrinkage(shrinkage)?;
    let d = dim;
    if d == 0 || !rows.len().is_multiple_of(d) {
        return Err(WhitenError::BadRows);
    }
    let n = rows.len() / d;
    if n <= d {
        return Err(WhitenError::TooFewRows { rows: n, dim: d });
    }
    if rows.iter().any(|x| !x.is_finite()) {
        return Err(WhitenError::BadRows);
    }
    let mean = row_mean(rows, d);
    let c = second_moment(rows.chunks_exact(d).map(|v| (v, Some(&mean[..]))), d, n);
    from_covariance(&mean, c, shrinkage)
}

/// Fits a whitening learnt from matching pairs: `queries[i]` and `references[i]` are
/// descriptors of one place seen two ways (another date, another camera), row-major, `dim`
/// each. The matrix whitens the second moment of their differences, (C_S + s·λ̄ I)^(−1/2), so
/// that what changes between two views of one place weighs little and what is left weighs
/// the most (the learnt whitening of Radenović, Tolias and Chum, 2018). The mean is the
/// mean of `centre` (e.g. the reference views), which the map's views are centred on.
pub fn fit_matched(
    queries: &[f32],
    references: &[f32],
    centre: &[f32],
    dim: usize,
    shrinkage: f64,
) -> Result<WhiteningFit, WhitenError> {
    check_shrinkage(shrinkage)?;
    let d = dim;
    if d == 0
        || queries.len() != references.len()
        || !queries.len().is_multiple_of(d)
        || centre.is_empty()
        || !centre.len().is_multiple_of(d)
    {
        return Err(WhitenError::BadRows);
    }
    let n = queries.len() / d;
    if n <= d {
        return Err(WhitenError::TooFewRows { rows: n, dim: d });
    }
    if queries.iter().chain(references).chain(centre).any(|x| !x.is_finite()) {
        return Err(WhitenError::BadRows);
    }
    let mean = row_mean(centre, d);
    let diffs: Vec<f32> = queries.iter().zip(references).map(|(q, r)| q - r).collect();
    let c = second_moment(diffs.chunks_exact(d).map(|v| (v, None)), d, n);
    from_covariance(&mean, c, shrinkage)
}

/// The mean row of `rows` (row-major, `d` each; at least one row), in f64.
fn row_mean(rows: &[f32], d: usize) -> Vec<f64> {
    let mut mean = vec![0f64; d];
    for v in rows.chunks_exact(d) {
        for (m, x) in mean.iter_mut().zip(v) {
            *m += *x as f64;
        }
    }
    let n = (rows.len() / d) as f64;
    mean.iter_mut().for_each(|m| *m /= n);
    mean
}

/// Σ (v − m)(v − m)ᵀ / n over the rows (m = 0 where a row's mean is None).
fn second_moment<'a>(
    rows: impl Iterator<Item = (&'a [f32], Option<&'a [f64]>)>,
    d: usize,
    n: usize,
) -> nalgebra::DMatrix<f64> {
    let mut c = nalgebra::DMatrix::<f64>::zeros(d, d);
    let mut centred = nalgebra::DVector::<f64>::zeros(d);
    for (v, mean) in rows {
        for i in 0..d {
            centred[i] = v[i] as f64 - mean.map_or(0.0, |m| m[i]);
        }
        c.syger(1.0, &centred, &centred, 1.0);
    }
    c / n as f64
}

/// W = (C + s·λ̄ I)^(−1/2) by the eigen-decomposition of C.
fn from_covariance(
    mean: &[f64],
    c: nalgebra::DMatrix<f64>,
    shrinkage: f64,
) -> Result<WhiteningFit, WhitenError> {
    let d = mean.len();
    let eig = nalgebra::SymmetricEigen::new(c);
    let lambda_mean = eig.eigenvalues.iter().map(|l| l.max(0.0)).sum::<f64>() / d as f64;
    if !(lambda_mean.is_finite() && lambda_mean > 0.0) {
        return Err(WhitenError::NoVariance);
    }
    let scale = eig.eigenvalues.map(|l| (l.max(0.0) + shrinkage * lambda_mean).powf(-0.5));
    let v = &eig.eigenvectors;
    let w = v * nalgebra::DMatrix::from_diagonal(&scale) * v.transpose();
    Ok(WhiteningFit {
        dim: d,
        mean: mean.iter().map(|m| *m as f32).collect(),
        matrix: (0..d * d).map(|k| w[(k / d, k % d)] as f32).collect(),
    })
}
