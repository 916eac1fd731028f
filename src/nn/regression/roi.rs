use super::*;

/// The region of interest: the box the normalised coordinates span.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Roi {
    pub bounds: GeoBounds,
    /// East–west and north–south extent, m (at the box's centre).
    pub width_m: f64,
    pub height_m: f64,
}

impl Roi {
    pub fn new(bounds: GeoBounds) -> Self {
        let c = bounds.centre();
        let lf = LocalFrame::new(Geodetic::new(c.lat, c.lon, 0.0));
        let w = lf.latlon_to_ned(LatLon::new(c.lat, bounds.east)).e
            - lf.latlon_to_ned(LatLon::new(c.lat, bounds.west)).e;
        let h = lf.latlon_to_ned(LatLon::new(bounds.north, c.lon)).n
            - lf.latlon_to_ned(LatLon::new(bounds.south, c.lon)).n;
        Self { bounds, width_m: w, height_m: h }
    }
    /// (x, y) of a position: 0 at the west/south edge, 1 at the east/north edge.
    pub fn normalise(&self, p: LatLon) -> (f64, f64) {
        let b = &self.bounds;
        ((p.lon - b.west) / (b.east - b.west), (p.lat - b.south) / (b.north - b.south))
    }
    pub fn denormalise(&self, x: f64, y: f64) -> LatLon {
        let b = &self.bounds;
        LatLon::new(b.south + y * (b.north - b.south), b.west + x * (b.east - b.west))
    }
    /// The larger side, m (the paper's normalised error divides by the area's extent).
    pub fn extent_m(&self) -> f64 {
        self.width_m.max(self.height_m)
    }
    /// Whether a ROI read from a file is one [`Roi::new`] could have made: finite bounds on the
    /// globe (radians) with south < north and west < east, and the extents those bounds give
    /// (to 1e-6). A box of zero or NaN size would make every normalised coordinate NaN or
    /// infinite; extents that disagree with the bounds would scale σ and errors wrongly.
    pub fn check(&self) -> Result<(), String> {
        let b = &self.bounds;
        let half_pi = std::f64::consts::FRAC_PI_2;
        let pi = std::f64::consts::PI;
        for (name, v, lim, what) in [
            ("south", b.south, half_pi, "latitude"),
            ("north", b.north, half_pi, "latitude"),
            ("west", b.west, pi, "longitude"),
            ("east", b.east, pi, "longitude"),
        ] {
            if !(v.is_finite() && v.abs() <= lim) {
                return Err(format!("roi.bounds.{name} = {v}: not a {what} in radians"));
            }
        }
        if b.south >= b.north || b.west >= b.east {
            return Err(format!(
                "roi.bounds: south {} .. north {}, west {} .. east {}: an empty box (south < north and west < east)",
                b.south, b.north, b.west, b.east
            ));
        }
        let want = Roi::new(self.bounds);
        for (name, v, w) in
            [("width_m", self.width_m, want.width_m), ("height_m", self.height_m, want.height_m)]
        {
            if !(v.is_finite() && (v - w).abs() <= 1e-6 * w) {
                return Err(format!("roi.{name} = {v}: its bounds give {w:.3} m"));
            }
        }
        Ok(())
    }
}
