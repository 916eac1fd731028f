//! The binary away from its source tree: installed as `scripts/install` lays it out
//! (`<prefix>/bin/pilotage`, the shipped files in `<prefix>/share/pilotage/`), run from another
//! folder, it finds its models and routes; with none anywhere it says where it looked.

use crate::common;
use std::path::{Path, PathBuf};

/// A prefix under the target folder holding `bin/pilotage` (a hard link to the test build's
/// binary: the same file system) and, with `shipped`, `share/pilotage/{models,routes}` copied
/// from fixtures/.
fn prefix(name: &str, shipped: bool) -> PathBuf {
    let p = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("install-{}-{name}", std::process::id()));
    std::fs::remove_dir_all(&p).ok();
    std::fs::create_dir_all(p.join("bin")).unwrap();
    std::fs::hard_link(env!("CARGO_BIN_EXE_pilotage"), p.join("bin/pilotage"))
        .or_else(|_| std::fs::copy(env!("CARGO_BIN_EXE_pilotage"), p.join("bin/pilotage")).map(|_| ()))
        .unwrap();
    if shipped {
        let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures");
        for kind in ["models", "routes"] {
            let to = p.join("share/pilotage").join(kind);
            std::fs::create_dir_all(&to).unwrap();
            for e in std::fs::read_dir(fixtures.join(kind)).unwrap() {
                let e = e.unwrap();
                if e.file_type().unwrap().is_file() {
                    std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
                }
            }
        }
    }
    p
}

/// Installed and run from an empty folder, `pilotage fly` finds its default route and
/// `eval regress` its default model in the installed folder; `--models` (or `$PILOTAGE_MODELS`)
/// points elsewhere and wins (a flight's regression fixes read the model from a copy); with no shipped files anywhere, each names every place it looked. Nothing reads the
/// source tree (the binary's path and the current folder are the only clues it has).
#[test]
fn the_installed_binary_finds_its_files_from_any_folder() {
    let p = prefix("shipped", true);
    let away = p.join("elsewhere");
    std::fs::create_dir_all(&away).unwrap();
    let run = |bin: &Path, args: &[&str], data: &Path| {
        std::process::Command::new(bin)
            .args(args)
            .current_dir(&away)
            .env("PILOTAGE_DATA", data)
            .output()
            .unwrap()
    };
    let bin = p.join("bin/pilotage");
    let out = p.join("flight");
    let o =
        run(&bin, &["fly", "--max-frames", "20", "--json", "--out", out.to_str().unwrap()], &common::data());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.join("trajectory.csv").is_file());
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(report["route"].as_str().unwrap().ends_with("share/pilotage/routes/survey.toml"), "{report}");
    // `--models` to a copy of the models elsewhere: the flight's regression fixes read it.
    let copy = p.join("my-models");
    std::fs::create_dir_all(&copy).unwrap();
    for e in std::fs::read_dir(p.join("share/pilotage/models")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), copy.join(e.file_name())).unwrap();
    }
    let args = ["--models", copy.to_str().unwrap(), "fly", "--fixes", "regression", "--max-frames", "20"];
    let o = run(&bin, &[&args[..], &["--json", "--out", out.to_str().unwrap()]].concat(), &common::data());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let model = report["regression_model"].as_str().unwrap();
    assert!(model.starts_with(copy.to_str().unwrap()), "{model}");
    // `--models` to a folder without the model: named, with the file it wanted.
    let empty = p.join("no-models");
    std::fs::create_dir_all(&empty).unwrap();
    let o = run(
        &bin,
        &["--models", empty.to_str().unwrap(), "eval", "regress", "--views", "10"],
        &common::data(),
    );
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("no-models") && e.contains("regression.safetensors"), "{e}");
    let o = run(&bin, &["--models", "/nonexistent/models", "eval", "regress"], &common::data());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("--models /nonexistent/models: not a folder"), "{e}");
    let o = std::process::Command::new(&bin)
        .args(["eval", "regress"])
        .current_dir(&away)
        .env("PILOTAGE_DATA", common::data())
        .env("PILOTAGE_MODELS", "/nonexistent/models")
        .output()
        .unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("$PILOTAGE_MODELS /nonexistent/models: not a folder"), "{e}");
    // No shipped files anywhere: every place looked is named.
    let bare = prefix("bare", false);
    let o = run(&bare.join("bin/pilotage"), &["fly", "--max-frames", "5"], &empty);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("no routes folder"), "{e}");
    for place in ["no-models/routes", "share/pilotage/routes", "fixtures/routes"] {
        assert!(e.contains(place), "{place} not named: {e}");
    }
    std::fs::remove_dir_all(&p).ok();
    std::fs::remove_dir_all(&bare).ok();
}
