//! The integration tests: one binary, so that the OpenCV, libtorch and rerun stack links once
//! and the tests of every subsystem share one process (and its once-built view sets and
//! indexes). `cargo test --workspace --test it MODULE::` runs one module.

mod common;

mod area;
mod cache;
mod camera;
mod eval_traj;
mod fly;
mod geo;
mod geotiff;
mod graph;
mod install;
mod lens;
mod locate;
mod lost_track;
mod map_errors;
mod mavlink;
mod nav;
mod regression;
mod regression_pair;
mod retrieval;
mod run;
mod sim;
mod sim_effects;
mod stack;
mod tiles;
mod train;
mod view;
mod vo_feature;
mod vo_hybrid;
mod vo_real_images;
mod vo_siamese;
