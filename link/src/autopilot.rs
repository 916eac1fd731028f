//! What the autopilot tells the link: its liveness and type (HEARTBEAT), attitude (ATTITUDE),
//! the height that scales VO (ALTITUDE, else GLOBAL_POSITION_INT's `relative_alt`), its GNSS
//! receiver (GPS_RAW_INT, for the navigator's GNSS monitor, which compares it with the
//! estimate and never fuses it), TIMESYNC, which is answered (requests) or measured
//! (answers to ours), and an operator's position fix (MAV_CMD_EXTERNAL_POSITION_ESTIMATE),
//! from the autopilot or a ground station, which is acknowledged and handed to the navigator.
//!
//! Times are this computer's monotonic clock in µs (`now_us`, given by the caller), the clock
//! the link answers TIMESYNC with.

use crate::inbound::Received;
use crate::mav::{Profile, TimeSync};
use ::mavlink::dialects::common::{GpsFixType, MavAutopilot, MavCmd, MavMessage, MavResult, MavType};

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

/// An operator's position fix: MAV_CMD_EXTERNAL_POSITION_ESTIMATE (43003, common.xml: "for
/// occasional position resets that may be provided by an external system such as a remote
/// pilot using landmarks over a video link"), in COMMAND_INT (x, y degE7) or COMMAND_LONG
/// (param5, param6 degrees), param3 the 1σ accuracy in m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExternalPosition {
    /// Received, our clock, µs.
    pub at_us: u64,
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub sigma_m: f64,
    /// Who sent it (a ground station, usually, through the autopilot).
    pub system_id: u8,
    pub component_id: u8,
}

/// What the link must send in answer to a message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reply {
    Timesync(TimesyncAnswer),
    /// COMMAND_ACK to the sender of a command addressed to us.
    Ack {
        command: MavCmd,
        result: MavResult,
        target_system: u8,
        target_component: u8,
    },
}

/// The autopilot as the link sees it.
#[derive(Debug, Clone)]
pub struct AutopilotState {
    /// Our own system and component ids: commands addressed to them (or to all) are ours.
    pub our_system: u8,
    pub our_component: u8,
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
    /// The latest accepted operator's position fix (the navigator takes it by its `at_us`).
    pub external_position: Option<ExternalPosition>,
    /// Operator's position fixes accepted, and refused (a position out of range or a σ that
    /// is not a positive number: COMMAND_ACK MAV_RESULT_DENIED).
    pub external_positions: u64,
    pub external_positions_refused: u64,
}

impl Default for AutopilotState {
    fn default() -> Self {
        Self::new(1, crate::mav::COMPONENT_ID)
    }
}

impl AutopilotState {
    /// Nothing heard yet; commands addressed to `our_system`/`our_component` are ours.
    pub fn new(our_system: u8, our_component: u8) -> Self {
        Self {
            our_system,
            our_component,
            system_id: None,
            component_id: None,
            autopilot: None,
            last_heartbeat_us: None,
            heartbeats: 0,
            attitude: None,
            height: None,
            gnss: None,
            timesync: TimeSync::default(),
            timesync_requests_answered: 0,
            others: 0,
            external_position: None,
            external_positions: 0,
            external_positions_refused: 0,
        }
    }

    /// The profile its HEARTBEAT names.
    pub fn profile(&self) -> Option<Profile> {
        self.autopilot.and_then(Profile::from_autopilot)
    }

    /// Whether a HEARTBEAT came within [`HEARTBEAT_TIMEOUT_US`].
    pub fn alive(&self, now_us: u64) -> bool {
        self.last_heartbeat_us.is_some_and(|t| now_us.saturating_sub(t) <= HEARTBEAT_TIMEOUT_US)
    }

    /// Takes one message received at `now_us`; returns what to send in answer: the TIMESYNC
    /// answer to a request, or the COMMAND_ACK of a command addressed to us.
    pub fn handle(&mut self, r: &Received, now_us: u64) -> Option<Reply> {
        if let Some(reply) = self.command(r, now_us) {
            return Some(reply);
        }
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
                    return Some(Reply::Timesync(TimesyncAnswer {
                        tc1: now_ns,
                        ts1: t.ts1,
                        target_system: r.system_id,
                        target_component: r.component_id,
                    }));
                }
                self.timesync.answer(t.ts1, t.tc1, now_ns);
            }
            _ => {}
        }
        None
    }

    /// A command addressed to us (our system and component, or either as 0, all) from any
    /// sender: MAV_CMD_EXTERNAL_POSITION_ESTIMATE is taken, or refused when its position or
    /// σ is not usable; any other command addressed to our component is answered
    /// MAV_RESULT_UNSUPPORTED. Commands for others, and broadcast ones we do not take, get no
    /// answer (None).
    fn command(&mut self, r: &Received, now_us: u64) -> Option<Reply> {
        let (command, target, lat, lon, sigma) = match &r.message {
            MavMessage::COMMAND_INT(c) => (
                c.command,
                (c.target_system, c.target_component),
                f64::from(c.x) * 1e-7,
                f64::from(c.y) * 1e-7,
                f64::from(c.param3),
            ),
            MavMessage::COMMAND_LONG(c) => (
                c.command,
                (c.target_system, c.target_component),
                f64::from(c.param5),
                f64::from(c.param6),
                f64::from(c.param3),
            ),
            _ => return None,
        };
        let mine = |v: u8, ours: u8| v == 0 || v == ours;
        if !(mine(target.0, self.our_system) && mine(target.1, self.our_component)) {
            return None;
        }
        let result = if command != MavCmd::MAV_CMD_EXTERNAL_POSITION_ESTIMATE {
            if target.1 == 0 {
                // Broadcast to every component: another one's to answer.
                return None;
            }
            MavResult::MAV_RESULT_UNSUPPORTED
        } else if lat.is_finite()
            && lat.abs() <= 90.0
            && lon.is_finite()
            && lon.abs() <= 180.0
            && sigma.is_finite()
            && sigma > 0.0
        {
            self.external_position = Some(ExternalPosition {
                at_us: now_us,
                lat_deg: lat,
                lon_deg: lon,
                sigma_m: sigma,
                system_id: r.system_id,
                component_id: r.component_id,
            });
            self.external_positions += 1;
            MavResult::MAV_RESULT_ACCEPTED
        } else {
            self.external_positions_refused += 1;
            MavResult::MAV_RESULT_DENIED
        };
        Some(Reply::Ack { command, result, target_system: r.system_id, target_component: r.component_id })
    }

    fn is_ours(&self, r: &Received) -> bool {
        self.system_id == Some(r.system_id) && self.component_id == Some(r.component_id)
    }
}
