use super::*;

#[derive(clap::Args)]
pub(super) struct LocateArgs {
    /// XYZ tiles the camera sees (default: $PILOTAGE_DATA/tiles/wv3, WorldView-3, Oct 2014).
    #[arg(long)]
    pub(super) camera_map: Option<PathBuf>,
    /// XYZ tiles of the reference map (default: $PILOTAGE_DATA/tiles/wv2, WorldView-2, Jun 2014).
    #[arg(long)]
    pub(super) map: Option<PathBuf>,
    /// True latitude of the frame centre, degrees (default: the centre of the common area).
    #[arg(long, allow_hyphen_values = true)]
    pub(super) lat_deg: Option<f64>,
    /// True longitude of the frame centre, degrees.
    #[arg(long, allow_hyphen_values = true)]
    pub(super) lon_deg: Option<f64>,
    /// Prior error north, m: where the navigator believes it is, relative to the truth.
    #[arg(long, default_value_t = 12.0, allow_hyphen_values = true)]
    pub(super) prior_north_m: f64,
    /// Prior error east, m.
    #[arg(long, default_value_t = -15.0, allow_hyphen_values = true)]
    pub(super) prior_east_m: f64,
    /// Ground resolution of the frame, m/px.
    #[arg(long, default_value_t = 0.5)]
    pub(super) mpp: f64,
    /// Frame width, px.
    #[arg(long, default_value_t = 320)]
    pub(super) width: u32,
    /// Frame height, px.
    #[arg(long, default_value_t = 240)]
    pub(super) height: u32,
    /// Also run this many seeded random trials over the common area and print their statistics.
    #[arg(long, default_value_t = 0)]
    pub(super) trials: usize,
    /// Seed of the random trials.
    #[arg(long, default_value_t = 1)]
    pub(super) seed: u64,
    /// Folder for frame.png and reference.png (default: out/locate).
    #[arg(long)]
    pub(super) out: Option<PathBuf>,
}

pub(super) fn locate(a: LocateArgs) -> Result<(), Box<dyn std::error::Error>> {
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
