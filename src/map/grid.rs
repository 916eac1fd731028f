//! A square grid of places over a map, in a local frame at its centre: where the retrieval
//! index keeps its reference views (`fix::index`, `fix::retrieval::build_index`) and the
//! descriptor training draws its positives (`nn::retrieval`). It lives here, below both, so
//! that the index reads the grid of its manifest without the network code.

use super::{GeoBounds, MapError};
use crate::geo::{Geodetic, LatLon, LocalFrame, Ned};

/// A square grid of reference places over a map, in a local frame at the map's centre.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ReferenceGrid {
    /// The local frame's origin (the map's centre).
    pub origin_lat_deg: f64,
    pub origin_lon_deg: f64,
    /// Node (0, 0), m north and east of the origin, and the spacing, m.
    pub north0: f64,
    pub east0: f64,
    pub spacing_m: f64,
    pub rows: usize,
    pub cols: usize,
}

impl ReferenceGrid {
    /// The grid with `spacing_m` over the part of `bounds` where a square of `margin_m` around
    /// each node stays inside.
    pub fn over(bounds: GeoBounds, spacing_m: f64, margin_m: f64) -> Result<Self, MapError> {
        if !(spacing_m.is_finite() && spacing_m >= 1.0) {
            return Err(MapError::BadRequest {
                field: "grid spacing_m",
                value: spacing_m.to_string(),
                reason: "must be at least 1 m",
            });
        }
        let c = bounds.centre();
        let lf = LocalFrame::new(Geodetic::new(c.lat, c.lon, 0.0));
        let sw = lf.latlon_to_ned(LatLon::new(bounds.south, bounds.west));
        let ne = lf.latlon_to_ned(LatLon::new(bounds.north, bounds.east));
        let (n_span, e_span) = (ne.n - sw.n - 2.0 * margin_m, ne.e - sw.e - 2.0 * margin_m);
        if n_span < 0.0 || e_span < 0.0 {
            return Err(MapError::BadRequest {
                field: "map",
                value: format!("{:.0}×{:.0} m", ne.e - sw.e, ne.n - sw.n),
                reason: "too small for one reference view",
            });
        }
        let rows = (n_span / spacing_m).floor() as usize + 1;
        let cols = (e_span / spacing_m).floor() as usize + 1;
        // Centre the nodes in the usable span.
        let north0 = sw.n + margin_m + 0.5 * (n_span - (rows - 1) as f64 * spacing_m);
        let east0 = sw.e + margin_m + 0.5 * (e_span - (cols - 1) as f64 * spacing_m);
        Ok(Self {
            origin_lat_deg: c.lat.to_degrees(),
            origin_lon_deg: c.lon.to_degrees(),
            north0,
            east0,
            spacing_m,
            rows,
            cols,
        })
    }

    pub fn frame(&self) -> LocalFrame {
        LocalFrame::new(Geodetic::from_deg(self.origin_lat_deg, self.origin_lon_deg, 0.0))
    }
    pub fn len(&self) -> usize {
        self.rows * self.cols
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Node `i` (row-major, south-west first), m north and east of the origin.
    pub fn node_ne(&self, i: usize) -> (f64, f64) {
        let (r, c) = (i / self.cols, i % self.cols);
        (self.north0 + r as f64 * self.spacing_m, self.east0 + c as f64 * self.spacing_m)
    }
    pub fn node(&self, i: usize) -> LatLon {
        let (n, e) = self.node_ne(i);
        self.frame().to_geodetic(Ned::new(n, e, 0.0)).latlon()
    }
}
