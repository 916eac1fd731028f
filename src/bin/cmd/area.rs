//! `pilotage area prepare`: an area folder from a map (pilotage::area), and the flags that let
//! `fly`, `run` and `config` take one.

use pilotage::area::{AreaCard, Source};
use std::path::{Path, PathBuf};

#[derive(clap::Subcommand)]
pub enum AreaCmd {
    /// Make an area folder from a map (GeoTIFF in UTM or WGS84, XYZ folder or MBTiles): the
    /// map copied in, every tile read and the unreadable ones listed, the altitude band each
    /// fix source supports at the map's ground resolution, and the retrieval index where the
    /// descriptor model suits that resolution; all of it in AREA/area.toml (docs/areas.md).
    Prepare(PrepareArgs),
}

#[derive(clap::Args)]
pub struct PrepareArgs {
    /// The map.
    #[arg(long)]
    map: PathBuf,
    /// The area folder to write; it must not exist (or give --force to replace it).
    #[arg(long)]
    out: PathBuf,
    /// The descriptor model the retrieval index is built with (default: the shipped one).
    #[arg(long)]
    retrieval_model: Option<PathBuf>,
    /// The regression model judged for this area (default: the shipped pair's card).
    #[arg(long)]
    regression_model: Option<PathBuf>,
    /// Replace an existing area folder.
    #[arg(long)]
    force: bool,
    #[command(flatten)]
    threads: crate::threads::Threads,
}

/// The camera `fly` simulates, for which an area's bands are written.
pub fn fly_camera() -> pilotage::camera::Intrinsics {
    pilotage::camera::Intrinsics::from_hfov(320, 240, 60f64.to_radians()).expect("a valid camera")
}

/// The NCC matcher's search window in `cam`'s pixels: what bounds an area's usable altitude from
/// above. A frame wider than `fix_match_width` is matched at an integer fraction of its
/// resolution (fix::ncc), so the window spans that many more of its pixels.
pub fn search_px(nav: &pilotage::nav::NavConfig, cam: &pilotage::camera::Intrinsics) -> f64 {
    let factor = cam.width.div_ceil(nav.fix_match_width.max(1)).max(1);
    (nav.ncc.search_width.min(nav.ncc.search_height) * factor) as f64
}

pub fn run(cmd: AreaCmd) -> Result<(), Box<dyn std::error::Error>> {
    let AreaCmd::Prepare(a) = cmd;
    a.threads.apply();
    prepare(a)
}

fn prepare(a: PrepareArgs) -> Result<(), Box<dyn std::error::Error>> {
    let probe = pilotage::map::open(&a.map).map_err(|e| match e {
        pilotage::map::MapError::UnknownCrs { .. } => format!(
            "--map: {e}; warp it first, e.g. gdalwarp -t_srs EPSG:326zz -r bilinear {} utm.tif (docs/areas.md)",
            a.map.display()
        ),
        e => format!("--map: {e}"),
    })?;
    drop(probe);
    if a.out.exists() && !a.force {
        return Err(format!(
            "--out {}: exists; choose a new folder, or give --force to replace it",
            a.out.display()
        )
        .into());
    }
    let parent = a.out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| format!("{}: {e}", parent.display()))?;
    let name = a.out.file_name().ok_or_else(|| format!("--out {}: not a folder name", a.out.display()))?;
    let tmp = parent.join(format!(".{}.partial-{}", name.to_string_lossy(), std::process::id()));
    let result = build(&a, &tmp);
    if result.is_err() {
        std::fs::remove_dir_all(&tmp).ok();
        return result;
    }
    if a.out.exists() {
        std::fs::remove_dir_all(&a.out).map_err(|e| format!("{}: {e}", a.out.display()))?;
    }
    std::fs::rename(&tmp, &a.out).map_err(|e| format!("{} -> {}: {e}", tmp.display(), a.out.display()))?;
    println!("wrote {}", a.out.display());
    Ok(())
}

fn bar(template: &str) -> indicatif::ProgressBar {
    let b = indicatif::ProgressBar::new(0);
    b.set_style(
        indicatif::ProgressStyle::with_template(template).expect("a valid template").progress_chars("=> "),
    );
    b
}

fn build(a: &PrepareArgs, dir: &Path) -> Result<(), Box<dyn std::error::Error>> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let ext = a.map.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
    let file = match (a.map.is_dir(), ext.as_deref()) {
        (true, _) => "map".to_string(),
        (false, Some(e)) => format!("map.{e}"),
        (false, None) => return Err(format!("--map {}: no extension", a.map.display()).into()),
    };
    pilotage::area::copy_map(&a.map, &dir.join(&file))?;
    let map = pilotage::map::open(&dir.join(&file))?;
    let b = bar("checking tiles [{bar:30}] {pos}/{len} ({elapsed}, eta {eta})");
    let check = map.check(&mut |d, t| {
        b.set_length(t as u64);
        b.set_position(d as u64);
    });
    b.finish_and_clear();
    let cam = fly_camera();
    let nav = pilotage::nav::NavConfig::default();
    let retrieval_model = match &a.retrieval_model {
        Some(m) => m.clone(),
        None => crate::index_cmd::default_model()?,
    };
    let (net, _) = pilotage::nn::DescriptorNet::load(&retrieval_model, tch::Device::Cpu)
        .map_err(|e| format!("--retrieval-model {}: {e}", retrieval_model.display()))?;
    let regression_model = match &a.regression_model {
        Some(m) => m.clone(),
        None => crate::assets::model("regression-pair.json")?,
    };
    let regression = pilotage::fix::regression::Regression::load(&regression_model, Default::default())
        .map_err(|e| format!("--regression-model {}: {e}", regression_model.display()))?;
    let regression_view = match regression.roi().bounds.intersection(&map.bounds()) {
        Some(_) => Ok((regression.config().view_m, regression.config().input as f64)),
        None => Err(format!(
            "the regression model {} regresses positions inside the area it was trained on, which this map does not overlap",
            regression_model.display()
        )),
    };
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let mut card = AreaCard::describe(
        map.as_ref(),
        &file,
        &a.map,
        check,
        &cam,
        search_px(&nav, &cam),
        Ok((net.config.view_m, net.config.input as f64)),
        regression_view,
        command.clone(),
    );
    card.retrieval.model = Some(retrieval_model.display().to_string());
    card.retrieval.model_fingerprint = Some(format!("{:016x}", net.fingerprint));
    card.regression.model = Some(regression_model.display().to_string());
    if card.retrieval.supported {
        let b = bar("describing [{bar:30}] {pos}/{len} grid places ({elapsed}, eta {eta})");
        pilotage::fix::retrieval::build_index(
            &net,
            &retrieval_model,
            map.as_ref(),
            Default::default(),
            &dir.join("index"),
            &command,
            &mut |d, t| {
                b.set_length(t as u64);
                b.set_position(d as u64);
            },
        )?;
        b.finish_and_clear();
        card.retrieval.built = Some("index".into());
    } else {
        card.retrieval.model_fingerprint = None;
    }
    card.save(dir)?;
    print!("{}", summary(&card));
    Ok(())
}

/// What a card says, for people.
pub fn summary(c: &AreaCard) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let [south, west, north, east] = c.map.bounds_deg;
    let _ = writeln!(
        s,
        "map {} ({}): {:.2} × {:.2} km, {south:.5}..{north:.5} N, {west:.5}..{east:.5} E, {:.3} m/px",
        c.map.file,
        c.map.source,
        c.map.width_m / 1e3,
        c.map.height_m / 1e3,
        c.map.native_mpp
    );
    if c.map.levels.len() > 1 {
        let lv: Vec<String> = c
            .map
            .levels
            .iter()
            .map(|l| format!("z{} {:.3} m/px", l.zoom.map_or(String::new(), |z| z.to_string()), l.mpp))
            .collect();
        let _ = writeln!(s, "levels: {}", lv.join(", "));
    }
    let _ = writeln!(
        s,
        "tiles: {} read, {} unreadable{}",
        c.map.check.parts,
        c.map.check.unreadable.len(),
        if c.map.check.unreadable.is_empty() { "" } else { " (fixes over them are refused):" }
    );
    for u in &c.map.check.unreadable {
        let _ = writeln!(s, "  {}: {}", u.tile, u.reason);
    }
    let _ = writeln!(
        s,
        "camera {}×{} px, {:.0}° across; altitude bands above the ground:",
        c.camera.width, c.camera.height, c.camera.hfov_deg
    );
    for (name, sc) in [("ncc", &c.ncc), ("retrieval", &c.retrieval), ("regression", &c.regression)] {
        match (&sc.band, &sc.reason) {
            (Some(b), _) if b.min_m <= b.max_m => {
                let _ = writeln!(
                    s,
                    "  {name:<10} {:.0}–{:.0} m{}",
                    b.min_m,
                    b.max_m,
                    sc.built.as_ref().map_or(String::new(), |d| format!(" (built: {d})"))
                );
            }
            (Some(b), _) => {
                let _ = writeln!(s, "  {name:<10} none: {}; {}", b.min_reason, b.max_reason);
            }
            (None, r) => {
                let _ = writeln!(s, "  {name:<10} not supported: {}", r.as_deref().unwrap_or("?"));
            }
        }
    }
    s
}

/// An area as `fly`, `run` and `config` use it: the card, with its folder.
pub struct Area {
    pub dir: PathBuf,
    pub card: AreaCard,
}

impl Area {
    pub fn open(dir: &Path) -> Result<Self, Box<dyn std::error::Error>> {
        Ok(Self { dir: dir.to_path_buf(), card: AreaCard::load(dir)? })
    }
    pub fn map_path(&self) -> PathBuf {
        self.card.map_path(&self.dir)
    }
    /// The retrieval index, refused when the card has none or `model` (fingerprint) is not the
    /// one it was built with.
    pub fn index(&self, model: &Path, fingerprint: u64) -> Result<PathBuf, Box<dyn std::error::Error>> {
        self.card.check_retrieval_model(&self.dir, model, fingerprint)?;
        let built = self.card.retrieval.built.as_deref().ok_or("no index built")?;
        Ok(self.dir.join(built))
    }
    /// Checks every height against the band of each fix source a flight uses.
    pub fn check_altitudes(
        &self,
        sources: &[(Source, Option<(f64, f64)>)],
        cam: &pilotage::camera::Intrinsics,
        nav: &pilotage::nav::NavConfig,
        altitudes: &[f64],
    ) -> Result<(), Box<dyn std::error::Error>> {
        for &(s, view) in sources {
            self.card.check_altitudes(
                &self.dir,
                s,
                cam,
                search_px(nav, cam),
                view,
                altitudes.iter().copied(),
            )?;
        }
        Ok(())
    }
}
