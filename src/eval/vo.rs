//! `pilotage eval vo`: FeatureOdometry, the Siamese network and the hybrid side by side on
//! pairs rendered from the held-out region of a map (never trained on), in named sets:
//! - `clean`: no photometric effects, at least 50% overlap (FeatureOdometry's home ground);
//! - `mixed`: the training distribution of effects, displacements and turns;
//! - hard sets: `blur` (8–14 px motion blur), `haze` (55–75%), `low-texture` (contrast cut to
//!   10–18%), `large` (displacement 30–50% of the footprint, mixed effects).

use crate::map::MapSource;
use crate::nn::NnError;
use crate::nn::pairs::{Effects, Pair, PairConfig, PairSampler, Region};
use crate::vo::hybrid::{HybridOdometry, HybridSource};
use pilotage_filters::Odometry;
use std::time::Instant;

/// One set of pairs.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SetSpec {
    pub name: &'static str,
    pub effects: Effects,
    pub min_shift: f64,
    pub max_shift: f64,
    /// Keep only pairs whose frames overlap at least this much (fraction of frame 1).
    pub min_overlap: f64,
    pub hard: bool,
    /// Both views with exactly these effects instead of the `effects` draws ([`effect_sets`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub photometric: Option<crate::sim::Photometric>,
}

/// The sets of the issue-5 table.
pub fn standard_sets() -> Vec<SetSpec> {
    let s = |name, effects, min_shift, max_shift, min_overlap, hard| SetSpec {
        name,
        effects,
        min_shift,
        max_shift,
        min_overlap,
        hard,
        photometric: None,
    };
    vec![
        s("clean", Effects::Clean, 0.0, 0.5, 0.5, false),
        s("mixed", Effects::Mixed, 0.0, 0.5, 0.0, false),
        s("blur", Effects::Blur, 0.0, 0.3, 0.0, true),
        s("haze", Effects::Haze, 0.0, 0.3, 0.0, true),
        s("low-texture", Effects::LowContrast, 0.0, 0.3, 0.0, true),
        s("large", Effects::Mixed, 0.3, 0.5, 0.0, true),
    ]
}

/// One camera effect at a time at the levels of issue 46's table, the rest off: `none`, then
/// noise σ 2/4/8 grey levels, motion blur 1.5/3 px, haze 0.12/0.3, contrast 0.85/0.7, cloud
/// shadows 3/6 (darkness 0.3), vignetting 0.2/0.4; and `camera`, the default camera
/// ([`crate::sim::Photometric::realistic`]: of it, a pair sees the noise and the vignetting).
/// Displacements up to 30% of the footprint.
pub fn effect_sets() -> Vec<SetSpec> {
    use crate::sim::Photometric;
    let off = Photometric::perfect();
    let levels: [(&'static str, Photometric); 15] = [
        ("none", off),
        ("noise-2", Photometric { noise_std: 2.0, ..off }),
        ("noise-4", Photometric { noise_std: 4.0, ..off }),
        ("noise-8", Photometric { noise_std: 8.0, ..off }),
        ("blur-1.5", Photometric { blur_px: 1.5, ..off }),
        ("blur-3", Photometric { blur_px: 3.0, ..off }),
        ("haze-0.12", Photometric { haze: 0.12, ..off }),
        ("haze-0.3", Photometric { haze: 0.3, ..off }),
        ("contrast-0.85", Photometric { contrast: 0.85, ..off }),
        ("contrast-0.7", Photometric { contrast: 0.7, ..off }),
        ("clouds-3", Photometric { cloud_shadows: 3, cloud_darkness: 0.3, ..off }),
        ("clouds-6", Photometric { cloud_shadows: 6, cloud_darkness: 0.3, ..off }),
        ("vignetting-0.2", Photometric { vignetting: 0.2, ..off }),
        ("vignetting-0.4", Photometric { vignetting: 0.4, ..off }),
        ("camera", Photometric::realistic()),
    ];
    levels
        .into_iter()
        .map(|(name, p)| SetSpec {
            name,
            effects: Effects::Clean,
            min_shift: 0.0,
            max_shift: 0.3,
            min_overlap: 0.0,
            hard: false,
            photometric: Some(p),
        })
        .collect()
}

/// Figures of one method on one set.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct MethodStats {
    pub pairs: usize,
    /// Share of pairs with an answer (not a typed failure).
    pub answered: f64,
    /// Of the answered: median and 90th percentile translation error, px of the full frame
    /// and % of the footprint; median rotation error, degrees.
    pub median_px: f64,
    pub p90_px: f64,
    pub median_pct: f64,
    pub p90_pct: f64,
    pub median_rot_deg: f64,
    /// Share of all pairs answered within 10% of the footprint (failures count as misses).
    pub within_10pct: f64,
    /// Of the answered: share whose error lies within 1σ of the reported covariance, per axis
    /// (dx, dy, dθ) averaged.
    pub within_1sigma: f64,
    /// Of the answered: the 68.3% quantile of |error| / σ per axis (dx, dy, dθ), σ from the
    /// reported covariance: 1 where the σ is honest, below 1 where it is conservative (the
    /// factor that would make it honest).
    pub z68: [f64; 3],
    /// Mean wall time per pair, ms (this machine, libtorch's thread count as set).
    pub ms_per_pair: f64,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SetReport {
    pub set: SetSpec,
    pub mean_overlap: f64,
    pub features: MethodStats,
    pub siamese: MethodStats,
    pub hybrid: MethodStats,
    /// How often each hybrid stage gave the answer: features, windowed, seeded, network.
    pub hybrid_sources: [usize; 4],
    /// Pairs where features answered and the hybrid's error exceeds theirs by more than
    /// 0.05 px (the issue: never worse than features where they work).
    pub hybrid_worse_than_features: usize,
}

/// One method's answer on one pair: translation error (m), rotation error (rad), |e|/σ.
#[derive(Debug, Clone, Copy)]
pub struct Answer {
    pub err_m: f64,
    pub err_rad: f64,
    pub z: [f64; 3],
}

pub fn answer(p: &Pair, o: &Odometry) -> Answer {
    let (ex, ey) = (o.dx - p.dx, o.dy - p.dy);
    let et = crate::geo::wrap_pi(o.dtheta - p.dtheta);
    let sd = |k: usize| o.cov[(k, k)].max(1e-30).sqrt();
    Answer {
        err_m: ex.hypot(ey),
        err_rad: et.abs(),
        z: [ex.abs() / sd(0), ey.abs() / sd(1), et.abs() / sd(2)],
    }
}

/// Fraction of frame 1 (a 16×12 grid of points) that frame 2 also sees.
pub fn overlap(p: &Pair) -> f64 {
    let (w, h) = (p.width as f64, p.height as f64);
    let gsd = p.footprint / w;
    let (s, c) = p.dtheta.sin_cos();
    let mut inside = 0;
    for j in 0..12 {
        for i in 0..16 {
            // Body coordinates (forward, right) of the grid point, relative to frame 1's centre.
            let (u, v) = ((i as f64 + 0.5) / 16.0 * w - 0.5 * w, (j as f64 + 0.5) / 12.0 * h - 0.5 * h);
            let (f, r) = (-v * gsd - p.dx, u * gsd - p.dy);
            // Into frame 2's body axes (turned by dθ).
            let (f2, r2) = (c * f + s * r, -s * f + c * r);
            if r2.abs() <= 0.5 * w * gsd && f2.abs() <= 0.5 * h * gsd {
                inside += 1;
            }
        }
    }
    inside as f64 / 192.0
}

fn stats(answers: &[Option<Answer>], pairs: &[Pair], ms: f64) -> MethodStats {
    let n = answers.len().max(1) as f64;
    let mut px = Vec::new();
    let mut pct = Vec::new();
    let mut rot = Vec::new();
    let mut within10 = 0usize;
    let mut in1 = 0usize;
    let mut z: [Vec<f64>; 3] = Default::default();
    for (a, p) in answers.iter().zip(pairs) {
        if let Some(a) = a {
            for (k, v) in z.iter_mut().enumerate() {
                v.push(a.z[k]);
            }
            let gsd = p.footprint / p.width as f64;
            px.push(a.err_m / gsd);
            pct.push(100.0 * a.err_m / p.footprint);
            rot.push(a.err_rad.to_degrees());
            if a.err_m <= 0.1 * p.footprint {
                within10 += 1;
            }
            in1 += a.z.iter().filter(|&&z| z <= 1.0).count();
        }
    }
    let q = |v: &mut Vec<f64>, q: f64| {
        v.sort_by(f64::total_cmp);
        crate::stats::quantile_sorted(v, q)
    };
    let answered = px.len();
    MethodStats {
        pairs: answers.len(),
        answered: answered as f64 / n,
        median_px: q(&mut px, 0.5),
        p90_px: q(&mut px, 0.9),
        median_pct: q(&mut pct, 0.5),
        p90_pct: q(&mut pct, 0.9),
        median_rot_deg: q(&mut rot, 0.5),
        within_10pct: within10 as f64 / n,
        within_1sigma: if answered == 0 { f64::NAN } else { in1 as f64 / (3 * answered) as f64 },
        z68: z.map(|mut v| q(&mut v, 0.683)),
        ms_per_pair: ms,
    }
}

/// Renders `n` pairs of a set from the held-out region (seeded; pairs below the set's overlap
/// are drawn again).
pub fn set_pairs(
    map: &dyn MapSource,
    base: PairConfig,
    set: &SetSpec,
    n: usize,
    seed: u64,
) -> Result<Vec<Pair>, NnError> {
    let cfg = PairConfig { effects: set.effects, min_shift: set.min_shift, max_shift: set.max_shift, ..base };
    let mut sampler = PairSampler::new(map, cfg, Region::HeldOut)?;
    if let Some(p) = set.photometric {
        sampler = sampler.with_fixed_effects(p)?;
    }
    let mut out = Vec::with_capacity(n);
    let mut k = 0u64;
    while out.len() < n {
        let p = sampler.sample(crate::nn::train::pair_seed(seed, 0xE7A1, k))?;
        k += 1;
        if overlap(&p) >= set.min_overlap {
            out.push(p);
        }
        if k > 50 * n as u64 + 100 {
            return Err(NnError::BadConfig {
                field: "min_overlap",
                value: set.min_overlap.to_string(),
                reason: "too few pairs reach this overlap",
            });
        }
    }
    Ok(out)
}

/// Evaluates the three methods on one set of pairs.
pub fn evaluate_set(
    hybrid: &HybridOdometry,
    set: &SetSpec,
    pairs: &[Pair],
) -> Result<SetReport, crate::vo::hybrid::HybridError> {
    let (mut fa, mut sa, mut ha) = (Vec::new(), Vec::new(), Vec::new());
    let (mut ft, mut st, mut ht) = (0.0, 0.0, 0.0);
    let mut sources = [0usize; 4];
    let mut worse = 0;
    for p in pairs {
        let t = Instant::now();
        let f = hybrid.features.measure(&p.f1, 0.0, &p.f2, 0.1, p.altitude).ok().map(|o| answer(p, &o));
        ft += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let s = answer(p, &hybrid.network.measure(&p.f1, 0.0, &p.f2, 0.1, p.altitude)?);
        st += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let hm = hybrid.measure(&p.f1, 0.0, &p.f2, 0.1, p.altitude)?;
        ht += t.elapsed().as_secs_f64();
        sources[match hm.source {
            HybridSource::Features => 0,
            HybridSource::Windowed => 1,
            HybridSource::Seeded => 2,
            HybridSource::Network => 3,
        }] += 1;
        let h = answer(p, &hm.odometry);
        if let Some(f) = f {
            let gsd = p.footprint / p.width as f64;
            if (h.err_m - f.err_m) / gsd > 0.05 {
                worse += 1;
            }
        }
        fa.push(f);
        sa.push(Some(s));
        ha.push(Some(h));
    }
    let n = pairs.len().max(1) as f64;
    Ok(SetReport {
        set: *set,
        mean_overlap: pairs.iter().map(overlap).sum::<f64>() / n,
        features: stats(&fa, pairs, 1e3 * ft / n),
        siamese: stats(&sa, pairs, 1e3 * st / n),
        hybrid: stats(&ha, pairs, 1e3 * ht / n),
        hybrid_sources: sources,
        hybrid_worse_than_features: worse,
    })
}

/// The table of [`evaluate_set`] reports, one row per set and method.
pub fn table(reports: &[SetReport]) -> String {
    let mut s = String::new();
    s.push_str("set          method    answered  median px  p90 px  median %fp  p90 %fp  median rot°  ≤10% fp  in 1σ   ms/pair\n");
    for r in reports {
        for (name, m) in [("features", &r.features), ("siamese", &r.siamese), ("hybrid", &r.hybrid)] {
            s.push_str(&format!(
                "{:<12} {:<9} {:>7.1}%  {:>9.3}  {:>6.2}  {:>10.2}  {:>7.2}  {:>11.3}  {:>6.1}%  {:>5.1}%  {:>7.1}\n",
                r.set.name,
                name,
                100.0 * m.answered,
                m.median_px,
                m.p90_px,
                m.median_pct,
                m.p90_pct,
                m.median_rot_deg,
                100.0 * m.within_10pct,
                100.0 * m.within_1sigma,
                m.ms_per_pair
            ));
        }
        let [f, w, sd, nt] = r.hybrid_sources;
        s.push_str(&format!(
            "{:<12} (hybrid answers: features {f}, windowed {w}, seeded {sd}, network {nt}; worse than features on {} pairs; mean overlap {:.0}%)\n",
            r.set.name,
            r.hybrid_worse_than_features,
            100.0 * r.mean_overlap
        ));
    }
    s
}
