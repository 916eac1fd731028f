//! Featureless ground for lost-track experiments: a map wrapper that paints a disc of constant
//! grey over another map, the way calm water or a fresh snowfield looks to a camera. Both the
//! camera's map and the navigator's reference can be wrapped, so neither VO nor map matching
//! finds anything there.

use crate::geo::LatLon;
use crate::map::{GeoBounds, MapError, MapSource, RenderRequest, Window};

/// `inner` with a disc of radius `radius_m` around `centre` set to `value`.
pub struct FlatPatch<'a> {
    pub inner: &'a dyn MapSource,
    pub centre: LatLon,
    pub radius_m: f64,
    pub value: u8,
}

impl MapSource for FlatPatch<'_> {
    fn name(&self) -> String {
        format!(
            "{} with a flat disc of {:.0} m at ({:.5}°, {:.5}°)",
            self.inner.name(),
            self.radius_m,
            self.centre.lat.to_degrees(),
            self.centre.lon.to_degrees()
        )
    }

    fn bounds(&self) -> GeoBounds {
        self.inner.bounds()
    }

    fn native_resolution(&self) -> f64 {
        self.inner.native_resolution()
    }

    fn render(&self, req: &RenderRequest) -> Result<Window, MapError> {
        let mut w = self.inner.render(req)?;
        // Offset of the window centre from the disc centre (local tangent plane; windows are
        // at most a few hundred metres across).
        let frame =
            crate::geo::LocalFrame::new(crate::geo::Geodetic::new(self.centre.lat, self.centre.lon, 0.0));
        let c = frame.latlon_to_ned(req.centre);
        let r2 = self.radius_m * self.radius_m;
        for v in 0..w.height {
            for u in 0..w.width {
                let (dn, de) = req.pixel_offset_ne(u as f64, v as f64);
                let (n, e) = (c.n + dn, c.e + de);
                if n * n + e * e <= r2 {
                    w.data[(v * w.width + u) as usize] = self.value;
                }
            }
        }
        Ok(w)
    }
}
