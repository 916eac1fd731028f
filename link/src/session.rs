//! One MAVLink link to an autopilot: the transport (UDP in or out, TCP, serial), the inbound
//! parser and the autopilot's state, the outgoing encoder, and the periodic duties: HEARTBEAT at
//! 1 Hz, a TIMESYNC request at 1 Hz, every TIMESYNC request of the autopilot answered, the
//! telemetry streams requested with MAV_CMD_SET_MESSAGE_INTERVAL once the autopilot is heard,
//! and the EKF origin before the first position.
//!
//! [`MavLink::poll`] never blocks: call it often (each estimate, and from a timer); it reads
//! whatever has arrived. [`MavLink::send_pose`] sends one estimate.

use crate::autopilot::{AutopilotState, Reply};
use crate::inbound::{Counters, Parser, Received};
use crate::mav::{Encoder, MavConfig, MavError, Origin, Pose, Profile};
use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs, UdpSocket};
use std::time::{Duration, Instant};

/// Where the autopilot is, in MAVProxy's spelling.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Endpoint {
    /// `udpout:HOST:PORT`: we send to it from an ephemeral port; its replies come back there.
    UdpOut(String),
    /// `udpin:HOST:PORT`: we listen there and answer whoever sent last.
    UdpIn(String),
    /// `tcp:HOST:PORT`: a TCP client.
    Tcp(String),
    /// `serial:PATH:BAUD` (or `PATH:BAUD`, `PATH` at 57600).
    Serial(String, u32),
}

impl std::str::FromStr for Endpoint {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = |why: &str| {
            format!(
                "link endpoint {s:?}: {why} (udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT or serial:PATH:BAUD)"
            )
        };
        let host_port = |rest: &str| -> Result<String, String> {
            let (h, p) = rest.rsplit_once(':').ok_or_else(|| bad("no port"))?;
            p.parse::<u16>().map_err(|_| bad("the port is not a number from 0 to 65535"))?;
            if h.is_empty() {
                return Err(bad("no host"));
            }
            Ok(rest.to_string())
        };
        if let Some(r) = s.strip_prefix("udpout:") {
            return Ok(Endpoint::UdpOut(host_port(r)?));
        }
        if let Some(r) = s.strip_prefix("udpin:") {
            return Ok(Endpoint::UdpIn(host_port(r)?));
        }
        if let Some(r) = s.strip_prefix("tcp:") {
            return Ok(Endpoint::Tcp(host_port(r)?));
        }
        let r = s.strip_prefix("serial:").unwrap_or(s);
        if !r.starts_with('/') && !r.to_ascii_uppercase().starts_with("COM") {
            return Err(bad("unknown kind"));
        }
        match r.rsplit_once(':') {
            Some((path, baud)) => {
                let b = baud.parse::<u32>().map_err(|_| bad("the baud rate is not a number"))?;
                if b == 0 {
                    return Err(bad("the baud rate is 0"));
                }
                Ok(Endpoint::Serial(path.to_string(), b))
            }
            None => Ok(Endpoint::Serial(r.to_string(), 57_600)),
        }
    }
}

enum Transport {
    /// `fixed`: udpout's destination; else (udpin) the last sender.
    Udp {
        socket: UdpSocket,
        peer: Option<SocketAddr>,
        fixed: bool,
    },
    Tcp(TcpStream),
    Serial(Box<dyn serialport::SerialPort>),
}

fn resolve(addr: &str) -> std::io::Result<SocketAddr> {
    addr.to_socket_addrs()?
        .next()
        .ok_or_else(|| std::io::Error::new(ErrorKind::NotFound, format!("{addr}: no address")))
}

impl Transport {
    fn open(e: &Endpoint) -> std::io::Result<Transport> {
        Ok(match e {
            Endpoint::UdpOut(a) => {
                let peer = resolve(a)?;
                let bind: SocketAddr =
                    if peer.is_ipv4() { "0.0.0.0:0" } else { "[::]:0" }.parse().expect("literal");
                let socket = UdpSocket::bind(bind)?;
                socket.set_nonblocking(true)?;
                Transport::Udp { socket, peer: Some(peer), fixed: true }
            }
            Endpoint::UdpIn(a) => {
                let socket = UdpSocket::bind(resolve(a)?)?;
                socket.set_nonblocking(true)?;
                Transport::Udp { socket, peer: None, fixed: false }
            }
            Endpoint::Tcp(a) => {
                let s = TcpStream::connect_timeout(&resolve(a)?, Duration::from_secs(5))?;
                s.set_nodelay(true)?;
                s.set_nonblocking(true)?;
                Transport::Tcp(s)
            }
            Endpoint::Serial(path, baud) => Transport::Serial(
                serialport::new(path, *baud)
                    .timeout(Duration::from_millis(0))
                    .open()
                    .map_err(|err| std::io::Error::other(format!("{path}: {err}")))?,
            ),
        })
    }

    /// Sends one frame; a UDP link that has heard no one yet (udpin) drops it, counted by the
    /// caller.
    fn send(&mut self, bytes: &[u8]) -> std::io::Result<bool> {
        match self {
            Transport::Udp { socket, peer, .. } => match peer {
                Some(p) => match socket.send_to(bytes, *p) {
                    Ok(_) => Ok(true),
                    // Nobody listening yet (ICMP port unreachable) or a full buffer: dropped.
                    Err(e) if matches!(e.kind(), ErrorKind::ConnectionRefused | ErrorKind::WouldBlock) => {
                        Ok(false)
                    }
                    Err(e) => Err(e),
                },
                None => Ok(false),
            },
            Transport::Tcp(s) => write_all_nonblocking(s, bytes).map(|_| true),
            Transport::Serial(s) => write_all_nonblocking(s, bytes).map(|_| true),
        }
    }

    /// What has arrived: bytes appended to `buf`; whether they are one datagram.
    fn recv(&mut self, buf: &mut [u8]) -> std::io::Result<Option<(usize, bool)>> {
        let r = match self {
            Transport::Udp { socket, peer, fixed } => match socket.recv_from(buf) {
                Ok((n, from)) => {
                    if !*fixed {
                        *peer = Some(from);
                    }
                    return Ok(Some((n, true)));
                }
                Err(e) => Err(e),
            },
            Transport::Tcp(s) => s.read(buf),
            Transport::Serial(s) => s.read(buf),
        };
        match r {
            Ok(0) => Err(std::io::Error::new(ErrorKind::UnexpectedEof, "the autopilot closed the link")),
            Ok(n) => Ok(Some((n, false))),
            Err(e)
                if matches!(
                    e.kind(),
                    ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted
                ) =>
            {
                Ok(None)
            }
            Err(e) if e.kind() == ErrorKind::ConnectionRefused => Ok(None),
            Err(e) => Err(e),
        }
    }
}

/// A serial port at `baud` (8N1) to write to: NMEA to an autopilot's GPS input, for example.
pub fn open_serial_writer(path: &str, baud: u32) -> std::io::Result<Box<dyn Write + Send>> {
    let port = serialport::new(path, baud)
        .timeout(Duration::from_millis(500))
        .open()
        .map_err(|err| std::io::Error::other(format!("{path}: {err}")))?;
    Ok(Box::new(port))
}

fn write_all_nonblocking(w: &mut impl Write, mut bytes: &[u8]) -> std::io::Result<()> {
    let deadline = Instant::now() + Duration::from_millis(50);
    while !bytes.is_empty() {
        match w.write(bytes) {
            Ok(0) => return Err(std::io::Error::new(ErrorKind::WriteZero, "the link took no bytes")),
            Ok(n) => bytes = &bytes[n..],
            Err(e)
                if matches!(
                    e.kind(),
                    ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted
                ) =>
            {
                if Instant::now() > deadline {
                    return Err(std::io::Error::new(ErrorKind::TimedOut, "the link did not drain for 50 ms"));
                }
                std::thread::sleep(Duration::from_micros(200));
            }
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

/// Which profile the link speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ProfileChoice {
    Fixed(Profile),
    /// The one the autopilot's HEARTBEAT names; poses wait (counted) until it is heard.
    Auto,
}

/// The link's options.
#[derive(Debug, Clone)]
pub struct LinkConfig {
    pub endpoint: Endpoint,
    pub profile: ProfileChoice,
    /// Our ids (the autopilot's system id is learnt from its HEARTBEAT when heard).
    pub system_id: u8,
    pub component_id: u8,
    pub sensor_id: u8,
    /// MAVLink 2 signing, both ways: outgoing frames signed, incoming ones required to be.
    pub key: Option<[u8; 32]>,
    /// ArduPilot: GPS_INPUT with every pose, besides ODOMETRY (PX4 does not read it).
    pub gps_input: bool,
    /// ATTITUDE and ALTITUDE as requested of the autopilot, Hz.
    pub attitude_hz: f32,
    pub altitude_hz: f32,
}

impl LinkConfig {
    pub fn new(endpoint: Endpoint, profile: ProfileChoice) -> Self {
        Self {
            endpoint,
            profile,
            system_id: 1,
            component_id: crate::mav::COMPONENT_ID,
            sensor_id: 1,
            key: None,
            gps_input: false,
            attitude_hz: 50.0,
            altitude_hz: 10.0,
        }
    }
}

/// Reads a 32-byte signing key: 64 hex digits, or the 32 raw bytes, or anything else hashed
/// with SHA-256 (MAVProxy's `signing setup` passphrase convention).
pub fn read_key(path: &std::path::Path) -> Result<[u8; 32], String> {
    let bytes = std::fs::read(path).map_err(|e| format!("signing key {}: {e}", path.display()))?;
    let text = String::from_utf8_lossy(&bytes);
    let t = text.trim();
    if t.len() == 64 && t.bytes().all(|b| b.is_ascii_hexdigit()) {
        let mut k = [0u8; 32];
        for (i, k) in k.iter_mut().enumerate() {
            *k = u8::from_str_radix(&t[2 * i..2 * i + 2], 16).expect("hex checked");
        }
        return Ok(k);
    }
    if bytes.len() == 32 {
        return Ok(bytes.try_into().expect("32 bytes"));
    }
    if t.is_empty() {
        return Err(format!("signing key {}: the file is empty", path.display()));
    }
    use sha2::Digest;
    Ok(sha2::Sha256::digest(t.as_bytes()).into())
}

/// What the link did, for the run's report.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LinkStats {
    pub frames_sent: u64,
    pub poses_sent: u64,
    /// Poses not sent: no profile yet (auto, autopilot not heard), or no peer yet (udpin).
    pub poses_held: u64,
    pub frames_dropped: u64,
    pub timesync_answers_sent: u64,
    pub command_acks_sent: u64,
    pub inbound: Counters,
    /// When the autopilot's HEARTBEAT stopped for more than 3 s, and how often, our clock µs.
    pub link_losses: u64,
    pub first_link_loss_us: Option<u64>,
}

/// The link.
pub struct MavLink {
    transport: Transport,
    parser: Parser,
    state: AutopilotState,
    /// Speaks before the profile is known (HEARTBEAT, TIMESYNC are the same in both), so that a
    /// udpout peer hears us; `profile` is set once fixed or heard.
    encoder: Encoder,
    profile: Option<Profile>,
    config: LinkConfig,
    clock: Instant,
    next_heartbeat_us: u64,
    next_timesync_us: u64,
    streams_requested: bool,
    origin: Option<Origin>,
    was_alive: bool,
    stats: LinkStats,
    inbox: Vec<Received>,
    buf: Vec<u8>,
    lost: bool,
}

impl MavLink {
    /// Opens the transport; nothing is sent until [`MavLink::poll`].
    pub fn open(config: LinkConfig) -> std::io::Result<Self> {
        let transport = Transport::open(&config.endpoint)?;
        let profile = match config.profile {
            ProfileChoice::Fixed(p) => Some(p),
            ProfileChoice::Auto => None,
        };
        let encoder = Self::encoder_for(&config, profile.unwrap_or(Profile::Px4));
        Ok(Self {
            transport,
            parser: Parser::new(config.key),
            state: AutopilotState::new(config.system_id, config.component_id),
            encoder,
            profile,
            config,
            clock: Instant::now(),
            next_heartbeat_us: 0,
            next_timesync_us: 0,
            streams_requested: false,
            origin: None,
            was_alive: false,
            stats: LinkStats::default(),
            inbox: Vec::new(),
            buf: vec![0u8; 65_536],
            lost: false,
        })
    }

    fn encoder_for(config: &LinkConfig, p: Profile) -> Encoder {
        let mut c = MavConfig::new(p);
        c.system_id = config.system_id;
        c.component_id = config.component_id;
        c.sensor_id = config.sensor_id;
        c.signing = config.key.map(|k| (k, 0));
        Encoder::new(c)
    }

    /// This link's clock: µs since it was opened (monotonic). Exposure times go out on it.
    pub fn now_us(&self) -> u64 {
        self.clock.elapsed().as_micros() as u64
    }

    /// The link clock's reading of an instant.
    pub fn us_of(&self, at: Instant) -> u64 {
        at.saturating_duration_since(self.clock).as_micros() as u64
    }

    pub fn state(&self) -> &AutopilotState {
        &self.state
    }

    pub fn profile(&self) -> Option<Profile> {
        self.profile
    }

    pub fn stats(&self) -> LinkStats {
        LinkStats { inbound: self.parser.counters(), ..self.stats }
    }

    /// Whether the autopilot's HEARTBEAT came within 3 s.
    pub fn alive(&self) -> bool {
        self.state.alive(self.now_us())
    }

    /// Sets the EKF origin sent before the first position (default: the first pose's
    /// position and altitude).
    pub fn set_origin(&mut self, origin: Origin) {
        self.origin = Some(origin);
    }

    /// Marks the estimate lost (HEARTBEAT's status CRITICAL) or not.
    pub fn set_lost(&mut self, lost: bool) {
        self.lost = lost;
    }

    fn send(&mut self, frame: Vec<u8>) -> std::io::Result<()> {
        if self.transport.send(&frame)? {
            self.stats.frames_sent += 1;
        } else {
            self.stats.frames_dropped += 1;
        }
        Ok(())
    }

    /// Reads what has arrived and does the periodic duties. Returns the messages read (the
    /// autopilot's state is already updated from them).
    pub fn poll(&mut self) -> std::io::Result<&[Received]> {
        self.inbox.clear();
        let mut got = Vec::new();
        // At most 64 reads a poll, so that a flood cannot hold the caller.
        for _ in 0..64 {
            match self.transport.recv(&mut self.buf)? {
                Some((n, true)) => self.parser.datagram(&self.buf[..n], &mut got),
                Some((n, false)) => self.parser.push(&self.buf[..n], &mut got),
                None => break,
            }
        }
        let now = self.now_us();
        for r in &got {
            match self.state.handle(r, now) {
                Some(Reply::Timesync(a)) => {
                    let f = self.encoder.timesync(a.tc1, a.ts1, a.target_system, a.target_component);
                    self.send(f)?;
                    self.stats.timesync_answers_sent += 1;
                }
                Some(Reply::Ack { command, result, target_system, target_component }) => {
                    let f = self.encoder.command_ack(command, result, target_system, target_component);
                    self.send(f)?;
                    self.stats.command_acks_sent += 1;
                }
                None => {}
            }
        }
        self.inbox = got;
        if let Some(sys) = self.state.system_id {
            self.encoder.set_target_system(sys);
        }
        if self.profile.is_none()
            && let Some(p) = self.state.profile()
        {
            self.encoder.set_profile(p);
            self.profile = Some(p);
        }
        let alive = self.state.alive(now);
        if self.was_alive && !alive {
            self.stats.link_losses += 1;
            self.stats.first_link_loss_us.get_or_insert(now);
        }
        self.was_alive = alive;
        let enc = &mut self.encoder;
        let mut out = Vec::new();
        if now >= self.next_heartbeat_us {
            out.push(enc.heartbeat(self.lost));
            self.next_heartbeat_us = now + 1_000_000;
        }
        if now >= self.next_timesync_us {
            out.push(enc.timesync(0, now as i64 * 1000, 0, 0));
            self.next_timesync_us = now + 1_000_000;
        }
        if alive && !self.streams_requested {
            use ::mavlink::MessageData;
            use ::mavlink::dialects::common::{ALTITUDE_DATA, ATTITUDE_DATA, GLOBAL_POSITION_INT_DATA};
            let (att, alt) = (self.config.attitude_hz, self.config.altitude_hz);
            out.push(enc.set_message_interval(ATTITUDE_DATA::ID, 1e6 / att));
            out.push(enc.set_message_interval(ALTITUDE_DATA::ID, 1e6 / alt));
            out.push(enc.set_message_interval(GLOBAL_POSITION_INT_DATA::ID, 1e6 / alt));
            self.streams_requested = true;
        }
        for f in out {
            self.send(f)?;
        }
        Ok(&self.inbox)
    }

    /// Sends one estimate: the origin first if it has not gone out, then ODOMETRY (and for
    /// PX4 GLOBAL_POSITION_SENSOR; for ArduPilot GPS_INPUT if configured). A pose the encoder
    /// refuses is an error naming its field; with no profile yet (auto) it is held, counted.
    pub fn send_pose(&mut self, pose: &Pose) -> Result<(), LinkError> {
        let now = self.now_us();
        if self.profile.is_none() {
            self.stats.poses_held += 1;
            return Ok(());
        }
        let enc = &mut self.encoder;
        let mut out = Vec::new();
        if enc.origin_set().is_none() {
            let s = &pose.solution;
            let origin = self.origin.unwrap_or(Origin {
                lat_deg: s.lat_deg,
                lon_deg: s.lon_deg,
                alt_msl_m: if s.alt_msl_m.is_finite() { s.alt_msl_m } else { 0.0 },
            });
            out.extend(enc.origin(origin, now)?);
        }
        out.push(enc.odometry(pose)?);
        match enc.config().profile {
            Profile::Px4 => out.push(enc.global_position(pose, now)?),
            Profile::ArduPilot if self.config.gps_input => out.push(enc.gps_input(pose)?),
            Profile::ArduPilot => {}
        }
        for f in out {
            self.send(f).map_err(LinkError::Io)?;
        }
        self.stats.poses_sent += 1;
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error(transparent)]
    Pose(#[from] MavError),
    #[error("link: {0}")]
    Io(std::io::Error),
}
