//! Render a camera frame from the October tiles and find it on the June tiles: the absolute fix
//! behind `pilotage locate`, in a dozen lines. Run `scripts/setup` first for the data.
//!
//! `cargo run --example find_frame_on_map`

use pilotage::fix::ncc::{NccConfig, match_frame};
use pilotage::geo::{Geodetic, LocalFrame, Ned};
use pilotage::map::{MapSource, RenderRequest, XyzTiles};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let data = pilotage::data_dir();
    let camera_map = XyzTiles::open(data.join("tiles/wv3"))?;
    let reference = XyzTiles::open(data.join("tiles/wv2"))?;
    let truth = camera_map.bounds().centre();
    let frame = camera_map.render(&RenderRequest::north_up(truth, 320, 240, 0.5))?;
    // The navigator believes it is 15 m north and 10 m west of the truth.
    let lf = LocalFrame::new(Geodetic::new(truth.lat, truth.lon, 0.0));
    let prior = lf.to_geodetic(Ned::new(15.0, -10.0, 0.0)).latlon();
    let m = match_frame(&frame.data, 320, 240, 0.5, 0.0, prior, &reference, &NccConfig::default())?;
    let err = lf.latlon_to_ned(m.position);
    println!("truth {truth}\nprior {prior}\nfound {} (NCC {:.3})", m.position, m.score);
    println!("error {:.2} m (north {:+.2}, east {:+.2})", err.n.hypot(err.e), err.n, err.e);
    Ok(())
}
