//! Real lenses: OpenCV's Brown–Conrady model (radial k1, k2, k3 and tangential p1, p2, in
//! normalised image coordinates, as `cv::projectPoints` applies it), the calibration file it is
//! read from (OpenCV's YAML or JSON `FileStorage` layout, which ROS's `camera_info` YAML shares),
//! and the undistortion of whole frames, so that VO and the fixes, which all assume a pinhole,
//! see the frame an ideal camera of the same intrinsics would have taken.
//!
//! A calibration file holds, in either syntax:
//!
//! ```yaml
//! image_width: 320
//! image_height: 240
//! camera_matrix: !!opencv-matrix
//!    rows: 3
//!    cols: 3
//!    dt: d
//!    data: [ 277.1, 0., 159.5, 0., 277.1, 119.5, 0., 0., 1. ]
//! distortion_coefficients: !!opencv-matrix
//!    rows: 1
//!    cols: 5
//!    dt: d
//!    data: [ -0.25, 0.08, 0., 0., 0. ]
//! ```
//!
//! Other entries (calibration time, reprojection error, ROS's rectification and projection
//! matrices) are ignored. Four coefficients mean k3 = 0; OpenCV's longer rational and prism
//! models (8, 12 or 14) are refused unless their extra terms are zero.

use super::Intrinsics;
use std::path::{Path, PathBuf};

/// A calibration file that cannot be used: the file, the line where there is one, the field and
/// its value, and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    #[error("{path}: {why}")]
    File { path: PathBuf, why: String },
    #[error("{path}{}: {field} = {value}: {why}", line.map(|l| format!(", line {l}")).unwrap_or_default())]
    Field { path: PathBuf, line: Option<usize>, field: String, value: String, why: String },
}

/// Brown–Conrady lens distortion, OpenCV's coefficients: an ideal point (x, y) in normalised
/// coordinates (pixel − principal point, over the focal length), r² = x² + y², is seen at
/// x·(1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2x²), and
/// y·(1 + k1 r² + k2 r⁴ + k3 r⁶) + p1 (r² + 2y²) + 2 p2 x y.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Distortion {
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub k3: f64,
}

impl Distortion {
    /// Radial only (k1, k2), as the simulator's lens takes it.
    pub fn radial(k1: f64, k2: f64) -> Self {
        Self { k1, k2, ..Self::default() }
    }

    /// No distortion at all: frames pass unchanged.
    pub fn is_none(&self) -> bool {
        *self == Self::default()
    }

    /// Where the lens shows the ideal normalised point (x, y).
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        (
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        )
    }

    /// The ideal normalised point the lens shows at (xd, yd): Newton's method on
    /// [`Self::distort`] from (xd, yd), to 1e-13 (OpenCV's `undistortPoints` iterates a fixed
    /// point five times by default, good to about 1e-4 at a frame's corner). None where it does
    /// not converge (beyond where the distortion folds back).
    pub fn undistort(&self, xd: f64, yd: f64) -> Option<(f64, f64)> {
        if self.is_none() {
            return Some((xd, yd));
        }
        let (mut x, mut y) = (xd, yd);
        for _ in 0..30 {
            let (fx, fy) = self.distort(x, y);
            let (ex, ey) = (fx - xd, fy - yd);
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
            let dr = 2.0 * (self.k1 + r2 * (2.0 * self.k2 + 3.0 * self.k3 * r2));
            let a = radial + x * x * dr + 2.0 * self.p1 * y + 6.0 * self.p2 * x;
            let b = x * y * dr + 2.0 * self.p1 * x + 2.0 * self.p2 * y;
            let c = x * y * dr + 2.0 * self.p1 * x + 2.0 * self.p2 * y;
            let d = radial + y * y * dr + 6.0 * self.p1 * y + 2.0 * self.p2 * x;
            let det = a * d - b * c;
            if !(det.is_finite() && det.abs() > 1e-12) {
                return None;
            }
            let (sx, sy) = ((d * ex - b * ey) / det, (a * ey - c * ex) / det);
            x -= sx;
            y -= sy;
            if sx.abs().max(sy.abs()) < 1e-13 {
                let (fx, fy) = self.distort(x, y);
                return ((fx - xd).abs().max((fy - yd).abs()) < 1e-9).then_some((x, y));
            }
        }
        None
    }
}

impl Distortion {
    /// The ideal (undistorted) pixel of the raw pixel (u, v) of a camera of intrinsics `k`; None
    /// outside the lens's range.
    pub fn undistort_pixel(&self, k: &Intrinsics, u: f64, v: f64) -> Option<(f64, f64)> {
        let (x, y) = self.undistort((u - k.cx) / k.fx, (v - k.cy) / k.fy)?;
        Some((k.fx * x + k.cx, k.fy * y + k.cy))
    }

    /// The raw pixel where the lens of a camera of intrinsics `k` shows the ideal pixel (u, v).
    pub fn distort_pixel(&self, k: &Intrinsics, u: f64, v: f64) -> (f64, f64) {
        let (x, y) = self.distort((u - k.cx) / k.fx, (v - k.cy) / k.fy);
        (k.fx * x + k.cx, k.fy * y + k.cy)
    }
}

/// A calibrated camera: its pinhole intrinsics and its lens.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Calibration {
    pub intrinsics: Intrinsics,
    pub distortion: Distortion,
}

impl Calibration {
    /// A calibration whose lens is checked: the coefficients finite, and the distortion
    /// one-to-one over the whole frame (a radial profile that folds back inside the frame's
    /// corners cannot be undistorted). `what` names the source in errors.
    pub fn new(
        intrinsics: Intrinsics,
        distortion: Distortion,
        what: &Path,
    ) -> Result<Self, CalibrationError> {
        let field = |field: &str, value: f64, why: &str| CalibrationError::Field {
            path: what.to_path_buf(),
            line: None,
            field: field.into(),
            value: value.to_string(),
            why: why.into(),
        };
        let Distortion { k1, k2, p1, p2, k3 } = distortion;
        for (name, v) in [("k1", k1), ("k2", k2), ("p1", p1), ("p2", p2), ("k3", k3)] {
            if !v.is_finite() {
                return Err(field(name, v, "must be finite"));
            }
        }
        let c = Self { intrinsics, distortion };
        // The radial profile r (1 + k1 r² + k2 r⁴ + k3 r⁶) must rise until it has passed the
        // farthest corner of the frame (in normalised coordinates), so that every pixel is the
        // image of one ideal point.
        let k = &intrinsics;
        let (w, h) = (k.width as f64 - 1.0, k.height as f64 - 1.0);
        let corner = [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)]
            .map(|(u, v)| ((u - k.cx) / k.fx).hypot((v - k.cy) / k.fy))
            .into_iter()
            .fold(0.0, f64::max);
        let mut r = 0.0;
        while distortion.distort(r, 0.0).0 < 1.02 * corner {
            let r2 = r * r;
            let slope = 1.0 + r2 * (3.0 * k1 + r2 * (5.0 * k2 + 7.0 * k3 * r2));
            if slope <= 0.0 || r > 10.0 * corner.max(0.1) {
                return Err(field(
                    "distortion_coefficients",
                    k1,
                    "the lens's radial profile folds back inside the frame (k1 first): it cannot be undistorted",
                ));
            }
            r += 1e-3 * corner.max(1e-3);
        }
        if p1.abs().max(p2.abs()) > 0.1 {
            return Err(field(
                if p1.abs() > 0.1 { "p1" } else { "p2" },
                p1.abs().max(p2.abs()),
                "beyond ±0.1",
            ));
        }
        Ok(c)
    }

    /// Reads a calibration file: OpenCV's YAML (`.yaml`, `.yml`) or JSON (`.json`) layout.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, CalibrationError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path)
            .map_err(|e| CalibrationError::File { path: path.to_path_buf(), why: e.to_string() })?;
        let json = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("json"))
            || text.trim_start().starts_with('{');
        let raw = if json { read_json(&text, path)? } else { read_yaml(&text, path)? };
        raw.into_calibration(path)
    }

    /// The ideal (undistorted) pixel of the raw pixel (u, v); None outside the lens's range.
    pub fn undistort_pixel(&self, u: f64, v: f64) -> Option<(f64, f64)> {
        self.distortion.undistort_pixel(&self.intrinsics, u, v)
    }

    /// The raw pixel where the lens shows the ideal pixel (u, v).
    pub fn distort_pixel(&self, u: f64, v: f64) -> (f64, f64) {
        self.distortion.distort_pixel(&self.intrinsics, u, v)
    }

    /// The calibration in OpenCV's YAML layout (what [`Self::load`] reads; `pilotage sim`
    /// writes it beside a recording taken through a lens).
    pub fn to_yaml(&self) -> String {
        let k = &self.intrinsics;
        let d = &self.distortion;
        let m = |v: &[f64]| v.iter().map(|x| format!("{x:e}")).collect::<Vec<_>>().join(", ");
        format!(
            "%YAML:1.0\n---\nimage_width: {}\nimage_height: {}\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ {} ]\n\
             distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: [ {} ]\n",
            k.width,
            k.height,
            m(&[k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0]),
            m(&[d.k1, d.k2, d.p1, d.p2, d.k3]),
        )
    }
}

/// Turns raw frames into the frames an ideal pinhole of the same intrinsics would have taken:
/// each ideal pixel reads the raw frame where the lens shows it (bilinear), as OpenCV's
/// `initUndistortRectifyMap` + `remap` do with the camera matrix kept. Ideal pixels the lens
/// shows outside the raw frame are 0 and counted. The map is computed once per camera.
#[derive(Debug, Clone)]
pub struct Undistorter {
    width: u32,
    height: u32,
    /// Per ideal pixel: the raw frame's top-left neighbour's index and the bilinear weights of
    /// the right and lower neighbours; `u32::MAX` where the lens shows a point outside the frame.
    taps: Vec<(u32, f64, f64)>,
    outside: usize,
}

impl Undistorter {
    pub fn new(cal: &Calibration) -> Self {
        let k = &cal.intrinsics;
        let (w, h) = (k.width as usize, k.height as usize);
        let mut taps = Vec::with_capacity(w * h);
        let mut outside = 0;
        for v in 0..h {
            for u in 0..w {
                let (su, sv) = cal.distort_pixel(u as f64, v as f64);
                let (x0, y0) = (su.floor(), sv.floor());
                if su >= 0.0 && sv >= 0.0 && su <= (w - 1) as f64 && sv <= (h - 1) as f64 {
                    // The last row and column read their own pixel (weight 0 beyond them).
                    let (xi, yi) = ((x0 as usize).min(w - 1), (y0 as usize).min(h - 1));
                    taps.push(((yi * w + xi) as u32, su - x0, sv - y0));
                } else {
                    taps.push((u32::MAX, 0.0, 0.0));
                    outside += 1;
                }
            }
        }
        Self { width: k.width, height: k.height, taps, outside }
    }

    /// How many ideal pixels the lens shows outside the raw frame (left 0).
    pub fn outside(&self) -> usize {
        self.outside
    }

    /// The ideal frame of the raw `frame` (`width × height` grey levels, row-major).
    pub fn apply(&self, frame: &[u8]) -> Result<Vec<u8>, String> {
        let (w, h) = (self.width as usize, self.height as usize);
        if frame.len() != w * h {
            return Err(format!("{} bytes for the calibration's {w}×{h} frame", frame.len()));
        }
        let at = |i: usize| frame[i] as f64;
        Ok(self
            .taps
            .iter()
            .map(|&(i, ax, ay)| {
                if i == u32::MAX {
                    return 0;
                }
                let i = i as usize;
                let (x, y) = (i % w, i / w);
                let (r, d) = (if x + 1 < w { 1 } else { 0 }, if y + 1 < h { w } else { 0 });
                crate::map::bilinear(at(i), at(i + r), at(i + d), at(i + d + r), ax, ay)
            })
            .collect())
    }
}

/// An entry of a calibration file, with the line it is on (YAML).
type Entry<T> = Option<(T, Option<usize>)>;

/// What a calibration file says, before it is checked.
#[derive(Default)]
struct RawCalibration {
    width: Entry<f64>,
    height: Entry<f64>,
    matrix: Entry<Vec<f64>>,
    coefficients: Entry<Vec<f64>>,
    model: Entry<String>,
}

impl RawCalibration {
    fn into_calibration(self, path: &Path) -> Result<Calibration, CalibrationError> {
        let err = |field: &str, value: String, line: Option<usize>, why: &str| CalibrationError::Field {
            path: path.to_path_buf(),
            line,
            field: field.into(),
            value,
            why: why.into(),
        };
        let missing = |field: &str| err(field, "missing".into(), None, "the calibration needs it");
        if let Some((m, line)) = &self.model
            && !matches!(m.as_str(), "plumb_bob" | "radtan" | "brown_conrady" | "opencv")
        {
            return Err(err(
                "distortion_model",
                m.clone(),
                *line,
                "only the Brown–Conrady (plumb_bob) model is read",
            ));
        }
        let size = |v: Entry<f64>, field: &str| -> Result<u32, CalibrationError> {
            let (x, line) = v.ok_or_else(|| missing(field))?;
            if !(x.fract() == 0.0 && (1.0..=65_535.0).contains(&x)) {
                return Err(err(field, x.to_string(), line, "must be a whole number of pixels, 1 to 65535"));
            }
            Ok(x as u32)
        };
        let (width, height) = (size(self.width, "image_width")?, size(self.height, "image_height")?);
        let (m, mline) = self.matrix.ok_or_else(|| missing("camera_matrix"))?;
        if m.len() != 9 {
            return Err(err("camera_matrix", format!("{} values", m.len()), mline, "must be 3×3"));
        }
        for (i, want) in [(1usize, 0.0), (3, 0.0), (6, 0.0), (7, 0.0), (8, 1.0)] {
            if m[i] != want {
                return Err(err(
                    &format!("camera_matrix[{}][{}]", i / 3, i % 3),
                    m[i].to_string(),
                    mline,
                    "must be [fx 0 cx; 0 fy cy; 0 0 1] (no skew)",
                ));
            }
        }
        let k = Intrinsics::new(width, height, m[0], m[4], m[2], m[5]).map_err(|e| {
            err("camera_matrix", format!("{:?}", [m[0], m[4], m[2], m[5]]), mline, &e.to_string())
        })?;
        let (d, dline) = self.coefficients.unwrap_or((vec![0.0; 5], None));
        if !matches!(d.len(), 4 | 5 | 8 | 12 | 14) {
            return Err(err(
                "distortion_coefficients",
                format!("{} values", d.len()),
                dline,
                "must be 4 or 5",
            ));
        }
        if let Some(x) = d.iter().skip(5).find(|x| **x != 0.0) {
            return Err(err(
                "distortion_coefficients",
                x.to_string(),
                dline,
                "only k1, k2, p1, p2, k3 are read: OpenCV's rational and prism terms must be 0",
            ));
        }
        let dist =
            Distortion { k1: d[0], k2: d[1], p1: d[2], p2: d[3], k3: d.get(4).copied().unwrap_or(0.0) };
        Calibration::new(k, dist, path).map_err(|e| match e {
            CalibrationError::Field { path, field, value, why, .. } => {
                CalibrationError::Field { path, line: dline, field, value, why }
            }
            other => other,
        })
    }
}

/// OpenCV's YAML layout: top-level `key: value` entries and matrices as a mapping whose `data`
/// is a flow list (`[ … ]`, over one or more lines).
fn read_yaml(text: &str, path: &Path) -> Result<RawCalibration, CalibrationError> {
    let bad = |line: usize, field: &str, value: &str, why: &str| CalibrationError::Field {
        path: path.to_path_buf(),
        line: Some(line),
        field: field.into(),
        value: value.into(),
        why: why.into(),
    };
    let number = |s: &str, line: usize, field: &str| -> Result<f64, CalibrationError> {
        let t = s.trim();
        let x = match t.to_ascii_lowercase().as_str() {
            ".nan" | "nan" => f64::NAN,
            ".inf" | "+.inf" | "inf" => f64::INFINITY,
            "-.inf" | "-inf" => f64::NEG_INFINITY,
            _ => t.parse().map_err(|_| bad(line, field, t, "is not a number"))?,
        };
        if !x.is_finite() {
            return Err(bad(line, field, t, "must be finite"));
        }
        Ok(x)
    };
    let mut raw = RawCalibration::default();
    let mut section: Option<String> = None;
    let lines: Vec<&str> = text.lines().collect();
    let mut i = 0;
    while i < lines.len() {
        let n = i + 1;
        let full = lines[i];
        i += 1;
        let line = match full.find(" #") {
            Some(p) => &full[..p],
            None if full.trim_start().starts_with('#') => "",
            None => full,
        };
        let t = line.trim();
        if t.is_empty() || t.starts_with('%') || t == "---" || t == "..." {
            continue;
        }
        let indent = line.len() - line.trim_start().len();
        let Some((key, rest)) = t.split_once(':') else {
            return Err(bad(n, "line", t, "is not a `key: value` entry"));
        };
        let key = key.trim().trim_matches('"');
        let mut rest = rest.trim().to_string();
        if rest.starts_with("!!") {
            rest = rest.split_once(' ').map_or("", |(_, r)| r).trim().to_string();
        }
        if indent == 0 {
            section = None;
            match key {
                "image_width" => raw.width = Some((number(&rest, n, key)?, Some(n))),
                "image_height" => raw.height = Some((number(&rest, n, key)?, Some(n))),
                "distortion_model" => raw.model = Some((rest.trim_matches('"').to_string(), Some(n))),
                "camera_matrix" | "distortion_coefficients" if rest.is_empty() => section = Some(key.into()),
                "camera_matrix" | "distortion_coefficients" => {
                    return Err(bad(
                        n,
                        key,
                        &rest,
                        "must be a matrix: rows, cols and data on the lines below",
                    ));
                }
                _ => {}
            }
            continue;
        }
        let Some(sec) = section.as_deref() else { continue };
        if key != "data" {
            continue;
        }
        // The flow list, possibly over several lines.
        let mut list = rest;
        while !list.contains(']') && i < lines.len() {
            list.push(' ');
            list.push_str(lines[i].trim());
            i += 1;
        }
        let inner = list
            .trim()
            .strip_prefix('[')
            .and_then(|l| l.strip_suffix(']'))
            .ok_or_else(|| bad(n, &format!("{sec}.data"), list.trim(), "must be a list `[ … ]`"))?;
        let values = inner
            .split(',')
            .filter(|s| !s.trim().is_empty())
            .map(|s| number(s, n, &format!("{sec}.data")))
            .collect::<Result<Vec<f64>, _>>()?;
        if sec == "camera_matrix" {
            raw.matrix = Some((values, Some(n)));
        } else {
            raw.coefficients = Some((values, Some(n)));
        }
    }
    Ok(raw)
}

/// OpenCV's JSON layout: the same entries, matrices as objects with `rows`, `cols` and `data`.
fn read_json(text: &str, path: &Path) -> Result<RawCalibration, CalibrationError> {
    let v: serde_json::Value = serde_json::from_str(text)
        .map_err(|e| CalibrationError::File { path: path.to_path_buf(), why: format!("not JSON: {e}") })?;
    let bad = |field: &str, value: &serde_json::Value, why: &str| CalibrationError::Field {
        path: path.to_path_buf(),
        line: None,
        field: field.into(),
        value: value.to_string(),
        why: why.into(),
    };
    let scalar = |key: &str| -> Result<Entry<f64>, CalibrationError> {
        match v.get(key) {
            None => Ok(None),
            Some(x) => x.as_f64().map(|f| Some((f, None))).ok_or_else(|| bad(key, x, "is not a number")),
        }
    };
    let matrix = |key: &str| -> Result<Entry<Vec<f64>>, CalibrationError> {
        let Some(m) = v.get(key) else { return Ok(None) };
        let data = m.get("data").and_then(|d| d.as_array()).ok_or_else(|| bad(key, m, "has no data list"))?;
        let values = data
            .iter()
            .map(|x| {
                x.as_f64()
                    .filter(|f| f.is_finite())
                    .ok_or_else(|| bad(&format!("{key}.data"), x, "must be a finite number"))
            })
            .collect::<Result<Vec<f64>, _>>()?;
        Ok(Some((values, None)))
    };
    Ok(RawCalibration {
        width: scalar("image_width")?,
        height: scalar("image_height")?,
        matrix: matrix("camera_matrix")?,
        coefficients: matrix("distortion_coefficients")?,
        model: v.get("distortion_model").and_then(|m| m.as_str()).map(|m| (m.to_string(), None)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn k320() -> Intrinsics {
        Intrinsics::from_hfov(320, 240, 60f64.to_radians()).unwrap()
    }

    /// Undistortion inverts the distortion to 1e-10 over the whole frame and a little beyond it,
    /// for the issue's lens (k1 −0.25, k2 0.08) and one with tangential terms and k3.
    #[test]
    fn undistort_inverts_distort_over_the_frame() {
        let k = k320();
        for d in [
            Distortion::radial(-0.25, 0.08),
            Distortion { k1: 0.1, k2: -0.05, p1: 0.002, p2: -0.003, k3: 0.01 },
        ] {
            let cal = Calibration::new(k, d, Path::new("test")).unwrap();
            for v in (-20..=260).step_by(20) {
                for u in (-20..=340).step_by(20) {
                    let (iu, iv) = cal.undistort_pixel(u as f64, v as f64).expect("converges");
                    let (ru, rv) = cal.distort_pixel(iu, iv);
                    assert!((ru - u as f64).abs().max((rv - v as f64).abs()) < 1e-10, "{d:?} at ({u}, {v})");
                }
            }
        }
        // No lens: the identity.
        assert_eq!(Distortion::default().undistort(0.3, -0.2), Some((0.3, -0.2)));
    }

    /// The lens of OpenCV's YAML layout and of ROS's camera_info, OpenCV's JSON layout and what
    /// [`Calibration::to_yaml`] writes, read to the same calibration; comments and other entries
    /// ignored.
    #[test]
    fn calibration_files_of_both_layouts_read_alike() {
        let dir = std::env::temp_dir().join(format!("pilotage-lens-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let opencv = "%YAML:1.0\n---\ncalibration_time: \"Tue Dec 22\"\nimage_width: 320\nimage_height: 240\n\
            camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 277.1, 0., 159.5, 0.,\n       277.3, 119.5, 0., 0., 1. ]\n\
            distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: [ -0.25, 0.08, 1e-3, -2e-3, 0. ]\n\
            avg_reprojection_error: 0.21 # px\n";
        let ros = "image_width: 320\nimage_height: 240\ncamera_name: down\ncamera_matrix:\n  rows: 3\n  cols: 3\n  data: [277.1, 0, 159.5, 0, 277.3, 119.5, 0, 0, 1]\n\
            distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [-0.25, 0.08, 0.001, -0.002, 0]\n\
            rectification_matrix:\n  rows: 3\n  cols: 3\n  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n";
        let json = r#"{ "image_width": 320, "image_height": 240,
            "camera_matrix": { "type_id": "opencv-matrix", "rows": 3, "cols": 3, "dt": "d",
                "data": [ 277.1, 0.0, 159.5, 0.0, 277.3, 119.5, 0.0, 0.0, 1.0 ] },
            "distortion_coefficients": { "type_id": "opencv-matrix", "rows": 1, "cols": 5, "dt": "d",
                "data": [ -0.25, 0.08, 0.001, -0.002, 0.0 ] } }"#;
        let want = Calibration::new(
            Intrinsics::new(320, 240, 277.1, 277.3, 159.5, 119.5).unwrap(),
            Distortion { k1: -0.25, k2: 0.08, p1: 0.001, p2: -0.002, k3: 0.0 },
            Path::new("want"),
        )
        .unwrap();
        let written = want.to_yaml();
        for (name, text) in
            [("opencv.yaml", opencv), ("ros.yaml", ros), ("opencv.json", json), ("ours.yaml", &written)]
        {
            let p = dir.join(name);
            std::fs::write(&p, text).unwrap();
            assert_eq!(Calibration::load(&p).unwrap(), want, "{name}");
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    /// Each bad calibration is an error naming the file, the line, the field and the value.
    #[test]
    fn a_bad_calibration_names_its_field() {
        let dir = std::env::temp_dir().join(format!("pilotage-lens-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let good_k = "camera_matrix:\n  data: [277.1, 0, 159.5, 0, 277.3, 119.5, 0, 0, 1]\n";
        let size = "image_width: 320\nimage_height: 240\n";
        let cases: [(&str, String, &[&str]); 9] = [
            ("size.yaml", good_k.to_string(), &["image_width = missing"]),
            ("half.yaml", format!("image_width: 320.5\nimage_height: 240\n{good_k}"), &["line 1", "image_width = 320.5"]),
            ("fx.yaml", format!("{size}camera_matrix:\n  data: [-1, 0, 159.5, 0, 277.3, 119.5, 0, 0, 1]\n"), &["line 4", "camera_matrix", "fx"]),
            ("skew.yaml", format!("{size}camera_matrix:\n  data: [277, 2, 159.5, 0, 277, 119.5, 0, 0, 1]\n"), &["camera_matrix[0][1] = 2"]),
            ("nan.yaml", format!("{size}{good_k}distortion_coefficients:\n  data: [.nan, 0, 0, 0, 0]\n"), &["line 6", "distortion_coefficients.data = .nan"]),
            ("count.yaml", format!("{size}{good_k}distortion_coefficients:\n  data: [0.1, 0, 0]\n"), &["3 values"]),
            ("fold.yaml", format!("{size}{good_k}distortion_coefficients:\n  data: [-2, 0, 0, 0, 0]\n"), &["line 6", "folds back"]),
            ("model.yaml", format!("{size}{good_k}distortion_model: equidistant\n"), &["line 5", "distortion_model = equidistant"]),
            ("word.json", r#"{"image_width": 320, "image_height": 240, "camera_matrix": {"data": [277, 0, 159.5, 0, 277, 119.5, 0, 0, "one"]}}"#.to_string(), &["camera_matrix.data = \"one\""]),
        ];
        for (name, text, wants) in cases {
            let p = dir.join(name);
            std::fs::write(&p, text).unwrap();
            let e = Calibration::load(&p).expect_err(name).to_string();
            assert!(e.contains(name), "{e}");
            for w in wants {
                assert!(e.contains(w), "{name}: {e} has no {w:?}");
            }
        }
        let e = Calibration::load(dir.join("none.yaml")).unwrap_err().to_string();
        assert!(e.contains("none.yaml"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    /// A frame taken through the lens, undistorted, is the ideal frame again: a smooth pattern
    /// (amplitude 100 grey levels, periods of 57 and 44 px) drawn at the ideal pixels, seen
    /// where the lens shows them, read back within 2 grey levels (measured 1.25: bilinear
    /// interpolation and two roundings), none of the ideal frame outside for barrel distortion.
    #[test]
    fn undistorting_a_distorted_frame_gives_the_ideal_frame() {
        let k = k320();
        let cal = Calibration::new(k, Distortion::radial(-0.25, 0.08), Path::new("test")).unwrap();
        let pattern = |u: f64, v: f64| 128.0 + 100.0 * (u / 9.0).sin() * (v / 7.0).cos();
        // The raw frame: each raw pixel shows the ideal point the lens maps there.
        let mut raw = vec![0u8; 320 * 240];
        for v in 0..240 {
            for u in 0..320 {
                let (iu, iv) = cal.undistort_pixel(u as f64, v as f64).unwrap();
                raw[v * 320 + u] = pattern(iu, iv).round() as u8;
            }
        }
        let und = Undistorter::new(&cal);
        assert_eq!(und.outside(), 0, "barrel distortion keeps the ideal frame inside the raw one");
        let ideal = und.apply(&raw).unwrap();
        let mut worst = 0.0f64;
        for v in 2..238 {
            for u in 2..318 {
                worst = worst.max((ideal[v * 320 + u] as f64 - pattern(u as f64, v as f64)).abs());
            }
        }
        eprintln!("undistorted frame: worst {worst} grey levels");
        assert!(worst <= 2.0, "worst {worst}");
        // A frame of another size is refused.
        assert!(und.apply(&raw[..100]).unwrap_err().contains("320×240"));
    }
}

/// The lens against OpenCV itself: its `projectPoints` distortion, its `undistortPoints`, its
/// `initUndistortRectifyMap`, and its `FileStorage` writing the file this module reads.
#[cfg(all(test, feature = "vision"))]
mod opencv_peer {
    use super::*;
    use opencv::core::{self, FileStorage, Mat, Point2f, Point3d, Vector};
    use opencv::prelude::*;

    fn cal() -> Calibration {
        Calibration::new(
            Intrinsics::new(320, 240, 277.1, 277.3, 159.5, 119.5).unwrap(),
            Distortion { k1: -0.25, k2: 0.08, p1: 0.001, p2: -0.002, k3: 0.01 },
            Path::new("peer"),
        )
        .unwrap()
    }

    fn mats(c: &Calibration) -> (Mat, Mat) {
        let k = &c.intrinsics;
        let d = &c.distortion;
        let km = Mat::from_slice_2d(&[[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]]).unwrap();
        let dm = Mat::from_slice(&[d.k1, d.k2, d.p1, d.p2, d.k3]).unwrap().try_clone().unwrap();
        (km, dm)
    }

    #[test]
    fn the_lens_is_opencvs() {
        let c = cal();
        let (km, dm) = mats(&c);
        // Distortion: projectPoints of ideal rays.
        let mut rays = Vector::<Point3d>::new();
        let mut ideal = Vec::new();
        for v in (0..240).step_by(30) {
            for u in (0..320).step_by(40) {
                let (x, y) = ((u as f64 - 159.5) / 277.1, (v as f64 - 119.5) / 277.3);
                rays.push(Point3d::new(x, y, 1.0));
                ideal.push((u as f64, v as f64));
            }
        }
        let zero = Mat::from_slice(&[0.0f64, 0.0, 0.0]).unwrap().try_clone().unwrap();
        let mut px = Vector::<core::Point2d>::new();
        opencv::calib3d::project_points_def(&rays, &zero, &zero, &km, &dm, &mut px).unwrap();
        for (p, &(u, v)) in px.iter().zip(&ideal) {
            let (du, dv) = c.distort_pixel(u, v);
            assert!(
                (p.x - du).abs().max((p.y - dv).abs()) < 1e-9,
                "({u}, {v}): OpenCV {p:?}, ours ({du}, {dv})"
            );
        }
        // Undistortion: undistortPoints, iterated to convergence.
        let raw: Vector<Point2f> = px.iter().map(|p| Point2f::new(p.x as f32, p.y as f32)).collect();
        let mut und = Vector::<Point2f>::new();
        let crit =
            core::TermCriteria::new(core::TermCriteria_COUNT + core::TermCriteria_EPS, 100, 1e-12).unwrap();
        opencv::calib3d::undistort_points_iter(&raw, &mut und, &km, &dm, &core::no_array(), &km, crit)
            .unwrap();
        for (p, r) in und.iter().zip(raw.iter()) {
            let (iu, iv) = c.undistort_pixel(r.x as f64, r.y as f64).unwrap();
            assert!(
                (p.x as f64 - iu).abs().max((p.y as f64 - iv).abs()) < 1e-3,
                "OpenCV {p:?}, ours ({iu}, {iv})"
            );
        }
        // The frame map: initUndistortRectifyMap with the camera matrix kept (float32 maps:
        // measured 1.5e-5 px apart).
        let (mut mx, mut my) = (Mat::default(), Mat::default());
        opencv::calib3d::init_undistort_rectify_map(
            &km,
            &dm,
            &core::no_array(),
            &km,
            core::Size::new(320, 240),
            core::CV_32FC1,
            &mut mx,
            &mut my,
        )
        .unwrap();
        let mut worst = 0.0f64;
        for v in 0..240 {
            for u in 0..320 {
                let (su, sv) = c.distort_pixel(u as f64, v as f64);
                let (ou, ov) =
                    (*mx.at_2d::<f32>(v, u).unwrap() as f64, *my.at_2d::<f32>(v, u).unwrap() as f64);
                worst = worst.max((su - ou).abs().max((sv - ov).abs()));
            }
        }
        eprintln!("undistortion map against OpenCV's: {worst} px");
        assert!(worst < 1e-3, "the undistortion map differs from OpenCV's by {worst} px");
    }

    /// What OpenCV's FileStorage writes, YAML and JSON, this module reads back exactly.
    #[test]
    fn files_written_by_opencv_read_back() {
        let c = cal();
        let (km, dm) = mats(&c);
        let dir = std::env::temp_dir().join(format!("pilotage-lens-fs-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for name in ["cam.yaml", "cam.json"] {
            let p = dir.join(name);
            let mut fs = FileStorage::new_def(&p, core::FileStorage_WRITE).unwrap();
            fs.write_i32("image_width", 320).unwrap();
            fs.write_i32("image_height", 240).unwrap();
            fs.write_mat("camera_matrix", &km).unwrap();
            fs.write_mat("distortion_coefficients", &dm).unwrap();
            fs.release().unwrap();
            assert_eq!(Calibration::load(&p).unwrap(), c, "{name}: {}", std::fs::read_to_string(&p).unwrap());
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
