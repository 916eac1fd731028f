//! Find a camera frame anywhere on the map with no prior: the retrieval fix (issue 6). The
//! frame comes from the October tiles at a place in the map's held-out east, the map is the
//! June tiles; the index is built on first use into `out/index` (about a minute).
//!
//! `cargo run --release --example find_frame_without_prior`

use pilotage::fix::index::DescriptorIndex;
use pilotage::fix::retrieval::{IndexOptions, Retrieval, RetrievalConfig, build_index};
use pilotage::geo::{Geodetic, LatLon, LocalFrame, Ned};
use pilotage::map::{MapSource, RenderRequest, XyzTiles};
use pilotage::nn::DescriptorNet;
use std::path::Path;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let data = pilotage::data_dir();
    let camera_map = XyzTiles::open(data.join("tiles/wv3"))?;
    let reference = XyzTiles::open(data.join("tiles/wv2"))?;
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/models/retrieval.safetensors");
    let (net, _) = DescriptorNet::load(&model, tch::Device::Cpu)?;
    let dir = Path::new("out/index");
    let index = match DescriptorIndex::open(dir) {
        // Reused when built by this model with the default options.
        Ok(i)
            if i.fingerprint() == net.fingerprint
                && i.manifest.mirrored == IndexOptions::default().mirrored
                && i.manifest.reference_offset_m == IndexOptions::default().reference_offset_m =>
        {
            i
        }
        _ => build_index(&net, &model, &reference, Default::default(), dir, "example", &mut |_, _| {})?,
    };
    let retrieval = Retrieval::new(net, index, &reference, RetrievalConfig::default())?;

    // A frame 200 m east of the map's centre, camera yawed 40°, at 0.5 m/px; the compass
    // reads 41.5°.
    let c = reference.bounds().centre();
    let truth: LatLon =
        LocalFrame::new(Geodetic::new(c.lat, c.lon, 0.0)).to_geodetic(Ned::new(0.0, 200.0, 0.0)).latlon();
    let yaw = 40f64.to_radians();
    let frame = camera_map.render(&RenderRequest::north_up(truth, 320, 240, 0.5).with_rotation(yaw))?;
    let out = retrieval.locate(&frame.data, 320, 240, 0.5, 41.5f64.to_radians())?;
    let t = out.timings;
    println!(
        "{} candidates, {:.1} ms (network {:.1}, search {:.2}, verification {:.1})",
        out.candidates.len(),
        1e3 * (t.network + t.search + t.verify),
        1e3 * t.network,
        1e3 * t.search,
        1e3 * t.verify
    );
    match out.result {
        Ok(fix) => {
            let e = LocalFrame::new(Geodetic::new(truth.lat, truth.lon, 0.0)).latlon_to_ned(fix.position);
            println!(
                "fix {} heading {:.2}° (truth 40°), error {:.2} m, σ north {:.2} m east {:.2} m",
                fix.position,
                fix.heading.to_degrees(),
                e.n.hypot(e.e),
                fix.covariance[0][0].sqrt(),
                fix.covariance[1][1].sqrt()
            );
        }
        Err(rejection) => println!("no fix: {rejection}"),
    }
    Ok(())
}
