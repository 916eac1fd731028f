//! The pilotage command line.

use clap::{Parser, Subcommand};
use pilotage::eval::cross_date::{self, CrossDateConfig};
use pilotage::geo::{Geodetic, LatLon, LocalFrame, Ned};
use pilotage::map::{MapSource, RenderRequest, TilePyramid, XyzTiles};
use pilotage::viz::Marker;
use std::path::PathBuf;
use std::process::ExitCode;

#[path = "cmd/eval_fixes.rs"]
mod eval_fixes;
#[path = "cmd/eval_regress.rs"]
mod eval_regress;
#[path = "cmd/eval_vo.rs"]
mod eval_vo;
#[path = "cmd/index.rs"]
mod index_cmd;
#[path = "cmd/train.rs"]
mod train_cmd;

#[derive(Parser)]
#[command(
    name = "pilotage",
    version,
    about = "Navigate drones and boats without GNSS: visual odometry, map fixes and an EKF"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Render a camera frame from one date's tiles and find where it lies on the other date's
    /// tiles (cross-date map matching by gradient NCC). Works today.
    Locate(LocateArgs),
    /// Fly a route with no GNSS: feature VO + cross-date map fixes + the EKF, beside the
    /// VO-only and fixes-only baselines. Prints the summary; writes out/<run>/ (trajectory.csv,
    /// *.tum, fixes.csv, report.json, run.rrd). Default: the 6.3 km Longmont survey, camera on
    /// WorldView-3, reference map WorldView-2. Also trajectory.png.
    Fly(FlyArgs),
    /// Fly a route over a map: camera frames (through the camera model, with optional
    /// photometric effects), groundtruth.csv, groundtruth.tum (for evo), sensors.csv, run.toml.
    Sim(SimArgs),
    /// Train a network: `train siamese` (the VO network), `train retrieval` (the place
    /// descriptors for retrieval fixes), `train regress` (direct position regression).
    #[command(subcommand)]
    Train(train_cmd::TrainCmd),
    /// Descriptor indexes of reference maps for retrieval fixes: `index build`.
    #[command(subcommand)]
    Index(index_cmd::IndexCmd),
    /// Evaluation: `eval ape` / `eval rpe` (trajectory metrics that match evo, on TUM or KITTI
    /// files), `eval vo` (the three VO methods on held-out pairs), `eval fixes` (retrieval) and
    /// `eval regress` (direct regression).
    #[command(subcommand)]
    Eval(EvalCmd),
    /// Per-stage timing of a flight: the same flight as `fly` (same options), nothing recorded
    /// or written, then the real-time factor and each stage's time per call (mean, median,
    /// p95, max). Use a release build. The criterion benchmarks of single stages are
    /// `cargo bench` (docs/benchmarks.md).
    Bench(FlyArgs),
    /// Print the effective `pilotage fly` configuration as TOML: the defaults, or with
    /// --config FILE that file's values over them (a file for `fly --config`).
    Config(ConfigArgs),
}

#[derive(clap::Args)]
struct ConfigArgs {
    /// A configuration file to check and print merged over the defaults.
    #[arg(long)]
    config: Option<PathBuf>,
}

fn load_fly_config(path: Option<&std::path::Path>) -> Result<FlyConfig, Box<dyn std::error::Error>> {
    Ok(match path {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
            let c: FlyConfig = toml::from_str(&text).map_err(|e| format!("{}: {e}", p.display()))?;
            c.nav.validate().map_err(|e| format!("{}: {e}", p.display()))?;
            c
        }
        None => FlyConfig::default(),
    })
}

#[derive(clap::Args)]
struct FlyArgs {
    /// Route (.toml or .geojson). Default: fixtures/routes/survey.toml.
    #[arg(long)]
    route: Option<PathBuf>,
    /// The reference map the navigator fixes against. Default: $PILOTAGE_DATA/tiles/wv2.
    #[arg(long)]
    map: Option<PathBuf>,
    /// The map the simulated camera sees. Default: $PILOTAGE_DATA/tiles/wv3 (another date).
    #[arg(long)]
    camera_map: Option<PathBuf>,
    /// TOML configuration with optional tables [nav], [nav.filter], [nav.ncc], [trajectory],
    /// [sensors], [photometric], and `seed` (`pilotage config` prints the defaults).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output folder. Default: out/<route name>-<unix time>.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Stop after this many frames.
    #[arg(long)]
    max_frames: Option<usize>,
    /// Fly a recorded flight instead of simulating one: a folder in `pilotage sim`'s format
    /// (run.toml, groundtruth.csv, sensors.csv, frames/). --route, --camera-map and the
    /// [trajectory], [sensors], [photometric] settings then do not apply.
    #[arg(long, conflicts_with_all = ["route", "camera_map"])]
    dataset: Option<PathBuf>,
    /// Print report.json to stdout instead of the table.
    #[arg(long)]
    json: bool,
    /// Frame-to-frame odometry: `features` (ORB + refined homography, the default), `hybrid`
    /// (the Siamese network seeding and checking the features, falling back to it) or
    /// `siamese` (the network alone: for experiments; at 10 Hz the motion between frames,
    /// about 1% of the footprint, is below its noise and the estimate diverges).
    #[arg(long, value_enum, default_value_t = VoKind::Features)]
    vo: VoKind,
    /// The Siamese model for --vo hybrid / siamese. Default: fixtures/models/siamese.safetensors.
    #[arg(long)]
    siamese_model: Option<PathBuf>,
    /// Absolute fixes: `ncc` (the frame matched against the reference map around the estimate,
    /// the default), `retrieval` (descriptor retrieval within the filter's uncertainty, the
    /// whole map when lost, verified against the reference map), `regression` (the direct
    /// regression network alone, its calibrated covariance; no map is read for fixes) or
    /// `both` (retrieval, and the regression for the frames retrieval refuses). The networks
    /// need the frame to cover their 112 m view disc: 130 m AGL and up for the shipped models
    /// (fixtures/routes/survey_145m.toml).
    #[arg(long, value_enum, default_value_t = FixKind::Ncc)]
    fixes: FixKind,
    /// The model for --fixes regression/both: a regression head (NAME.safetensors) or a
    /// pair's card (NAME.json). Default: fixtures/models/regression-pair.json, the two heads
    /// read as one (docs/regression.md); fixtures/models/regression.safetensors is the single
    /// head.
    #[arg(long)]
    regression_model: Option<PathBuf>,
    /// The descriptor model for --fixes retrieval/both. Default:
    /// fixtures/models/retrieval.safetensors.
    #[arg(long)]
    retrieval_model: Option<PathBuf>,
    /// libtorch threads for the networks (--vo hybrid / siamese, --fixes retrieval /
    /// regression / both). Default 1, as the eval commands: their latencies are one core's,
    /// and two threads beside other work on a 2-core machine made a retrieval flight 1.9×
    /// slower (docs/benchmarks.md).
    #[arg(long, default_value_t = 1)]
    threads: i32,
    /// The index for --fixes retrieval/both (`pilotage index build`). Default: the one kept in
    /// $PILOTAGE_DATA/index/ for this map and model, built the first time (about a minute).
    #[arg(long)]
    index: Option<PathBuf>,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum FixKind {
    Ncc,
    Retrieval,
    Regression,
    Both,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum VoKind {
    Features,
    Hybrid,
    Siamese,
}

/// The odometry source of `pilotage fly --vo` for `camera` (`None`: the navigator's default).
fn odometry_source(
    kind: VoKind,
    model: Option<&std::path::Path>,
    camera: pilotage::camera::Camera,
) -> Result<Option<Box<dyn pilotage::vo::OdometrySource>>, Box<dyn std::error::Error>> {
    use pilotage::vo::{hybrid::HybridOdometry, siamese::SiameseOdometry};
    let path = model.map(PathBuf::from).unwrap_or_else(eval_vo::default_model);
    Ok(match kind {
        VoKind::Features => None,
        VoKind::Siamese => Some(Box::new(SiameseOdometry::load(&path, camera)?)),
        VoKind::Hybrid => Some(Box::new(HybridOdometry::load(&path, camera)?)),
    })
}

/// `pilotage fly --config` file: every table and field optional.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
struct FlyConfig {
    seed: u64,
    nav: pilotage::nav::NavConfig,
    trajectory: pilotage::sim::TrajectoryConfig,
    sensors: pilotage::sim::SensorConfig,
    photometric: pilotage::sim::Photometric,
}

impl Default for FlyConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            nav: Default::default(),
            trajectory: Default::default(),
            sensors: Default::default(),
            photometric: Default::default(),
        }
    }
}

fn fly(a: FlyArgs) -> Result<(), Box<dyn std::error::Error>> {
    fly_or_bench(a, false)
}

fn bench(a: FlyArgs) -> Result<(), Box<dyn std::error::Error>> {
    if a.out.is_some() {
        return Err("--out: bench writes nothing".into());
    }
    if cfg!(debug_assertions) {
        eprintln!("pilotage bench: this is a debug build; time a release build (cargo build --release)");
    }
    fly_or_bench(a, true)
}

/// `fly`, or with `bench` the same flight with nothing recorded or written and the stage
/// timing printed.
fn fly_or_bench(a: FlyArgs, bench: bool) -> Result<(), Box<dyn std::error::Error>> {
    use pilotage::camera::{Camera, Intrinsics};
    use pilotage::eval::flight::{self, Summary};
    use pilotage::nav::flight::FlightSetup;
    if a.threads < 1 {
        return Err(format!("--threads {}: must be at least 1", a.threads).into());
    }
    tch::set_num_threads(a.threads);
    let data = pilotage::data_dir();
    let route_path = a
        .route
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/routes/survey.toml"));
    let map_path = a.map.unwrap_or_else(|| data.join("tiles/wv2"));
    let cam_path = a.camera_map.unwrap_or_else(|| data.join("tiles/wv3"));
    let cfg = load_fly_config(a.config.as_deref())?;
    let reference = pilotage::map::open(&map_path)?;
    let camera = Camera::nadir(Intrinsics::from_hfov(320, 240, 60f64.to_radians())?);
    let dataset = match &a.dataset {
        Some(d) => Some(pilotage::sim::Dataset::open(d)?),
        None => None,
    };
    let camera_map = if dataset.is_none() { Some(pilotage::map::open(&cam_path)?) } else { None };
    let route = match &camera_map {
        Some(cm) => {
            let route = pilotage::sim::Route::load(&route_path)?;
            route.check_inside(&route_path, &cm.bounds(), &cm.name())?;
            route.check_inside(&route_path, &reference.bounds(), &reference.name())?;
            Some(route)
        }
        None => None,
    };
    let name = match &a.dataset {
        Some(d) => d.file_name().map_or("dataset".into(), |s| s.to_string_lossy().into_owned()),
        None => route_path.file_stem().map_or("route".into(), |s| s.to_string_lossy().into_owned()),
    };
    let out = a.out.unwrap_or_else(|| {
        let secs =
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
        PathBuf::from("out").join(format!("{name}-{secs}"))
    });
    if !bench {
        std::fs::create_dir_all(&out).map_err(|e| format!("{}: {e}", out.display()))?;
    }
    if !a.json {
        match (&a.dataset, &route, &camera_map) {
            (Some(d), _, _) => {
                eprintln!("flying the recording {}: fixes on {}", d.display(), reference.name())
            }
            (None, Some(r), Some(cm)) => eprintln!(
                "flying {} ({:.2} km): camera on {}, fixes on {}",
                route_path.display(),
                r.length() / 1e3,
                cm.name(),
                reference.name()
            ),
            _ => {}
        }
    }
    let pb = indicatif::ProgressBar::new(0);
    if a.json {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let fx = dataset.as_ref().map_or(camera.intrinsics.fx, |d| d.camera.intrinsics.fx);
    let mut recorder =
        if bench { None } else { Some(pilotage::viz::FlightRecorder::create(&out.join("run.rrd"), 1.0)?) };
    let mut rec_err = None;
    let observe = |f: &pilotage::sim::Frame, s: &pilotage::nav::Step, i: usize, n: usize| {
        pb.set_length(n as u64);
        pb.set_position(i as u64);
        if let Some(r) = recorder.as_mut()
            && rec_err.is_none()
            && let Err(e) = r.step(f, s, Some((reference.as_ref(), fx)))
        {
            rec_err = Some(e);
        }
    };
    let vo_camera = dataset.as_ref().map_or(camera, |d| d.camera);
    let vo = odometry_source(a.vo, a.siamese_model.as_deref(), vo_camera)?;
    let vo_name = vo.as_ref().map_or("features", |v| v.name());
    let regression_path = match a.fixes {
        FixKind::Ncc | FixKind::Retrieval => None,
        FixKind::Regression | FixKind::Both => Some(a.regression_model.clone().unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/models/regression-pair.json")
        })),
    };
    let regression = match &regression_path {
        None => None,
        Some(p) => Some(
            pilotage::fix::regression::Regression::load(p, Default::default())
                .map_err(|e| format!("--regression-model {}: {e}", p.display()))?,
        ),
    };
    if !matches!(a.fixes, FixKind::Retrieval | FixKind::Both)
        && let Some(flag) =
            [("--index", a.index.is_some()), ("--retrieval-model", a.retrieval_model.is_some())]
                .into_iter()
                .find_map(|(f, given)| given.then_some(f))
    {
        return Err(format!("{flag} is for --fixes retrieval or both").into());
    }
    if !matches!(a.fixes, FixKind::Regression | FixKind::Both) && a.regression_model.is_some() {
        return Err("--regression-model is for --fixes regression or both".into());
    }
    let retrieval = match a.fixes {
        FixKind::Retrieval | FixKind::Both => Some(index_cmd::retrieval_source(
            reference.as_ref(),
            &map_path,
            a.retrieval_model.as_deref(),
            a.index.as_deref(),
            a.json,
        )?),
        FixKind::Ncc | FixKind::Regression => None,
    };
    let plugins =
        pilotage::nav::Plugins { vo, regression: regression.as_ref(), retrieval: retrieval.as_ref() };
    let log = match (dataset, route, &camera_map) {
        (Some(d), _, _) => pilotage::nav::flight::fly_dataset(
            d,
            a.max_frames,
            cfg.nav,
            reference.as_ref(),
            plugins,
            observe,
        )?,
        (None, Some(route), Some(cm)) => {
            let setup = FlightSetup {
                route,
                camera,
                trajectory: cfg.trajectory,
                sensors: cfg.sensors,
                photometric: cfg.photometric,
                nav: cfg.nav,
                seed: cfg.seed,
                max_frames: a.max_frames,
            };
            pilotage::nav::flight::fly_with(&setup, cm.as_ref(), reference.as_ref(), plugins, observe)?
        }
        _ => return Err("no frame source".into()),
    };
    pb.finish_and_clear();
    if let Some(e) = rec_err {
        return Err(e.into());
    }
    if bench {
        let b = flight::Breakdown::of(&log).ok_or("the flight produced no frames")?;
        if a.json {
            println!("{}", serde_json::to_string_pretty(&b)?);
        } else {
            println!("{}", b.table());
        }
        return Ok(());
    }
    if let Some(r) = recorder {
        r.finish(&log)?;
    }
    let summary = Summary::of(&log).ok_or("the flight produced no frames")?;
    flight::write_trajectories(&log, &out).map_err(|e| format!("{}: {e}", out.display()))?;
    let report = serde_json::json!({
        "route": if a.dataset.is_some() { None } else { Some(&route_path) },
        "dataset": a.dataset,
        "camera_map": if a.dataset.is_some() { None } else { Some(&cam_path) },
        "reference_map": map_path,
        "odometry": vo_name,
        "regression_model": regression_path,
        "origin_deg": [log.origin_lat_deg, log.origin_lon_deg],
        "config": cfg,
        "summary": summary,
    });
    pilotage::plot::trajectory_png(&log, &out.join("trajectory.png"), 1600, 1000, 10.0)?;
    let json = serde_json::to_string_pretty(&report)?;
    std::fs::write(out.join("report.json"), &json).map_err(|e| format!("{}: {e}", out.display()))?;
    if a.json {
        println!("{json}");
    } else {
        println!("{}", summary.table());
        println!("wrote {}", out.display());
    }
    Ok(())
}

#[derive(Subcommand)]
enum EvalCmd {
    /// Absolute pose error (ATE), as `evo_ape`.
    Ape(TrajArgs),
    /// Relative pose error between poses --delta frames apart, as `evo_rpe`.
    Rpe(TrajArgs),
    /// Visual odometry: FeatureOdometry, the Siamese network and the hybrid side by side on
    /// pairs from the map's held-out region (clean, mixed and hard sets).
    Vo(eval_vo::EvalVoArgs),
    /// Retrieval fixes: held-out camera views of one date located on the other date's map with
    /// no prior (R@1/R@5, refined error, rejections, NIS, latency per stage).
    Fixes(eval_fixes::EvalFixesArgs),
    /// Direct regression fixes: test camera views of the date the network was not trained on
    /// (errors in m and as fractions, calibration table, reliability plot, loss comparison).
    Regress(eval_regress::EvalRegressArgs),
}

#[derive(clap::Args)]
struct TrajArgs {
    /// File format of both trajectories.
    #[arg(value_enum)]
    format: TrajFormat,
    /// Reference (ground truth) trajectory.
    reference: PathBuf,
    /// Estimated trajectory.
    estimate: PathBuf,
    /// SE(3) Umeyama alignment of the estimate onto the reference (evo's -a).
    #[arg(short = 'a', long)]
    align: bool,
    /// With --align, also correct the scale: Sim(3) (evo's -s).
    #[arg(short = 's', long)]
    correct_scale: bool,
    /// Pose relation: the translation (m) or the rotation angle (degrees).
    #[arg(short = 'r', long, value_enum, default_value_t = Relation::TransPart)]
    pose_relation: Relation,
    /// RPE: the pair distance, in --delta-unit.
    #[arg(short = 'd', long, default_value_t = 1.0)]
    delta: f64,
    /// RPE: the unit of --delta, f (frames) or m (metres of path).
    #[arg(short = 'u', long, default_value = "f", value_parser = ["f", "m"])]
    delta_unit: String,
    /// RPE: choose the pairs on the reference's path instead of the estimate's.
    #[arg(long)]
    pairs_from_reference: bool,
    /// Largest timestamp difference when associating TUM files, s (evo's default).
    #[arg(long, default_value_t = 0.01)]
    t_max_diff: f64,
    /// Print the statistics as one JSON object.
    #[arg(long)]
    json: bool,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum TrajFormat {
    Tum,
    Kitti,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum Relation {
    TransPart,
    AngleDeg,
}

fn eval_traj(cmd: EvalCmd) -> Result<(), Box<dyn std::error::Error>> {
    use pilotage::eval::traj::{self, Align, PoseRelation, Trajectory};
    let (is_rpe, a) = match cmd {
        EvalCmd::Ape(a) => (false, a),
        EvalCmd::Rpe(a) => (true, a),
        EvalCmd::Vo(a) => return eval_vo::run(a),
        EvalCmd::Fixes(a) => return eval_fixes::run(a),
        EvalCmd::Regress(a) => return eval_regress::run(a),
    };
    let read = |p: &PathBuf| match a.format {
        TrajFormat::Tum => Trajectory::read_tum(p),
        TrajFormat::Kitti => Trajectory::read_kitti(p),
    };
    let (r, e) = (read(&a.reference)?, read(&a.estimate)?);
    let (r, e) = match a.format {
        TrajFormat::Tum => traj::associate(&r, &e, a.t_max_diff)?,
        TrajFormat::Kitti => (r, e),
    };
    let align = match (a.align, a.correct_scale) {
        (false, false) => Align::None,
        (true, false) => Align::Se3,
        (_, true) => Align::Sim3,
    };
    let rel = match a.pose_relation {
        Relation::TransPart => PoseRelation::Translation,
        Relation::AngleDeg => PoseRelation::AngleDeg,
    };
    let delta = if a.delta_unit == "m" {
        traj::Delta::Meters(a.delta)
    } else if a.delta >= 1.0 && a.delta.fract() == 0.0 {
        traj::Delta::Frames(a.delta as usize)
    } else {
        return Err(format!("--delta {} must be a whole number of frames (or use -u m)", a.delta).into());
    };
    let res = if is_rpe {
        traj::rpe(&r, &e, rel, delta, a.pairs_from_reference, align)?
    } else {
        traj::ape(&r, &e, rel, align)?
    };
    let s = res.stats;
    if a.json {
        println!("{}", serde_json::to_string(&s)?);
    } else {
        let unit = if matches!(rel, PoseRelation::Translation) { "m" } else { "deg" };
        println!(
            "{} w.r.t. {} ({unit}), {} values{}",
            if is_rpe { format!("RPE (delta {} {})", a.delta, a.delta_unit) } else { "APE".into() },
            if matches!(rel, PoseRelation::Translation) { "translation part" } else { "rotation angle" },
            res.errors.len(),
            match align {
                Align::None => "",
                Align::Se3 => ", SE(3) Umeyama alignment",
                Align::Sim3 => ", Sim(3) Umeyama alignment",
            }
        );
        for (k, v) in [
            ("max", s.max),
            ("mean", s.mean),
            ("median", s.median),
            ("min", s.min),
            ("rmse", s.rmse),
            ("sse", s.sse),
            ("std", s.std),
        ] {
            println!("  {k:>6}  {v:.6}");
        }
    }
    Ok(())
}

#[derive(clap::Args)]
struct SimArgs {
    /// The map the camera sees: XYZ tile folder, .mbtiles or GeoTIFF.
    #[arg(long)]
    map: PathBuf,
    /// Route: .toml ([[waypoint]] lat_deg, lon_deg, alt_m, speed_mps) or .geojson LineString.
    #[arg(long)]
    route: PathBuf,
    /// Output folder (frames/, groundtruth.csv, groundtruth.tum).
    #[arg(long)]
    out: PathBuf,
    /// Stop after this many frames.
    #[arg(long)]
    max_frames: Option<usize>,
    /// Camera rate, Hz.
    #[arg(long, default_value_t = 10.0)]
    rate_hz: f64,
    #[arg(long, default_value_t = 320)]
    width: u32,
    #[arg(long, default_value_t = 240)]
    height: u32,
    /// Horizontal field of view, degrees.
    #[arg(long, default_value_t = 60.0)]
    hfov_deg: f64,
    /// Camera tilt forward from nadir, degrees.
    #[arg(long, default_value_t = 0.0)]
    tilt_deg: f64,
    /// Largest turn rate, °/s.
    #[arg(long, default_value_t = 30.0)]
    max_turn_rate_deg_s: f64,
    /// Wind crab angle (yaw minus course), degrees.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    crab_deg: f64,
    /// Roll/pitch oscillation amplitude, degrees.
    #[arg(long, default_value_t = 0.0)]
    oscillation_deg: f64,
    /// Cross-date mode: the map the navigator will use as its reference (for example the
    /// WorldView-2 tiles while the camera sees WorldView-3); recorded in run.toml.
    #[arg(long)]
    reference_map: Option<PathBuf>,
    /// Seed of the sensor noise and the photometric effects.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Photometric: Gaussian noise σ, grey levels.
    #[arg(long, default_value_t = 0.0)]
    noise_std: f64,
    /// Photometric: brightness offset, grey levels.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    brightness: f64,
    /// Photometric: contrast factor.
    #[arg(long, default_value_t = 1.0)]
    contrast: f64,
    /// Photometric: gamma.
    #[arg(long, default_value_t = 1.0)]
    gamma: f64,
    /// Photometric: motion blur along the image x axis, px.
    #[arg(long, default_value_t = 0.0)]
    blur_px: f64,
    /// Photometric: haze fraction 0..1.
    #[arg(long, default_value_t = 0.0)]
    haze: f64,
    /// Photometric: vignetting (corner darkening fraction) 0..1.
    #[arg(long, default_value_t = 0.0)]
    vignetting: f64,
    /// Photometric: number of cloud shadows per frame.
    #[arg(long, default_value_t = 0)]
    clouds: u32,
}

fn sim(a: SimArgs) -> Result<(), Box<dyn std::error::Error>> {
    use pilotage::camera::{Camera, Intrinsics, Pose};
    use pilotage::sim::{Route, Simulator, TrajectoryConfig};
    use std::io::Write as _;
    let map = pilotage::map::open(&a.map)?;
    let route = Route::load(&a.route)?;
    route.check_inside(&a.route, &map.bounds(), &map.name())?;
    let cfg = TrajectoryConfig {
        rate_hz: a.rate_hz,
        max_turn_rate_deg_s: a.max_turn_rate_deg_s,
        crab_deg: a.crab_deg,
        oscillation_deg: a.oscillation_deg,
        ..TrajectoryConfig::default()
    };
    let photo = pilotage::sim::Photometric {
        noise_std: a.noise_std,
        brightness: a.brightness,
        contrast: a.contrast,
        gamma: a.gamma,
        blur_px: a.blur_px,
        haze: a.haze,
        vignetting: a.vignetting,
        cloud_shadows: a.clouds,
        ..Default::default()
    };
    photo
        .validate()
        .map_err(|(field, value)| format!("--{}: {value} is out of range", field.replace('_', "-")))?;
    if let Some(r) = &a.reference_map {
        let reference = pilotage::map::open(r)?;
        route.check_inside(&a.route, &reference.bounds(), &reference.name())?;
    }

    let cam = Camera {
        intrinsics: Intrinsics::from_hfov(a.width, a.height, a.hfov_deg.to_radians())?,
        tilt: a.tilt_deg.to_radians(),
    };
    let simulator = Simulator::new(
        map.as_ref(),
        cam,
        &route,
        &cfg,
        pilotage::sim::SensorConfig::default(),
        photo,
        a.seed,
    )?;
    let total = simulator.remaining();
    let duration = total.saturating_sub(1) as f64 / a.rate_hz;
    let n = a.max_frames.unwrap_or(total).min(total);
    let frames = a.out.join("frames");
    std::fs::create_dir_all(&frames).map_err(|e| format!("cannot create {}: {e}", frames.display()))?;
    let csv_path = a.out.join("groundtruth.csv");
    let tum_path = a.out.join("groundtruth.tum");
    let mut csv = std::io::BufWriter::new(
        std::fs::File::create(&csv_path).map_err(|e| format!("{}: {e}", csv_path.display()))?,
    );
    let mut tum = std::io::BufWriter::new(
        std::fs::File::create(&tum_path).map_err(|e| format!("{}: {e}", tum_path.display()))?,
    );
    let sensors_path = a.out.join("sensors.csv");
    let mut sen = std::io::BufWriter::new(
        std::fs::File::create(&sensors_path).map_err(|e| format!("{}: {e}", sensors_path.display()))?,
    );
    writeln!(sen, "t,roll_deg,pitch_deg,baro_alt_m,compass_deg")?;
    writeln!(csv, "t,lat_deg,lon_deg,alt_m,roll_deg,pitch_deg,yaw_deg")?;
    writeln!(
        tum,
        "# t x_east y_north z_up qx qy qz qw (body FLU to local ENU; origin at the first waypoint)"
    )?;
    let pb = indicatif::ProgressBar::new(n as u64);
    for frame in simulator.take(n) {
        let f = frame?;
        let (i, s, r) = (f.index, f.truth, f.sensors);
        f.image.save_png(&frames.join(format!("{i:06}.png")))?;
        writeln!(
            sen,
            "{:.3},{:.4},{:.4},{:.3},{:.4}",
            r.t,
            r.roll.to_degrees(),
            r.pitch.to_degrees(),
            r.baro_alt,
            r.compass_heading.to_degrees()
        )?;
        writeln!(
            csv,
            "{:.3},{:.9},{:.9},{:.3},{:.4},{:.4},{:.4}",
            s.t,
            s.position.lat_deg(),
            s.position.lon_deg(),
            s.alt_agl,
            s.roll.to_degrees(),
            s.pitch.to_degrees(),
            s.yaw.to_degrees()
        )?;
        // ENU = C·NED, FLU = D·FRD with C, D proper rotations: R_enu_flu = C R_ned_frd D.
        let pose =
            Pose { position: s.position, altitude_agl: s.alt_agl, roll: s.roll, pitch: s.pitch, yaw: s.yaw };
        let r = pose.r_ned_body().into_inner();
        let c = nalgebra::Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0);
        let d = nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, -1.0, -1.0));
        let q = nalgebra::UnitQuaternion::from_matrix(&(c * r * d));
        writeln!(
            tum,
            "{:.3} {:.4} {:.4} {:.4} {:.9} {:.9} {:.9} {:.9}",
            s.t, s.ned.e, s.ned.n, -s.ned.d, q.i, q.j, q.k, q.w
        )?;
        pb.inc(1);
    }
    pb.finish_and_clear();
    let run = format!(
        "# Written by pilotage sim.\ncamera_map = {:?}\nreference_map = {:?}\nroute = {:?}\nseed = {}\nframes = {n}\nwidth = {}\nheight = {}\nhfov_deg = {}\ntilt_deg = {}\nrate_hz = {}\n",
        map.name(),
        a.reference_map.as_ref().map(|p| p.display().to_string()).unwrap_or_else(|| map.name()),
        a.route.display().to_string(),
        a.seed,
        a.width,
        a.height,
        a.hfov_deg,
        a.tilt_deg,
        a.rate_hz
    );
    std::fs::write(a.out.join("run.toml"), run)
        .map_err(|e| format!("{}: {e}", a.out.join("run.toml").display()))?;
    let km = route.length() / 1000.0;
    println!("route   {}  ({} waypoints, {km:.2} km)", a.route.display(), route.waypoints.len());
    println!(
        "flown   {} samples at {} Hz ({:.1} s); wrote {n} frames of {}×{} px",
        total, a.rate_hz, duration, a.width, a.height
    );
    println!(
        "output  {}/frames/, {}, {}, {}, run.toml",
        a.out.display(),
        csv_path.display(),
        tum_path.display(),
        sensors_path.display()
    );
    Ok(())
}

#[derive(clap::Args)]
struct LocateArgs {
    /// XYZ tiles the camera sees (default: $PILOTAGE_DATA/tiles/wv3, WorldView-3, Oct 2014).
    #[arg(long)]
    camera_map: Option<PathBuf>,
    /// XYZ tiles of the reference map (default: $PILOTAGE_DATA/tiles/wv2, WorldView-2, Jun 2014).
    #[arg(long)]
    map: Option<PathBuf>,
    /// True latitude of the frame centre, degrees (default: the centre of the common area).
    #[arg(long, allow_hyphen_values = true)]
    lat_deg: Option<f64>,
    /// True longitude of the frame centre, degrees.
    #[arg(long, allow_hyphen_values = true)]
    lon_deg: Option<f64>,
    /// Prior error north, m: where the navigator believes it is, relative to the truth.
    #[arg(long, default_value_t = 12.0, allow_hyphen_values = true)]
    prior_north_m: f64,
    /// Prior error east, m.
    #[arg(long, default_value_t = -15.0, allow_hyphen_values = true)]
    prior_east_m: f64,
    /// Ground resolution of the frame, m/px.
    #[arg(long, default_value_t = 0.5)]
    mpp: f64,
    /// Frame width, px.
    #[arg(long, default_value_t = 320)]
    width: u32,
    /// Frame height, px.
    #[arg(long, default_value_t = 240)]
    height: u32,
    /// Also run this many seeded random trials over the common area and print their statistics.
    #[arg(long, default_value_t = 0)]
    trials: usize,
    /// Seed of the random trials.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Folder for frame.png and reference.png (default: out/locate).
    #[arg(long)]
    out: Option<PathBuf>,
}

fn locate(a: LocateArgs) -> Result<(), Box<dyn std::error::Error>> {
    let data = pilotage::data_dir();
    let cam_dir = a.camera_map.unwrap_or_else(|| data.join("tiles/wv3"));
    let ref_dir = a.map.unwrap_or_else(|| data.join("tiles/wv2"));
    let cam = XyzTiles::open(&cam_dir)?;
    let reference = XyzTiles::open(&ref_dir)?;
    let cfg = CrossDateConfig { width: a.width, height: a.height, mpp: a.mpp, ..Default::default() };
    let truth = match (a.lat_deg, a.lon_deg) {
        (Some(lat), Some(lon)) => LatLon::try_from_deg(lat, lon)?,
        (None, None) => cross_date::common_area(&cam, &reference, 0.0).centre(),
        _ => return Err("give both --lat-deg and --lon-deg, or neither".into()),
    };
    if !a.prior_north_m.is_finite() || !a.prior_east_m.is_finite() {
        return Err(format!(
            "--prior-north-m {} / --prior-east-m {}: not finite",
            a.prior_north_m, a.prior_east_m
        )
        .into());
    }
    let lf = LocalFrame::new(Geodetic::new(truth.lat, truth.lon, 0.0));
    let prior = lf.to_geodetic(Ned::new(a.prior_north_m, a.prior_east_m, 0.0)).latlon();
    let trial = cross_date::run_trial(&cam, &reference, truth, prior, &cfg)?;

    let out = a.out.unwrap_or_else(|| PathBuf::from("out/locate"));
    std::fs::create_dir_all(&out).map_err(|e| format!("cannot create {}: {e}", out.display()))?;
    let frame = cam.render(&RenderRequest::north_up(truth, cfg.width, cfg.height, cfg.mpp))?;
    frame.save_png(&out.join("frame.png"))?;
    let ref_win = reference.render(&RenderRequest::north_up(
        prior,
        cfg.ncc.search_width,
        cfg.ncc.search_height,
        cfg.mpp,
    ))?;
    ref_win.save_png(&out.join("reference.png"))?;
    // Markers on the reference window (north-up, centred on the prior).
    let to_px = |n: f64, e: f64| {
        (
            (0.5 * (ref_win.width as f64 - 1.0) + e / cfg.mpp) as f32,
            (0.5 * (ref_win.height as f64 - 1.0) - n / cfg.mpp) as f32,
        )
    };
    let (tu, tv) = to_px(-trial.prior_error.n, -trial.prior_error.e);
    let (fu, fv) = to_px(trial.matched.offset_from_prior.n, trial.matched.offset_from_prior.e);
    let (pu, pv) = to_px(0.0, 0.0);
    let markers = [
        Marker { label: "truth", u: tu, v: tv, rgb: [40, 220, 40] },
        Marker { label: "prior", u: pu, v: pv, rgb: [240, 200, 0] },
        Marker { label: "found", u: fu, v: fv, rgb: [240, 40, 40] },
    ];
    let summary = format!("cross-date match: error {:.2} m, NCC {:.3}", trial.error_m(), trial.matched.score);
    pilotage::viz::record_match(&out.join("locate.rrd"), &frame, &ref_win, &markers, &summary)?;

    println!(
        "camera map    {}  (zoom {}-{}, native {:.3} m/px)",
        cam.name(),
        cam.min_zoom(),
        cam.max_zoom(),
        cam.native_resolution()
    );
    println!(
        "reference map {}  (zoom {}-{}, native {:.3} m/px)",
        reference.name(),
        reference.min_zoom(),
        reference.max_zoom(),
        reference.native_resolution()
    );
    println!(
        "frame         {}×{} px at {} m/px, north-up, rendered at the true position",
        cfg.width, cfg.height, cfg.mpp
    );
    println!("true position {truth}");
    println!("prior         {prior}  ({:.2} m off)", trial.prior_error.horizontal_norm());
    println!(
        "found         {}  (NCC {:.3}, peak ratio {:.2}, {:.1} ms)",
        trial.matched.position,
        trial.matched.score,
        trial.matched.peak_ratio(),
        trial.seconds * 1e3
    );
    println!(
        "error         {:.2} m  (north {:+.2} m, east {:+.2} m)",
        trial.error_m(),
        trial.error.n,
        trial.error.e
    );
    println!("images        {0}/frame.png, {0}/reference.png, recording {0}/locate.rrd", out.display());

    if a.trials > 0 {
        println!(
            "\n{} random trials (seed {}), prior up to {} m off:",
            a.trials, a.seed, cfg.max_prior_error
        );
        let pb = indicatif::ProgressBar::new(a.trials as u64);
        let trials = cross_date::run_trials(&cam, &reference, a.trials, a.seed, &cfg, |_| pb.inc(1))?;
        pb.finish_and_clear();
        let s = cross_date::stats(&trials).ok_or("no trials")?;
        let over5 = trials.iter().filter(|t| t.error_m() > 5.0).count();
        let ms = trials.iter().map(|t| t.seconds).sum::<f64>() / trials.len() as f64 * 1e3;
        println!(
            "  error median {:.2} m, mean {:.2} m, p95 {:.2} m, max {:.2} m; {} of {} beyond 5 m; {:.1} ms per match",
            s.median, s.mean, s.p95, s.max, over5, s.count, ms
        );
    }
    Ok(())
}

/// The exit status of a command: its error, if any, on stderr after the command's name.
fn finish<T>(cmd: &str, r: Result<T, Box<dyn std::error::Error>>) -> ExitCode {
    match r {
        Ok(_) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("pilotage {cmd}: {e}");
            ExitCode::FAILURE
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Locate(a) => finish("locate", locate(a)),
        Cmd::Fly(a) => finish("fly", fly(a)),
        Cmd::Sim(a) => finish("sim", sim(a)),
        Cmd::Train(c) => finish("train", train_cmd::run(c)),
        Cmd::Index(c) => finish("index", index_cmd::run(c)),
        Cmd::Eval(c) => finish("eval", eval_traj(c)),
        Cmd::Bench(a) => finish("bench", bench(a)),
        Cmd::Config(a) => finish(
            "config",
            load_fly_config(a.config.as_deref()).and_then(|c| {
                print!("# pilotage fly configuration (pilotage config)\n{}", toml::to_string(&c)?);
                Ok(())
            }),
        ),
    }
}
