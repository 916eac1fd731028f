//! Where the binary finds its shipped files (the trained models, the default routes) without
//! its source tree: the binary may be installed anywhere and run from any folder.
//!
//! The models folder is the first of: `--models DIR` (or `$PILOTAGE_MODELS`), `models/` in the
//! data folder (`$PILOTAGE_DATA`, default `data/`), the installed folder
//! `<prefix>/share/pilotage/models` beside `<prefix>/bin/pilotage`, and `fixtures/models` in the
//! current folder (a checkout of the project). The routes folder is found the same way
//! (`routes/`). A folder that is missing everywhere is an error naming every place looked.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

static MODELS: OnceLock<Option<(PathBuf, &'static str)>> = OnceLock::new();

/// Sets the models folder the user gave for the rest of the process (once, from the command
/// line or the environment), with where it was given (`--models`, `$PILOTAGE_MODELS`).
pub fn set_models(dir: Option<(PathBuf, &'static str)>) {
    let _ = MODELS.set(dir);
}

/// The places a shipped folder `kind` (`models`, `routes`) is looked for, in order, each with
/// what put it there.
fn candidates(kind: &str) -> Vec<(PathBuf, String)> {
    let mut c = Vec::new();
    if kind == "models"
        && let Some(Some((d, given))) = MODELS.get()
    {
        c.push((d.clone(), given.to_string()));
    }
    let data = pilotage::data_dir();
    c.push((data.join(kind), format!("the data folder ({})", data.display())));
    if let Some(prefix) =
        std::env::current_exe().ok().and_then(|e| e.parent()?.parent().map(Path::to_path_buf))
    {
        c.push((prefix.join("share/pilotage").join(kind), "the installed folder".into()));
    }
    c.push((PathBuf::from("fixtures").join(kind), "a checkout of pilotage in the current folder".into()));
    c
}

/// The folder of shipped `kind` files, or an error naming every place looked.
pub fn dir(kind: &str) -> Result<PathBuf, String> {
    let c = candidates(kind);
    if let Some((d, why)) = c.first().filter(|(_, why)| why.starts_with("--") || why.starts_with('$'))
        && !d.is_dir()
    {
        return Err(format!("{why} {}: not a folder", d.display()));
    }
    if let Some((d, _)) = c.iter().find(|(d, _)| d.is_dir()) {
        return Ok(d.clone());
    }
    let looked: Vec<String> = c.iter().map(|(d, why)| format!("{} ({why})", d.display())).collect();
    let give =
        if kind == "models" { "give --models DIR (or $PILOTAGE_MODELS)" } else { "give the file's path" };
    Err(format!(
        "no {kind} folder: looked in {}; {give}, or install the shipped files (scripts/install)",
        looked.join(", ")
    ))
}

/// The shipped model `name` (a file in the models folder).
pub fn model(name: &str) -> Result<PathBuf, String> {
    let p = dir("models")?.join(name);
    if p.is_file() { Ok(p) } else { Err(format!("{}: no such model file", p.display())) }
}

/// The shipped route `name` (a file in the routes folder).
pub fn route(name: &str) -> Result<PathBuf, String> {
    let p = dir("routes")?.join(name);
    if p.is_file() { Ok(p) } else { Err(format!("{}: no such route file", p.display())) }
}
