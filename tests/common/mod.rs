//! Shared helpers of the integration tests.
#![allow(dead_code)]

use pilotage::map::XyzTiles;
use std::path::PathBuf;

/// The data folder that scripts/setup fills. Tests fail (not skip) when it is missing: CI runs
/// them through scripts/test, which runs scripts/setup first.
pub fn data() -> PathBuf {
    let d = pilotage::data_dir();
    let d = if d.is_absolute() { d } else { PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(d) };
    assert!(d.join("tiles/wv3").is_dir(), "{} has no tiles: run scripts/setup first", d.display());
    d
}

pub fn wv3() -> XyzTiles {
    XyzTiles::open(data().join("tiles/wv3")).expect("open wv3 tiles")
}

pub fn wv2() -> XyzTiles {
    XyzTiles::open(data().join("tiles/wv2")).expect("open wv2 tiles")
}

/// The project's venv binaries (rerun, python).
pub fn venv_bin(name: &str) -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv/bin").join(name);
    assert!(p.exists(), "{} is missing: run scripts/setup first", p.display());
    p
}
