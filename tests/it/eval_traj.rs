//! ATE/RPE against evo 1.38.1 (`evo_ape`, `evo_rpe`) on evo's own test trajectories (KITTI_00
//! ground truth and ORB-SLAM estimate; TUM freiburg1_xyz with RGBD-SLAM, whose timestamps
//! must be associated). Issue 8 asks for agreement within 1e-6.

use crate::common;

use pilotage::eval::traj::{self, Align, Delta, EvoStats, PoseRelation, Trajectory};
use std::path::PathBuf;

fn evo_dir() -> PathBuf {
    let d = common::data().join("evo");
    assert!(d.join("KITTI_00_gt.txt").is_file(), "{} is missing: run scripts/setup", d.display());
    d
}

fn evo(args: &[&str]) -> EvoStats {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/peer/evo_stats.py");
    let out = std::process::Command::new(common::venv_bin("python")).arg(script).args(args).output().unwrap();
    assert!(out.status.success(), "evo failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

fn assert_same(label: &str, ours: &EvoStats, theirs: &EvoStats) {
    eprintln!("{label}: ours {ours:?}\n{:>width$}evo  {theirs:?}", "", width = label.len() + 2);
    let pairs = [
        ("rmse", ours.rmse, theirs.rmse),
        ("mean", ours.mean, theirs.mean),
        ("median", ours.median, theirs.median),
        ("std", ours.std, theirs.std),
        ("min", ours.min, theirs.min),
        ("max", ours.max, theirs.max),
    ];
    for (name, a, b) in pairs {
        assert!((a - b).abs() <= 1e-6, "{label} {name}: ours {a}, evo {b}");
    }
    // SSE sums thousands of squares: compare it relative to its size.
    assert!((ours.sse - theirs.sse).abs() <= 1e-6 * theirs.sse.max(1.0), "{label} sse");
}

#[test]
fn kitti_00_ape_and_rpe_match_evo() {
    let d = evo_dir();
    let (gt, est) = (d.join("KITTI_00_gt.txt"), d.join("KITTI_00_ORB.txt"));
    let (g, e) = (Trajectory::read_kitti(&gt).unwrap(), Trajectory::read_kitti(&est).unwrap());
    assert_eq!(g.len(), 4541);
    let (gs, es) = (gt.to_str().unwrap(), est.to_str().unwrap());

    let ours = traj::ape(&g, &e, PoseRelation::Translation, Align::Se3).unwrap();
    assert_same("APE -a", &ours.stats, &evo(&["evo_ape", "kitti", gs, es, "-a"]));
    let ours = traj::ape(&g, &e, PoseRelation::Translation, Align::Sim3).unwrap();
    assert_same("APE -as", &ours.stats, &evo(&["evo_ape", "kitti", gs, es, "-as"]));
    let ours = traj::ape(&g, &e, PoseRelation::Translation, Align::None).unwrap();
    assert_same("APE", &ours.stats, &evo(&["evo_ape", "kitti", gs, es]));

    let ours = traj::rpe(&g, &e, PoseRelation::Translation, Delta::Frames(1), false, Align::None).unwrap();
    assert_same("RPE", &ours.stats, &evo(&["evo_rpe", "kitti", gs, es]));
    let ours = traj::rpe(&g, &e, PoseRelation::Translation, Delta::Frames(10), false, Align::None).unwrap();
    assert_same("RPE d10", &ours.stats, &evo(&["evo_rpe", "kitti", gs, es, "--delta", "10"]));
    // KITTI-style drift: pairs 100 m apart along the path, chosen on either trajectory.
    let ours =
        traj::rpe(&g, &e, PoseRelation::Translation, Delta::Meters(100.0), false, Align::None).unwrap();
    assert_same("RPE 100 m", &ours.stats, &evo(&["evo_rpe", "kitti", gs, es, "-d", "100", "-u", "m"]));
    let ours = traj::rpe(&g, &e, PoseRelation::Translation, Delta::Meters(100.0), true, Align::None).unwrap();
    let theirs = evo(&["evo_rpe", "kitti", gs, es, "-d", "100", "-u", "m", "--pairs_from_reference"]);
    assert_same("RPE 100 m from reference", &ours.stats, &theirs);
}

#[test]
fn tum_freiburg1_with_association_matches_evo() {
    let d = evo_dir();
    let (gt, est) = (d.join("freiburg1_xyz-groundtruth.txt"), d.join("freiburg1_xyz-rgbdslam.txt"));
    let (g, e) = (Trajectory::read_tum(&gt).unwrap(), Trajectory::read_tum(&est).unwrap());
    let (ga, ea) = traj::associate(&g, &e, 0.01).unwrap();
    assert!(ga.len() > 700 && ga.len() == ea.len(), "{} associated", ga.len());
    let (gs, es) = (gt.to_str().unwrap(), est.to_str().unwrap());

    let ours = traj::ape(&ga, &ea, PoseRelation::Translation, Align::Se3).unwrap();
    assert_same("TUM APE -a", &ours.stats, &evo(&["evo_ape", "tum", gs, es, "-a"]));
    let ours = traj::ape(&ga, &ea, PoseRelation::AngleDeg, Align::Se3).unwrap();
    assert_same("TUM APE angle", &ours.stats, &evo(&["evo_ape", "tum", gs, es, "-a", "-r", "angle_deg"]));
    let ours = traj::rpe(&ga, &ea, PoseRelation::Translation, Delta::Frames(1), false, Align::None).unwrap();
    assert_same("TUM RPE", &ours.stats, &evo(&["evo_rpe", "tum", gs, es]));
    let ours = traj::rpe(&ga, &ea, PoseRelation::AngleDeg, Delta::Frames(1), false, Align::None).unwrap();
    assert_same("TUM RPE angle", &ours.stats, &evo(&["evo_rpe", "tum", gs, es, "-r", "angle_deg"]));
}

#[test]
fn our_tum_files_round_trip_through_evo() {
    // A trajectory we write must read back in evo with the same numbers as ours: write the
    // KITTI pair as TUM and compare evo_ape on those files with our APE on the originals.
    let d = evo_dir();
    let g = Trajectory::read_kitti(d.join("KITTI_00_gt.txt")).unwrap();
    let e = Trajectory::read_kitti(d.join("KITTI_00_ORB.txt")).unwrap();
    let tmp = std::env::temp_dir().join(format!("pilotage-evo-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let (gp, ep) = (tmp.join("gt.tum"), tmp.join("est.tum"));
    g.write_tum(&gp).unwrap();
    e.write_tum(&ep).unwrap();
    let ours = traj::ape(&g, &e, PoseRelation::Translation, Align::Se3).unwrap();
    let theirs = evo(&["evo_ape", "tum", gp.to_str().unwrap(), ep.to_str().unwrap(), "-a"]);
    assert_same("TUM written by us", &ours.stats, &theirs);
    let back = Trajectory::read_tum(&gp).unwrap();
    assert_eq!(back.len(), g.len());
    std::fs::remove_dir_all(&tmp).ok();
}

#[test]
fn bad_trajectory_files_name_the_line() {
    let tmp = std::env::temp_dir().join(format!("pilotage-badtraj-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    let p = tmp.join("bad.tum");
    std::fs::write(&p, "# header\n0 1 2 3 0 0 0 1\n1 1 nan 3 0 0 0 1\n").unwrap();
    let e = Trajectory::read_tum(&p).unwrap_err().to_string();
    assert!(e.contains("bad.tum") && e.contains("line 3"), "{e}");
    std::fs::write(&p, "0 1 2 3 0 0 0\n").unwrap();
    let e = Trajectory::read_tum(&p).unwrap_err().to_string();
    assert!(e.contains("line 1") && e.contains("7 values"), "{e}");
    std::fs::write(&p, "0 1 2 3 0 0 0 0\n").unwrap();
    assert!(Trajectory::read_tum(&p).unwrap_err().to_string().contains("quaternion"));
    assert!(Trajectory::read_tum(tmp.join("missing.tum")).unwrap_err().to_string().contains("missing.tum"));
    std::fs::remove_dir_all(&tmp).ok();
}

#[cfg(all(feature = "vision", feature = "nn", feature = "rerun"))]
#[test]
fn the_eval_command_prints_evo_s_numbers() {
    let d = evo_dir();
    let (gt, est) = (d.join("KITTI_00_gt.txt"), d.join("KITTI_00_ORB.txt"));
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(["eval", "ape", "kitti"])
        .args([&gt, &est])
        .args(["-a", "--json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let ours: EvoStats = serde_json::from_slice(&o.stdout).unwrap();
    let theirs = evo(&["evo_ape", "kitti", gt.to_str().unwrap(), est.to_str().unwrap(), "-a"]);
    assert_same("pilotage eval ape", &ours, &theirs);
    // A missing file is an error that names it, not a panic.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"))
        .args(["eval", "rpe", "tum", "/nonexistent/gt.tum", "/nonexistent/est.tum"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent/gt.tum"));
}
