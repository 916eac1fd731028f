use super::*;
use crate::autopilot_link::{LinkThread, MavlinkReport, NmeaThread, ProfileArg, pose_of};
use pilotage::nav::{CameraFrame, Estimate};
use std::collections::VecDeque;
use std::io::Write as _;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

#[derive(clap::Args)]
pub(super) struct RunArgs {
    /// The camera's recording: a folder with frames.csv (src/sensor/folder.rs), or a video
    /// file OpenCV decodes (src/sensor/video.rs); the telemetry and the calibration beside it
    /// (README "Run it on your own camera"; `pilotage sim` writes both kinds).
    #[arg(long)]
    pub(super) input: PathBuf,
    /// The camera's calibration file (OpenCV's YAML or JSON, or ROS's camera_info YAML).
    /// Default: calibration.yaml, .yml or .json in the folder, or beside the video.
    #[arg(long)]
    pub(super) calibration: Option<PathBuf>,
    /// The telemetry file (src/sensor/telemetry.rs). Default: telemetry.csv in the folder, or
    /// beside the video.
    #[arg(long)]
    pub(super) telemetry: Option<PathBuf>,
    /// A video's exposure times: a CSV file with a `t` column, one row per frame. Default: the
    /// video's name with the extension .csv.
    #[arg(long, conflicts_with = "fps")]
    pub(super) timestamps: Option<PathBuf>,
    /// A video's frame rate instead of its stamps, Hz: frame i is exposed at --t0 + i / FPS.
    #[arg(long, allow_hyphen_values = true)]
    pub(super) fps: Option<f64>,
    /// With --fps: the first frame's exposure time on the telemetry's clock, s.
    #[arg(long, default_value_t = 0.0, requires = "fps", allow_hyphen_values = true)]
    pub(super) t0: f64,
    /// The camera's mount, degrees forward from nadir.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub(super) tilt_deg: f64,
    /// Where the vehicle is at the first frame, `LAT,LON` in degrees. Default: the telemetry's
    /// first GNSS reading (the last fix before the outage).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub(super) start: Vec<f64>,
    /// The reference map the fixes are made on. Default: $PILOTAGE_DATA/tiles/wv2.
    #[arg(long, conflicts_with = "area")]
    pub(super) map: Option<PathBuf>,
    /// TOML configuration; its [nav] table applies (`pilotage config` prints the defaults).
    #[arg(long)]
    pub(super) config: Option<PathBuf>,
    /// The estimates' file (`-`: standard output).
    #[arg(long, default_value = "-")]
    pub(super) out: PathBuf,
    /// The estimates' format: `csv` (every field of an estimate), `tum` (x east, y north, z 0,
    /// the heading as a rotation about z: what `pilotage eval ape` and evo read) or `jsonl` (one
    /// JSON object per estimate, covariances and records included).
    #[arg(long, value_enum, default_value_t = OutFormat::Csv)]
    pub(super) format: OutFormat,
    /// Take the frames at their own pace (each at its exposure time after the first) instead
    /// of as fast as the navigator goes. Frames that arrive while the navigator is busy wait in
    /// a queue of --queue frames; when it is full, the oldest waiting frame is dropped, counted.
    #[arg(long)]
    pub(super) realtime: bool,
    /// The queue's length with --realtime, frames (at least 1).
    #[arg(long, default_value_t = 2)]
    pub(super) queue: usize,
    /// Stop after this many frames.
    #[arg(long)]
    pub(super) max_frames: Option<usize>,
    /// Live visual debugging in rerun: `spawn` (a viewer started for it), `connect [URL]` (a
    /// running viewer; default rerun+http://127.0.0.1:9876/proxy) or `save FILE` (.rrd).
    #[arg(long, num_args = 1..=2, value_names = ["MODE", "ARG"])]
    pub(super) rerun: Vec<String>,
    /// The run's report (counts, latency) as JSON to this file, besides the table on stderr.
    #[arg(long)]
    pub(super) report: Option<PathBuf>,
    /// Puts the estimates on a MAVLink 2 link to the autopilot (docs/integration.md):
    /// `udpout:HOST:PORT`, `udpin:HOST:PORT`, `tcp:HOST:PORT` or `serial:PATH:BAUD`. The
    /// autopilot's ATTITUDE and ALTITUDE then give the frames' roll, pitch and height, and its
    /// GPS_RAW_INT is compared with the estimate, never fused.
    #[arg(long)]
    pub(super) mavlink: Option<String>,
    /// The autopilot: `px4`, `ardupilot`, or `auto` (the one its HEARTBEAT names). `--profile`
    /// is the same flag.
    #[arg(long, alias = "profile", value_enum, default_value_t = ProfileArg::Auto, requires = "mavlink")]
    pub(super) mavlink_profile: ProfileArg,
    /// MAVLink 2 signing: the key file (64 hex digits, 32 raw bytes, or a passphrase hashed
    /// with SHA-256); outgoing frames are signed and only signed incoming ones read.
    #[arg(long, requires = "mavlink")]
    pub(super) mavlink_key: Option<PathBuf>,
    /// ArduPilot: GPS_INPUT besides ODOMETRY, each estimate as a MAVLink GPS for
    /// `GPS1_TYPE` = 14 (PX4 does not read GPS_INPUT).
    #[arg(long, requires = "mavlink")]
    pub(super) mavlink_gps_input: bool,
    /// Writes each estimate as NMEA 0183 (GGA, RMC, GST, GBS, GSA, VTG, HDT; docs/integration.md)
    /// for an autopilot that reads a GPS: a file or PTY path, or `PATH:BAUD` for a serial port.
    #[arg(long)]
    pub(super) nmea: Option<String>,
    /// The start's altitude above mean sea level, m (its ground's altitude plus its height):
    /// the MAVLink origin's altitude (default 0), and with the height gained since, the
    /// altitude of the positions sent (NMEA leaves it empty when not given).
    #[arg(long, allow_hyphen_values = true)]
    pub(super) start_alt_msl: Option<f64>,
    #[command(flatten)]
    pub(super) est: EstimatorArgs,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(super) enum OutFormat {
    Csv,
    Tum,
    Jsonl,
}

/// Set by SIGINT: the reader stops, the frames already read are navigated and written.
static INTERRUPTED: AtomicBool = AtomicBool::new(false);

#[cfg(unix)]
fn on_ctrl_c() {
    extern "C" fn handler(_: std::ffi::c_int) {
        INTERRUPTED.store(true, Ordering::SeqCst);
    }
    unsafe extern "C" {
        fn signal(sig: std::ffi::c_int, handler: extern "C" fn(std::ffi::c_int)) -> usize;
    }
    const SIGINT: std::ffi::c_int = 2;
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        signal(SIGINT, handler);
    }
}

#[cfg(not(unix))]
fn on_ctrl_c() {}

/// A bounded queue of frames that drops the oldest when full.
struct Queue {
    q: Mutex<(VecDeque<(CameraFrame, Instant)>, bool)>,
    ready: Condvar,
    room: Condvar,
    cap: usize,
}

impl Queue {
    /// Adds a frame (with the instant it arrived); returns whether one was dropped for it.
    fn push(&self, f: CameraFrame, at: Instant) -> bool {
        let mut g = self.q.lock().unwrap_or_else(|e| e.into_inner());
        let dropped = g.0.len() >= self.cap && g.0.pop_front().is_some();
        g.0.push_back((f, at));
        self.ready.notify_one();
        dropped
    }
    /// Adds a frame once there is room (as fast as possible: nothing is dropped).
    fn push_waiting(&self, f: CameraFrame) {
        let mut g = self.q.lock().unwrap_or_else(|e| e.into_inner());
        while g.0.len() >= self.cap {
            g = self.room.wait(g).unwrap_or_else(|e| e.into_inner());
        }
        g.0.push_back((f, Instant::now()));
        self.ready.notify_one();
    }
    fn close(&self) {
        self.q.lock().unwrap_or_else(|e| e.into_inner()).1 = true;
        self.ready.notify_all();
    }
    /// The oldest waiting frame; `None` once closed and empty.
    fn pop(&self) -> Option<(CameraFrame, Instant)> {
        let mut g = self.q.lock().unwrap_or_else(|e| e.into_inner());
        loop {
            if let Some(f) = g.0.pop_front() {
                self.room.notify_one();
                return Some(f);
            }
            if g.1 {
                return None;
            }
            g = self.ready.wait(g).unwrap_or_else(|e| e.into_inner());
        }
    }
}

/// The run's counts and latencies.
#[derive(Debug, Default, serde::Serialize)]
struct RunReport {
    input: PathBuf,
    frames_read: usize,
    estimates: usize,
    /// Frames the queue dropped (--realtime).
    dropped: usize,
    /// Frames whose image could not be read (named on stderr).
    unreadable: usize,
    /// Frames read on telemetry held over a gap.
    stale_telemetry: usize,
    /// The frames' stamps: intervals over 1.5 median ones (frames that never arrived), the
    /// longest interval, and the stamps' jitter about the median interval.
    timing: pilotage::sensor::FrameTiming,
    vo_failures: usize,
    fixes_requested: usize,
    /// Fixes the filter fused (accepted, or a reset to agreeing fixes).
    fixes_fused: usize,
    /// Map tiles a fix needed that could not be read (each named on stderr once), and the
    /// fixes refused for them.
    unreadable_map_tiles: Vec<PathBuf>,
    fixes_refused_unreadable_map: usize,
    /// With --area: frames whose height is outside the band of a fix source the run uses (the
    /// first is warned on stderr with the reason).
    frames_outside_area_band: usize,
    /// The largest factor on the odometry's covariance that the fixes' NIS set (`[nav]
    /// vo_noise_adapt_fixes`; 1: VO as consistent as it says); from 4 on (σ × 2) it is warned
    /// on stderr once.
    vo_noise_factor_max: f64,
    resets: u32,
    lost_frames: usize,
    /// GNSS readings compared with the estimate (never fused), those outside `[nav] gnss_gate`,
    /// the first of those, and the largest distance between a reading and its estimate, m.
    gnss_checked: usize,
    gnss_disagreed: usize,
    gnss_first_disagreement_t: Option<f64>,
    gnss_max_distance_m: f64,
    interrupted: bool,
    /// From a frame's arrival (read, or due at its exposure time with --realtime) to its
    /// estimate written, ms.
    latency_p50_ms: f64,
    latency_p99_ms: f64,
    latency_max_ms: f64,
    /// Estimates per second of wall time.
    rate_hz: f64,
    wall_s: f64,
    /// With --nmea: the epochs written, and those dropped because the port was behind.
    #[serde(skip_serializing_if = "Option::is_none")]
    nmea_epochs: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    nmea_dropped: Option<u64>,
    /// With --mavlink: what the link sent and read.
    #[serde(skip_serializing_if = "Option::is_none")]
    mavlink: Option<MavlinkReport>,
}

fn write_estimate(w: &mut dyn std::io::Write, f: OutFormat, e: &Estimate) -> std::io::Result<()> {
    match f {
        OutFormat::Csv => writeln!(
            w,
            "{:.6},{:.9},{:.9},{:.4},{:.4},{:.4},{:.4},{:.4},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:?},{},{},{},{},{}",
            e.t,
            e.estimate.lat.to_degrees(),
            e.estimate.lon.to_degrees(),
            e.estimate_ne.0,
            e.estimate_ne.1,
            e.velocity_ne.0,
            e.velocity_ne.1,
            e.yaw.to_degrees(),
            e.yaw_std.to_degrees(),
            e.position_cov[0][0],
            e.position_cov[0][1],
            e.position_cov[1][1],
            e.velocity_cov[0][0],
            e.velocity_cov[0][1],
            e.velocity_cov[1][1],
            e.health,
            e.resets,
            e.lost as u8,
            e.vo_failed as u8,
            e.gnss.map(|g| format!("{:.3}", g.distance_m)).unwrap_or_default(),
            e.gnss.map(|g| format!("{:.3}", g.d2)).unwrap_or_default(),
        ),
        OutFormat::Tum => {
            let pose = pilotage::eval::traj::Pose::planar(e.estimate_ne.0, e.estimate_ne.1, e.yaw);
            writeln!(w, "{}", pose.tum_row(e.t))
        }
        OutFormat::Jsonl => {
            let mut e = e.clone();
            e.vo_matches.clear();
            serde_json::to_writer(&mut *w, &e)?;
            writeln!(w)
        }
    }
}

const CSV_HEADER: &str = "t,lat_deg,lon_deg,north_m,east_m,vn_mps,ve_mps,heading_deg,heading_std_deg,cov_nn,cov_ne,cov_ee,vcov_nn,vcov_ne,vcov_ee,health,resets,lost,vo_failed,gnss_distance_m,gnss_d2";

pub(super) fn run(a: RunArgs) -> Result<(), Box<dyn std::error::Error>> {
    a.est.threads.apply();
    if a.queue == 0 {
        return Err("--queue 0: the queue holds at least one frame".into());
    }
    if !(a.tilt_deg.is_finite() && a.tilt_deg.abs() < 80.0) {
        return Err(format!("--tilt-deg {}: must be finite and within ±80°", a.tilt_deg).into());
    }
    let cfg = load_fly_config(a.config.as_deref())?;
    let area = a.est.area.as_deref().map(area_cmd::Area::open).transpose()?;
    let map_path = match &area {
        Some(ar) => ar.map_path(),
        None => a.map.clone().unwrap_or_else(|| pilotage::data_dir().join("tiles/wv2")),
    };
    let reference = pilotage::map::open(&map_path)?;
    let opts = pilotage::sensor::OpenOptions {
        calibration: a.calibration.clone(),
        telemetry: a.telemetry.clone(),
        stamps: match (&a.timestamps, a.fps) {
            (Some(p), _) => Some(pilotage::sensor::Stamps::File(p.clone())),
            (None, Some(fps)) => Some(pilotage::sensor::Stamps::Rate { fps, t0: a.t0 }),
            (None, None) => None,
        },
    };
    let mut recording = pilotage::sensor::Recording::open(&a.input, &opts)?;
    let camera = recording.camera(a.tilt_deg.to_radians());
    let timing = recording.timing();
    let start = match a.start.as_slice() {
        [] => recording.start().map(|(_, p)| p).ok_or_else(|| {
            format!(
                "{}: no GNSS reading (lat_deg, lon_deg) to start from: give --start LAT,LON",
                recording.telemetry_path().display()
            )
        })?,
        [la, lo] if la.is_finite() && lo.is_finite() && la.abs() <= 90.0 && lo.abs() <= 180.0 => {
            LatLon::from_deg(*la, *lo)
        }
        other => return Err(format!("--start {other:?}: give LAT,LON in degrees").into()),
    };
    let vo = odometry_source(a.est.vo, a.est.siamese_model.as_deref(), camera)?;
    let models = FixModels::load(&a.est, reference.as_ref(), &map_path, area.as_ref(), true)?;
    // The heights each fix source supports over the area, for this camera.
    let bands = match &area {
        Some(ar) => models
            .area_sources(a.est.fixes)
            .into_iter()
            .map(|(s, view)| {
                ar.card
                    .band(
                        &ar.dir,
                        s,
                        &camera.intrinsics,
                        area_cmd::search_px(&cfg.nav, &camera.intrinsics),
                        view,
                    )
                    .map(|b| (s.name(), b))
            })
            .collect::<Result<Vec<_>, _>>()?,
        None => Vec::new(),
    };
    let mut band_warned = false;
    let fixes = models.source(cfg.nav.retrieval_radius()).unwrap_or_else(|| {
        Box::new(pilotage::fix::ncc::NccFixSource { reference: reference.as_ref(), cfg: cfg.nav.ncc_fix() })
    });
    let mut out: Box<dyn std::io::Write> = if a.out.as_os_str() == "-" {
        Box::new(std::io::BufWriter::new(std::io::stdout().lock()))
    } else {
        Box::new(std::io::BufWriter::new(
            std::fs::File::create(&a.out).map_err(|e| format!("--out {}: {e}", a.out.display()))?,
        ))
    };
    match a.format {
        OutFormat::Csv => writeln!(out, "{CSV_HEADER}")?,
        OutFormat::Tum => writeln!(out, "# t x_east y_north z qx qy qz qw (local frame of the start)")?,
        OutFormat::Jsonl => {}
    }
    let sink = match a.rerun.iter().map(String::as_str).collect::<Vec<_>>().as_slice() {
        [] => None,
        ["spawn"] => Some(pilotage::viz::Sink::Spawn),
        ["connect"] => Some(pilotage::viz::Sink::Connect("rerun+http://127.0.0.1:9876/proxy".into())),
        ["connect", url] => Some(pilotage::viz::Sink::Connect(url.to_string())),
        ["save", file] => Some(pilotage::viz::Sink::Save(PathBuf::from(file))),
        other => {
            return Err(format!("--rerun {}: give spawn, connect [URL] or save FILE", other.join(" ")).into());
        }
    };
    let mut recorder = match &sink {
        Some(s) => Some(pilotage::viz::LiveRecorder::create(s, 0.0)?),
        None => None,
    };
    if let Some(alt) = a.start_alt_msl.filter(|v| !(v.is_finite() && v.abs() < 1.0e5)) {
        return Err(format!("--start-alt-msl {alt}: must be finite, within ±100 km").into());
    }
    if a.mavlink_gps_input && a.mavlink_profile == ProfileArg::Px4 {
        return Err(
            "--mavlink-gps-input: PX4 does not read GPS_INPUT (ArduPilot's GPS1_TYPE = 14 does)".into()
        );
    }
    let link = match &a.mavlink {
        Some(ep) => Some(LinkThread::start(
            ep,
            a.mavlink_profile,
            a.mavlink_key.as_deref(),
            a.start_alt_msl.unwrap_or(0.0),
            a.mavlink_gps_input,
        )?),
        None => None,
    };
    let mut nmea = a.nmea.as_deref().map(NmeaThread::start).transpose()?;
    let mut link_report = MavlinkReport::default();
    let (mut height0, mut last_gnss) = (None::<f64>, None::<Instant>);
    let (mut last_external, mut external) = (None::<Instant>, None);
    on_ctrl_c();
    let total = a.max_frames.map_or(recording.remaining(), |m| m.min(recording.remaining()));
    let queue = Arc::new(Queue {
        q: Mutex::new((VecDeque::new(), false)),
        ready: Condvar::new(),
        room: Condvar::new(),
        cap: a.queue,
    });
    let mut report = RunReport { input: a.input.clone(), timing, ..Default::default() };
    let t0 = Instant::now();
    let realtime = a.realtime;
    let (mut latencies, mut nav_err) = (Vec::with_capacity(total), None);
    let reader = {
        let queue = Arc::clone(&queue);
        std::thread::spawn(move || {
            let (mut dropped, mut read, mut first) = (0usize, 0usize, None::<(f64, Instant)>);
            while read < total && !INTERRUPTED.load(Ordering::SeqCst) {
                let Some(f) = recording.next() else { break };
                let f = match f {
                    Ok(f) => f,
                    Err(e) => {
                        eprintln!("pilotage run: {e} (skipped)");
                        continue;
                    }
                };
                read += 1;
                // With --realtime a frame is due its exposure time after the first one's arrival.
                let due = match (realtime, first) {
                    (true, Some((ft, at))) => {
                        let due = at + Duration::from_secs_f64((f.t - ft).max(0.0));
                        if let Some(wait) = due.checked_duration_since(Instant::now()) {
                            std::thread::sleep(wait);
                        }
                        due
                    }
                    _ => Instant::now(),
                };
                first.get_or_insert((f.t, due));
                if realtime {
                    dropped += queue.push(f, due) as usize;
                } else {
                    queue.push_waiting(f);
                }
            }
            queue.close();
            (read, dropped, recording.counts)
        })
    };
    let mut nav: Option<Box<pilotage::nav::Navigator>> = None;
    let mut fixes = Some(fixes);
    let mut vo = Some(vo);
    while let Some((mut frame, arrived)) = queue.pop() {
        if nav_err.is_some() {
            continue;
        }
        if let Some(l) = &link {
            // The autopilot's telemetry over the recording's: attitude up to 0.2 s old, height
            // up to 1 s, each GNSS reading once.
            let v = l.view();
            if let Some((roll, pitch, at)) = v.attitude
                && arrived.saturating_duration_since(at) <= Duration::from_millis(200)
            {
                (frame.telemetry.roll, frame.telemetry.pitch) = (roll, pitch);
                link_report.frames_on_link_attitude += 1;
            }
            if let Some((h, at)) = v.height
                && arrived.saturating_duration_since(at) <= Duration::from_secs(1)
            {
                frame.telemetry.height_m = h.m;
                link_report.frames_on_link_height += 1;
            }
            if let Some((position, sigma_m, at)) = v.gnss
                && last_gnss != Some(at)
            {
                let age_s = arrived.saturating_duration_since(at).as_secs_f64();
                frame.telemetry.gnss = Some(pilotage::sensor::GnssReading { position, age_s, sigma_m });
                last_gnss = Some(at);
                link_report.frames_with_link_gnss += 1;
            }
            if let Some((x, at)) = v.external
                && last_external != Some(at)
            {
                last_external = Some(at);
                external = Some(x);
            }
        }
        let (roll, pitch, height) = (frame.telemetry.roll, frame.telemetry.pitch, frame.telemetry.height_m);
        if let Some((name, why)) = bands.iter().find_map(|(n, b)| b.check(height).err().map(|w| (n, w))) {
            report.frames_outside_area_band += 1;
            if !band_warned {
                band_warned = true;
                eprintln!(
                    "pilotage run: warning: at t = {:.2} s the height {height} m is outside what the area supports for {name} fixes ({why}); counted in the report",
                    frame.t
                );
            }
        }
        if nav.is_none() {
            let heading = frame.telemetry.heading;
            match pilotage::nav::Navigator::new(
                cfg.nav,
                camera,
                fixes.take().unwrap(),
                start,
                heading,
                frame.t,
            ) {
                Ok(mut n) => {
                    if let Some(v) = vo.take().flatten() {
                        n.set_odometry(v);
                    }
                    nav = Some(Box::new(n));
                }
                Err(e) => {
                    nav_err = Some(e.to_string());
                    continue;
                }
            }
        }
        if let Some(x) = external.take() {
            // An operator's position fix: the filter reset there before this frame's step.
            let position = pilotage::geo::LatLon::from_deg(x.lat_deg, x.lon_deg);
            let o = nav.as_mut().expect("set above").reset_position(position, x.sigma_m);
            link_report.external_positions_applied += usize::from(o.changed_state());
        }
        let shown = recorder.as_ref().map(|_| frame.clone());
        let e = nav.as_mut().expect("set above").step(frame);
        if let (Some(r), Some(f)) = (recorder.as_mut(), &shown)
            && let Err(err) = r.estimate(f, &e)
        {
            nav_err = Some(format!("--rerun: {err}"));
            continue;
        }
        if let Err(err) = write_estimate(&mut out, a.format, &e) {
            nav_err = Some(format!("--out {}: {err}", a.out.display()));
            continue;
        }
        if link.is_some() || nmea.is_some() {
            let h0 = *height0.get_or_insert(height);
            let exposure_us = link.as_ref().map_or(0, |l| l.us_of(arrived));
            let alt = a.start_alt_msl.unwrap_or(0.0) + (height - h0);
            // The UTC of the frame's arrival: its exposure, as far as this computer knows.
            let utc = std::time::SystemTime::now() - arrived.elapsed();
            let utc_s = utc.duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64());
            let pose =
                pose_of(nav.as_ref().expect("set above"), e.lost, roll, pitch, alt, exposure_us, utc_s);
            if let Some(n) = nmea.as_mut() {
                let mut s = pose.solution;
                if a.start_alt_msl.is_none() {
                    s.alt_msl_m = f64::NAN;
                }
                n.send(s);
            }
            if let Some(l) = &link {
                l.send(pose);
            }
        }
        latencies.push(arrived.elapsed().as_secs_f64());
        if e.vo_noise_factor >= 4.0 && report.vo_noise_factor_max < 4.0 {
            eprintln!(
                "pilotage run: warning: at t = {:.2} s the map fixes disagree with VO by more than its covariance allows: VO's noise is now taken as {:.1}× its own (its σ × {:.1}); the error may grow faster between fixes",
                e.t,
                e.vo_noise_factor,
                e.vo_noise_factor.sqrt()
            );
        }
        report.vo_noise_factor_max = report.vo_noise_factor_max.max(e.vo_noise_factor);
        report.estimates += 1;
        report.vo_failures += e.vo_failed as usize;
        report.lost_frames += e.lost as usize;
        report.fixes_requested += e.fix.is_some() as usize;
        if let Some(pilotage::nav::FixSkip::MapUnreadable { path, reason }) =
            e.fix.as_ref().and_then(|f| f.skipped.as_ref())
        {
            report.fixes_refused_unreadable_map += 1;
            if !report.unreadable_map_tiles.contains(path) {
                eprintln!(
                    "pilotage run: warning: map tile {} is unreadable ({reason}); fixes that need it are refused",
                    path.display()
                );
                report.unreadable_map_tiles.push(path.clone());
            }
        }
        report.fixes_fused += e
            .delivered
            .iter()
            .filter(|r| {
                use pilotage::filters::FuseOutcome::{Accepted, Reset};
                matches!(r.outcome, Some(Accepted { .. } | Reset { .. }))
            })
            .count();
        report.resets = e.resets;
        if let Some(g) = e.gnss {
            report.gnss_checked += 1;
            report.gnss_max_distance_m = report.gnss_max_distance_m.max(g.distance_m);
            if !g.agrees {
                report.gnss_disagreed += 1;
                report.gnss_first_disagreement_t.get_or_insert(e.t);
            }
        }
    }
    out.flush().map_err(|e| format!("--out {}: {e}", a.out.display()))?;
    if let Some(r) = recorder {
        r.finish()?;
    }
    let (read, dropped, counts) = reader.join().map_err(|_| "the frame reader stopped")?;
    if let Some(n) = nmea.take() {
        let dropped = n.dropped;
        report.nmea_epochs = Some(n.finish()?);
        report.nmea_dropped = Some(dropped);
    }
    if let Some(l) = link {
        let v = l.finish()?;
        link_report.fill(&v);
        report.mavlink = Some(link_report);
    }
    if let Some(e) = nav_err {
        return Err(e.into());
    }
    report.frames_read = read;
    report.dropped = dropped;
    report.unreadable = counts.unreadable;
    report.stale_telemetry = counts.stale_telemetry;
    report.interrupted = INTERRUPTED.load(Ordering::SeqCst);
    report.wall_s = t0.elapsed().as_secs_f64();
    report.rate_hz = report.estimates as f64 / report.wall_s.max(1e-9);
    latencies.sort_by(f64::total_cmp);
    report.latency_p50_ms = 1e3 * pilotage::stats::nearest_rank_sorted(&latencies, 0.5);
    report.latency_p99_ms = 1e3 * pilotage::stats::nearest_rank_sorted(&latencies, 0.99);
    report.latency_max_ms = 1e3 * latencies.last().copied().unwrap_or(0.0);
    eprintln!(
        "pilotage run: {} frames read, {} estimates, {} dropped, {} unreadable, {} on stale telemetry{}\n\
         stamps: median interval {:.1} ms, {} gaps (longest {:.1} ms), jitter up to {:.1} ms\n\
         latency p50 {:.1} ms, p99 {:.1} ms, max {:.1} ms; {:.1} estimates/s; VO failed on {}, {} fixes fused of {} requested, {} resets{}",
        report.frames_read,
        report.estimates,
        report.dropped,
        report.unreadable,
        report.stale_telemetry,
        if report.interrupted { " (interrupted)" } else { "" },
        1e3 * timing.median_interval_s,
        timing.gaps,
        1e3 * timing.max_interval_s,
        timing.max_jitter_ms,
        report.latency_p50_ms,
        report.latency_p99_ms,
        report.latency_max_ms,
        report.rate_hz,
        report.vo_failures,
        report.fixes_fused,
        report.fixes_requested,
        report.resets,
        match (report.gnss_checked, report.gnss_first_disagreement_t) {
            (0, _) => String::new(),
            (n, None) => format!(
                "\nGNSS: {n} readings checked, all agree (largest distance {:.1} m)",
                report.gnss_max_distance_m
            ),
            (n, Some(t)) => format!(
                "\nGNSS: {} of {n} readings disagree with the estimate, the first at t = {t:.2} s (largest distance {:.1} m)",
                report.gnss_disagreed, report.gnss_max_distance_m
            ),
        }
    );
    if let Some(m) = &report.mavlink {
        eprintln!(
            "MAVLink ({}): {} estimates sent ({} held), {} frames out, {} heartbeats in, {} TIMESYNC answered, \
             {} link losses; in: {} frames, {} CRC errors, {} unknown ids, {} bad signatures, {} unsigned rejected, {} sequence gaps",
            m.profile.as_deref().unwrap_or("no profile"),
            m.poses_sent,
            m.poses_held,
            m.frames_sent,
            m.heartbeats_received,
            m.timesync_answers_sent,
            m.link_losses,
            m.inbound_frames,
            m.inbound_crc_errors,
            m.inbound_unknown_ids,
            m.inbound_bad_signatures,
            m.inbound_unsigned_rejected,
            m.inbound_sequence_gaps,
        );
    }
    if let Some(p) = &a.report {
        std::fs::write(p, serde_json::to_string_pretty(&report)?)
            .map_err(|e| format!("--report {}: {e}", p.display()))?;
    }
    if report.estimates == 0 {
        return Err(format!("{}: no frame could be navigated", a.input.display()).into());
    }
    Ok(())
}
