//! Trajectory metrics that match evo (`evo_ape`, `evo_rpe`, version 1.38.1) on the same files:
//! TUM and KITTI readers, evo's timestamp association, Umeyama alignment (SE(3) or Sim(3)), the
//! absolute pose error (APE/ATE) and the relative pose error (RPE) with evo's statistics.
//!
//! Conventions follow evo so that the numbers agree to 1e-6 (tests/it/eval_traj.rs):
//! - a pose is a 3×3 matrix and a translation taken as written: KITTI rows are not
//!   re-orthonormalised, and an inverse is `(Rᵀ, −Rᵀt)` as in evo's `se3_inverse`;
//! - association starts from the trajectory with fewer poses and keeps, for each of its stamps,
//!   the closest stamp of the other within `max_diff` (evo's `matching_time_indices`);
//! - the alignment moves the estimate onto the reference: `p ← R·(c·p) + t`;
//! - RPE between poses `i` and `i + delta` (frames): `E = (Qᵢ⁻¹Qⱼ)⁻¹(Pᵢ⁻¹Pⱼ)`;
//! - statistics: RMSE, mean, median (midpoint of the two middle values), population standard
//!   deviation, min, max, SSE.

use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3};
use std::path::{Path, PathBuf};

/// One pose: rotation matrix and translation (the estimate or the reference).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub r: Matrix3<f64>,
    pub t: Vector3<f64>,
}

impl Pose {
    pub fn new(r: Matrix3<f64>, t: Vector3<f64>) -> Self {
        Self { r, t }
    }

    /// A horizontal pose in the TUM convention the flights write: x east, y north, z 0 (up),
    /// the heading `yaw` (rad clockwise from north) as a rotation about z.
    pub fn planar(north: f64, east: f64, yaw: f64) -> Self {
        let r = Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2 - yaw);
        Self::new(r.into_inner(), Vector3::new(east, north, 0.0))
    }

    /// The pose as a TUM row at time `t`: the stamp with 6 decimals, the position and the
    /// quaternion with 9.
    pub fn tum_row(&self, t: f64) -> String {
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(self.r));
        format!(
            "{t:.6} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}",
            self.t.x, self.t.y, self.t.z, q.i, q.j, q.k, q.w
        )
    }

    /// `self⁻¹ · other` with the rigid inverse (evo's `relative_se3`).
    pub fn relative(&self, other: &Pose) -> Pose {
        let rt = self.r.transpose();
        Pose { r: rt * other.r, t: rt * (other.t - self.t) }
    }
}

/// A trajectory: poses with timestamps (KITTI files have none: stamps are the row index).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Trajectory {
    pub stamps: Vec<f64>,
    pub poses: Vec<Pose>,
}

#[derive(Debug, thiserror::Error)]
pub enum TrajError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}, line {line}: {what}")]
    Parse { path: PathBuf, line: usize, what: String },
    #[error("{0}")]
    Mismatch(String),
}

fn parse_rows(path: &Path, cols: usize) -> Result<Vec<(usize, Vec<f64>)>, TrajError> {
    let text =
        std::fs::read_to_string(path).map_err(|source| TrajError::Io { path: path.to_path_buf(), source })?;
    let mut rows = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let l = line.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let vals: Vec<&str> = l.split_whitespace().collect();
        let err = |what: String| TrajError::Parse { path: path.to_path_buf(), line: i + 1, what };
        if vals.len() != cols {
            return Err(err(format!("{} values, expected {cols}", vals.len())));
        }
        let mut v = Vec::with_capacity(cols);
        for (k, s) in vals.iter().enumerate() {
            let x: f64 = s.parse().map_err(|_| err(format!("value {} {s:?} is not a number", k + 1)))?;
            if !x.is_finite() {
                return Err(err(format!("value {} is {x}", k + 1)));
            }
            v.push(x);
        }
        rows.push((i + 1, v));
    }
    if rows.is_empty() {
        return Err(TrajError::Parse { path: path.to_path_buf(), line: 0, what: "no poses".into() });
    }
    Ok(rows)
}

impl Trajectory {
    pub fn len(&self) -> usize {
        self.poses.len()
    }

    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// Reads a TUM file: `t x y z qx qy qz qw` per line, `#` comments.
    pub fn read_tum(path: impl AsRef<Path>) -> Result<Self, TrajError> {
        let path = path.as_ref();
        let mut out = Trajectory::default();
        for (line, v) in parse_rows(path, 8)? {
            let q = Quaternion::new(v[7], v[4], v[5], v[6]);
            if q.norm() < 1e-9 {
                return Err(TrajError::Parse {
                    path: path.to_path_buf(),
                    line,
                    what: "the quaternion is zero".into(),
                });
            }
            let r = UnitQuaternion::from_quaternion(q).to_rotation_matrix().into_inner();
            out.stamps.push(v[0]);
            out.poses.push(Pose::new(r, Vector3::new(v[1], v[2], v[3])));
        }
        Ok(out)
    }

    /// Reads a KITTI file: a row-major 3×4 `[R | t]` per line; stamps are 0, 1, 2, …
    pub fn read_kitti(path: impl AsRef<Path>) -> Result<Self, TrajError> {
        let mut out = Trajectory::default();
        for (i, (_, v)) in parse_rows(path.as_ref(), 12)?.into_iter().enumerate() {
            let r = Matrix3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
            out.stamps.push(i as f64);
            out.poses.push(Pose::new(r, Vector3::new(v[3], v[7], v[11])));
        }
        Ok(out)
    }

    /// Writes a TUM file (stamps with 6 decimals, positions and quaternions with 9).
    pub fn write_tum(&self, path: impl AsRef<Path>) -> std::io::Result<()> {
        use std::fmt::Write;
        let mut s = String::from("# timestamp tx ty tz qx qy qz qw\n");
        for (t, p) in self.stamps.iter().zip(&self.poses) {
            let _ = writeln!(s, "{}", p.tum_row(*t));
        }
        std::fs::write(path, s)
    }

    fn select(&self, idx: &[usize]) -> Trajectory {
        Trajectory {
            stamps: idx.iter().map(|&i| self.stamps[i]).collect(),
            poses: idx.iter().map(|&i| self.poses[i]).collect(),
        }
    }
}

/// evo's `matching_time_indices` for sorted `b` (binary search) and unsorted `b` (linear).
fn matching_time_indices(a: &[f64], b: &[f64], max_diff: f64) -> (Vec<usize>, Vec<usize>) {
    let (mut ia, mut ib) = (Vec::new(), Vec::new());
    if b.is_empty() {
        return (ia, ib);
    }
    if b.windows(2).any(|w| w[1] < w[0]) {
        for (i, &s) in a.iter().enumerate() {
            let (mut best, mut bd) = (0, f64::INFINITY);
            for (j, &t) in b.iter().enumerate() {
                if (t - s).abs() < bd {
                    (best, bd) = (j, (t - s).abs());
                }
            }
            if bd <= max_diff {
                ia.push(i);
                ib.push(best);
            }
        }
        return (ia, ib);
    }
    for (i, &s) in a.iter().enumerate() {
        if s < b[0] - max_diff || s > b[b.len() - 1] + max_diff {
            continue;
        }
        // numpy searchsorted(side="right"): the first index whose stamp is > s.
        let mut j = b.partition_point(|&t| t <= s);
        if j >= b.len() {
            j = b.len() - 1;
        }
        let ub = b[j] - s;
        let lb = if j > 0 { s - b[j - 1] } else { f64::INFINITY };
        let best = if ub <= max_diff && ub < lb {
            j
        } else if lb <= max_diff && lb <= ub {
            j - 1
        } else {
            continue;
        };
        ia.push(i);
        ib.push(best);
    }
    (ia, ib)
}

/// Associates two trajectories by timestamp as evo does (`max_diff` s; evo's default 0.01).
/// Returns `(reference, estimate)` with equal lengths.
pub fn associate(
    reference: &Trajectory,
    estimate: &Trajectory,
    max_diff: f64,
) -> Result<(Trajectory, Trajectory), TrajError> {
    let est_longer = estimate.len() > reference.len();
    let (short, long) = if est_longer { (reference, estimate) } else { (estimate, reference) };
    let (is, il) = matching_time_indices(&short.stamps, &long.stamps, max_diff);
    if is.is_empty() {
        return Err(TrajError::Mismatch(format!("no matching timestamps within {max_diff} s")));
    }
    let (s, l) = (short.select(&is), long.select(&il));
    Ok(if est_longer { (s, l) } else { (l, s) })
}

/// A similarity transform `y ≈ c·R·x + t` (Umeyama 1991).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Alignment {
    pub r: Matrix3<f64>,
    pub t: Vector3<f64>,
    pub scale: f64,
}

/// Umeyama's least-squares similarity from points `x` onto `y` (scale 1 unless `with_scale`).
pub fn umeyama(x: &[Vector3<f64>], y: &[Vector3<f64>], with_scale: bool) -> Result<Alignment, TrajError> {
    if x.len() != y.len() || x.is_empty() {
        return Err(TrajError::Mismatch(format!("{} and {} points", x.len(), y.len())));
    }
    let n = x.len() as f64;
    let mx = x.iter().sum::<Vector3<f64>>() / n;
    let my = y.iter().sum::<Vector3<f64>>() / n;
    let sigma_x = x.iter().map(|p| (p - mx).norm_squared()).sum::<f64>() / n;
    let mut cov = Matrix3::zeros();
    for (a, b) in x.iter().zip(y) {
        cov += (b - my) * (a - mx).transpose();
    }
    cov /= n;
    let svd = cov.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let d = svd.singular_values;
    if d.iter().filter(|&&s| s > f64::EPSILON).count() < 2 {
        return Err(TrajError::Mismatch("degenerate point set: Umeyama alignment is not possible".into()));
    }
    let mut s = Matrix3::identity();
    if u.determinant() * vt.determinant() < 0.0 {
        s[(2, 2)] = -1.0;
    }
    let r = u * s * vt;
    let scale = if with_scale { (Matrix3::from_diagonal(&d) * s).trace() / sigma_x } else { 1.0 };
    let t = my - scale * (r * mx);
    Ok(Alignment { r, t, scale })
}

impl Trajectory {
    /// Applies `p ← R·(c·p) + t`, `R_i ← R·R_i` (evo's `scale` then `transform`).
    pub fn transformed(&self, a: &Alignment) -> Trajectory {
        Trajectory {
            stamps: self.stamps.clone(),
            poses: self.poses.iter().map(|p| Pose::new(a.r * p.r, a.r * (a.scale * p.t) + a.t)).collect(),
        }
    }

    /// The Umeyama alignment of this trajectory's positions onto `reference`'s.
    pub fn alignment_to(&self, reference: &Trajectory, with_scale: bool) -> Result<Alignment, TrajError> {
        let x: Vec<_> = self.poses.iter().map(|p| p.t).collect();
        let y: Vec<_> = reference.poses.iter().map(|p| p.t).collect();
        umeyama(&x, &y, with_scale)
    }
}

/// evo's statistics of an error array.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EvoStats {
    pub rmse: f64,
    pub mean: f64,
    pub median: f64,
    pub std: f64,
    pub min: f64,
    pub max: f64,
    pub sse: f64,
}

impl EvoStats {
    pub fn of(e: &[f64]) -> Option<Self> {
        if e.is_empty() {
            return None;
        }
        let n = e.len() as f64;
        let sse: f64 = e.iter().map(|x| x * x).sum();
        let mean = e.iter().sum::<f64>() / n;
        let var = e.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
        let mut s = e.to_vec();
        s.sort_by(|a, b| a.total_cmp(b));
        Some(Self {
            rmse: (sse / n).sqrt(),
            mean,
            median: crate::stats::quantile_sorted(&s, 0.5),
            std: var.sqrt(),
            min: s[0],
            max: s[s.len() - 1],
            sse,
        })
    }
}

/// Which part of a pose error is measured (evo's `PoseRelation`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoseRelation {
    /// ‖translation‖ (m): evo's default, `translation_part`.
    Translation,
    /// The rotation angle of the error, degrees (`angle_deg`).
    AngleDeg,
}

/// How to align the estimate before measuring (evo's `-a`, `-as`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Align {
    #[default]
    None,
    /// SE(3) Umeyama (`-a`).
    Se3,
    /// Sim(3) Umeyama (`-a -s`).
    Sim3,
}

/// A metric's error array and statistics, plus the alignment used.
#[derive(Debug, Clone, PartialEq)]
pub struct MetricResult {
    pub errors: Vec<f64>,
    pub stats: EvoStats,
    pub alignment: Option<Alignment>,
}

fn rot_angle_deg(r: &Matrix3<f64>) -> f64 {
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r)).angle().to_degrees()
}

fn aligned(
    reference: &Trajectory,
    estimate: &Trajectory,
    align: Align,
) -> Result<(Trajectory, Option<Alignment>), TrajError> {
    if reference.len() != estimate.len() {
        return Err(TrajError::Mismatch(format!(
            "{} reference and {} estimated poses: associate them first",
            reference.len(),
            estimate.len()
        )));
    }
    Ok(match align {
        Align::None => (estimate.clone(), None),
        Align::Se3 | Align::Sim3 => {
            let a = estimate.alignment_to(reference, align == Align::Sim3)?;
            (estimate.transformed(&a), Some(a))
        }
    })
}

/// The absolute pose error of `estimate` against `reference` (same length, already associated).
pub fn ape(
    reference: &Trajectory,
    estimate: &Trajectory,
    relation: PoseRelation,
    align: Align,
) -> Result<MetricResult, TrajError> {
    let (est, alignment) = aligned(reference, estimate, align)?;
    let errors: Vec<f64> = reference
        .poses
        .iter()
        .zip(&est.poses)
        .map(|(q, p)| match relation {
            PoseRelation::Translation => (q.t - p.t).norm(),
            PoseRelation::AngleDeg => rot_angle_deg(&q.relative(p).r),
        })
        .collect();
    let stats = EvoStats::of(&errors).ok_or_else(|| TrajError::Mismatch("no poses".into()))?;
    Ok(MetricResult { errors, stats, alignment })
}

/// How far apart the two poses of an RPE pair are (evo's `--delta` with `--delta_unit f|m`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Delta {
    Frames(usize),
    /// Path length, m: consecutive pairs, each starting where the previous ended, each ending
    /// at the first pose at least this far along the path (evo's `filter_pairs_by_path`).
    Meters(f64),
}

fn id_pairs(poses: &[Pose], delta: Delta) -> Vec<(usize, usize)> {
    let ids: Vec<usize> = match delta {
        Delta::Frames(d) => (0..poses.len()).step_by(d.max(1)).collect(),
        Delta::Meters(d) => {
            let mut ids = vec![0];
            let mut path = 0.0;
            for i in 1..poses.len() {
                path += (poses[i].t - poses[i - 1].t).norm();
                if path >= d {
                    ids.push(i);
                    path = 0.0;
                }
            }
            ids
        }
    };
    ids.windows(2).map(|w| (w[0], w[1])).collect()
}

/// The relative pose error over consecutive pairs `delta` apart. The pairs are chosen on the
/// estimate's poses (evo's default) or on the reference's (`pairs_from_reference`).
pub fn rpe(
    reference: &Trajectory,
    estimate: &Trajectory,
    relation: PoseRelation,
    delta: Delta,
    pairs_from_reference: bool,
    align: Align,
) -> Result<MetricResult, TrajError> {
    match delta {
        Delta::Frames(0) => return Err(TrajError::Mismatch("delta must be at least 1 frame".into())),
        Delta::Meters(d) if d.is_nan() || d <= 0.0 => {
            return Err(TrajError::Mismatch(format!("delta must be a positive distance, not {d} m")));
        }
        _ => {}
    }
    let (est, alignment) = aligned(reference, estimate, align)?;
    let pairs = id_pairs(if pairs_from_reference { &reference.poses } else { &est.poses }, delta);
    let errors: Vec<f64> = pairs
        .iter()
        .map(|&(i, j)| {
            let q = reference.poses[i].relative(&reference.poses[j]);
            let p = est.poses[i].relative(&est.poses[j]);
            let e = q.relative(&p);
            match relation {
                PoseRelation::Translation => e.t.norm(),
                PoseRelation::AngleDeg => rot_angle_deg(&e.r),
            }
        })
        .collect();
    let stats = EvoStats::of(&errors).ok_or_else(|| {
        TrajError::Mismatch(format!("{} poses give no pair {delta:?} apart", reference.len()))
    })?;
    Ok(MetricResult { errors, stats, alignment })
}
