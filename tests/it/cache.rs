//! The tile cache keeps its memory limit and serves repeated tiles without decoding again; the
//! disk cache of view sets and backbone features (`PILOTAGE_CACHE`, src/nn/cache.rs) changes no
//! answer.

use crate::common;

use pilotage::map::{MapSource, RenderRequest, TileCache, TilePyramid, XyzTiles};
use std::sync::Arc;

#[test]
fn the_cache_stays_under_its_limit_and_hits_on_reuse() {
    // Room for 8 decoded tiles (256² grey + 256² validity ≈ 131 kB each).
    let limit = 8 * 131_200;
    let cache = Arc::new(TileCache::new(limit));
    let map = XyzTiles::open_with_cache(common::data().join("tiles/wv3"), Arc::clone(&cache)).unwrap();
    let r = map.range(19).unwrap();
    for x in r.x_min..=r.x_max {
        for y in r.y_min..r.y_min + 3 {
            map.tile(pilotage::geo::TileId::new(19, x, y)).unwrap();
            let (_, _, held, bytes) = cache.stats();
            assert!(bytes <= limit && held <= 8, "{held} tiles, {bytes} bytes");
        }
    }
    let (_, misses, _, _) = cache.stats();
    assert_eq!(misses as u32, (r.x_max - r.x_min + 1) * 3);
    // A window rendered twice decodes its tiles once.
    let c = map.bounds().centre();
    let req = RenderRequest::north_up(c, 128, 128, 0.25);
    map.render(&req).unwrap();
    let (h0, m0, _, _) = cache.stats();
    map.render(&req).unwrap();
    let (h1, m1, _, _) = cache.stats();
    assert_eq!(m1, m0, "second render decoded again");
    assert!(h1 > h0);
}

/// `eval regress` on 64 test views: without the cache, then with a fresh folder (written), again
/// (read back, nothing written), and with every entry damaged (recomputed and written over):
/// the four reports are the same to the last digit but the time per fix. The suite runs with
/// the cache on (scripts/test), so this is what makes its figures the uncached ones.
#[cfg(feature = "nn")]
#[test]
fn a_cached_evaluation_is_the_uncached_one() {
    let dir = std::env::temp_dir().join(format!("pilotage-disk-cache-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let run = |cache: Option<&std::path::Path>| -> serde_json::Value {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_pilotage"));
        let args = "eval regress --json --no-compare --views 64 --seed 5 --threads 1";
        c.args(args.split(' ')).env("PILOTAGE_DATA", common::data());
        match cache {
            Some(d) => c.env("PILOTAGE_CACHE", d),
            None => c.env_remove("PILOTAGE_CACHE"),
        };
        let o = c.output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let mut r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        for m in r["models"].as_array_mut().unwrap() {
            m.as_object_mut().unwrap().remove("latency_ms");
        }
        r
    };
    let entries = |d: &std::path::Path| -> Vec<(std::path::PathBuf, u64, std::time::SystemTime)> {
        let mut v = Vec::new();
        for kind in std::fs::read_dir(d).unwrap() {
            for e in std::fs::read_dir(kind.unwrap().path()).unwrap() {
                let p = e.unwrap().path();
                let m = std::fs::metadata(&p).unwrap();
                v.push((p, m.len(), m.modified().unwrap()));
            }
        }
        v.sort();
        v
    };
    let plain = run(None);
    assert_eq!(run(Some(&dir)), plain, "first run with the cache");
    let written = entries(&dir);
    let kinds: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|k| k.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(kinds.contains(&"views".into()) && kinds.contains(&"backbone".into()), "{kinds:?}");
    assert_eq!(run(Some(&dir)), plain, "read back from the cache");
    assert_eq!(entries(&dir), written, "a run that hits wrote");
    for (p, len, _) in &written {
        let mut b = std::fs::read(p).unwrap();
        b.truncate(*len as usize / 2);
        std::fs::write(p, b).unwrap();
    }
    assert_eq!(run(Some(&dir)), plain, "damaged entries");
    let rewritten = entries(&dir);
    assert_eq!(
        rewritten.iter().map(|(p, l, _)| (p, l)).collect::<Vec<_>>(),
        written.iter().map(|(p, l, _)| (p, l)).collect::<Vec<_>>(),
        "damaged entries written again in full"
    );
    std::fs::remove_dir_all(&dir).ok();
}
