use super::*;

/// What the deployed stage ([`DeployedScale`]) is fitted for.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DeployedFit {
    /// The deployed camera's photometric effects (default clean: the simulated flights').
    pub effects: crate::nn::pairs::Effects,
    /// The fix source's σ limit, m (default 60, `fix::regression::RegressionFixConfig`'s).
    pub max_sigma_m: f64,
    /// The filter's position gate, σ (default 5, `pilotage_filters::Config`'s).
    pub gate_sigma: f64,
}

impl Default for DeployedFit {
    fn default() -> Self {
        Self { effects: crate::nn::pairs::Effects::Clean, max_sigma_m: 60.0, gate_sigma: 5.0 }
    }
}

/// Fits the deployed stage of a calibrated network on the validation places of its card,
/// rendered with the deployed camera's effects.
pub(super) fn deployed_stage(
    net: &mut RegressionNet,
    card: &RegressionCard,
    camera_map: &dyn MapSource,
    d: DeployedFit,
) -> Result<DeployedScale, NnError> {
    let cal = card.calibration.ok_or(NnError::BadConfig {
        field: "calibration",
        value: "none".into(),
        reason: "the deployed stage scales the calibrated σ: calibrate first",
    })?;
    let val = validation_set(camera_map, card, Some(d.effects))?;
    net.set_logit_scale(cal.logit_scale);
    let sc = score(net, &val);
    net.set_logit_scale(1.0);
    let sc = sc?;
    let major: Vec<f64> =
        sc.iter().map(|s| major_sigma(&s.prediction.covariance_ne(&net.roi, &cal))).collect();
    let d2: Vec<f64> = sc.iter().map(|s| s.d2_calibrated(&net.roi, &cal)).collect();
    fit_deployed_scale(&major, &d2, d.max_sigma_m, d.gate_sigma, d.effects)
        .ok_or(NnError::NothingToFit { views: major.len(), max_sigma_m: d.max_sigma_m })
}

/// Fits the deployed stage of the calibrated model at `path` and writes it into its card.
pub fn fit_deployed(
    path: &Path,
    camera_map: &dyn MapSource,
    d: DeployedFit,
) -> Result<DeployedScale, NnError> {
    let (mut net, mut card) = RegressionNet::load(path, Device::Cpu)?;
    let stage = deployed_stage(&mut net, &card, camera_map, d)?;
    card.deployed = Some(stage);
    write_card(path, &card)?;
    Ok(stage)
}

/// What [`recalibrate`] fitted, and the validation views' error under it (the point estimate
/// does not depend on the spread; it does on the mirror images' look).
#[derive(Debug, Clone, Copy)]
pub struct Recalibrated {
    pub calibration: Calibration,
    pub deployed: Option<DeployedScale>,
    pub validation_mean_m: f64,
    pub validation_median_m: f64,
}

/// How [`recalibrate`] reads the card before it refits: the looks' weights and the
/// refinement (each None: as the card says), and the carried map the looks' prototypes are
/// rendered from.
#[derive(Clone, Copy, Default)]
pub struct Reading<'a> {
    /// The map the head was trained on, the one the vehicle carries: with it, the prototypes
    /// of every look the card then reads (mirror images, quarter turns) are fitted again on
    /// it; without it they stay the weights file's, and a look turned on is an error.
    pub carried: Option<&'a dyn MapSource>,
    /// The mirror images' weight ([`RegressionConfig::mirror_weight`]).
    pub mirror_weight: Option<f64>,
    /// The quarter turns' weight ([`RegressionConfig::turn_weight`]).
    pub turn_weight: Option<f64>,
    /// The sub-anchor refinement's scale on the logits ([`RegressionConfig::refine_scale`], 0 =
    /// none).
    pub refine_scale: Option<f64>,
    /// The refinement's radius, m ([`RegressionConfig::refine_radius_m`]).
    pub refine_radius_m: Option<f64>,
}

impl<'a> Reading<'a> {
    /// The card read as it says, its looks' prototypes fitted again on `carried`.
    pub fn of_card(carried: &'a dyn MapSource) -> Self {
        Self { carried: Some(carried), ..Self::default() }
    }
}

/// Refits the σ recalibration of the model at `path` on its validation views and writes it
/// into the card; the trained weights are not touched. `reading` first sets how the card reads
/// frames (the looks' weights and the refinement) and, with a carried map, fits the looks'
/// prototypes again (written into the weights file). With `deployed`, also fits the fix
/// source's second stage ([`DeployedScale`]) on the same validation places rendered with the
/// deployed camera's effects (else the card's stage is dropped: it was fitted over the old
/// calibration). Returns the new calibration and the deployed stage.
pub fn recalibrate(
    path: &Path,
    camera_map: &dyn MapSource,
    mode: CalibrationMode,
    deployed: Option<DeployedFit>,
    reading: Reading<'_>,
) -> Result<Recalibrated, NnError> {
    let Reading { carried, mirror_weight, turn_weight, refine_scale, refine_radius_m } = reading;
    let (mut net, mut card) = RegressionNet::load(path, Device::Cpu)?;
    if card.loss != Loss::Nll {
        return Err(NnError::File {
            path: path.with_extension("json"),
            reason: format!("trained with the {} loss: its σ outputs were never trained", card.loss.name()),
        });
    }
    card.config.refine_scale = refine_scale.unwrap_or(card.config.refine_scale);
    card.config.refine_radius_m = refine_radius_m.unwrap_or(card.config.refine_radius_m);
    let mirror = mirror_weight.unwrap_or(card.config.mirror_weight);
    let turns = turn_weight.unwrap_or(card.config.turn_weight);
    card.config.validate()?;
    net.config.refine_scale = card.config.refine_scale;
    net.config.refine_radius_m = card.config.refine_radius_m;
    let looks_changed = mirror != card.config.mirror_weight || turns != card.config.turn_weight;
    match carried {
        Some(map) => {
            if mirror > 0.0 {
                net.fit_mirror_prototypes(map, mirror)?;
            }
            if turns > 0.0 {
                net.fit_turn_prototypes(map, turns)?;
            }
        }
        None if looks_changed => {
            return Err(NnError::BadConfig {
                field: "carried",
                value: "none".into(),
                reason: "a changed look's prototypes are rendered from the carried map: give it",
            });
        }
        None => {}
    }
    net.config.mirror_weight = mirror;
    net.config.turn_weight = turns;
    card.config.mirror_weight = mirror;
    card.config.turn_weight = turns;
    let val = validation_set(camera_map, &card, None)?;
    // The validation views are described once, for the fit and for their errors.
    let input = head_input(&net, &val)?;
    let cal = fit_full_calibration_of(&mut net, &input, &val, mode)?;
    let mut errors: Vec<f64> = score_input(&net, &input, &val)?.iter().map(Scored::error).collect();
    errors.sort_by(f64::total_cmp);
    let validation_mean_m = errors.iter().sum::<f64>() / errors.len().max(1) as f64;
    let validation_median_m = crate::stats::nearest_rank_sorted(&errors, 0.5);
    card.calibration = Some(cal);
    card.deployed = None;
    if let Some(d) = deployed {
        card.deployed = Some(deployed_stage(&mut net, &card, camera_map, d)?);
    }
    if carried.is_some() {
        // The weights file gains (or renews) the looks' prototypes; the card follows it.
        net.save(path, card.loss, card.calibration, card.training.clone())?;
    }
    write_card(path, &card)?;
    Ok(Recalibrated { calibration: cal, deployed: card.deployed, validation_mean_m, validation_median_m })
}
