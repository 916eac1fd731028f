//! Universal Transverse Mercator, forward and inverse, for any zone and both hemispheres.
//!
//! Krüger's series to sixth order in the third flattening n, as given by Karney (2011),
//! "Transverse Mercator with an accuracy of a few nanometers", J. Geodesy 85:475–485,
//! eqs. (7)–(11), (35)–(36). Within a zone the truncation error is far below a millimetre.

use super::{GeoError, LatLon, wgs84};

/// UTM scale on the central meridian.
pub const K0: f64 = 0.9996;
/// False easting, m.
pub const FALSE_EASTING: f64 = 500_000.0;
/// False northing in the southern hemisphere, m.
pub const FALSE_NORTHING_SOUTH: f64 = 10_000_000.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Hemisphere {
    North,
    South,
}

/// A UTM coordinate.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Utm {
    /// Zone number, 1..=60.
    pub zone: u8,
    pub hemisphere: Hemisphere,
    /// m
    pub easting: f64,
    /// m
    pub northing: f64,
}

struct Series {
    /// Rectifying radius A (Karney eq. 14), m.
    big_a: f64,
    alpha: [f64; 6],
    beta: [f64; 6],
    /// 2√n/(1+n), the first eccentricity.
    e: f64,
}

fn series() -> Series {
    let n = wgs84::F / (2.0 - wgs84::F);
    let n2 = n * n;
    let n3 = n2 * n;
    let n4 = n3 * n;
    let n5 = n4 * n;
    let n6 = n5 * n;
    let big_a = wgs84::A / (1.0 + n) * (1.0 + n2 / 4.0 + n4 / 64.0 + n6 / 256.0);
    let alpha = [
        n / 2.0 - 2.0 * n2 / 3.0 + 5.0 * n3 / 16.0 + 41.0 * n4 / 180.0 - 127.0 * n5 / 288.0
            + 7891.0 * n6 / 37800.0,
        13.0 * n2 / 48.0 - 3.0 * n3 / 5.0 + 557.0 * n4 / 1440.0 + 281.0 * n5 / 630.0
            - 1983433.0 * n6 / 1935360.0,
        61.0 * n3 / 240.0 - 103.0 * n4 / 140.0 + 15061.0 * n5 / 26880.0 + 167603.0 * n6 / 181440.0,
        49561.0 * n4 / 161280.0 - 179.0 * n5 / 168.0 + 6601661.0 * n6 / 7257600.0,
        34729.0 * n5 / 80640.0 - 3418889.0 * n6 / 1995840.0,
        212378941.0 * n6 / 319334400.0,
    ];
    let beta = [
        n / 2.0 - 2.0 * n2 / 3.0 + 37.0 * n3 / 96.0 - n4 / 360.0 - 81.0 * n5 / 512.0
            + 96199.0 * n6 / 604800.0,
        n2 / 48.0 + n3 / 15.0 - 437.0 * n4 / 1440.0 + 46.0 * n5 / 105.0 - 1118711.0 * n6 / 3870720.0,
        17.0 * n3 / 480.0 - 37.0 * n4 / 840.0 - 209.0 * n5 / 4480.0 + 5569.0 * n6 / 90720.0,
        4397.0 * n4 / 161280.0 - 11.0 * n5 / 504.0 - 830251.0 * n6 / 7257600.0,
        4583.0 * n5 / 161280.0 - 108847.0 * n6 / 3991680.0,
        20648693.0 * n6 / 638668800.0,
    ];
    Series { big_a, alpha, beta, e: wgs84::E2.sqrt() }
}

/// τ' (conformal latitude tangent) from τ = tan φ (Karney eqs. 7–9).
fn taup(tau: f64, e: f64) -> f64 {
    let tau1 = tau.hypot(1.0);
    let sig = (e * (e * tau / tau1).atanh()).sinh();
    tau * sig.hypot(1.0) - sig * tau1
}

/// Inverse of [`taup`] by Newton's method (Karney eqs. 19–21).
fn tau_from_taup(taup_target: f64, e: f64) -> f64 {
    let e2m = 1.0 - e * e;
    let mut tau = taup_target / e2m;
    for _ in 0..10 {
        let tp = taup(tau, e);
        let dtau = (taup_target - tp) * (1.0 + e2m * tau * tau) / (e2m * tau.hypot(1.0) * tp.hypot(1.0));
        tau += dtau;
        if dtau.abs() <= 1e-15 * tau.abs().max(1.0) {
            break;
        }
    }
    tau
}

/// The standard UTM zone of a position, with the Norway and Svalbard exceptions.
pub fn standard_zone(ll: LatLon) -> u8 {
    let lat = ll.lat_deg();
    let lon = super::wrap_deg(ll.lon_deg());
    let lon = if lon == 180.0 { -180.0 } else { lon };
    let mut zone = (((lon + 180.0) / 6.0).floor() as i32 + 1).clamp(1, 60);
    if (56.0..64.0).contains(&lat) && (3.0..12.0).contains(&lon) {
        zone = 32;
    }
    if (72.0..84.0).contains(&lat) && (0.0..42.0).contains(&lon) {
        zone = if lon < 9.0 {
            31
        } else if lon < 21.0 {
            33
        } else if lon < 33.0 {
            35
        } else {
            37
        };
    }
    zone as u8
}

/// Central meridian of a zone, radians.
pub fn central_meridian(zone: u8) -> f64 {
    (6.0 * zone as f64 - 183.0).to_radians()
}

impl Utm {
    /// Projects into the standard zone of the position.
    pub fn from_latlon(ll: LatLon) -> Self {
        let hemi = if ll.lat >= 0.0 { Hemisphere::North } else { Hemisphere::South };
        // A standard zone is always valid.
        Self::project(ll, standard_zone(ll), hemi)
    }

    /// Projects into a given zone and hemisphere (for points near a zone edge, or a map that
    /// lives in one zone).
    pub fn from_latlon_in_zone(ll: LatLon, zone: i32, hemisphere: Hemisphere) -> Result<Self, GeoError> {
        if !(1..=60).contains(&zone) {
            return Err(GeoError::BadZone { zone });
        }
        Ok(Self::project(ll, zone as u8, hemisphere))
    }

    fn project(ll: LatLon, zone: u8, hemisphere: Hemisphere) -> Self {
        let s = series();
        let lam = super::wrap_pi(ll.lon - central_meridian(zone));
        let tau = ll.lat.tan();
        let tp = taup(tau, s.e);
        let xip = tp.atan2(lam.cos());
        let etap = (lam.sin() / tp.hypot(lam.cos())).asinh();
        let mut xi = xip;
        let mut eta = etap;
        for (j, a) in s.alpha.iter().enumerate() {
            let k = 2.0 * (j + 1) as f64;
            xi += a * (k * xip).sin() * (k * etap).cosh();
            eta += a * (k * xip).cos() * (k * etap).sinh();
        }
        let fn0 = match hemisphere {
            Hemisphere::North => 0.0,
            Hemisphere::South => FALSE_NORTHING_SOUTH,
        };
        Utm {
            zone,
            hemisphere,
            easting: FALSE_EASTING + K0 * s.big_a * eta,
            northing: fn0 + K0 * s.big_a * xi,
        }
    }

    /// Back to latitude and longitude.
    pub fn to_latlon(&self) -> LatLon {
        let s = series();
        let fn0 = match self.hemisphere {
            Hemisphere::North => 0.0,
            Hemisphere::South => FALSE_NORTHING_SOUTH,
        };
        let xi = (self.northing - fn0) / (K0 * s.big_a);
        let eta = (self.easting - FALSE_EASTING) / (K0 * s.big_a);
        let mut xip = xi;
        let mut etap = eta;
        for (j, b) in s.beta.iter().enumerate() {
            let k = 2.0 * (j + 1) as f64;
            xip -= b * (k * xi).sin() * (k * eta).cosh();
            etap -= b * (k * xi).cos() * (k * eta).sinh();
        }
        let tp = xip.sin() / etap.sinh().hypot(xip.cos());
        let lam = etap.sinh().atan2(xip.cos());
        let tau = tau_from_taup(tp, s.e);
        LatLon::new(tau.atan(), super::wrap_pi(lam + central_meridian(self.zone)))
    }
}
