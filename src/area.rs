//! An area folder: what a flight needs over one map, in one place (`pilotage area prepare`).
//!
//! ```text
//! AREA/
//!   area.toml   the card (AreaCard): format, the map's bounds and resolution per level, its
//!               tile check, the altitude band each fix source supports, what was built
//!   map.tif     the map (or map.mbtiles, or map/ for an XYZ folder), copied in
//!   index/      the retrieval index, where the map's resolution suits the descriptor model
//! ```
//!
//! The altitude bands follow from the map's ground resolution and the camera alone
//! ([`ncc_band`], [`view_band`]); the card keeps the camera it was written for, and a flight
//! with another camera recomputes them ([`AreaCard::band`]).

use crate::camera::Intrinsics;
use crate::map::{GeoBounds, MapCheck, MapLevel, MapSource};
use std::path::{Path, PathBuf};

/// The card's file name in an area folder.
pub const CARD_FILE: &str = "area.toml";
/// The card's format; a card of another format is refused ([`AreaCard::load`]).
pub const CARD_FORMAT: u32 = 1;
/// Below this many map pixels across the camera's footprint the matcher has nothing to match
/// (issue 45's bound: "camera footprint under about 20 map pixels").
pub const MIN_FOOTPRINT_MAP_PX: f64 = 20.0;
/// A map coarser than this many camera pixels is upsampled into the frame's views until they
/// hold only the map's blur (issue 45's bound: "the map coarser than 4× the camera's GSD").
pub const MAX_MAP_TO_CAMERA_GSD: f64 = 4.0;

/// Why an area folder cannot be read or used. Each names the file, field and value.
#[derive(Debug, thiserror::Error)]
pub enum AreaError {
    #[error("{path}: {reason}")]
    Card { path: PathBuf, reason: String },
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error(
        "{path}: format = {found}, this pilotage reads format {CARD_FORMAT}: prepare the area \
         again (pilotage area prepare)"
    )]
    Format { path: PathBuf, found: u32 },
    #[error("{path}: {source_name}: {reason}")]
    Unsupported { path: PathBuf, source_name: &'static str, reason: String },
    #[error(
        "{path}: retrieval.model_fingerprint = {card}, but the descriptor model {model} has \
         {found}: the index was built with another model; prepare the area again with this \
         model, or pass the one it was built with"
    )]
    ModelMismatch { path: PathBuf, card: String, model: PathBuf, found: String },
    #[error("altitude {altitude_m} m is outside what {path} supports for {source_name} fixes: {reason}")]
    Altitude { path: PathBuf, source_name: &'static str, altitude_m: f64, reason: String },
}

/// A range of heights above the ground, each end with the reason it is there.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AltitudeBand {
    pub min_m: f64,
    pub max_m: f64,
    pub min_reason: String,
    pub max_reason: String,
}

impl AltitudeBand {
    /// `Err(reason)` when `h` is outside the band.
    pub fn check(&self, h: f64) -> Result<(), String> {
        if !h.is_finite() {
            return Err(format!("{h} is not a height"));
        }
        if self.min_m > self.max_m {
            return Err(format!("no altitude suits this map: {}; {}", self.min_reason, self.max_reason));
        }
        if h < self.min_m {
            return Err(format!("below {:.0} m: {}", self.min_m, self.min_reason));
        }
        if h > self.max_m {
            return Err(format!("above {:.0} m: {}", self.max_m, self.max_reason));
        }
        Ok(())
    }
}

/// The camera a card's bands were written for.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CameraCard {
    pub width: u32,
    pub height: u32,
    pub hfov_deg: f64,
}

/// The map of an area.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MapCard {
    /// The map's file or folder, relative to the area folder.
    pub file: String,
    /// Where it was copied from.
    pub source: String,
    /// South, west, north, east, degrees.
    pub bounds_deg: [f64; 4],
    /// East-west and north-south extent at the centre, m.
    pub width_m: f64,
    pub height_m: f64,
    /// The finest level's ground resolution, m/px.
    pub native_mpp: f64,
    pub levels: Vec<MapLevel>,
    pub check: MapCheck,
}

/// One fix source on this area: supported (with its altitude band) or not (with why).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SourceCard {
    pub supported: bool,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub band: Option<AltitudeBand>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub reason: Option<String>,
    /// What was built for it, relative to the area folder (the retrieval index).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub built: Option<String>,
    /// The model file it was built or judged with, and that file's fingerprint (hex).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub model: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub model_fingerprint: Option<String>,
}

impl SourceCard {
    fn of(band: Result<AltitudeBand, String>) -> Self {
        match band {
            Ok(b) => Self {
                supported: true,
                band: Some(b),
                reason: None,
                built: None,
                model: None,
                model_fingerprint: None,
            },
            Err(r) => Self {
                supported: false,
                band: None,
                reason: Some(r),
                built: None,
                model: None,
                model_fingerprint: None,
            },
        }
    }
}

/// `area.toml`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AreaCard {
    pub format: u32,
    pub pilotage_version: String,
    pub command: String,
    pub camera: CameraCard,
    pub map: MapCard,
    pub ncc: SourceCard,
    pub retrieval: SourceCard,
    pub regression: SourceCard,
}

/// The fix sources an area card speaks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    Ncc,
    Retrieval,
    Regression,
}

impl Source {
    pub fn name(self) -> &'static str {
        match self {
            Source::Ncc => "ncc",
            Source::Retrieval => "retrieval",
            Source::Regression => "regression",
        }
    }
}

/// The camera's ground resolution at the frame centre, nadir, at height `h`, m/px.
pub fn camera_gsd(cam: &Intrinsics, h: f64) -> f64 {
    h / cam.fx
}

/// Where the map matcher works: the camera's footprint must hold [`MIN_FOOTPRINT_MAP_PX`] map
/// pixels and the map be at most [`MAX_MAP_TO_CAMERA_GSD`] times coarser than the camera (the
/// lower end), and the matcher's search window (`search_px` camera pixels wide, centred on the
/// frame) must fit inside the map's shorter side (the upper end).
pub fn ncc_band(map_mpp: f64, short_side_m: f64, cam: &Intrinsics, search_px: f64) -> AltitudeBand {
    // Footprint width at h: W·h/fx. Camera GSD: h/fx.
    let h_footprint = MIN_FOOTPRINT_MAP_PX * map_mpp * cam.fx / cam.width as f64;
    let h_gsd = map_mpp / MAX_MAP_TO_CAMERA_GSD * cam.fx;
    let (min_m, min_reason) = if h_gsd >= h_footprint {
        (
            h_gsd,
            format!(
                "lower, the map's {map_mpp:.3} m/px would be more than {MAX_MAP_TO_CAMERA_GSD}× the \
                 camera's (height / {:.0} px): frames would be matched against the map's blur",
                cam.fx
            ),
        )
    } else {
        (
            h_footprint,
            format!(
                "lower, the camera's footprint holds fewer than {MIN_FOOTPRINT_MAP_PX} of the map's {map_mpp:.3} m pixels"
            ),
        )
    };
    let max_m = short_side_m * cam.fx / search_px;
    let max_reason = format!(
        "higher, the matcher's {search_px:.0} px search window ({:.2}× the altitude) is wider than \
         the map's shorter side, {short_side_m:.0} m",
        search_px / cam.fx
    );
    AltitudeBand { min_m, max_m, min_reason, max_reason }
}

/// Where a network that reads a north-up disc of `view_m` metres at `view_px` pixels works: the
/// map must be at least as fine as the views (`Err` otherwise: no altitude helps), the disc
/// must fit inside the frame's shorter side (the lower end), and the camera's ground resolution
/// must be no coarser than the views' (the upper end).
pub fn view_band(view_m: f64, view_px: f64, map_mpp: f64, cam: &Intrinsics) -> Result<AltitudeBand, String> {
    let view_mpp = view_m / view_px;
    if map_mpp > view_mpp {
        return Err(format!(
            "the map's {map_mpp:.3} m/px is coarser than the model's views ({view_m} m over {view_px} px, \
             {view_mpp:.3} m/px): they would be drawn from an upsampled map it never saw"
        ));
    }
    let short_px = cam.width.min(cam.height) as f64;
    let f = if cam.height <= cam.width { cam.fy } else { cam.fx };
    let min_m = view_m * f / short_px;
    let max_m = view_mpp * cam.fx;
    Ok(AltitudeBand {
        min_m,
        max_m,
        min_reason: format!("lower, the model's {view_m} m view disc does not fit inside the frame"),
        max_reason: format!(
            "higher, the camera's ground resolution is coarser than the model's views ({view_mpp:.3} m/px)"
        ),
    })
}

impl AreaCard {
    /// Describes `map` (already copied to `file` in the area folder, read from `source`) for
    /// `cam`; the retrieval and regression entries are judged by their models' view discs
    /// (metres, pixels), or carry why the model cannot serve this map. Builds nothing: the caller fills `retrieval.built` and the
    /// models' fingerprints.
    #[allow(clippy::too_many_arguments)]
    pub fn describe(
        map: &dyn MapSource,
        file: &str,
        source: &Path,
        check: MapCheck,
        cam: &Intrinsics,
        search_px: f64,
        retrieval_view: Result<(f64, f64), String>,
        regression_view: Result<(f64, f64), String>,
        command: String,
    ) -> Self {
        let b = map.bounds();
        let (width_m, height_m) = extent_m(&b);
        let native_mpp = map.native_resolution();
        let judge = |v: Result<(f64, f64), String>| {
            SourceCard::of(v.and_then(|(m, px)| view_band(m, px, native_mpp, cam)))
        };
        AreaCard {
            format: CARD_FORMAT,
            pilotage_version: env!("CARGO_PKG_VERSION").into(),
            command,
            camera: CameraCard { width: cam.width, height: cam.height, hfov_deg: cam.hfov().to_degrees() },
            map: MapCard {
                file: file.into(),
                source: source.display().to_string(),
                bounds_deg: [
                    b.south.to_degrees(),
                    b.west.to_degrees(),
                    b.north.to_degrees(),
                    b.east.to_degrees(),
                ],
                width_m,
                height_m,
                native_mpp,
                levels: map.resolution_levels(),
                check,
            },
            ncc: SourceCard::of(Ok(ncc_band(native_mpp, width_m.min(height_m), cam, search_px))),
            retrieval: judge(retrieval_view),
            regression: judge(regression_view),
        }
    }

    /// Reads `AREA/area.toml`, refusing another format and a card whose fields do not parse.
    pub fn load(area: &Path) -> Result<Self, AreaError> {
        let path = area.join(CARD_FILE);
        let text =
            std::fs::read_to_string(&path).map_err(|e| AreaError::Io { path: path.clone(), source: e })?;
        let value: toml::Table = toml::from_str(&text)
            .map_err(|e| AreaError::Card { path: path.clone(), reason: e.to_string() })?;
        match value.get("format").and_then(|v| v.as_integer()) {
            Some(f) if f == CARD_FORMAT as i64 => {}
            Some(f) => return Err(AreaError::Format { path, found: f.clamp(0, u32::MAX as i64) as u32 }),
            None => return Err(AreaError::Card { path, reason: "no integer field format".into() }),
        }
        let card: AreaCard = toml::from_str(&text)
            .map_err(|e| AreaError::Card { path: path.clone(), reason: e.to_string() })?;
        Ok(card)
    }

    /// Writes `AREA/area.toml` (beside, then renamed over any old one).
    pub fn save(&self, area: &Path) -> Result<(), AreaError> {
        let path = area.join(CARD_FILE);
        let text = toml::to_string_pretty(self)
            .map_err(|e| AreaError::Card { path: path.clone(), reason: e.to_string() })?;
        let tmp = area.join(format!(".{CARD_FILE}.tmp"));
        std::fs::write(&tmp, text).map_err(|e| AreaError::Io { path: tmp.clone(), source: e })?;
        std::fs::rename(&tmp, &path).map_err(|e| AreaError::Io { path, source: e })
    }

    /// The map's bounds.
    pub fn bounds(&self) -> GeoBounds {
        let [s, w, n, e] = self.map.bounds_deg.map(f64::to_radians);
        GeoBounds { south: s, west: w, north: n, east: e }
    }

    /// The map's path.
    pub fn map_path(&self, area: &Path) -> PathBuf {
        area.join(&self.map.file)
    }

    fn source_card(&self, s: Source) -> &SourceCard {
        match s {
            Source::Ncc => &self.ncc,
            Source::Retrieval => &self.retrieval,
            Source::Regression => &self.regression,
        }
    }

    /// The altitude band of source `s` for camera `cam` (recomputed when `cam` is not the
    /// card's), or why the source cannot work on this area. `search_px` is the matcher's
    /// window, `view` the source's model disc (metres, pixels).
    pub fn band(
        &self,
        area: &Path,
        s: Source,
        cam: &Intrinsics,
        search_px: f64,
        view: Option<(f64, f64)>,
    ) -> Result<AltitudeBand, AreaError> {
        let unsupported = |reason: String| AreaError::Unsupported {
            path: area.join(CARD_FILE),
            source_name: s.name(),
            reason,
        };
        let c = self.source_card(s);
        if !c.supported {
            return Err(unsupported(c.reason.clone().unwrap_or_else(|| "not supported".into())));
        }
        let mpp = self.map.native_mpp;
        match s {
            Source::Ncc => Ok(ncc_band(mpp, self.map.width_m.min(self.map.height_m), cam, search_px)),
            _ => {
                let (view_m, view_px) = view.ok_or_else(|| unsupported("no model".into()))?;
                view_band(view_m, view_px, mpp, cam).map_err(unsupported)
            }
        }
    }

    /// `Ok` when every height in `altitudes` is inside the band of `s`; otherwise the first
    /// one outside, with the band's reason.
    pub fn check_altitudes(
        &self,
        area: &Path,
        s: Source,
        cam: &Intrinsics,
        search_px: f64,
        view: Option<(f64, f64)>,
        altitudes: impl IntoIterator<Item = f64>,
    ) -> Result<AltitudeBand, AreaError> {
        let band = self.band(area, s, cam, search_px, view)?;
        for h in altitudes {
            band.check(h).map_err(|reason| AreaError::Altitude {
                path: area.join(CARD_FILE),
                source_name: s.name(),
                altitude_m: h,
                reason,
            })?;
        }
        Ok(band)
    }

    /// Checks that the descriptor model at `model` (fingerprint `found`) is the one the area's
    /// index was built with.
    pub fn check_retrieval_model(&self, area: &Path, model: &Path, found: u64) -> Result<(), AreaError> {
        let found = format!("{found:016x}");
        match &self.retrieval.model_fingerprint {
            Some(card) if *card == found => Ok(()),
            Some(card) => Err(AreaError::ModelMismatch {
                path: area.join(CARD_FILE),
                card: card.clone(),
                model: model.to_path_buf(),
                found,
            }),
            None => Err(AreaError::Unsupported {
                path: area.join(CARD_FILE),
                source_name: "retrieval",
                reason: self.retrieval.reason.clone().unwrap_or_else(|| "no index was built".into()),
            }),
        }
    }
}

/// East-west and north-south extent of a box at its centre, m.
pub fn extent_m(b: &GeoBounds) -> (f64, f64) {
    use crate::geo::{LatLon, sphere::haversine_distance};
    let c = b.centre();
    let w = haversine_distance(LatLon::new(c.lat, b.west), LatLon::new(c.lat, b.east));
    let h = haversine_distance(LatLon::new(b.south, c.lon), LatLon::new(b.north, c.lon));
    (w, h)
}

/// Copies a map (a file, or an XYZ folder with everything under it) to `dst`.
pub fn copy_map(src: &Path, dst: &Path) -> Result<(), AreaError> {
    let io = |p: &Path| {
        let p = p.to_path_buf();
        move |e| AreaError::Io { path: p, source: e }
    };
    if src.is_dir() {
        std::fs::create_dir_all(dst).map_err(io(dst))?;
        for e in std::fs::read_dir(src).map_err(io(src))? {
            let e = e.map_err(io(src))?;
            let from = e.path();
            let to = dst.join(e.file_name());
            if from.is_dir() {
                copy_map(&from, &to)?;
            } else {
                std::fs::copy(&from, &to).map_err(io(&from))?;
            }
        }
        Ok(())
    } else {
        std::fs::copy(src, dst).map(|_| ()).map_err(io(src))
    }
}
