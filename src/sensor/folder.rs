//! An image folder: `frames.csv` with `t,file`, one row per frame: the exposure time, s, on the
//! telemetry's clock, and the image's path relative to the folder (PNG, JPEG, TIFF…; colour is
//! read as grey). Times strictly increase. The telemetry ([`super::telemetry`]) and the
//! calibration ([`crate::camera::Calibration`]) lie beside it ([`super::Recording`]).

use super::SourceError;
use super::recording::{FrameError, Grey, Images};
use super::table::{check_increasing, number, read_table};
use std::path::{Path, PathBuf};

/// One row of `frames.csv`.
#[derive(Debug, Clone)]
struct FrameEntry {
    file: PathBuf,
    line: usize,
}

/// The frames of an image folder.
pub struct Folder {
    frames_csv: PathBuf,
    stamps: Vec<f64>,
    frames: Vec<FrameEntry>,
}

impl Folder {
    /// Reads `dir/frames.csv`; the images are read as they are asked for.
    pub fn open(dir: &Path) -> Result<Self, SourceError> {
        let frames_csv = dir.join("frames.csv");
        let (names, rows) = read_table(&frames_csv)?;
        if names != ["t", "file"] {
            return Err(SourceError::Line {
                path: frames_csv,
                line: 1,
                why: format!("the header is {:?}, expected t,file", names.join(",")),
            });
        }
        let (mut stamps, mut frames) = (Vec::with_capacity(rows.len()), Vec::with_capacity(rows.len()));
        for (line, cells) in rows {
            let t = number(&frames_csv, line, "t", &cells[0])?.ok_or_else(|| SourceError::Field {
                path: frames_csv.clone(),
                line,
                field: "t".into(),
                value: String::new(),
                why: "every frame needs its exposure time".into(),
            })?;
            check_increasing(&frames_csv, line, stamps.last().copied(), t)?;
            if cells[1].is_empty() {
                return Err(SourceError::Field {
                    path: frames_csv,
                    line,
                    field: "file".into(),
                    value: String::new(),
                    why: "no image named".into(),
                });
            }
            stamps.push(t);
            frames.push(FrameEntry { file: dir.join(&cells[1]), line });
        }
        if frames.is_empty() {
            return Err(SourceError::File { path: frames_csv, why: "no frames".into() });
        }
        Ok(Folder { frames_csv, stamps, frames })
    }
}

impl Images for Folder {
    fn stamps(&self) -> &[f64] {
        &self.stamps
    }

    fn read(&mut self, i: usize) -> Result<Grey, FrameError> {
        let img = image::open(&self.frames[i].file).map_err(|x| self.error(i, x.to_string()))?;
        Ok((img.width(), img.height(), img.into_luma8().into_raw()))
    }

    fn error(&self, i: usize, why: String) -> FrameError {
        let e = &self.frames[i];
        FrameError::File { frames_csv: self.frames_csv.clone(), line: e.line, path: e.file.clone(), why }
    }
}
