//! Small OpenCV helpers shared by `vo` and `fix` (feature `vision`).

use opencv::core::{self, Mat, Scalar};
use opencv::imgproc;
use opencv::prelude::*;

/// An owned 8-bit single-channel `Mat` holding `data` (row-major, `width`×`height` bytes).
/// Returns `None` when the length does not match; callers turn that into their own error.
pub(crate) fn gray_mat(data: &[u8], width: u32, height: u32) -> Option<opencv::Result<Mat>> {
    if data.len() != (width as usize) * (height as usize) {
        return None;
    }
    Some((|| {
        let mut m =
            Mat::new_rows_cols_with_default(height as i32, width as i32, core::CV_8UC1, Scalar::all(0.0))?;
        m.data_bytes_mut()?.copy_from_slice(data);
        Ok(m)
    })())
}

/// Gradient magnitude (Sobel 3×3 after an optional Gaussian blur), 32-bit float.
pub(crate) fn gradient_magnitude(img: &Mat, blur_sigma: f64) -> opencv::Result<Mat> {
    let mut src = Mat::default();
    if blur_sigma > 0.0 {
        imgproc::gaussian_blur_def(img, &mut src, core::Size::new(0, 0), blur_sigma)?;
    } else {
        src = img.try_clone()?;
    }
    let mut gx = Mat::default();
    let mut gy = Mat::default();
    imgproc::sobel_def(&src, &mut gx, core::CV_32F, 1, 0)?;
    imgproc::sobel_def(&src, &mut gy, core::CV_32F, 0, 1)?;
    let mut mag = Mat::default();
    core::magnitude(&gx, &gy, &mut mag)?;
    Ok(mag)
}

/// Share of 16×16 px blocks of a gradient-magnitude image whose mean is at least `threshold`.
pub(crate) fn texture_fraction(grad: &Mat, threshold: f64) -> opencv::Result<f64> {
    let (w, h) = (grad.cols() / 16, grad.rows() / 16);
    if w == 0 || h == 0 {
        return Ok(0.0);
    }
    let roi = Mat::roi(grad, core::Rect::new(0, 0, w * 16, h * 16))?;
    let mut small = Mat::default();
    imgproc::resize(&roi, &mut small, core::Size::new(w, h), 0.0, 0.0, imgproc::INTER_AREA)?;
    let mut n = 0usize;
    for y in 0..h {
        for x in 0..w {
            if *small.at_2d::<f32>(y, x)? as f64 >= threshold {
                n += 1;
            }
        }
    }
    Ok(n as f64 / (w * h) as f64)
}

/// `data` (width×height grey bytes) shrunk by an integer `factor` with area averaging.
pub(crate) fn downsample(
    data: &[u8],
    width: u32,
    height: u32,
    factor: u32,
) -> Option<opencv::Result<(Vec<u8>, u32, u32)>> {
    let m = gray_mat(data, width, height)?;
    Some((|| {
        let m = m?;
        let (w, h) = ((width / factor).max(1), (height / factor).max(1));
        let mut small = Mat::default();
        imgproc::resize(&m, &mut small, core::Size::new(w as i32, h as i32), 0.0, 0.0, imgproc::INTER_AREA)?;
        Ok((small.data_bytes()?.to_vec(), w, h))
    })())
}

/// Phase correlation (OpenCV `phaseCorrelate`, Hanning window) of two equally sized grey
/// images: (dx, dy, response), where `b` shows the scene of `a` moved by (dx, dy) px.
pub(crate) fn phase_shift(a: &Mat, b: &Mat) -> opencv::Result<(f64, f64, f64)> {
    let (mut fa, mut fb) = (Mat::default(), Mat::default());
    a.convert_to_def(&mut fa, core::CV_64F)?;
    b.convert_to_def(&mut fb, core::CV_64F)?;
    let mut win = Mat::default();
    imgproc::create_hanning_window(&mut win, a.size()?, core::CV_64F)?;
    let mut response = 0.0;
    let p = imgproc::phase_correlate(&fa, &fb, &win, Some(&mut response))?;
    Ok((p.x, p.y, response))
}

/// `src` warped into the frame of a homography `h` (x_src ~ h x_dst), bilinear, 0 outside.
pub(crate) fn warp_inverse(src: &Mat, h: &nalgebra::Matrix3<f64>) -> opencv::Result<Mat> {
    let mut m = Mat::new_rows_cols_with_default(3, 3, core::CV_64F, Scalar::all(0.0))?;
    for r in 0..3 {
        for c in 0..3 {
            *m.at_2d_mut::<f64>(r, c)? = h[(r as usize, c as usize)];
        }
    }
    let mut out = Mat::default();
    imgproc::warp_perspective(
        src,
        &mut out,
        &m,
        src.size()?,
        imgproc::INTER_LINEAR | imgproc::WARP_INVERSE_MAP,
        core::BORDER_CONSTANT,
        Scalar::all(0.0),
    )?;
    Ok(out)
}
