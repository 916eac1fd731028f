//! Rerun recordings (feature `rerun`). Every run that produces pictures also writes a `.rrd`
//! file that the `rerun` viewer opens (`rerun out/locate/locate.rrd`).

use crate::map::Window;
use std::path::Path;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum VizError {
    #[error("rerun recording {path}: {reason}")]
    Recording { path: String, reason: String },
}

/// A point drawn on an image, in that image's pixel coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Marker<'a> {
    pub label: &'a str,
    pub u: f32,
    pub v: f32,
    pub rgb: [u8; 3],
}

/// Writes a recording of a map-matching result: the camera frame, the reference window, and
/// markers on the reference window (truth, prior, estimate).
pub fn record_match(
    path: &Path,
    frame: &Window,
    reference: &Window,
    markers: &[Marker<'_>],
    summary: &str,
) -> Result<(), VizError> {
    let err = |e: &dyn std::fmt::Display| VizError::Recording {
        path: path.display().to_string(),
        reason: e.to_string(),
    };
    let rec = rerun::RecordingStreamBuilder::new("pilotage").save(path).map_err(|e| err(&e))?;
    rec.log("camera/frame", &rerun::Image::from_l8(frame.data.clone(), [frame.width, frame.height]))
        .map_err(|e| err(&e))?;
    rec.log(
        "map/reference",
        &rerun::Image::from_l8(reference.data.clone(), [reference.width, reference.height]),
    )
    .map_err(|e| err(&e))?;
    for m in markers {
        rec.log(
            format!("map/reference/{}", m.label),
            &rerun::Points2D::new([(m.u, m.v)])
                .with_radii([4.0])
                .with_colors([rerun::Color::from_rgb(m.rgb[0], m.rgb[1], m.rgb[2])])
                .with_labels([m.label]),
        )
        .map_err(|e| err(&e))?;
    }
    rec.log("log", &rerun::TextLog::new(summary)).map_err(|e| err(&e))?;
    rec.flush_blocking().map_err(|e| err(&e))?;
    Ok(())
}
