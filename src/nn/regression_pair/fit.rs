use super::*;

/// Scored picked predictions of `set`'s views.
pub fn scored(roi: &Roi, preds: &[Prediction], set: &ViewSet) -> Vec<Scored> {
    preds.iter().zip(&set.views).map(|(p, v)| Scored::at(roi, *p, v.position)).collect()
}

pub(super) fn mean_median(e: &mut [f64]) -> (f64, f64) {
    e.sort_by(f64::total_cmp);
    (e.iter().sum::<f64>() / e.len().max(1) as f64, crate::stats::nearest_rank_sorted(e, 0.5))
}

/// Makes the pair of the models at `first` and `second` and writes its card at `out`
/// (`NAME.json`, beside or above the members): the pair's calibration fitted on the first
/// member's validation views (both members' own, checked), least NLL σ map then a quantile
/// map ([`RadialMap`]), then with `deployed` the fix source's stage on the same places
/// rendered like the deployed camera. `options` give the card's disagreement, fusion
/// distance and tones, and with `views` the number of validation draws the fit reads instead of the
/// card's `val_views` (the same draws extended: the views stay out of both members'
/// training and test areas). `command` is recorded.
pub fn fit_pair(
    first: &Path,
    second: &Path,
    out: &Path,
    camera_map: &dyn MapSource,
    deployed: Option<DeployedFit>,
    options: PairOptions,
    command: &str,
) -> Result<PairCard, NnError> {
    let PairOptions { views, disagreement, fuse_within_m, familiarity_gain, tone } = options;
    for t in &tone {
        t.check().map_err(|(field, v, reason)| NnError::BadConfig { field, value: v.to_string(), reason })?;
    }
    if let Some(g) = familiarity_gain.filter(|g| !(g.is_finite() && (0.0..=32.0).contains(g))) {
        return Err(NnError::BadConfig {
            field: "familiarity_gain",
            value: g.to_string(),
            reason: "the calibration's familiarity gain lies in [0, 32]",
        });
    }
    if check_disagreement(disagreement).is_err() {
        return Err(NnError::BadConfig {
            field: "disagreement",
            value: disagreement.to_string(),
            reason: "the share of the members' disagreement added to the pair's covariance lies in [0, 100]",
        });
    }
    if check_fuse_within(fuse_within_m).is_err() {
        return Err(NnError::BadConfig {
            field: "fuse_within_m",
            value: fuse_within_m.to_string(),
            reason: "the distance within which the members' means are fused lies in [0, 1000] m",
        });
    }
    if out.extension().and_then(|e| e.to_str()) != Some("json") {
        return Err(file_err(out, "a pair's card ends in .json".into()));
    }
    if let Some(n) = views.filter(|&n| !(20..=20_000).contains(&n)) {
        return Err(NnError::BadConfig {
            field: "views",
            value: n.to_string(),
            reason: "a pair's calibration is fitted on 20 to 20000 validation views",
        });
    }
    let mut a = load_member(first, out, 0)?;
    let mut b = load_member(second, out, 1)?;
    RegressionPair::check(&a, &b).map_err(|e| file_err(out, e))?;
    a.set_tone(tone[0]);
    b.set_tone(tone[1]);
    let refs = [first, second].map(|p| -> Result<MemberRef, NnError> {
        Ok(MemberRef {
            file: crate::nn::relative_to(p, out),
            fingerprint: crate::nn::descriptor::file_fingerprint(p)?,
        })
    });
    let [ra, rb] = refs;
    let roi = a.net.roi;
    let val = validation_views(camera_map, &a.card, None, views)?;
    let mut pair = RegressionPair {
        members: [a, b],
        card: PairCard {
            kind: PAIR_KIND.into(),
            format: crate::nn::CARD_FORMAT,
            members: vec![ra?, rb?],
            calibration: None,
            deployed: None,
            disagreement,
            fuse_within_m,
            tone,
            fit: None,
            command: command.into(),
        },
        roi,
        fingerprint: 0,
    };
    let reading = pair.read_set(&val)?;
    let sc = scored(&roi, &reading.picked_calibrated(), &val);
    let member_mean_m = [0, 1].map(|k| {
        let mut e: Vec<f64> = scored(&roi, &reading.calibrated[k], &val).iter().map(Scored::error).collect();
        mean_median(&mut e).0
    });
    let mut e: Vec<f64> = sc.iter().map(Scored::error).collect();
    let (mean_m, median_m) = mean_median(&mut e);
    let mut cal = fit_calibration_nll_at(&sc, &roi, familiarity_gain);
    let d2: Vec<f64> = sc.iter().map(|s| s.d2_calibrated(&roi, &cal)).collect();
    let map = RadialMap::fit(&d2).ok_or_else(|| NnError::BadConfig {
        field: "val_views",
        value: d2.len().to_string(),
        reason: "a quantile recalibration needs at least 20 validation views with a finite distance",
    })?;
    cal.radial = Some(map);
    let after: Vec<f64> = d2.iter().map(|&d| cal.radial_d2(d)).collect();
    cal.coverage_after = coverage(&after, 1.0);
    pair.card.calibration = Some(cal);
    pair.card.fit =
        Some(PairFitRecord { views: sc.len(), picked: reading.counts(), mean_m, median_m, member_mean_m });
    if let Some(d) = deployed {
        let dv = validation_views(camera_map, &pair.members[0].card, Some(d.effects), views)?;
        let r = pair.read_set(&dv)?;
        let sc = scored(&roi, &r.picked_calibrated(), &dv);
        let major: Vec<f64> =
            sc.iter().map(|s| major_sigma(&s.prediction.covariance_ne(&roi, &cal))).collect();
        let d2: Vec<f64> = sc.iter().map(|s| s.d2_calibrated(&roi, &cal)).collect();
        pair.card.deployed = Some(
            fit_deployed_scale(&major, &d2, d.max_sigma_m, d.gate_sigma, d.effects)
                .ok_or(NnError::NothingToFit { views: major.len(), max_sigma_m: d.max_sigma_m })?,
        );
    }
    let tmp = out.with_extension("tmp.json");
    let text = serde_json::to_string_pretty(&pair.card).expect("a card serialises");
    std::fs::write(&tmp, text + "\n").map_err(|e| file_err(&tmp, e.to_string()))?;
    std::fs::rename(&tmp, out).map_err(|e| file_err(out, e.to_string()))?;
    Ok(pair.card)
}
