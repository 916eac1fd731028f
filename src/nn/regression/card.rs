use super::*;

/// The JSON card beside the weights.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct RegressionCard {
    pub kind: String,
    /// [`crate::nn::CARD_FORMAT`], checked on load.
    pub format: u32,
    pub config: RegressionConfig,
    pub roi: Roi,
    pub loss: Loss,
    /// A frozen backbone is not stored again: the card names the place descriptor model it
    /// comes from (a file name beside this model, or a path) and that file's fingerprint.
    pub backbone: Option<BackboneRef>,
    pub calibration: Option<Calibration>,
    /// The fix source's second calibration stage, for the deployed camera (absent: 1).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub deployed: Option<DeployedScale>,
    /// How it was trained ([`RegressionTrainState`]).
    pub training: serde_json::Value,
}

impl RegressionCard {
    /// How the head was trained: its split, camera and seeds, which the validation and test
    /// views are rebuilt from. A card without a readable record is an error, never a default
    /// split.
    pub fn training_state(&self) -> Result<RegressionTrainState, NnError> {
        serde_json::from_value(self.training.clone()).map_err(|e| NnError::BadConfig {
            field: "training",
            value: e.to_string(),
            reason: "the card holds no readable training record (its split, camera and seeds)",
        })
    }
}

/// Where a frozen backbone's weights live.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct BackboneRef {
    /// The descriptor model's weights: a path relative to this model's folder (or absolute).
    pub file: String,
    /// FNV-1a 64 of that file, checked on load.
    pub fingerprint: u64,
}

/// Whether a variable belongs to the head (trained) rather than the backbone (shared with the
/// place descriptor).
pub(super) fn is_head_var(name: &str) -> bool {
    ["anchors", "whiten"].iter().any(|p| name.starts_with(p))
}

impl RegressionNet {
    /// Writes the weights and the card, each in full before either replaces the old one
    /// ([`crate::nn::commit_model`]).
    pub fn save(
        &self,
        path: &Path,
        loss: Loss,
        calibration: Option<Calibration>,
        training: serde_json::Value,
    ) -> Result<(), NnError> {
        let shared = self
            .backbone_source
            .as_ref()
            .map(|(p, fp)| BackboneRef { file: crate::nn::relative_to(p, path), fingerprint: *fp });
        let card = RegressionCard {
            kind: CARD_KIND.into(),
            format: crate::nn::CARD_FORMAT,
            config: self.config,
            roi: self.roi,
            loss,
            backbone: shared.clone(),
            calibration,
            deployed: None,
            training,
        };
        if shared.is_none() {
            return crate::nn::save_model(&self.vs, path, &card);
        }
        // Only the head's variables: the backbone is the descriptor model's file.
        if path.extension().and_then(|e| e.to_str()) != Some("safetensors") {
            return Err(NnError::File {
                path: path.into(),
                reason: "model files end in .safetensors".into(),
            });
        }
        let mut vars: Vec<(String, Tensor)> =
            self.vs.variables().into_iter().filter(|(n, _)| is_head_var(n)).collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let tmp = path.with_extension("tmp.safetensors");
        Tensor::write_safetensors(&vars, &tmp)
            .map_err(|e| NnError::File { path: tmp.clone(), reason: e.to_string() })?;
        crate::nn::commit_model(&tmp, path, &card)
    }

    /// Loads a model written by [`save`](Self::save), checking its kind, architecture, names and
    /// shapes (and, for a shared backbone, the descriptor file's fingerprint).
    pub fn load(path: &Path, device: Device) -> Result<(Self, RegressionCard), NnError> {
        let cp = path.with_extension("json");
        let card: RegressionCard = crate::nn::read_card(path, CARD_KIND, "position regressor")?;
        card.config.validate().map_err(|e| NnError::File { path: cp.clone(), reason: e.to_string() })?;
        card.roi.check().map_err(|reason| NnError::File { path: cp.clone(), reason })?;
        if let Some(m) = card.calibration.and_then(|c| c.radial) {
            m.validate().map_err(|e| NnError::File {
                path: cp.clone(),
                reason: format!("calibration.radial: {e}"),
            })?;
        }
        let mut net = Self::new(card.config, card.roi, device)?;
        match &card.backbone {
            None => crate::nn::siamese::load_checked(&mut net.vs, path)?,
            Some(b) => {
                let bp = path.parent().unwrap_or(Path::new(".")).join(&b.file);
                let fp = crate::nn::descriptor::file_fingerprint(&bp)
                    .map_err(|e| NnError::File { path: cp.clone(), reason: format!("its backbone: {e}") })?;
                if fp != b.fingerprint {
                    return Err(NnError::File {
                        path: cp,
                        reason: format!(
                            "its backbone {} has changed (fingerprint {fp:016x}, the head was trained on {:016x}): retrain the head",
                            bp.display(),
                            b.fingerprint
                        ),
                    });
                }
                net.init_backbone_from(&bp)?;
                copy_tensors(&net.vs, path, is_head_var, true)?;
            }
        }
        net.fingerprint = crate::nn::descriptor::file_fingerprint(path)?;
        net.backbone_key = std::sync::OnceLock::new();
        Ok((net, card))
    }
}

/// Copies the variables of `vs` that `pick` names from the safetensors file at `path`: each
/// must be there with its shape; with `exact`, the file may hold nothing else. Returns how
/// many were copied.
pub(super) fn copy_tensors(
    vs: &nn::VarStore,
    path: &Path,
    pick: impl Fn(&str) -> bool,
    exact: bool,
) -> Result<usize, NnError> {
    let file_err = |reason: String| NnError::File { path: path.into(), reason };
    let tensors =
        Tensor::read_safetensors(path).map_err(|e| file_err(format!("not a readable model: {e}")))?;
    let have: std::collections::HashMap<String, Tensor> = tensors.into_iter().collect();
    let want: std::collections::HashMap<String, Tensor> =
        vs.variables().into_iter().filter(|(n, _)| pick(n)).collect();
    for (name, var) in &want {
        let t = have
            .get(name)
            .ok_or_else(|| file_err(format!("has no tensor {name:?}: another architecture")))?;
        if t.size() != var.size() {
            return Err(file_err(format!(
                "tensor {name:?} is {:?}, this network needs {:?} (another width or head)",
                t.size(),
                var.size()
            )));
        }
        tch::no_grad(|| var.shallow_clone().copy_(&t.to_device(var.device())));
    }
    if exact && let Some(extra) = have.keys().find(|k| !want.contains_key(*k)) {
        return Err(file_err(format!("holds a tensor {extra:?} this head does not have")));
    }
    Ok(want.len())
}

/// Writes a card beside `path`'s weights, atomically.
pub(super) fn write_card(path: &Path, card: &RegressionCard) -> Result<(), NnError> {
    let cp = path.with_extension("json");
    let tmp = path.with_extension("tmp.json");
    let text = serde_json::to_string_pretty(card).expect("a card serialises");
    std::fs::write(&tmp, text + "\n")
        .map_err(|e| NnError::File { path: tmp.clone(), reason: e.to_string() })?;
    std::fs::rename(&tmp, &cp).map_err(|e| NnError::File { path: cp, reason: e.to_string() })
}
