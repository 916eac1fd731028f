//! A video file, read through OpenCV's videoio with its FFmpeg backend (FFmpeg's containers and
//! codecs, as the OpenCV build links them), with each frame's exposure time from a sidecar CSV file (a `t`
//! column, one row per frame of the video, in order; times strictly increase) or from a frame
//! rate and a start time. Colour frames are read as grey. The telemetry and the calibration lie
//! beside it ([`super::Recording`]).

use super::SourceError;
use super::recording::{FrameError, Grey, Images, Stamps};
use super::table::{check_increasing, number, read_table};
use opencv::core::Mat;
use opencv::prelude::*;
use opencv::{imgproc, videoio};
use std::path::{Path, PathBuf};

/// A video's frames, decoded in order.
pub struct Video {
    path: PathBuf,
    capture: videoio::VideoCapture,
    stamps: Vec<f64>,
    /// Frames decoded so far.
    pos: usize,
    /// Set when the video ended before its stamps did: the frames it holds.
    held: Option<usize>,
    mat: Mat,
}

/// The sidecar's stamps: its `t` column.
fn read_stamps(path: &Path) -> Result<Vec<f64>, SourceError> {
    let (names, rows) = read_table(path)?;
    let Some(k) = names.iter().position(|n| n == "t") else {
        return Err(SourceError::Line {
            path: path.to_path_buf(),
            line: 1,
            why: format!("no `t` column in the header {:?}", names.join(",")),
        });
    };
    let mut stamps: Vec<f64> = Vec::with_capacity(rows.len());
    for (line, cells) in rows {
        let t = number(path, line, "t", &cells[k])?.ok_or_else(|| SourceError::Field {
            path: path.to_path_buf(),
            line,
            field: "t".into(),
            value: String::new(),
            why: "every frame needs its exposure time".into(),
        })?;
        check_increasing(path, line, stamps.last().copied(), t)?;
        stamps.push(t);
    }
    if stamps.is_empty() {
        return Err(SourceError::File { path: path.to_path_buf(), why: "no stamps".into() });
    }
    Ok(stamps)
}

impl Video {
    /// Opens the video at `path`, its stamps from `stamps` or else from the sidecar of its name
    /// with the extension `.csv`.
    pub fn open(path: &Path, stamps: Option<&Stamps>) -> Result<Self, SourceError> {
        let fail = |why: String| SourceError::File { path: path.to_path_buf(), why };
        if !path.is_file() {
            return Err(fail("no such file or folder".into()));
        }
        let name = path.to_str().ok_or_else(|| fail("the path is not UTF-8".into()))?;
        let capture = videoio::VideoCapture::from_file(name, videoio::CAP_FFMPEG)
            .map_err(|e| fail(format!("cannot be opened as a video: {e}")))?;
        if !capture.is_opened().unwrap_or(false) {
            return Err(fail(
                "cannot be opened as a video (OpenCV's FFmpeg backend cannot decode it)".into(),
            ));
        }
        let stamps = match stamps {
            Some(Stamps::File(p)) => read_stamps(p)?,
            Some(&Stamps::Rate { fps, t0 }) => {
                if !(fps.is_finite() && fps > 0.0 && t0.is_finite()) {
                    return Err(fail(format!("frame rate {fps} Hz from t0 {t0} s: give a finite rate > 0")));
                }
                let n = capture.get(videoio::CAP_PROP_FRAME_COUNT).unwrap_or(0.0);
                if !(n.is_finite() && n >= 1.0) {
                    return Err(fail(format!(
                        "the container gives no frame count ({n}): give the frames' stamps in a file"
                    )));
                }
                (0..n as usize).map(|i| t0 + i as f64 / fps).collect()
            }
            None => {
                let sidecar = path.with_extension("csv");
                if !sidecar.is_file() {
                    return Err(fail(format!(
                        "no stamps: no {} beside it (a `t` column, one row per frame), and no frame rate given",
                        sidecar.display()
                    )));
                }
                read_stamps(&sidecar)?
            }
        };
        Ok(Video { path: path.to_path_buf(), capture, stamps, pos: 0, held: None, mat: Mat::default() })
    }
}

impl Images for Video {
    fn stamps(&self) -> &[f64] {
        &self.stamps
    }

    fn read(&mut self, i: usize) -> Result<Grey, FrameError> {
        debug_assert_eq!(i, self.pos, "a video is read in order");
        let got = self.capture.read(&mut self.mat).map_err(|e| self.error(i, e.to_string()))?;
        if !got || self.mat.empty() {
            self.held = Some(self.pos);
            return Err(self.error(
                i,
                format!("the video ends after {} frames; its stamps list {}", self.pos, self.stamps.len()),
            ));
        }
        self.pos += 1;
        let grey = match self.mat.channels() {
            1 => self.mat.try_clone(),
            c => {
                let code = if c == 4 { imgproc::COLOR_BGRA2GRAY } else { imgproc::COLOR_BGR2GRAY };
                let mut g = Mat::default();
                imgproc::cvt_color_def(&self.mat, &mut g, code).map(|_| g)
            }
        }
        .map_err(|e| self.error(i, e.to_string()))?;
        if grey.depth() != opencv::core::CV_8U {
            return Err(self.error(i, format!("pixel depth {} is not 8 bits", grey.depth())));
        }
        let (w, h) = (grey.cols() as u32, grey.rows() as u32);
        let pixels = grey.data_bytes().map_err(|e| self.error(i, e.to_string()))?.to_vec();
        Ok((w, h, pixels))
    }

    fn error(&self, i: usize, why: String) -> FrameError {
        FrameError::Video { video: self.path.clone(), index: i, t: self.stamps[i], why }
    }

    fn frames_held(&self) -> Option<usize> {
        self.held
    }
}

/// Writes grey frames as a video: FFV1, lossless, in a Matroska or AVI file (`.mkv`, `.avi`);
/// MPEG-4 part 2, lossy, in anything else (`.mp4`). What `pilotage sim --video` records.
pub struct Writer {
    path: PathBuf,
    writer: videoio::VideoWriter,
    size: (u32, u32),
}

impl Writer {
    pub fn create(path: &Path, fps: f64, width: u32, height: u32) -> Result<Self, SourceError> {
        let fail = |why: String| SourceError::File { path: path.to_path_buf(), why };
        let name = path.to_str().ok_or_else(|| fail("the path is not UTF-8".into()))?;
        let lossless =
            path.extension().is_some_and(|e| e.eq_ignore_ascii_case("mkv") || e.eq_ignore_ascii_case("avi"));
        let code = if lossless { ['F', 'F', 'V', '1'] } else { ['m', 'p', '4', 'v'] };
        let fourcc = videoio::VideoWriter::fourcc(code[0], code[1], code[2], code[3])
            .map_err(|e| fail(e.to_string()))?;
        let size = opencv::core::Size::new(width as i32, height as i32);
        let writer =
            videoio::VideoWriter::new_with_backend(name, videoio::CAP_FFMPEG, fourcc, fps, size, false)
                .map_err(|e| fail(format!("cannot write a video: {e}")))?;
        if !writer.is_opened().unwrap_or(false) {
            return Err(fail("cannot write a video here (OpenCV's FFmpeg backend refused it)".into()));
        }
        Ok(Writer { path: path.to_path_buf(), writer, size: (width, height) })
    }

    /// Appends one frame of `width × height` grey levels.
    pub fn write(&mut self, pixels: &[u8]) -> Result<(), SourceError> {
        let fail = |why: String| SourceError::File { path: self.path.clone(), why };
        let m = crate::cv::gray_mat(pixels, self.size.0, self.size.1)
            .ok_or_else(|| {
                fail(format!("{} bytes for a {}×{} frame", pixels.len(), self.size.0, self.size.1))
            })?
            .map_err(|e| fail(e.to_string()))?;
        self.writer.write(&m).map_err(|e| fail(e.to_string()))
    }

    /// Writes the file's end.
    pub fn finish(mut self) -> Result<(), SourceError> {
        self.writer.release().map_err(|e| SourceError::File { path: self.path.clone(), why: e.to_string() })
    }
}
