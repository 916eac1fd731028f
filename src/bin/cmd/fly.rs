use super::*;

#[derive(clap::Args)]
pub(super) struct ConfigArgs {
    /// A configuration file to check and print merged over the defaults.
    #[arg(long)]
    pub(super) config: Option<PathBuf>,
    /// An area folder (`pilotage area prepare`): print what a flight over it at --altitude
    /// would use, and whether that altitude suits each fix source there.
    #[arg(long, requires = "altitude")]
    pub(super) area: Option<PathBuf>,
    /// Height above the ground for --area, m.
    #[arg(long, requires = "area")]
    pub(super) altitude: Option<f64>,
}

pub(super) fn load_fly_config(
    path: Option<&std::path::Path>,
) -> Result<FlyConfig, Box<dyn std::error::Error>> {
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
pub(super) struct FlyArgs {
    /// Route (.toml or .geojson). Default: fixtures/routes/survey.toml.
    #[arg(long)]
    pub(super) route: Option<PathBuf>,
    /// The reference map the navigator fixes against. Default: $PILOTAGE_DATA/tiles/wv2.
    #[arg(long, conflicts_with = "area")]
    pub(super) map: Option<PathBuf>,
    /// The map the simulated camera sees. Default: $PILOTAGE_DATA/tiles/wv3 (another date), or
    /// with --area the area's own map (the camera then differs from it by the photometric
    /// effects alone).
    #[arg(long)]
    pub(super) camera_map: Option<PathBuf>,
    /// TOML configuration with optional tables [nav], [nav.filter], [nav.ncc], [trajectory],
    /// [sensors], [photometric], and `seed` (`pilotage config` prints the defaults).
    #[arg(long)]
    pub(super) config: Option<PathBuf>,
    /// Output folder. Default: out/<route name>-<unix time>.
    #[arg(long)]
    pub(super) out: Option<PathBuf>,
    /// Stop after this many frames.
    #[arg(long)]
    pub(super) max_frames: Option<usize>,
    /// Fly a recorded flight instead of simulating one: a folder in `pilotage sim`'s format
    /// (run.toml, groundtruth.csv, sensors.csv, frames/). --route, --camera-map and the
    /// [trajectory], [sensors], [photometric] settings then do not apply.
    #[arg(long, conflicts_with_all = ["route", "camera_map"])]
    pub(super) dataset: Option<PathBuf>,
    /// Print report.json to stdout instead of the table.
    #[arg(long)]
    pub(super) json: bool,
    #[command(flatten)]
    pub(super) est: EstimatorArgs,
}

/// What the navigator runs on: the odometry and the fix sources with their models (shared by
/// `fly`, `bench` and `run`).
#[derive(clap::Args)]
pub(super) struct EstimatorArgs {
    /// Frame-to-frame odometry: `features` (ORB + refined homography, the default) or `hybrid`
    /// (the Siamese network seeding and checking the features, falling back to it).
    #[arg(long, value_enum, default_value_t = VoKind::Features)]
    pub(super) vo: VoKind,
    /// The Siamese model for --vo hybrid. Default: fixtures/models/siamese.safetensors.
    #[arg(long)]
    pub(super) siamese_model: Option<PathBuf>,
    /// Absolute fixes: `ncc` (the frame matched against the reference map around the estimate,
    /// the default), `retrieval` (descriptor retrieval within the filter's uncertainty, the
    /// whole map when lost, verified against the reference map), `regression` (the direct
    /// regression network alone, its calibrated covariance; no map is read for fixes) or
    /// `both` (retrieval, and the regression for the frames retrieval refuses). The networks
    /// need the frame to cover their 112 m view disc: 130 m AGL and up for the shipped models
    /// (fixtures/routes/survey_145m.toml).
    #[arg(long, value_enum, default_value_t = FixKind::Ncc)]
    pub(super) fixes: FixKind,
    /// The model for --fixes regression/both: a regression head (NAME.safetensors) or a
    /// pair's card (NAME.json). Default: fixtures/models/regression-pair.json, the two heads
    /// read as one (docs/regression.md); fixtures/models/regression.safetensors is the single
    /// head.
    #[arg(long)]
    pub(super) regression_model: Option<PathBuf>,
    /// The descriptor model for --fixes retrieval/both. Default:
    /// fixtures/models/retrieval.safetensors.
    #[arg(long)]
    pub(super) retrieval_model: Option<PathBuf>,
    #[command(flatten)]
    pub(super) threads: crate::threads::Threads,
    /// The index for --fixes retrieval/both (`pilotage index build`). Default: the one kept in
    /// $PILOTAGE_DATA/index/ for this map and model, built the first time (about a minute).
    #[arg(long, conflicts_with = "area")]
    pub(super) index: Option<PathBuf>,
    /// An area folder (`pilotage area prepare`) in place of --map and --index: its map, its
    /// index (refused when built with another descriptor model), and its altitude bands
    /// (a flight outside the band of a fix source it uses is refused, with the reason).
    #[arg(long)]
    pub(super) area: Option<PathBuf>,
}

/// The fix sources' models that [`EstimatorArgs`] names, loaded once; the navigator's fix
/// source borrows them ([`FixModels::source`]).
pub(super) struct FixModels<'a> {
    pub(super) regression_path: Option<PathBuf>,
    regression: Option<pilotage::fix::regression::Regression>,
    retrieval: Option<pilotage::fix::retrieval::Retrieval<'a>>,
}

impl<'a> FixModels<'a> {
    /// Checks the flags against `--fixes` and loads what it needs; `reference` is the map the
    /// fixes are made on (`map_path` names it for the retrieval index).
    pub(super) fn load(
        a: &EstimatorArgs,
        reference: &'a dyn MapSource,
        map_path: &std::path::Path,
        area: Option<&area_cmd::Area>,
        quiet: bool,
    ) -> Result<Self, Box<dyn std::error::Error>> {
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
        let regression_path = match a.fixes {
            FixKind::Ncc | FixKind::Retrieval => None,
            FixKind::Regression | FixKind::Both => Some(match a.regression_model.clone() {
                Some(m) => m,
                None => crate::assets::model("regression-pair.json")?,
            }),
        };
        let regression = match &regression_path {
            None => None,
            Some(p) => Some(
                pilotage::fix::regression::Regression::load(p, Default::default())
                    .map_err(|e| format!("--regression-model {}: {e}", p.display()))?,
            ),
        };
        let index = match (area, a.fixes) {
            (Some(area), FixKind::Retrieval | FixKind::Both) => {
                let model = match &a.retrieval_model {
                    Some(m) => m.clone(),
                    None => index_cmd::default_model()?,
                };
                let fp = pilotage::nn::descriptor::file_fingerprint(&model)
                    .map_err(|e| format!("--retrieval-model {}: {e}", model.display()))?;
                Some(area.index(&model, fp)?)
            }
            _ => a.index.clone(),
        };
        let retrieval = match a.fixes {
            FixKind::Retrieval | FixKind::Both => Some(index_cmd::retrieval_source(
                reference,
                map_path,
                a.retrieval_model.as_deref(),
                index.as_deref(),
                quiet,
            )?),
            FixKind::Ncc | FixKind::Regression => None,
        };
        Ok(Self { regression_path, regression, retrieval })
    }

    /// The fix sources these models make, each with its model's view disc (metres, pixels):
    /// what an area's altitude bands are checked for. Retrieval verifies with the matcher.
    pub(super) fn area_sources(&self, kind: FixKind) -> Vec<(pilotage::area::Source, Option<(f64, f64)>)> {
        use pilotage::area::Source;
        let mut v = Vec::new();
        if matches!(kind, FixKind::Ncc | FixKind::Retrieval | FixKind::Both) {
            v.push((Source::Ncc, None));
        }
        if let Some(r) = &self.retrieval {
            v.push((Source::Retrieval, Some((r.net.config.view_m, r.net.config.input as f64))));
        }
        if let Some(g) = &self.regression {
            v.push((Source::Regression, Some((g.config().view_m, g.config().input as f64))));
        }
        v
    }

    /// The navigator's fix source (`None`: its default, NCC on the reference map).
    pub(super) fn source(
        &self,
        radius: pilotage::fix::retrieval::SearchRadius,
    ) -> Option<Box<dyn pilotage::fix::FixSource + '_>> {
        match (&self.retrieval, &self.regression) {
            (Some(r), Some(g)) => Some(Box::new(pilotage::fix::Fallback {
                first: pilotage::fix::retrieval::RetrievalFixSource { retrieval: r, radius },
                then: g,
            })),
            (Some(r), None) => {
                Some(Box::new(pilotage::fix::retrieval::RetrievalFixSource { retrieval: r, radius }))
            }
            (None, Some(g)) => Some(Box::new(g)),
            (None, None) => None,
        }
    }
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(super) enum FixKind {
    Ncc,
    Retrieval,
    Regression,
    Both,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(super) enum VoKind {
    Features,
    Hybrid,
}

/// The odometry source of `pilotage fly --vo` for `camera` (`None`: the navigator's default).
pub(super) fn odometry_source(
    kind: VoKind,
    model: Option<&std::path::Path>,
    camera: pilotage::camera::Camera,
) -> Result<Option<Box<dyn pilotage::vo::OdometrySource>>, Box<dyn std::error::Error>> {
    use pilotage::vo::hybrid::HybridOdometry;
    if kind == VoKind::Features {
        return Ok(None);
    }
    let path = match model {
        Some(m) => PathBuf::from(m),
        None => eval_vo::default_model()?,
    };
    Ok(Some(Box::new(HybridOdometry::load(&path, camera)?)))
}

/// `pilotage fly --config` file: every table and field optional.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub(super) struct FlyConfig {
    pub(super) seed: u64,
    pub(super) nav: pilotage::nav::NavConfig,
    pub(super) trajectory: pilotage::sim::TrajectoryConfig,
    pub(super) sensors: pilotage::sim::SensorConfig,
    /// The camera (docs/camera.md): the realistic one, each field a `[photometric]` table
    /// names set over it (fixtures/configs/perfect-camera.toml turns every effect off).
    #[serde(deserialize_with = "photometric_over_realistic")]
    pub(super) photometric: pilotage::sim::Photometric,
}

fn photometric_over_realistic<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> Result<pilotage::sim::Photometric, D::Error> {
    pilotage::nav::fields_over(&pilotage::sim::Photometric::realistic(), d, "[photometric]")
}

impl Default for FlyConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            nav: Default::default(),
            trajectory: Default::default(),
            sensors: Default::default(),
            photometric: pilotage::sim::Photometric::realistic(),
        }
    }
}

pub(super) fn fly(a: FlyArgs) -> Result<(), Box<dyn std::error::Error>> {
    fly_or_bench(a, false)
}

pub(super) fn bench(a: FlyArgs) -> Result<(), Box<dyn std::error::Error>> {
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
pub(super) fn fly_or_bench(a: FlyArgs, bench: bool) -> Result<(), Box<dyn std::error::Error>> {
    use pilotage::camera::{Camera, Intrinsics};
    use pilotage::eval::flight::{self, Summary};
    use pilotage::eval::fly::FlightSetup;
    a.est.threads.apply();
    let data = pilotage::data_dir();
    let route_path = match a.route {
        Some(r) => r,
        None => crate::assets::route("survey.toml")?,
    };
    let area = a.est.area.as_deref().map(area_cmd::Area::open).transpose()?;
    let map_path = match &area {
        Some(ar) => ar.map_path(),
        None => a.map.unwrap_or_else(|| data.join("tiles/wv2")),
    };
    let cam_path = match (a.camera_map, &area) {
        (Some(c), _) => c,
        (None, Some(_)) => map_path.clone(),
        (None, None) => data.join("tiles/wv3"),
    };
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
            if let Some((i, w)) =
                route.waypoints.iter().enumerate().find(|(_, w)| w.speed_mps >= cfg.nav.max_speed)
            {
                return Err(format!(
                    "--route {}: waypoint {} flies at {} m/s, at or above [nav] max_speed = {} m/s, the \
                     vehicle limit every VO step is checked against: give the vehicle's own limit \
                     (fixtures/configs/fixed-wing.toml)",
                    route_path.display(),
                    i + 1,
                    w.speed_mps,
                    cfg.nav.max_speed
                )
                .into());
            }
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
    let observe = |f: &pilotage::nav::CameraFrame, s: &pilotage::eval::fly::Step, i: usize, n: usize| {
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
    let vo = odometry_source(a.est.vo, a.est.siamese_model.as_deref(), vo_camera)?;
    let vo_name = vo.as_ref().map_or("features", |v| v.name());
    let models = FixModels::load(&a.est, reference.as_ref(), &map_path, area.as_ref(), a.json)?;
    if let (Some(ar), Some(r)) = (&area, &route) {
        let alts: Vec<f64> = r.waypoints.iter().map(|w| w.alt_m).collect();
        ar.check_altitudes(&models.area_sources(a.est.fixes), &camera.intrinsics, &cfg.nav, &alts)
            .map_err(|e| format!("--route {}: {e}", route_path.display()))?;
    }
    let fixes = models.source(cfg.nav.retrieval_radius());
    let plugins = pilotage::nav::Plugins { vo, fixes };
    let log = match (dataset, route, &camera_map) {
        (Some(d), _, _) => {
            pilotage::eval::fly::fly_dataset(d, a.max_frames, cfg.nav, reference.as_ref(), plugins, observe)?
        }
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
            pilotage::eval::fly::fly_with(&setup, cm.as_ref(), reference.as_ref(), plugins, observe)?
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
        "area": a.est.area,
        "odometry": vo_name,
        "regression_model": models.regression_path,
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
        if a.dataset.is_none() {
            println!("camera: {}", cfg.photometric.describe());
        }
        println!("{}", summary.table());
        println!("wrote {}", out.display());
    }
    Ok(())
}

/// `pilotage config`: the effective configuration as TOML; with --area and --altitude, first
/// (as TOML comments) what a flight over that area at that height would see and whether each
/// fix source supports it there.
pub(super) fn config(a: ConfigArgs) -> Result<(), Box<dyn std::error::Error>> {
    let c = load_fly_config(a.config.as_deref())?;
    if let (Some(dir), Some(h)) = (&a.area, a.altitude) {
        if !(h.is_finite() && h > 0.0) {
            return Err(format!("--altitude {h}: must be a height above the ground, m").into());
        }
        let area = area_cmd::Area::open(dir)?;
        let cam = area_cmd::fly_camera();
        let gsd = pilotage::area::camera_gsd(&cam, h);
        let map_mpp = area.card.map.native_mpp;
        let search = area_cmd::search_px(&c.nav, &cam);
        println!("# area {} at {h} m above the ground", dir.display());
        for line in area_cmd::summary(&area.card).lines() {
            println!("#   {line}");
        }
        println!(
            "# camera: {:.3} m/px ({:.2}× the map's {map_mpp:.3} m/px), footprint {:.0} × {:.0} m ({:.0} map px across)",
            gsd,
            map_mpp / gsd,
            gsd * cam.width as f64,
            gsd * cam.height as f64,
            gsd * cam.width as f64 / map_mpp
        );
        println!(
            "# matcher: search window {search:.0} px = {:.0} m, lost search {} px = {:.0} m",
            search * gsd,
            c.nav.lost_search_px,
            c.nav.lost_search_px as f64 * gsd
        );
        for (name, sc) in [
            ("ncc", &area.card.ncc),
            ("retrieval", &area.card.retrieval),
            ("regression", &area.card.regression),
        ] {
            let verdict = match &sc.band {
                Some(b) => match b.check(h) {
                    Ok(()) => format!("supported at {h} m ({:.0}–{:.0} m)", b.min_m, b.max_m),
                    Err(r) => format!("NOT SUPPORTED at {h} m: {r}"),
                },
                None => format!("NOT SUPPORTED on this map: {}", sc.reason.as_deref().unwrap_or("?")),
            };
            println!("# {name}: {verdict}");
            if verdict.contains("NOT SUPPORTED") {
                eprintln!("pilotage config: {name} fixes: {verdict}");
            }
        }
    }
    print!("# pilotage fly configuration (pilotage config)\n{}", toml::to_string(&c)?);
    Ok(())
}
