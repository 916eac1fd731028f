//! MAVLink 2 for PX4 and ArduPilot: the vision estimate as ODOMETRY (#331), PX4's auxiliary
//! global position as GLOBAL_POSITION_SENSOR (#296), the EKF origin as SET_GPS_GLOBAL_ORIGIN
//! (#48), HEARTBEAT (#0) at 1 Hz as an onboard controller, and the answer to TIMESYNC (#111).
//! Frames are built by the `mavlink` crate (common dialect, MAVLink 2, optionally signed); this
//! module decides what goes into each field, from the autopilots' own handlers:
//!
//! - PX4 `MavlinkReceiver::handle_message_odometry` (src/modules/mavlink/mavlink_receiver.cpp):
//!   the pose frame LOCAL_NED or LOCAL_FRD, the velocity taken only with `child_frame_id`
//!   BODY_FRD, `q` body → local normalised, `time_usec` through its timesync, estimator types
//!   VISION/VIO/UNKNOWN routed to visual odometry.
//! - ArduPilot `GCS_MAVLINK::handle_odometry` (libraries/GCS_MAVLink/GCS_Common.cpp): only
//!   `frame_id` LOCAL_FRD with `child_frame_id` BODY_FRD, others dropped silently; the position
//!   σ it uses is √(cov[0] + cov[6] + cov[11]) and the angle σ √(cov[15] + cov[18] + cov[20]),
//!   so every one of these entries must be finite; the body velocity is rotated to NED by `q`.
//!   `handle_set_gps_global_origin` takes the altitude in mm and keeps the first origin set.
//!
//! Local positions are north/east/down from the origin, projected the way each autopilot
//! projects its own local frame (PX4 `MapProjection`: azimuthal equidistant on a sphere of
//! 6 371 000 m; ArduPilot `Location::get_distance_NE`: latitude and longitude differences
//! times 6 378 100 m · π/180, the longitude scaled by the cosine of the mean latitude), so the
//! autopilot's global position is the one pilotage estimated.

use crate::solution::{Quality, Solution, SolutionError};
#[allow(deprecated)] // SET_GPS_GLOBAL_ORIGIN: superseded, but what the stacks' receivers handle
use ::mavlink::dialects::common::SET_GPS_GLOBAL_ORIGIN_DATA;
use ::mavlink::dialects::common::{
    COMMAND_ACK_DATA, COMMAND_INT_DATA, COMMAND_LONG_DATA, GLOBAL_POSITION_SENSOR_DATA, GPS_INPUT_DATA,
    GlobalPositionFlags, GlobalPositionSrc, GpsFixType, GpsInputIgnoreFlags, HEARTBEAT_DATA, MavAutopilot,
    MavCmd, MavEstimatorType, MavFrame, MavMessage, MavModeFlag, MavResult, MavState, MavType, ODOMETRY_DATA,
    TIMESYNC_DATA,
};
use ::mavlink::{MAVLinkV2MessageRaw, MavHeader, SigningConfig, SigningData};

/// MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY.
pub const COMPONENT_ID: u8 = 197;

/// Which autopilot reads the frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Profile {
    Px4,
    ArduPilot,
}

impl Profile {
    /// The profile for the autopilot a HEARTBEAT names (None: neither PX4 nor ArduPilot).
    pub fn from_autopilot(autopilot: MavAutopilot) -> Option<Profile> {
        match autopilot {
            MavAutopilot::MAV_AUTOPILOT_PX4 => Some(Profile::Px4),
            MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA => Some(Profile::ArduPilot),
            _ => None,
        }
    }

    /// ODOMETRY's pose frame: PX4 takes a north-aligned LOCAL_NED; ArduPilot takes only
    /// LOCAL_FRD (here aligned with north, so its yaw alignment has nothing to correct).
    pub fn pose_frame(self) -> MavFrame {
        match self {
            Profile::Px4 => MavFrame::MAV_FRAME_LOCAL_NED,
            Profile::ArduPilot => MavFrame::MAV_FRAME_LOCAL_FRD,
        }
    }

    /// What an unknown covariance entry is written as: NaN as the MAVLink spec says for PX4,
    /// 0 for ArduPilot, which sums the diagonal entries and would turn a NaN into no σ at all.
    pub fn unknown(self) -> f32 {
        match self {
            Profile::Px4 => f32::NAN,
            Profile::ArduPilot => 0.0,
        }
    }

    /// North and east of `(lat, lon)` from the origin, m, as this autopilot projects them.
    pub fn local_ne(self, origin: &Origin, lat_deg: f64, lon_deg: f64) -> (f64, f64) {
        match self {
            Profile::Px4 => {
                let (lat0, lon0) = (origin.lat_deg.to_radians(), origin.lon_deg.to_radians());
                let (lat, lon) = (lat_deg.to_radians(), lon_deg.to_radians());
                let cos_dlon = (lon - lon0).cos();
                let arg = (lat0.sin() * lat.sin() + lat0.cos() * lat.cos() * cos_dlon).clamp(-1.0, 1.0);
                let c = arg.acos();
                let k = if c.abs() > 0.0 { c / c.sin() } else { 1.0 };
                let n = k * (lat0.cos() * lat.sin() - lat0.sin() * lat.cos() * cos_dlon) * PX4_EARTH_RADIUS_M;
                let e = k * lat.cos() * (lon - lon0).sin() * PX4_EARTH_RADIUS_M;
                (n, e)
            }
            Profile::ArduPilot => {
                let (dlat, dlon) = (lat_deg - origin.lat_deg, wrap_180(lon_deg - origin.lon_deg));
                let scale = (0.5 * (lat_deg + origin.lat_deg)).to_radians().cos().max(0.01);
                (dlat * AP_METRES_PER_DEGREE, dlon * AP_METRES_PER_DEGREE * scale)
            }
        }
    }

    /// The inverse of [`Profile::local_ne`]: latitude and longitude, degrees.
    pub fn global(self, origin: &Origin, north_m: f64, east_m: f64) -> (f64, f64) {
        match self {
            Profile::Px4 => {
                let (lat0, lon0) = (origin.lat_deg.to_radians(), origin.lon_deg.to_radians());
                let (x, y) = (north_m / PX4_EARTH_RADIUS_M, east_m / PX4_EARTH_RADIUS_M);
                let c = x.hypot(y);
                if c == 0.0 {
                    return (origin.lat_deg, origin.lon_deg);
                }
                let (sin_c, cos_c) = c.sin_cos();
                let lat = (cos_c * lat0.sin() + x * sin_c * lat0.cos() / c).asin();
                let lon = lon0 + (y * sin_c).atan2(c * lat0.cos() * cos_c - x * lat0.sin() * sin_c);
                (lat.to_degrees(), wrap_180(lon.to_degrees()))
            }
            Profile::ArduPilot => {
                // Location::offset scales the longitude at the latitude halfway along.
                let lat = origin.lat_deg + north_m / AP_METRES_PER_DEGREE;
                let scale = (0.5 * (lat + origin.lat_deg)).to_radians().cos().max(0.01);
                (lat, wrap_180(origin.lon_deg + east_m / (AP_METRES_PER_DEGREE * scale)))
            }
        }
    }
}

/// PX4 `CONSTANTS_RADIUS_OF_EARTH`, m (src/lib/geo/geo.h).
pub const PX4_EARTH_RADIUS_M: f64 = 6_371_000.0;
/// ArduPilot `LOCATION_SCALING_FACTOR` per degree: `RADIUS_OF_EARTH` 6 378 100 m · π/180.
pub const AP_METRES_PER_DEGREE: f64 = 6_378_100.0 * std::f64::consts::PI / 180.0;

fn wrap_180(deg: f64) -> f64 {
    let w = (deg + 180.0).rem_euclid(360.0) - 180.0;
    if w == -180.0 && deg > 0.0 { 180.0 } else { w }
}

/// The autopilot's EKF origin: the local frame's zero.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Origin {
    pub lat_deg: f64,
    pub lon_deg: f64,
    /// Above mean sea level, m.
    pub alt_msl_m: f64,
}

/// One estimate with what MAVLink carries beyond the NMEA [`Solution`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub solution: Solution,
    /// The frame's exposure on this computer's monotonic clock, µs: the clock the link answers
    /// TIMESYNC with.
    pub exposure_us: u64,
    /// Roll and pitch of the body, rad (the autopilot's ATTITUDE; 0 when level by design).
    pub roll_rad: f64,
    pub pitch_rad: f64,
    /// Heading variance, rad² (NaN: unknown).
    pub var_heading: f64,
    /// Horizontal velocity covariance, (north, east), (m/s)² (NaN entries: unknown).
    pub cov_vel_ne: [[f64; 2]; 2],
    /// How many times the filter was reset (re-initialised, or its state jumped); the link
    /// sends it modulo 256 as `reset_counter`.
    pub resets: u32,
}

/// The 6×6 upper triangle's index of (row, col), row ≤ col, in MAVLink's 21-float arrays.
pub const fn urt(row: usize, col: usize) -> usize {
    row * 6 - row * (row.saturating_sub(1)) / 2 + (col - row)
}

/// √λmax of a 2×2 symmetric block, the conservative σ per axis for a receiver that drops the
/// cross term; NaN when an entry is not finite.
pub fn sigma_max(c: &[[f64; 2]; 2]) -> f64 {
    let (a, b, d) = (c[0][0], 0.5 * (c[0][1] + c[1][0]), c[1][1]);
    (0.5 * (a + d) + (0.25 * (a - d) * (a - d) + b * b).sqrt()).sqrt()
}

/// Body → NED quaternion (w, x, y, z) of ZYX Euler angles.
pub fn quaternion(roll: f64, pitch: f64, yaw: f64) -> [f64; 4] {
    let (sr, cr) = (0.5 * roll).sin_cos();
    let (sp, cp) = (0.5 * pitch).sin_cos();
    let (sy, cy) = (0.5 * yaw).sin_cos();
    [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]
}

/// The rotation body → NED of the quaternion (w, x, y, z), rows N, E, D.
fn rotation(q: [f64; 4]) -> [[f64; 3]; 3] {
    let [w, x, y, z] = q;
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

/// The link's identity and options.
#[derive(Debug, Clone)]
pub struct MavConfig {
    pub profile: Profile,
    /// Our system id: the vehicle's (the autopilot's), default 1.
    pub system_id: u8,
    /// Our component id, default 197 (MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY).
    pub component_id: u8,
    /// The autopilot's system id, the target of SET_GPS_GLOBAL_ORIGIN and TIMESYNC answers.
    pub target_system: u8,
    /// GLOBAL_POSITION_SENSOR's `id`: PX4's `EKF2_AGP0_ID` must be the same (default 1).
    pub sensor_id: u8,
    /// MAVLink 2 signing: the 32-byte secret key and the link id (None: unsigned).
    pub signing: Option<([u8; 32], u8)>,
}

impl MavConfig {
    pub fn new(profile: Profile) -> Self {
        Self {
            profile,
            system_id: 1,
            component_id: COMPONENT_ID,
            target_system: 1,
            sensor_id: 1,
            signing: None,
        }
    }
}

/// A pose that cannot be sent, or a frame that could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MavError {
    #[error(transparent)]
    Solution(#[from] SolutionError),
    #[error("pose field {field} = {value}: {reason}")]
    Pose { field: &'static str, value: String, reason: &'static str },
    #[error("no origin: the EKF origin goes out before the first position (Encoder::origin)")]
    NoOrigin,
}

/// Builds the outgoing frames, numbering them in one sequence, signing them when configured.
///
/// Every `time_usec` is on this computer's clock. Both autopilots convert it themselves: PX4's
/// `Timesync::sync_stamp` (src/lib/timesync/Timesync.cpp) adds the offset it measured from its
/// own TIMESYNC requests, which the link answers with this clock, and uses its arrival time
/// until that has converged; ArduPilot's `correct_offboard_timestamp_usec_to_ms` estimates the
/// offset from the arrival times. A stamp already on the autopilot's clock would be corrected
/// twice.
pub struct Encoder {
    config: MavConfig,
    signing: Option<SigningData>,
    sequence: u8,
    origin: Option<Origin>,
}

impl Encoder {
    pub fn new(config: MavConfig) -> Self {
        let signing = config
            .signing
            .map(|(key, link_id)| SigningData::from_config(SigningConfig::new(key, link_id, true, false)));
        Self { config, signing, sequence: 0, origin: None }
    }

    pub fn config(&self) -> &MavConfig {
        &self.config
    }

    /// Changes the profile (before the first position: the frames already sent are the
    /// same for both).
    pub fn set_profile(&mut self, profile: Profile) {
        self.config.profile = profile;
    }

    /// Changes the autopilot's system id, the target of the origin and the stream requests.
    pub fn set_target_system(&mut self, target_system: u8) {
        self.config.target_system = target_system;
    }

    /// The origin set so far.
    pub fn origin_set(&self) -> Option<Origin> {
        self.origin
    }

    /// One frame of `msg` with the next sequence number.
    pub fn frame(&mut self, msg: &MavMessage) -> Vec<u8> {
        let header = MavHeader {
            system_id: u32::from(self.config.system_id),
            component_id: self.config.component_id,
            sequence: self.sequence,
        };
        self.sequence = self.sequence.wrapping_add(1);
        let mut raw = MAVLinkV2MessageRaw::new();
        match &self.signing {
            Some(s) => {
                raw.serialize_message_for_signing(header, msg);
                s.sign_message(&mut raw);
            }
            None => raw.serialize_message(header, msg),
        }
        raw.raw_bytes().to_vec()
    }

    /// HEARTBEAT as an onboard controller (MAV_TYPE_ONBOARD_CONTROLLER, no autopilot);
    /// `system_status` ACTIVE, or CRITICAL while the estimate is lost.
    pub fn heartbeat(&mut self, lost: bool) -> Vec<u8> {
        let msg = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: if lost { MavState::MAV_STATE_CRITICAL } else { MavState::MAV_STATE_ACTIVE },
            mavlink_version: 3,
        });
        self.frame(&msg)
    }

    /// The local frame's zero, before any position: SET_GPS_GLOBAL_ORIGIN (#48, altitude in
    /// mm), which PX4's and ArduPilot's receivers handle, and its successor, COMMAND_INT with
    /// MAV_CMD_DO_SET_GLOBAL_ORIGIN (MAV_FRAME_GLOBAL, altitude in m) for the autopilot
    /// component. Both stacks keep the first origin they accept.
    pub fn origin(&mut self, origin: Origin, now_us: u64) -> Result<[Vec<u8>; 2], MavError> {
        let bad = |field, value: f64, reason| Err(MavError::Pose { field, value: value.to_string(), reason });
        if !(origin.lat_deg.is_finite() && origin.lat_deg.abs() <= 90.0) {
            return bad("origin.lat_deg", origin.lat_deg, "must be finite, within ±90°");
        }
        if !(origin.lon_deg.is_finite() && origin.lon_deg.abs() <= 180.0) {
            return bad("origin.lon_deg", origin.lon_deg, "must be finite, within ±180°");
        }
        if !(origin.alt_msl_m.is_finite() && origin.alt_msl_m.abs() < 1.0e6) {
            return bad("origin.alt_msl_m", origin.alt_msl_m, "must be finite, within ±1000 km");
        }
        self.origin = Some(origin);
        #[allow(deprecated)]
        let message = MavMessage::SET_GPS_GLOBAL_ORIGIN(SET_GPS_GLOBAL_ORIGIN_DATA {
            latitude: degrees_e7(origin.lat_deg),
            longitude: degrees_e7(origin.lon_deg),
            altitude: (origin.alt_msl_m * 1000.0).round() as i32,
            target_system: self.config.target_system,
            time_usec: now_us,
        });
        let command = MavMessage::COMMAND_INT(COMMAND_INT_DATA {
            param1: f32::NAN,
            param2: f32::NAN,
            param3: f32::NAN,
            param4: f32::NAN,
            x: degrees_e7(origin.lat_deg),
            y: degrees_e7(origin.lon_deg),
            z: origin.alt_msl_m as f32,
            command: MavCmd::MAV_CMD_DO_SET_GLOBAL_ORIGIN,
            target_system: self.config.target_system,
            target_component: 1, // MAV_COMP_ID_AUTOPILOT1
            frame: MavFrame::MAV_FRAME_GLOBAL,
            current: 0,
            autocontinue: 0,
        });
        Ok([self.frame(&message), self.frame(&command)])
    }

    /// The ODOMETRY message of a pose (not yet framed): what the autopilot will read.
    pub fn odometry_message(&self, pose: &Pose) -> Result<ODOMETRY_DATA, MavError> {
        let s = &pose.solution;
        s.validate()?;
        for (field, v) in [("roll_rad", pose.roll_rad), ("pitch_rad", pose.pitch_rad)] {
            if !v.is_finite() {
                return Err(MavError::Pose { field, value: v.to_string(), reason: "must be finite" });
            }
        }
        if pose.var_heading.is_infinite() || pose.var_heading < 0.0 {
            let value = pose.var_heading.to_string();
            return Err(MavError::Pose {
                field: "var_heading",
                value,
                reason: "must be ≥ 0 or NaN (unknown)",
            });
        }
        let origin = self.origin.ok_or(MavError::NoOrigin)?;
        let profile = self.config.profile;
        let (n, e) = profile.local_ne(&origin, s.lat_deg, s.lon_deg);
        let d = origin.alt_msl_m - s.alt_msl_m; // NaN when the altitude is unknown
        let q = quaternion(pose.roll_rad, pose.pitch_rad, s.heading_rad);
        // The body velocity: Rᵀ (v_n, v_e, 0); the vertical speed is not estimated.
        let r = rotation(q);
        let v_body: [f64; 3] = std::array::from_fn(|i| r[0][i] * s.vel_n + r[1][i] * s.vel_e);
        let unknown = profile.unknown();
        let known = |v: f64| if v.is_finite() { v as f32 } else { unknown };

        let mut pose_cov = [0f32; 21];
        let sigma_h = sigma_max(&s.cov_ne);
        pose_cov[urt(0, 0)] = (sigma_h * sigma_h) as f32;
        pose_cov[urt(1, 1)] = (sigma_h * sigma_h) as f32;
        pose_cov[urt(2, 2)] = if d.is_finite() { known(s.var_alt) } else { unknown };
        pose_cov[urt(3, 3)] = unknown;
        pose_cov[urt(4, 4)] = unknown;
        pose_cov[urt(5, 5)] = known(pose.var_heading);
        let mut vel_cov = [0f32; 21];
        // The horizontal velocity variance is isotropic (λmax), so it is the same along the
        // body's x and y for any heading (level flight: tilt mixes in the unknown vertical).
        let sigma_v = sigma_max(&pose.cov_vel_ne);
        vel_cov[urt(0, 0)] = known(sigma_v * sigma_v);
        vel_cov[urt(1, 1)] = known(sigma_v * sigma_v);
        for i in 2..6 {
            vel_cov[urt(i, i)] = unknown;
        }
        let quality = match s.quality {
            Quality::Valid => 100,
            Quality::DeadReckoning => 50,
            Quality::Invalid => -1,
        };
        Ok(ODOMETRY_DATA {
            time_usec: pose.exposure_us,
            x: n as f32,
            y: e as f32,
            z: d as f32,
            q: q.map(|v| v as f32),
            vx: v_body[0] as f32,
            vy: v_body[1] as f32,
            vz: v_body[2] as f32,
            rollspeed: f32::NAN,
            pitchspeed: f32::NAN,
            yawspeed: f32::NAN,
            pose_covariance: pose_cov,
            velocity_covariance: vel_cov,
            frame_id: profile.pose_frame(),
            child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
            reset_counter: (pose.resets % 256) as u8,
            estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_VISION,
            quality,
        })
    }

    /// ODOMETRY, framed.
    pub fn odometry(&mut self, pose: &Pose) -> Result<Vec<u8>, MavError> {
        let m = self.odometry_message(pose)?;
        Ok(self.frame(&MavMessage::ODOMETRY(m)))
    }

    /// GLOBAL_POSITION_SENSOR for PX4's auxiliary global position (EKF2_AGP0_*): `time_usec`
    /// the transmission, `processing_time` from the exposure to `now_us` (both ours, µs), `eph`
    /// the conservative horizontal σ, `epv` the altitude's σ, source VISION; flagged unhealthy
    /// while lost.
    pub fn global_position(&mut self, pose: &Pose, now_us: u64) -> Result<Vec<u8>, MavError> {
        let s = &pose.solution;
        s.validate()?;
        let processing = now_us.saturating_sub(pose.exposure_us).min(u64::from(u32::MAX)) as u32;
        let flags = if s.quality == Quality::Invalid {
            GlobalPositionFlags::GLOBAL_POSITION_UNHEALTHY
        } else {
            GlobalPositionFlags::empty()
        };
        let msg = MavMessage::GLOBAL_POSITION_SENSOR(GLOBAL_POSITION_SENSOR_DATA {
            time_usec: now_us,
            processing_time: processing,
            lat: degrees_e7(s.lat_deg),
            lon: degrees_e7(s.lon_deg),
            alt_ellipsoid: f32::NAN,
            alt: s.alt_msl_m as f32,
            eph: sigma_max(&s.cov_ne) as f32,
            epv: s.var_alt.sqrt() as f32,
            target_system: self.config.target_system,
            target_component: 0,
            id: self.config.sensor_id,
            source: GlobalPositionSrc::GLOBAL_POSITION_SRC_VISION,
            flags,
        });
        Ok(self.frame(&msg))
    }

    /// GPS_INPUT (#232) for ArduPilot's MAVLink GPS (`GPS1_TYPE` = 14), as its
    /// `AP_GPS_MAV::handle_msg` reads it: fix type 3 with an altitude, 2 without (the altitude
    /// then ignored), none while lost; lat/lon degE7; HDOP (and VDOP) the σ over 1 m, as in
    /// NMEA; the velocity north and east (vertical ignored: not estimated); `horiz_accuracy`
    /// the conservative horizontal σ, `speed_accuracy` the velocity's, `vert_accuracy` the
    /// altitude's (ignored when unknown); `yaw` the heading in cdeg, 36000 for north (0 means
    /// "no yaw" to ArduPilot); `time_week` and `time_week_ms` the exposure in GPS time (UTC +
    /// [`GPS_UTC_LEAP_S`]), which ArduPilot jitter-corrects; `time_usec` the exposure on our
    /// clock; 10 satellites, a stand-in for its arming checks as in NMEA.
    pub fn gps_input(&mut self, pose: &Pose) -> Result<Vec<u8>, MavError> {
        let s = &pose.solution;
        s.validate()?;
        let gps_s = s.utc_s - GPS_EPOCH_UNIX_S + GPS_UTC_LEAP_S;
        if !(gps_s.is_finite() && gps_s >= 0.0) {
            return Err(MavError::Pose {
                field: "solution.utc_s",
                value: s.utc_s.to_string(),
                reason: "must be after the GPS epoch, 1980-01-06",
            });
        }
        let week = (gps_s / SECONDS_PER_WEEK).floor();
        let week_ms =
            ((gps_s - week * SECONDS_PER_WEEK) * 1000.0).round().min(SECONDS_PER_WEEK * 1000.0 - 1.0);
        let mut ignore = GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_VEL_VERT;
        let has_alt = s.alt_msl_m.is_finite();
        if !has_alt {
            ignore |= GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_ALT;
        }
        let sigma_alt = s.var_alt.sqrt();
        if !sigma_alt.is_finite() {
            ignore |= GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_VDOP
                | GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY;
        }
        let speed_sigma = sigma_max(&pose.cov_vel_ne);
        if !speed_sigma.is_finite() {
            ignore |= GpsInputIgnoreFlags::GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY;
        }
        let fix_type = match (s.quality, has_alt) {
            (Quality::Invalid, _) => GpsFixType::GPS_FIX_TYPE_NO_FIX,
            (_, true) => GpsFixType::GPS_FIX_TYPE_3D_FIX,
            (_, false) => GpsFixType::GPS_FIX_TYPE_2D_FIX,
        };
        let sigma = sigma_max(&s.cov_ne);
        let cdeg = (s.heading_rad.rem_euclid(std::f64::consts::TAU).to_degrees() * 100.0).round() as u16;
        let or_zero = |v: f64| if v.is_finite() { v as f32 } else { 0.0 };
        let msg = MavMessage::GPS_INPUT(GPS_INPUT_DATA {
            time_usec: pose.exposure_us,
            time_week_ms: week_ms as u32,
            lat: degrees_e7(s.lat_deg),
            lon: degrees_e7(s.lon_deg),
            alt: or_zero(s.alt_msl_m),
            hdop: sigma as f32,
            vdop: or_zero(sigma_alt),
            vn: s.vel_n as f32,
            ve: s.vel_e as f32,
            vd: 0.0,
            speed_accuracy: or_zero(speed_sigma),
            horiz_accuracy: sigma as f32,
            vert_accuracy: or_zero(sigma_alt),
            ignore_flags: ignore,
            time_week: week as u16,
            gps_id: 0,
            fix_type,
            satellites_visible: 10,
            yaw: if cdeg == 0 || cdeg >= 36000 { 36000 } else { cdeg },
        });
        Ok(self.frame(&msg))
    }

    /// COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL to the autopilot (component 1): message `id`
    /// every `interval_us` (−1 stops it).
    pub fn set_message_interval(&mut self, id: u32, interval_us: f32) -> Vec<u8> {
        self.frame(&MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: id as f32,
            param2: interval_us,
            param3: 0.0,
            param4: 0.0,
            param5: 0.0,
            param6: 0.0,
            param7: 0.0,
            command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            target_system: self.config.target_system,
            target_component: 1,
            confirmation: 0,
        }))
    }

    /// TIMESYNC: the answer to a request (`tc1` 0) is ours now in ns as `tc1`, their `ts1`
    /// echoed; a request of ours carries `tc1` 0 and our time in ns as `ts1`.
    pub fn timesync(&mut self, tc1: i64, ts1: i64, target_system: u8, target_component: u8) -> Vec<u8> {
        self.frame(&MavMessage::TIMESYNC(TIMESYNC_DATA { tc1, ts1, target_system, target_component }))
    }

    /// COMMAND_ACK of `command` with `result`, to its sender.
    pub fn command_ack(
        &mut self,
        command: MavCmd,
        result: MavResult,
        target_system: u8,
        target_component: u8,
    ) -> Vec<u8> {
        self.frame(&MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command,
            result,
            progress: 0,
            result_param2: 0,
            target_system,
            target_component,
        }))
    }
}

/// The GPS epoch, 1980-01-06 00:00:00 UTC, in Unix seconds.
pub const GPS_EPOCH_UNIX_S: f64 = 315_964_800.0;
/// GPS time less UTC, s: 18 since 2017-01-01, the last leap second (IERS Bulletin C has
/// announced none since).
pub const GPS_UTC_LEAP_S: f64 = 18.0;
const SECONDS_PER_WEEK: f64 = 604_800.0;

/// Degrees as the int32 degE7 that MAVLink carries, rounded to the nearest.
pub fn degrees_e7(deg: f64) -> i32 {
    (deg * 1e7).round() as i32
}

/// The autopilot clock's offset from ours, from TIMESYNC round trips: each answer to a
/// request of ours (sent at `ts1`, answered with their `tc1`, back at `now`) gives
/// offset = tc1 − (ts1 + now)/2, exact when the two legs take equally long. The sample with
/// the shortest round trip of the last [`TimeSync::WINDOW`] is kept, since queueing only
/// lengthens one leg.
#[derive(Debug, Clone, Default)]
pub struct TimeSync {
    samples: std::collections::VecDeque<(i64, i64)>, // (round trip, offset), ns
}

impl TimeSync {
    pub const WINDOW: usize = 16;

    /// One answer: `ts1` and `now` ours, `tc1` theirs, all ns. Returns the offset now held, ns.
    pub fn answer(&mut self, ts1: i64, tc1: i64, now: i64) -> Option<i64> {
        let rtt = now - ts1;
        // Not an answer to a request of ours: a round trip backwards or over 10 s.
        if !(0..=10_000_000_000).contains(&rtt) || tc1 <= 0 {
            return self.offset_ns();
        }
        if self.samples.len() == Self::WINDOW {
            self.samples.pop_front();
        }
        self.samples.push_back((rtt, tc1 - ts1 - rtt / 2));
        self.offset_ns()
    }

    /// Their clock − ours, ns, from the shortest round trip held.
    pub fn offset_ns(&self) -> Option<i64> {
        self.samples.iter().min_by_key(|(rtt, _)| *rtt).map(|(_, off)| *off)
    }

    /// The shortest round trip held, ns.
    pub fn round_trip_ns(&self) -> Option<i64> {
        self.samples.iter().map(|(rtt, _)| *rtt).min()
    }
}
