//! The pilotage command line.

use clap::{Parser, Subcommand};
use pilotage::eval::cross_date::{self, CrossDateConfig};
use pilotage::geo::{Geodetic, LatLon, LocalFrame, Ned};
use pilotage::map::{MapSource, RenderRequest, TilePyramid, XyzTiles};
use pilotage::viz::Marker;
use std::path::PathBuf;
use std::process::ExitCode;

#[path = "cmd/area.rs"]
mod area_cmd;
#[path = "cmd/assets.rs"]
mod assets;
#[path = "cmd/autopilot_link.rs"]
mod autopilot_link;
#[path = "cmd/eval_fixes.rs"]
mod eval_fixes;
#[path = "cmd/eval_ncc.rs"]
mod eval_ncc;
#[path = "cmd/eval_regress.rs"]
mod eval_regress;
#[path = "cmd/eval_vo.rs"]
mod eval_vo;
#[path = "cmd/index.rs"]
mod index_cmd;
#[path = "cmd/threads.rs"]
mod threads;
#[path = "cmd/train.rs"]
mod train_cmd;

#[derive(Parser)]
#[command(
    name = "pilotage",
    version,
    about = "Navigate drones and boats without GNSS: visual odometry, map fixes and an EKF"
)]
struct Cli {
    /// The folder of the trained models (default: `models/` in the data folder, the installed
    /// `<prefix>/share/pilotage/models`, or `fixtures/models` of a checkout in the current
    /// folder, the first that exists). `$PILOTAGE_MODELS` stands for it when it is not given.
    #[arg(long, global = true, value_name = "DIR")]
    models: Option<PathBuf>,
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
    /// Navigate a camera's recording: frames.csv, telemetry.csv and the calibration in a
    /// folder (README "Run it on your own camera"; `pilotage sim` writes one). The estimates
    /// stream out as CSV, TUM or JSON lines as each frame is navigated; the counts (drops,
    /// unreadable frames, stale telemetry) and the latency p50/p99 go to stderr.
    Run(RunArgs),
    /// Fly a route over a map: camera frames (through the camera model, with optional
    /// photometric effects), groundtruth.csv, groundtruth.tum (for evo), sensors.csv, run.toml.
    Sim(SimArgs),
    /// Train a network: `train siamese` (the VO network), `train retrieval` (the place
    /// descriptors for retrieval fixes), `train regress` (direct position regression).
    #[command(subcommand)]
    Train(train_cmd::TrainCmd),
    /// Area folders: `area prepare` makes one from a map (docs/areas.md); `fly`, `run` and
    /// `config` take it with --area.
    #[command(subcommand)]
    Area(area_cmd::AreaCmd),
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

#[path = "cmd/fly.rs"]
mod fly;
#[path = "cmd/locate.rs"]
mod locate;
#[path = "cmd/run.rs"]
mod run;
#[path = "cmd/sim.rs"]
mod sim;

use fly::*;
use locate::*;
use run::*;
use sim::*;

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
    /// NCC map-matching fixes on a random walk of their own: error, coverage under the fix's σ,
    /// error by peak ratio, and the errors shared by separation with the fix offset's fit.
    Ncc(eval_ncc::EvalNccArgs),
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
        EvalCmd::Ncc(a) => return eval_ncc::run(a),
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
    pilotage::nn::keep_freed_memory();
    let cli = Cli::parse();
    let models = match cli.models {
        Some(d) => Some((d, "--models")),
        None => std::env::var_os("PILOTAGE_MODELS").map(|d| (PathBuf::from(d), "$PILOTAGE_MODELS")),
    };
    assets::set_models(models);
    match cli.cmd {
        Cmd::Locate(a) => finish("locate", locate(a)),
        Cmd::Fly(a) => finish("fly", fly(a)),
        Cmd::Sim(a) => finish("sim", sim(a)),
        Cmd::Run(a) => finish("run", run(a)),
        Cmd::Train(c) => finish("train", train_cmd::run(c)),
        Cmd::Index(c) => finish("index", index_cmd::run(c)),
        Cmd::Area(c) => finish("area", area_cmd::run(c)),
        Cmd::Eval(c) => finish("eval", eval_traj(c)),
        Cmd::Bench(a) => finish("bench", bench(a)),
        Cmd::Config(a) => finish("config", config(a)),
    }
}
