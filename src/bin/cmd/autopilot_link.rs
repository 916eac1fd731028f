//! `pilotage run --mavlink`: the estimator on the wire to PX4 or ArduPilot (crate
//! pilotage-link), and the autopilot's telemetry back into the frames.
//!
//! The link runs on its own thread, polling every 2 ms: HEARTBEAT, TIMESYNC and the stream
//! requests keep their rates and a flood on the inbound side never stalls the navigator. The
//! navigator hands each estimate over a channel and reads the latest attitude, height and GNSS
//! reading from a shared view.

use pilotage_link::autopilot::{ExternalPosition, Height};
use pilotage_link::mav::{Origin, Pose, Profile};
use pilotage_link::session::{Endpoint, LinkConfig, LinkStats, MavLink, ProfileChoice};
use pilotage_link::{Quality, Solution};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(super) enum ProfileArg {
    Px4,
    Ardupilot,
    Auto,
}

/// What the navigator reads of the autopilot.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct View {
    /// Roll, pitch, rad, and the instant they arrived.
    pub attitude: Option<(f64, f64, Instant)>,
    pub height: Option<(Height, Instant)>,
    /// The latest GPS_RAW_INT with a fix: position, the receiver's σ if it states one, and the
    /// instant it arrived.
    pub gnss: Option<(pilotage::geo::LatLon, Option<f64>, Instant)>,
    pub profile: Option<Profile>,
    pub stats: LinkStats,
    pub heartbeats: u64,
    /// The latest operator's position fix accepted (MAV_CMD_EXTERNAL_POSITION_ESTIMATE), and
    /// the instant it arrived; the counts of those accepted and refused.
    pub external: Option<(ExternalPosition, Instant)>,
    pub external_accepted: u64,
    pub external_refused: u64,
}

pub(super) struct LinkThread {
    poses: Option<mpsc::Sender<Pose>>,
    view: Arc<Mutex<View>>,
    handle: Option<std::thread::JoinHandle<Result<(), String>>>,
    epoch: Instant,
}

impl LinkThread {
    pub(super) fn start(
        endpoint: &str,
        profile: ProfileArg,
        key: Option<&std::path::Path>,
        origin_alt_m: f64,
        gps_input: bool,
    ) -> Result<LinkThread, String> {
        let endpoint: Endpoint = endpoint.parse().map_err(|e| format!("--mavlink: {e}"))?;
        let choice = match profile {
            ProfileArg::Px4 => ProfileChoice::Fixed(Profile::Px4),
            ProfileArg::Ardupilot => ProfileChoice::Fixed(Profile::ArduPilot),
            ProfileArg::Auto => ProfileChoice::Auto,
        };
        let mut config = LinkConfig::new(endpoint.clone(), choice);
        config.gps_input = gps_input;
        config.key = key
            .map(pilotage_link::session::read_key)
            .transpose()
            .map_err(|e| format!("--mavlink-key: {e}"))?;
        let mut link = MavLink::open(config).map_err(|e| format!("--mavlink {endpoint:?}: {e}"))?;
        let epoch = Instant::now() - Duration::from_micros(link.now_us());
        let (tx, rx) = mpsc::channel::<Pose>();
        let view = Arc::new(Mutex::new(View::default()));
        let handle = {
            let view = Arc::clone(&view);
            std::thread::spawn(move || -> Result<(), String> {
                let mut origin_set = false;
                loop {
                    let at = |us: u64| epoch + Duration::from_micros(us);
                    link.poll().map_err(|e| format!("--mavlink: {e}"))?;
                    let s = link.state();
                    {
                        let mut v = view.lock().unwrap_or_else(|e| e.into_inner());
                        v.attitude = s.attitude.map(|a| (a.roll, a.pitch, at(a.at_us)));
                        v.height = s.height.map(|h| (h, at(h.at_us)));
                        v.gnss = s.gnss.filter(|g| g.fix_type as u8 >= 2).map(|g| {
                            (pilotage::geo::LatLon::from_deg(g.lat_deg, g.lon_deg), g.sigma_m, at(g.at_us))
                        });
                        v.profile = link.profile();
                        v.stats = link.stats();
                        v.heartbeats = s.heartbeats;
                        v.external = s.external_position.map(|x| (x, at(x.at_us)));
                        (v.external_accepted, v.external_refused) =
                            (s.external_positions, s.external_positions_refused);
                    }
                    loop {
                        match rx.try_recv() {
                            Ok(p) => {
                                if !origin_set {
                                    let sol = &p.solution;
                                    link.set_origin(Origin {
                                        lat_deg: sol.lat_deg,
                                        lon_deg: sol.lon_deg,
                                        alt_msl_m: origin_alt_m,
                                    });
                                    origin_set = true;
                                }
                                link.set_lost(p.solution.quality == Quality::Invalid);
                                link.send_pose(&p).map_err(|e| e.to_string())?;
                            }
                            Err(mpsc::TryRecvError::Empty) => break,
                            Err(mpsc::TryRecvError::Disconnected) => {
                                // The navigator is done: one last poll so that the last
                                // answers go out, then stop.
                                link.poll().map_err(|e| format!("--mavlink: {e}"))?;
                                view.lock().unwrap_or_else(|e| e.into_inner()).stats = link.stats();
                                return Ok(());
                            }
                        }
                    }
                    std::thread::sleep(Duration::from_millis(2));
                }
            })
        };
        Ok(LinkThread { poses: Some(tx), view, handle: Some(handle), epoch })
    }

    /// The link clock's reading of an instant, µs.
    pub(super) fn us_of(&self, at: Instant) -> u64 {
        at.saturating_duration_since(self.epoch).as_micros() as u64
    }

    pub(super) fn view(&self) -> View {
        *self.view.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub(super) fn send(&self, pose: Pose) {
        if let Some(tx) = &self.poses {
            let _ = tx.send(pose);
        }
    }

    /// Sends what is queued, stops the thread (it ends once the channel is closed and empty)
    /// and returns its last view.
    pub(super) fn finish(mut self) -> Result<View, String> {
        self.poses.take();
        if let Some(h) = self.handle.take() {
            h.join().map_err(|_| "--mavlink: the link thread stopped".to_string())??;
        }
        Ok(self.view())
    }
}

/// The pose of the navigator's estimate of the frame just stepped (its filter's, through
/// pilotage-link's `filter::pose`, the path a companion computer running the filter alone
/// takes), with the frame's roll and pitch, exposed at `exposure_us` on the link's clock and at
/// `utc_s` (s since the Unix epoch); the altitude the origin's plus the height change since the
/// start (the navigator estimates no altitude of its own: its variance is unknown).
pub(super) fn pose_of(
    nav: &pilotage::nav::Navigator,
    lost: bool,
    roll: f64,
    pitch: f64,
    alt_msl_m: f64,
    exposure_us: u64,
    utc_s: f64,
) -> Pose {
    let origin = nav.origin();
    let to_lat_lon = |n: f64, east: f64| {
        let p = origin.to_geodetic(pilotage::geo::Ned::new(n, east, 0.0)).latlon();
        (p.lat_deg(), p.lon_deg())
    };
    let frame = pilotage_link::filter::FrameInfo {
        exposure_us,
        utc_s,
        roll_rad: roll,
        pitch_rad: pitch,
        alt_msl_m,
        var_alt: f64::NAN,
        lost,
    };
    pilotage_link::filter::pose(nav.filter(), to_lat_lon, &frame)
}

/// The link's part of the run's report.
#[derive(Debug, Default, serde::Serialize)]
pub(super) struct MavlinkReport {
    pub profile: Option<String>,
    pub frames_sent: u64,
    pub poses_sent: u64,
    pub poses_held: u64,
    pub frames_dropped: u64,
    pub heartbeats_received: u64,
    pub timesync_answers_sent: u64,
    pub command_acks_sent: u64,
    /// Operator's position fixes (MAV_CMD_EXTERNAL_POSITION_ESTIMATE) accepted and refused by
    /// the link, and those the navigator reset to.
    pub external_positions_accepted: u64,
    pub external_positions_refused: u64,
    pub external_positions_applied: usize,
    pub link_losses: u64,
    /// The first loss of the autopilot's HEARTBEAT, s after the link opened.
    pub first_link_loss_s: Option<f64>,
    /// Frames whose roll and pitch, and whose height, came from the autopilot.
    pub frames_on_link_attitude: usize,
    pub frames_on_link_height: usize,
    pub frames_with_link_gnss: usize,
    pub inbound_bytes: u64,
    pub inbound_frames: u64,
    pub inbound_crc_errors: u64,
    pub inbound_unknown_ids: u64,
    pub inbound_garbage_bytes: u64,
    pub inbound_truncated: u64,
    pub inbound_bad_signatures: u64,
    pub inbound_unsigned_rejected: u64,
    pub inbound_sequence_gaps: u64,
}

impl MavlinkReport {
    pub(super) fn fill(&mut self, v: &View) {
        let s = &v.stats;
        self.profile = v.profile.map(|p| format!("{p:?}"));
        self.frames_sent = s.frames_sent;
        self.poses_sent = s.poses_sent;
        self.poses_held = s.poses_held;
        self.frames_dropped = s.frames_dropped;
        self.heartbeats_received = v.heartbeats;
        self.timesync_answers_sent = s.timesync_answers_sent;
        self.command_acks_sent = s.command_acks_sent;
        (self.external_positions_accepted, self.external_positions_refused) =
            (v.external_accepted, v.external_refused);
        self.link_losses = s.link_losses;
        self.first_link_loss_s = s.first_link_loss_us.map(|u| u as f64 * 1e-6);
        let c = &s.inbound;
        self.inbound_bytes = c.bytes;
        self.inbound_frames = c.frames;
        self.inbound_crc_errors = c.crc_errors;
        self.inbound_unknown_ids = c.unknown_ids;
        self.inbound_garbage_bytes = c.garbage_bytes;
        self.inbound_truncated = c.truncated;
        self.inbound_bad_signatures = c.bad_signatures;
        self.inbound_unsigned_rejected = c.unsigned_rejected;
        self.inbound_sequence_gaps = c.sequence_gaps;
    }
}

/// `pilotage run --nmea`: each estimate as one NMEA 0183 epoch (GGA, RMC, GST, GBS, GSA, VTG, HDT)
/// to a file, a PTY or a serial port, from a thread of its own so that a slow port never holds
/// the navigator: at most 16 epochs wait, and one that finds the queue full is dropped,
/// counted.
pub(super) struct NmeaThread {
    tx: Option<mpsc::SyncSender<Solution>>,
    handle: Option<std::thread::JoinHandle<Result<u64, String>>>,
    pub(super) dropped: u64,
}

impl NmeaThread {
    /// `target`: a path (a file, a PTY, a FIFO), or `PATH:BAUD` for a serial port set to that
    /// rate (8N1).
    pub(super) fn start(target: &str) -> Result<NmeaThread, String> {
        let mut w: Box<dyn std::io::Write + Send> = match target.rsplit_once(':') {
            Some((path, baud)) if baud.chars().all(|c| c.is_ascii_digit()) && !baud.is_empty() => {
                let b: u32 = baud
                    .parse()
                    .map_err(|_| format!("--nmea {target}: the baud rate {baud} is too large"))?;
                pilotage_link::session::open_serial_writer(path, b)
                    .map_err(|e| format!("--nmea {target}: {e}"))?
            }
            _ => Box::new(
                std::fs::OpenOptions::new()
                    .write(true)
                    .create(true)
                    .truncate(true)
                    .open(target)
                    .map_err(|e| format!("--nmea {target}: {e}"))?,
            ),
        };
        let nmea = pilotage_link::nmea::Nmea::default();
        let (tx, rx) = mpsc::sync_channel::<Solution>(16);
        let target = target.to_string();
        let handle = std::thread::spawn(move || -> Result<u64, String> {
            let mut written = 0u64;
            for s in rx {
                let text = nmea.epoch(&s).map_err(|e| format!("--nmea: {e}"))?;
                w.write_all(text.as_bytes())
                    .and_then(|_| w.flush())
                    .map_err(|e| format!("--nmea {target}: {e}"))?;
                written += 1;
            }
            Ok(written)
        });
        Ok(NmeaThread { tx: Some(tx), handle: Some(handle), dropped: 0 })
    }

    pub(super) fn send(&mut self, s: Solution) {
        if let Some(tx) = &self.tx
            && tx.try_send(s).is_err()
        {
            self.dropped += 1;
        }
    }

    /// Writes what waits and returns the epochs written.
    pub(super) fn finish(mut self) -> Result<u64, String> {
        self.tx.take();
        match self.handle.take() {
            Some(h) => h.join().map_err(|_| "--nmea: the writer stopped".to_string())?,
            None => Ok(0),
        }
    }
}
