//! Rendering a camera's view of a flat-ground map through the camera model.

use crate::camera::{Camera, CameraError, Distortion, Pose};
use crate::geo::{Geodetic, LocalFrame, Ned};
use crate::map::{MapError, MapSource, RenderRequest, Window};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum ViewError {
    #[error(transparent)]
    Camera(#[from] CameraError),
    #[error(transparent)]
    Map(#[from] MapError),
}

/// Largest side of the intermediate north-up window, px.
const MAX_SOURCE_SIDE: f64 = 4096.0;

/// Renders what `camera` at `pose` sees of `map` (flat ground `pose.altitude_agl` below).
///
/// A level nadir camera with square pixels and a centred principal point is one rotated map
/// window at `altitude/f` m/px (a single bilinear resampling, exact by `tests/it/camera.rs`). Any
/// other pose goes through the ground homography: a north-up window covering the footprint at
/// the finest ground resolution the view needs, then a bilinear warp of it into the image.
pub fn render_view(
    map: &dyn MapSource,
    camera: &Camera,
    pose: &Pose,
    fill: Option<u8>,
) -> Result<Window, ViewError> {
    render_view_through(map, camera, &Distortion::default(), pose, fill)
}

/// [`render_view`] through a lens: each pixel of the frame shows the ground point of the ideal
/// pixel the lens maps there ([`Distortion::undistort_pixel`]), still one bilinear resampling
/// of the map.
pub fn render_view_through(
    map: &dyn MapSource,
    camera: &Camera,
    lens: &Distortion,
    pose: &Pose,
    fill: Option<u8>,
) -> Result<Window, ViewError> {
    pose.validate()?;
    let k = camera.intrinsics;
    let level = pose.roll == 0.0 && pose.pitch == 0.0 && camera.tilt == 0.0 && lens.is_none();
    let centred = k.fx == k.fy
        && (k.cx - 0.5 * (k.width as f64 - 1.0)).abs() < 1e-12
        && (k.cy - 0.5 * (k.height as f64 - 1.0)).abs() < 1e-12;
    if level && centred {
        let mut req =
            RenderRequest::north_up(pose.position, k.width, k.height, camera.nadir_gsd(pose.altitude_agl))
                .with_rotation(pose.yaw);
        req.fill = fill;
        return Ok(map.render(&req)?);
    }
    // Ground point of every pixel (n, e relative to the point below the camera).
    let (w, h) = (k.width as usize, k.height as usize);
    let mut ground = Vec::with_capacity(w * h);
    for v in 0..h {
        for u in 0..w {
            let (iu, iv) = lens.undistort_pixel(&k, u as f64, v as f64).ok_or(CameraError::BadParameter {
                field: "distortion",
                value: lens.k1,
                reason: "the lens does not invert at a pixel of the frame",
            })?;
            let g = camera.pixel_to_ground(pose, iu, iv)?;
            ground.push((g.n, g.e));
        }
    }
    let (mut n0, mut n1, mut e0, mut e1) =
        (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for &(n, e) in &ground {
        n0 = n0.min(n);
        n1 = n1.max(n);
        e0 = e0.min(e);
        e1 = e1.max(e);
    }
    // Finest ground step between neighbouring pixels, sampled along the image centre lines.
    let mut step = f64::INFINITY;
    for v in (0..h).step_by((h / 16).max(1)) {
        for u in (0..w.saturating_sub(1)).step_by((w / 16).max(1)) {
            let (a, b) = (ground[v * w + u], ground[v * w + u + 1]);
            step = step.min((a.0 - b.0).hypot(a.1 - b.1));
        }
    }
    let span = (n1 - n0).max(e1 - e0);
    let mpp = step.max(span / MAX_SOURCE_SIDE).max(1e-3);
    let (cn, ce) = (0.5 * (n0 + n1), 0.5 * (e0 + e1));
    let sw = ((e1 - e0) / mpp).ceil() as u32 + 4;
    let sh = ((n1 - n0) / mpp).ceil() as u32 + 4;
    let lf = LocalFrame::new(Geodetic::new(pose.position.lat, pose.position.lon, 0.0));
    let centre = lf.to_geodetic(Ned::new(cn, ce, 0.0)).latlon();
    let mut req = RenderRequest::north_up(centre, sw, sh, mpp);
    req.fill = fill;
    let src = map.render(&req)?;
    let (scx, scy) = (0.5 * (sw as f64 - 1.0), 0.5 * (sh as f64 - 1.0));
    let mut data = vec![0u8; w * h];
    let mut filled = 0;
    for (i, &(n, e)) in ground.iter().enumerate() {
        let x = scx + (e - ce) / mpp;
        let y = scy - (n - cn) / mpp;
        let (ix, iy) = (x.floor(), y.floor());
        let (ax, ay) = (x - ix, y - iy);
        let (ix, iy) = (ix as usize, iy as usize);
        if ix + 1 >= sw as usize || iy + 1 >= sh as usize {
            filled += 1;
            data[i] = fill.unwrap_or(0);
            continue;
        }
        let p = |xx: usize, yy: usize| src.data[yy * sw as usize + xx] as f64;
        let top = p(ix, iy) + (p(ix + 1, iy) - p(ix, iy)) * ax;
        let bot = p(ix, iy + 1) + (p(ix + 1, iy + 1) - p(ix, iy + 1)) * ax;
        data[i] = (top + (bot - top) * ay + 0.5) as u8;
    }
    let request = RenderRequest::north_up(pose.position, k.width, k.height, mpp);
    Ok(Window { request, width: k.width, height: k.height, data, filled: filled + src.filled })
}
