//! What the autopilot tells the link: its liveness and type (HEARTBEAT), attitude (ATTITUDE),
//! the height that scales VO (ALTITUDE, else GLOBAL_POSITION_INT's `relative_alt`), its GNSS
//! receiver (GPS_RAW_INT, for the navigator's GNSS monitor, which compares it with the
//! estimate and never fuses it), and TIMESYNC, which is answered (requests) or measured
//! (answers to ours).
//!
//! Times are this computer's monotonic clock in µs (`now_us`, given by the caller), the clock
//! the link answers TIMESYNC with.

use crate::inbound::Received;
use crate::mav::{Profile, TimeSync};
use ::mavlink::dialects::common::{GpsFixType, MavAutopilot, MavMessage, MavType};

/// A link is lost when no HEARTBEAT came from the autopilot for this long, µs (MAVLink's
/// heartbeat protocol: 1 Hz, a link lost after several missed).
pub const HEARTBEAT_TIMEOUT_US: u64 = 3_000_000;

/// The attitude the autopilot last reported.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Attitude {
    /// Received, our clock, µs.
    pub at_us: u64,
    /// The autopilot's stamp, ms since its boot.
    pub time_boot_ms: u32,
    pub roll: f64,
    pub pitch: f64,
    pub yaw: f64,
}

/// Where a height came from, best first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HeightSource {
    /// ALTITUDE `bottom_clearance`: a range to the ground below.
    BottomClearance,
    /// ALTITUDE `altitude_terrain`: above the terrain model.
    Terrain,
    /// ALTITUDE `altitude_relative`: above home.
    Relative,
    /// GLOBAL_POSITION_INT `relative_alt`: above home, mm.
    GlobalPositionRelative,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Height {
    pub at_us: u64,
    pub m: f64,
    pub source: HeightSource,
}

/// A GNSS receiver's reading (GPS_RAW_INT).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GnssReading {
    pub at_us: u64,
    pub fix_type: GpsFixType,
    pub lat_deg: f64,
    pub lon_deg: f64,
    /// Horizontal accuracy, m (`h_acc`; else HDOP × [`GNSS_UERE_M`]; None if neither).
    pub sigma_m: Option<f64>,
    pub satellites: u8,
}

/// The range error that turns a receiver's HDOP into a σ when it gives no `h_acc`, m.
pub const GNSS_UERE_M: f64 = 3.0;

/// A TIMESYNC the link must send: the answer to the autopilot's request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TimesyncAnswer {
    pub tc1: i64,
    pub ts1: i64,
    pub target_system: u8,
    pub target_component: u8,
}

/// The autopilot as the link sees it.
#[derive(Debug, Clone, Default)]
pub struct AutopilotState {
    /// The autopilot's system and component ids and type, from its first HEARTBEAT.
    pub system_id: Option<u8>,
    pub component_id: Option<u8>,
    pub autopilot: Option<MavAutopilot>,
    pub last_heartbeat_us: Option<u64>,
    pub heartbeats: u64,
    pub attitude: Option<Attitude>,
    pub height: Option<Height>,
    pub gnss: Option<GnssReading>,
    pub timesync: TimeSync,
    pub timesync_requests_answered: u64,
    /// Messages from other systems or components than the autopilot's (ignored).
    pub others: u64,
}

impl AutopilotState {
    /// The profile its HEARTBEAT names.
    pub fn profile(&self) -> Option<Profile> {
        self.autopilot.and_then(Profile::from_autopilot)
    }

    /// Whether a HEARTBEAT came within [`HEARTBEAT_TIMEOUT_US`].
    pub fn alive(&self, now_us: u64) -> bool {
        self.last_heartbeat_us.is_some_and(|t| now_us.saturating_sub(t) <= HEARTBEAT_TIMEOUT_US)
    }

    /// Takes one message received at `now_us`; returns the TIMESYNC answer to send, if it was
    /// a request.
    pub fn handle(&mut self, r: &Received, now_us: u64) -> Option<TimesyncAnswer> {
        if let MavMessage::HEARTBEAT(h) = &r.message {
            // The first autopilot that beats is ours: not a GCS, not a companion, not "invalid".
            let is_autopilot = h.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID
                && !matches!(h.mavtype, MavType::MAV_TYPE_GCS | MavType::MAV_TYPE_ONBOARD_CONTROLLER);
            if is_autopilot && self.system_id.is_none() {
                self.system_id = Some(r.system_id);
                self.component_id = Some(r.component_id);
            }
            if is_autopilot && self.is_ours(r) {
                self.autopilot = Some(h.autopilot);
                self.last_heartbeat_us = Some(now_us);
                self.heartbeats += 1;
            }
            return None;
        }
        if self.system_id.is_some() && !self.is_ours(r) {
            self.others += 1;
            return None;
        }
        match &r.message {
            MavMessage::ATTITUDE(a) if [a.roll, a.pitch, a.yaw].iter().all(|v| v.is_finite()) => {
                self.attitude = Some(Attitude {
                    at_us: now_us,
                    time_boot_ms: a.time_boot_ms,
                    roll: f64::from(a.roll),
                    pitch: f64::from(a.pitch),
                    yaw: f64::from(a.yaw),
                });
            }
            MavMessage::ALTITUDE(a) => {
                let pick = [
                    (a.bottom_clearance, HeightSource::BottomClearance),
                    (a.altitude_terrain, HeightSource::Terrain),
                    (a.altitude_relative, HeightSource::Relative),
                ]
                .into_iter()
                .find(|(v, _)| v.is_finite() && *v > 0.0);
                if let Some((m, source)) = pick {
                    self.height = Some(Height { at_us: now_us, m: f64::from(m), source });
                }
            }
            MavMessage::GLOBAL_POSITION_INT(g) => {
                let fresher = self.height.is_none_or(|h| {
                    h.source == HeightSource::GlobalPositionRelative
                        || now_us.saturating_sub(h.at_us) > HEARTBEAT_TIMEOUT_US
                });
                if fresher && g.relative_alt > 0 {
                    let m = f64::from(g.relative_alt) * 1e-3;
                    self.height =
                        Some(Height { at_us: now_us, m, source: HeightSource::GlobalPositionRelative });
                }
            }
            MavMessage::GPS_RAW_INT(g) => {
                let sigma_m = if g.h_acc > 0 {
                    Some(f64::from(g.h_acc) * 1e-3)
                } else if g.eph != u16::MAX && g.eph > 0 {
                    Some(f64::from(g.eph) * 0.01 * GNSS_UERE_M)
                } else {
                    None
                };
                let (lat_deg, lon_deg) = (f64::from(g.lat) * 1e-7, f64::from(g.lon) * 1e-7);
                if lat_deg.abs() <= 90.0 && lon_deg.abs() <= 180.0 {
                    self.gnss = Some(GnssReading {
                        at_us: now_us,
                        fix_type: g.fix_type,
                        lat_deg,
                        lon_deg,
                        sigma_m,
                        satellites: g.satellites_visible,
                    });
                }
            }
            MavMessage::TIMESYNC(t) => {
                let now_ns = now_us as i64 * 1000;
                if t.tc1 == 0 {
                    self.timesync_requests_answered += 1;
                    return Some(TimesyncAnswer {
                        tc1: now_ns,
                        ts1: t.ts1,
                        target_system: r.system_id,
                        target_component: r.component_id,
                    });
                }
                self.timesync.answer(t.ts1, t.tc1, now_ns);
            }
            _ => {}
        }
        None
    }

    fn is_ours(&self, r: &Received) -> bool {
        self.system_id == Some(r.system_id) && self.component_id == Some(r.component_id)
    }
}
