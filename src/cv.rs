//! Small OpenCV helpers shared by `vo` and `fix` (feature `vision`).

use opencv::core::{self, Mat, Scalar};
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
