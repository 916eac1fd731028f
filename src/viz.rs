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

/// A rerun recording of a flight, written step by step (`run.rrd` of `pilotage fly`).
///
/// Timeline `flight_time` (s). Entities: `camera/frame` (JPEG, every `frame_every` s),
/// `world/{truth,fused,vo_only}` (2D, east/north metres, points per step and the whole path at
/// the end), `world/fused/ellipse` (2σ), `map/{truth,fused}` (GeoPoints and GeoLineStrings for
/// rerun's map view), `metrics/...` (error, σ, NIS as time series), `log/fixes` (text, when a
/// fix's answer reaches the filter, with its source and latency), `camera/frame/{matches,flow}`
/// (the odometry's inlier features and their motion from the previous frame), for retrieval
/// fixes `map/candidates` and `world/candidates` (the retrieved places, coloured by their
/// verification), and at every fix that found a peak `fix/frame` with `fix/reference` (the
/// reference map's crop around the match, in the frame's scale and orientation, the match and
/// the truth marked).
#[cfg(feature = "vision")]
pub struct FlightRecorder {
    rec: rerun::RecordingStream,
    path: String,
    frame_every: f64,
    next_frame_t: f64,
    next_fix_t: f64,
    /// The navigator's local frame (from the first step) and that step's north/east in it.
    origin: Option<(crate::geo::LocalFrame, (f64, f64))>,
}

/// A grey image as a JPEG (quality 80) for a recording: 10× smaller than raw pixels.
#[cfg(feature = "vision")]
fn jpeg(data: Vec<u8>, width: u32, height: u32) -> Result<rerun::EncodedImage, String> {
    let img = image::GrayImage::from_raw(width, height, data).ok_or("image buffer size")?;
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 80)
        .encode_image(&img)
        .map_err(|e| e.to_string())?;
    Ok(rerun::EncodedImage::from_file_contents(out).with_media_type(rerun::MediaType::JPEG))
}

#[cfg(feature = "vision")]
impl FlightRecorder {
    pub fn create(path: &Path, frame_every: f64) -> Result<Self, VizError> {
        let p = path.display().to_string();
        let rec = rerun::RecordingStreamBuilder::new("pilotage_fly")
            .save(path)
            .map_err(|e| VizError::Recording { path: p.clone(), reason: e.to_string() })?;
        Ok(Self {
            rec,
            path: p,
            frame_every,
            next_frame_t: f64::NEG_INFINITY,
            next_fix_t: f64::NEG_INFINITY,
            origin: None,
        })
    }

    fn jpeg(&self, data: Vec<u8>, width: u32, height: u32) -> Result<rerun::EncodedImage, VizError> {
        jpeg(data, width, height).map_err(|e| self.err(e))
    }

    fn err(&self, e: impl std::fmt::Display) -> VizError {
        VizError::Recording { path: self.path.clone(), reason: e.to_string() }
    }

    /// Logs one navigator step and its camera frame. With `reference` (the navigator's map) and
    /// the camera's focal length `fx` (px), a fix step also logs the reference crop.
    pub fn step(
        &mut self,
        frame: &crate::nav::CameraFrame,
        s: &crate::eval::fly::Step,
        reference: Option<(&dyn crate::map::MapSource, f64)>,
    ) -> Result<(), VizError> {
        let r = &self.rec;
        r.set_duration_secs("flight_time", s.t);
        if let (Some((map, fx)), Some(f)) = (reference, &s.fix)
            && let Some(p) = f.position
            && s.t + 1e-9 >= self.next_fix_t
        {
            self.next_fix_t = s.t + self.frame_every;
            let mpp = frame.telemetry.height_m / fx;
            let mut req = crate::map::RenderRequest::north_up(p, 400, 400, mpp).with_rotation(s.yaw);
            req.fill = Some(0);
            if let Ok(w) = map.render(&req) {
                r.log("fix/reference", &self.jpeg(w.data, w.width, w.height)?).map_err(|e| self.err(e))?;
                // The truth in the crop's pixels (north/east offset → right/down along the
                // crop's rotated axes).
                let lf = crate::geo::LocalFrame::new(crate::geo::Geodetic::new(p.lat, p.lon, 0.0));
                let d = lf.latlon_to_ned(s.truth);
                let (sn, cs) = s.yaw.sin_cos();
                let right = -d.n * sn + d.e * cs;
                let down = -(d.n * cs + d.e * sn);
                let c = 199.5f32;
                r.log(
                    "fix/reference/marks",
                    &rerun::Points2D::new([[c, c], [c + (right / mpp) as f32, c + (down / mpp) as f32]])
                        .with_radii([rerun::Radius::new_ui_points(5.0)])
                        .with_colors([rerun::Color::from_rgb(20, 80, 220), rerun::Color::from_rgb(0, 0, 0)])
                        .with_labels(["match", "truth"]),
                )
                .map_err(|e| self.err(e))?;
                r.log("fix/frame", &self.jpeg(frame.pixels.clone(), frame.width, frame.height)?)
                    .map_err(|e| self.err(e))?;
            }
        }
        if self.origin.is_none() {
            // The navigator's local frame starts at the first frame's position.
            let lf = crate::geo::LocalFrame::new(crate::geo::Geodetic::new(s.truth.lat, s.truth.lon, 0.0));
            self.origin = Some((lf, s.truth_ne));
        }
        if s.t + 1e-9 >= self.next_frame_t {
            self.next_frame_t = s.t + self.frame_every;
            r.log("camera/frame", &self.jpeg(frame.pixels.clone(), frame.width, frame.height)?)
                .map_err(|e| self.err(e))?;
            // The odometry's inliers against the previous frame: where each is now, and the
            // flow from where it was (cleared on frames without them).
            if s.vo_matches.is_empty() {
                r.log("camera/frame/matches", &rerun::Clear::flat()).map_err(|e| self.err(e))?;
                r.log("camera/frame/flow", &rerun::Clear::flat()).map_err(|e| self.err(e))?;
            } else {
                r.log(
                    "camera/frame/matches",
                    &rerun::Points2D::new(s.vo_matches.iter().map(|m| [m[2], m[3]]))
                        .with_radii([rerun::Radius::new_ui_points(2.0)])
                        .with_colors([rerun::Color::from_rgb(40, 200, 60)]),
                )
                .map_err(|e| self.err(e))?;
                r.log(
                    "camera/frame/flow",
                    &rerun::LineStrips2D::new(s.vo_matches.iter().map(|m| [[m[0], m[1]], [m[2], m[3]]]))
                        .with_colors([rerun::Color::from_rgb(230, 200, 40)]),
                )
                .map_err(|e| self.err(e))?;
            }
            let ell = crate::plot::ellipse_en(s, 2.0);
            r.log(
                "world/fused/ellipse",
                &rerun::LineStrips2D::new([ell
                    .iter()
                    .map(|&(e, n)| [e as f32, n as f32])
                    .collect::<Vec<_>>()])
                .with_colors([rerun::Color::from_rgb(20, 80, 220)]),
            )
            .map_err(|e| self.err(e))?;
            for (name, ll, rgb) in [("truth", s.truth, [0, 0, 0]), ("fused", s.estimate, [20, 80, 220])] {
                r.log(
                    format!("map/{name}/now"),
                    &rerun::GeoPoints::from_lat_lon([[ll.lat.to_degrees(), ll.lon.to_degrees()]])
                        .with_radii([rerun::Radius::new_ui_points(5.0)])
                        .with_colors([rerun::Color::from_rgb(rgb[0], rgb[1], rgb[2])]),
                )
                .map_err(|e| self.err(e))?;
            }
        }
        for (name, (n, e), rgb) in [
            ("truth", s.truth_ne, [0u8, 0, 0]),
            ("fused", s.estimate_ne, [20, 80, 220]),
            ("vo_only", s.vo_only_ne, [230, 120, 0]),
        ] {
            r.log(
                format!("world/{name}/now"),
                &rerun::Points2D::new([[e as f32, n as f32]])
                    .with_radii([rerun::Radius::new_ui_points(4.0)])
                    .with_colors([rerun::Color::from_rgb(rgb[0], rgb[1], rgb[2])]),
            )
            .map_err(|e| self.err(e))?;
        }
        let scalars = [
            ("metrics/error/fused", s.error),
            ("metrics/error/vo_only", s.vo_only_error),
            ("metrics/sigma/fused", s.position_std),
            ("metrics/heading_error_deg", s.heading_error.to_degrees()),
        ];
        for (path, v) in scalars {
            r.log(path, &rerun::Scalars::new([v])).map_err(|e| self.err(e))?;
        }
        if let Some(e) = s.fix_only_error {
            r.log("metrics/error/fixes_only", &rerun::Scalars::new([e])).map_err(|e| self.err(e))?;
        }
        if let Some(crate::filters::FuseOutcome::Accepted { nis, .. }) = s.odometry {
            r.log("metrics/nis/odometry", &rerun::Scalars::new([nis])).map_err(|e| self.err(e))?;
        }
        // Fixes are logged when their answer reaches the filter (fused at their own frame's
        // time), and at the request when nothing will be fused.
        let refused = s.fix.as_ref().filter(|f| f.skipped.is_some() && f.delivered_t.is_none());
        for f in s.delivered.iter().chain(refused) {
            if let Some(crate::filters::FuseOutcome::Accepted { nis, .. }) = f.outcome {
                r.log("metrics/nis/fix", &rerun::Scalars::new([nis])).map_err(|e| self.err(e))?;
            }
            let what = match (&f.outcome, &f.skipped) {
                (Some(o), _) => format!("{o:?}"),
                (None, Some(k)) => format!("{k:?}"),
                (None, None) => String::new(),
            };
            let level = if f.outcome.is_some_and(|o| o.changed_state()) { "INFO" } else { "WARN" };
            // What the source searched: a window, an index around the estimate, or nothing.
            let search = if f.search_px > 0 {
                format!("window {} px", f.search_px)
            } else if f.search_m.is_finite() {
                format!("{} candidates within {:.0} m, σ {:.1} m", f.candidates.len(), f.search_m, f.sigma_m)
            } else if f.search_m.is_infinite() {
                format!("{} candidates, whole map, σ {:.1} m", f.candidates.len(), f.sigma_m)
            } else {
                format!("σ {:.1} m", f.sigma_m)
            };
            r.log(
                "log/fixes",
                &rerun::TextLog::new(format!(
                    "{} fix of the frame at {:.1} s, fused after {:.0} ms: {what}; score {:.3}, peak ratio {:.2}, error {:.2} m, {search}",
                    f.source,
                    f.t,
                    1e3 * f.latency_s,
                    f.score,
                    f.peak_ratio,
                    f.error
                ))
                .with_level(level),
            )
            .map_err(|e| self.err(e))?;
        }
        if let Some(f) = &s.fix
            && !f.candidates.is_empty()
        {
            self.log_candidates(f)?;
        }
        if s.vo_failed {
            r.log("log/vo", &rerun::TextLog::new(format!("VO failed at {:.1} s", s.t)).with_level("WARN"))
                .map_err(|e| self.err(e))?;
        }
        Ok(())
    }

    /// A retrieval request's candidates: on the map view and in the 2D world view, labelled
    /// with their rank and verification score (grey: not verified).
    fn log_candidates(&self, f: &crate::nav::FixRecord) -> Result<(), VizError> {
        let r = &self.rec;
        let colour = |c: &crate::nav::FixCandidate| match c.score {
            Some(v) if v >= 0.22 => rerun::Color::from_rgb(0, 170, 80),
            Some(_) => rerun::Color::from_rgb(220, 60, 40),
            None => rerun::Color::from_rgb(150, 150, 150),
        };
        let labels: Vec<String> = f
            .candidates
            .iter()
            .enumerate()
            .map(|(i, c)| match c.score {
                Some(v) => format!("#{i} ncc {v:.2}"),
                None => format!("#{i}"),
            })
            .collect();
        let colours: Vec<_> = f.candidates.iter().map(colour).collect();
        r.log(
            "map/candidates",
            &rerun::GeoPoints::from_lat_lon(
                f.candidates.iter().map(|c| [c.position.lat.to_degrees(), c.position.lon.to_degrees()]),
            )
            .with_radii([rerun::Radius::new_ui_points(4.0)])
            .with_colors(colours.clone()),
        )
        .map_err(|e| self.err(e))?;
        if let Some((lf, o)) = &self.origin {
            let pts: Vec<[f32; 2]> = f
                .candidates
                .iter()
                .map(|c| {
                    let d = lf.latlon_to_ned(c.position);
                    [(d.e + o.1) as f32, (d.n + o.0) as f32]
                })
                .collect();
            r.log(
                "world/candidates",
                &rerun::Points2D::new(pts)
                    .with_radii([rerun::Radius::new_ui_points(4.0)])
                    .with_colors(colours)
                    .with_labels(labels),
            )
            .map_err(|e| self.err(e))?;
        }
        Ok(())
    }

    /// Logs the whole paths (static) and closes the file.
    pub fn finish(self, log: &crate::eval::fly::FlightLog) -> Result<(), VizError> {
        let r = &self.rec;
        let s = &log.steps;
        for (name, f, rgb) in [
            (
                "truth",
                (|s: &crate::eval::fly::Step| s.truth_ne) as fn(&crate::eval::fly::Step) -> (f64, f64),
                [0u8, 0, 0],
            ),
            ("fused", |s| s.estimate_ne, [20, 80, 220]),
            ("vo_only", |s| s.vo_only_ne, [230, 120, 0]),
        ] {
            let strip: Vec<[f32; 2]> = s.iter().map(f).map(|(n, e)| [e as f32, n as f32]).collect();
            r.log_static(
                format!("world/{name}/path"),
                &rerun::LineStrips2D::new([strip])
                    .with_colors([rerun::Color::from_rgb(rgb[0], rgb[1], rgb[2])]),
            )
            .map_err(|e| self.err(e))?;
        }
        for (name, f, rgb) in [
            (
                "truth",
                (|s: &crate::eval::fly::Step| s.truth) as fn(&crate::eval::fly::Step) -> crate::geo::LatLon,
                [0u8, 0, 0],
            ),
            ("fused", |s| s.estimate, [20, 80, 220]),
        ] {
            let line: Vec<[f64; 2]> =
                s.iter().map(f).map(|p| [p.lat.to_degrees(), p.lon.to_degrees()]).collect();
            r.log_static(
                format!("map/{name}/path"),
                &rerun::GeoLineStrings::from_lat_lon([line])
                    .with_radii([rerun::Radius::new_ui_points(2.0)])
                    .with_colors([rerun::Color::from_rgb(rgb[0], rgb[1], rgb[2])]),
            )
            .map_err(|e| self.err(e))?;
        }
        r.flush_blocking().map_err(|e| self.err(e))?;
        Ok(())
    }
}

/// Where a live run's recording goes (`pilotage run --rerun`).
#[derive(Debug, Clone, PartialEq)]
pub enum Sink {
    /// An .rrd file.
    Save(std::path::PathBuf),
    /// A viewer started for it.
    Spawn,
    /// A running viewer's gRPC proxy, `rerun+http://HOST:PORT/proxy`.
    Connect(String),
}

/// The live process's recording: what the navigator made of each frame, with no truth (the
/// camera frame with the odometry's inliers and flow, the estimate and its 2σ ellipse in the
/// local frame and on the map, its σ and heading σ over time, every fix's outcome).
#[cfg(feature = "vision")]
pub struct LiveRecorder {
    rec: rerun::RecordingStream,
    name: String,
    frame_every: f64,
    next_frame_t: f64,
}

#[cfg(feature = "vision")]
impl LiveRecorder {
    /// Opens `sink`; camera frames are logged at most every `frame_every` s of sensor time.
    pub fn create(sink: &Sink, frame_every: f64) -> Result<Self, VizError> {
        let b = rerun::RecordingStreamBuilder::new("pilotage_run");
        let (rec, name) = match sink {
            Sink::Save(p) => (b.save(p), p.display().to_string()),
            Sink::Spawn => (b.spawn(), "a spawned viewer".into()),
            Sink::Connect(url) => (b.connect_grpc_opts(url.clone()), url.clone()),
        };
        let rec = rec.map_err(|e| VizError::Recording { path: name.clone(), reason: e.to_string() })?;
        Ok(Self { rec, name, frame_every, next_frame_t: f64::NEG_INFINITY })
    }

    fn err(&self, e: impl std::fmt::Display) -> VizError {
        VizError::Recording { path: self.name.clone(), reason: e.to_string() }
    }

    /// Logs one estimate and its frame.
    pub fn estimate(
        &mut self,
        frame: &crate::nav::CameraFrame,
        e: &crate::nav::Estimate,
    ) -> Result<(), VizError> {
        let r = &self.rec;
        r.set_duration_secs("sensor_time", e.t);
        if e.t + 1e-9 >= self.next_frame_t {
            self.next_frame_t = e.t + self.frame_every;
            let enc = jpeg(frame.pixels.clone(), frame.width, frame.height).map_err(|x| self.err(x))?;
            r.log("camera/frame", &enc).map_err(|x| self.err(x))?;
            if e.vo_matches.is_empty() {
                r.log("camera/frame/flow", &rerun::Clear::flat()).map_err(|x| self.err(x))?;
            } else {
                r.log(
                    "camera/frame/flow",
                    &rerun::LineStrips2D::new(e.vo_matches.iter().map(|m| [[m[0], m[1]], [m[2], m[3]]]))
                        .with_colors([rerun::Color::from_rgb(230, 200, 40)]),
                )
                .map_err(|x| self.err(x))?;
            }
        }
        let ell = crate::plot::ellipse_en(e, 2.0);
        r.log(
            "world/estimate/ellipse",
            &rerun::LineStrips2D::new([ell.iter().map(|&(x, y)| [x as f32, y as f32]).collect::<Vec<_>>()])
                .with_colors([rerun::Color::from_rgb(20, 80, 220)]),
        )
        .map_err(|x| self.err(x))?;
        r.log(
            "world/estimate/now",
            &rerun::Points2D::new([[e.estimate_ne.1 as f32, e.estimate_ne.0 as f32]])
                .with_colors([rerun::Color::from_rgb(20, 80, 220)]),
        )
        .map_err(|x| self.err(x))?;
        r.log(
            "map/estimate/now",
            &rerun::GeoPoints::from_lat_lon([[e.estimate.lat.to_degrees(), e.estimate.lon.to_degrees()]])
                .with_radii([rerun::Radius::new_ui_points(5.0)])
                .with_colors([rerun::Color::from_rgb(20, 80, 220)]),
        )
        .map_err(|x| self.err(x))?;
        for (path, v) in
            [("metrics/sigma_m", e.position_std), ("metrics/heading_std_deg", e.yaw_std.to_degrees())]
        {
            r.log(path, &rerun::Scalars::new([v])).map_err(|x| self.err(x))?;
        }
        for f in &e.delivered {
            r.log(
                "log/fixes",
                &rerun::TextLog::new(format!(
                    "{} fix of the frame at {:.2} s: {:?}, σ {:.1} m, after {:.0} ms",
                    f.source,
                    f.t,
                    f.outcome,
                    f.sigma_m,
                    1e3 * f.latency_s
                )),
            )
            .map_err(|x| self.err(x))?;
        }
        if e.vo_failed {
            r.log("log/vo", &rerun::TextLog::new(format!("VO failed at {:.2} s", e.t)).with_level("WARN"))
                .map_err(|x| self.err(x))?;
        }
        Ok(())
    }

    /// Flushes the recording.
    pub fn finish(self) -> Result<(), VizError> {
        self.rec.flush_blocking().map_err(|x| self.err(x))
    }
}
