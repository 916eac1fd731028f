//! Position fixes by direct regression (issue 7): one camera frame → the network's Gaussian
//! over the area it was trained on → a fix with a 2×2 covariance, or a typed rejection when
//! the uncertainty is too large to help or the mean falls outside the area.
//!
//! No map and no database is read at run time: the model file is all there is. The σ is the
//! network's, recalibrated by the map fitted on validation views of another date
//! ([`crate::nn::regression::Calibration`], stored in the model's card).

use super::FixError;
use crate::geo::LatLon;
use crate::nn::NnError;
use crate::nn::regression::{Calibration, Prediction, RegressionCard, RegressionConfig, RegressionNet, Roi};
use crate::nn::regression::{frame_input, regression_discs};
use crate::nn::regression_pair::RegressionPair;
use nalgebra::Matrix2;
use std::path::Path;
use std::time::Instant;

/// When a regression fix is used.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RegressionFixConfig {
    /// Largest calibrated 1σ (the ellipse's major semi-axis), m, of a fix that is returned
    /// (default 60: beyond it the fix says little more than "somewhere in this part of the
    /// area", and the retrieval or the NCC matcher does better with any prior).
    pub max_sigma_m: f64,
    /// How far outside the area, in ROI units, the mean may fall before the fix is refused
    /// (default 0.02: 2% of the area's side).
    pub outside_margin: f64,
    /// Use the card's calibration (default true); false takes the network's raw σ.
    pub calibrated: bool,
    /// With `calibrated`, also the card's deployed-camera stage when it has one (default true;
    /// [`crate::nn::regression::DeployedScale`]: one factor on σ fitted on validation views
    /// rendered like the deployed camera). False keeps the σ of the validation camera's
    /// photometric mix.
    pub deployed_scale: bool,
}

impl Default for RegressionFixConfig {
    fn default() -> Self {
        Self { max_sigma_m: 60.0, outside_margin: 0.02, calibrated: true, deployed_scale: true }
    }
}

impl RegressionFixConfig {
    pub fn validate(&self) -> Result<(), FixError> {
        if !(self.max_sigma_m.is_finite() && self.max_sigma_m > 0.0) {
            return Err(FixError::BadConfig {
                field: "max_sigma_m",
                value: self.max_sigma_m.to_string(),
                reason: "must be > 0",
            });
        }
        if !(0.0..=1.0).contains(&self.outside_margin) {
            return Err(FixError::BadConfig {
                field: "outside_margin",
                value: self.outside_margin.to_string(),
                reason: "must be in 0..=1",
            });
        }
        Ok(())
    }
}

/// A usable fix.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RegressionFix {
    pub position: LatLon,
    /// Covariance (north, east), m², calibrated.
    pub cov_ne: [[f64; 2]; 2],
    /// Major semi-axis of the 1σ ellipse, m.
    pub sigma_major_m: f64,
}

impl RegressionFix {
    pub fn covariance(&self) -> Matrix2<f64> {
        Matrix2::new(self.cov_ne[0][0], self.cov_ne[0][1], self.cov_ne[1][0], self.cov_ne[1][1])
    }
}

/// Why a prediction was not returned as a fix.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub enum RegressionRejection {
    /// The calibrated 1σ major semi-axis exceeds `max_sigma_m`.
    TooUncertain { sigma_m: f64, max_m: f64 },
    /// The mean lies outside the trained area (normalised x, y).
    OutsideArea { x: f64, y: f64 },
}

impl std::fmt::Display for RegressionRejection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::TooUncertain { sigma_m, max_m } => {
                write!(f, "too uncertain: 1σ {sigma_m:.1} m > {max_m:.1} m")
            }
            Self::OutsideArea { x, y } => write!(f, "mean outside the trained area (x {x:.3}, y {y:.3})"),
        }
    }
}

/// What one frame gave.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RegressionOutcome {
    pub result: Result<RegressionFix, RegressionRejection>,
    /// The network's output (normalised units), at the calibration's logit scale, σ not yet
    /// recalibrated; of a pair, the picked member's with its own calibration folded into σ
    /// ([`crate::nn::regression_pair::calibrated_prediction`]).
    #[serde(skip)]
    pub prediction: Prediction,
    /// Of a pair, the member picked (0 or 1); 0 for one network.
    pub member: usize,
    /// Seconds: the north-up view, the network (of a pair: both members' views and networks
    /// in `network_s`, `view_s` 0).
    pub view_s: f64,
    pub network_s: f64,
}

/// The direct regression fix source: one network, or a pair of them read as one
/// ([`RegressionPair`]).
pub struct Regression {
    model: Model,
    /// The network's card (of a pair, its first member's; the calibration and deployed stage
    /// are then the pair's).
    card: RegressionCard,
    cfg: RegressionFixConfig,
    calibration: Calibration,
    /// The deployed stage's factor on σ (1 without one).
    sigma_scale: f64,
}

/// What reads the frames: one network, or a pair (which holds both members' networks).
enum Model {
    One(Box<RegressionNet>),
    Pair(Box<RegressionPair>),
}

impl Regression {
    /// Loads a model (its card must hold a calibration unless `cfg.calibrated` is false), or
    /// a pair when the card beside `path` is a pair's
    /// ([`crate::nn::regression_pair::PAIR_KIND`]).
    pub fn load(path: &Path, cfg: RegressionFixConfig) -> Result<Self, FixError> {
        if crate::nn::regression_pair::is_pair(path) {
            return Self::from_pair(RegressionPair::load(path)?, cfg);
        }
        let (net, card) = RegressionNet::load(path, tch::Device::Cpu)?;
        Self::new(net, card, cfg)
    }

    /// The fix source of a pair: calibrated by the pair's card (its members' calibrations are
    /// always applied: the pick reads their calibrated σ), unless `cfg.calibrated` is false.
    pub fn from_pair(pair: RegressionPair, cfg: RegressionFixConfig) -> Result<Self, FixError> {
        cfg.validate()?;
        let calibration = if cfg.calibrated {
            pair.card.calibration.ok_or_else(|| {
                FixError::Nn(NnError::BadConfig {
                    field: "calibration",
                    value: "none".into(),
                    reason: "the pair's card holds no calibration: fit the pair (pilotage train regress-pair); set calibrated = false to use its members' calibrated σ as they are",
                })
            })?
        } else {
            Calibration::IDENTITY
        };
        let sigma_scale = match pair.card.deployed {
            Some(d) if cfg.calibrated && cfg.deployed_scale => d.scale,
            _ => 1.0,
        };
        let card = pair.first_card().clone();
        Ok(Self { model: Model::Pair(Box::new(pair)), card, cfg, calibration, sigma_scale })
    }

    pub fn new(
        mut net: RegressionNet,
        card: RegressionCard,
        cfg: RegressionFixConfig,
    ) -> Result<Self, FixError> {
        cfg.validate()?;
        let calibration = if cfg.calibrated {
            card.calibration.ok_or_else(|| {
                FixError::Nn(NnError::BadConfig {
                    field: "calibration",
                    value: "none".into(),
                    reason: "the model card holds no calibration (a model trained with the MSE or Euclidean loss has no σ to calibrate); set calibrated = false to use the raw σ",
                })
            })?
        } else {
            Calibration::IDENTITY
        };
        net.set_logit_scale(calibration.logit_scale);
        let sigma_scale = match card.deployed {
            Some(d) if cfg.calibrated && cfg.deployed_scale => d.scale,
            _ => 1.0,
        };
        Ok(Self { model: Model::One(Box::new(net)), card, cfg, calibration, sigma_scale })
    }

    /// The pair this source reads, when it is one.
    pub fn pair(&self) -> Option<&RegressionPair> {
        match &self.model {
            Model::Pair(p) => Some(p),
            Model::One(_) => None,
        }
    }

    pub fn config(&self) -> &RegressionConfig {
        &self.net().config
    }
    /// The network's card (of a pair, its first member's: its training record names the
    /// views both members share).
    pub fn card(&self) -> &RegressionCard {
        &self.card
    }
    pub fn roi(&self) -> &Roi {
        &self.net().roi
    }
    /// The σ recalibration in use (identity when `calibrated` is false).
    pub fn calibration(&self) -> &Calibration {
        &self.calibration
    }
    /// The network (of a pair, its first member, at its own calibration's logit scale as the
    /// pair reads it): its view settings and area are the pair's, which both members share.
    pub fn net(&self) -> &RegressionNet {
        match &self.model {
            Model::One(n) => n,
            Model::Pair(p) => &p.members[0].net,
        }
    }
    /// The factor on the calibrated σ in use (the card's deployed stage, or 1).
    pub fn sigma_scale(&self) -> f64 {
        self.sigma_scale
    }
    /// The covariance (north, east), m², this source gives a prediction.
    pub fn covariance(&self, p: &Prediction) -> Matrix2<f64> {
        p.covariance_ne(self.roi(), &self.calibration) * (self.sigma_scale * self.sigma_scale)
    }

    /// The fix for one frame: `frame` is `width`×`height` grey, `mpp` the ground metres per
    /// pixel (altimeter), `heading` the compass heading (rad, image up from north, clockwise).
    pub fn locate(
        &self,
        frame: &[u8],
        width: u32,
        height: u32,
        mpp: f64,
        heading: f64,
    ) -> Result<RegressionOutcome, FixError> {
        if frame.len() != (width as usize) * (height as usize) {
            return Err(FixError::BadFrame { width, height, len: frame.len() });
        }
        let t0 = Instant::now();
        let net = match &self.model {
            Model::One(n) => n,
            Model::Pair(pair) => {
                let (p, member) = pair.read_frame(frame, width, height, mpp, heading)?;
                let t1 = Instant::now();
                return Ok(RegressionOutcome {
                    result: self.judge(&p),
                    prediction: p,
                    member,
                    view_s: 0.0,
                    network_s: (t1 - t0).as_secs_f64(),
                });
            }
        };
        // The centre disc alone, or with the side discs when the head reads them (a frame too
        // narrow for side discs is read by its centre disc).
        let (t1, p) = if net.uses_side_discs() {
            let discs = regression_discs(&net.config, frame, width, height, mpp, heading)?;
            (Instant::now(), net.predict_discs(std::slice::from_ref(&discs))?[0])
        } else {
            let input = frame_input(&net.config, frame, width, height, mpp, heading)?;
            (Instant::now(), net.predict(std::slice::from_ref(&input))?[0])
        };
        let t2 = Instant::now();
        Ok(RegressionOutcome {
            result: self.judge(&p),
            prediction: p,
            member: 0,
            view_s: (t1 - t0).as_secs_f64(),
            network_s: (t2 - t1).as_secs_f64(),
        })
    }

    /// The fix (or rejection) a prediction makes.
    pub fn judge(&self, p: &Prediction) -> Result<RegressionFix, RegressionRejection> {
        let m = self.cfg.outside_margin;
        if !(p.x >= -m && p.x <= 1.0 + m && p.y >= -m && p.y <= 1.0 + m) {
            return Err(RegressionRejection::OutsideArea { x: p.x, y: p.y });
        }
        let cov = self.covariance(p);
        let sigma = major_sigma(&cov);
        if sigma.is_nan() || sigma > self.cfg.max_sigma_m {
            return Err(RegressionRejection::TooUncertain { sigma_m: sigma, max_m: self.cfg.max_sigma_m });
        }
        Ok(RegressionFix {
            position: self.roi().denormalise(p.x, p.y),
            cov_ne: [[cov[(0, 0)], cov[(0, 1)]], [cov[(1, 0)], cov[(1, 1)]]],
            sigma_major_m: sigma,
        })
    }
}

pub use crate::nn::regression::major_sigma;

/// The regression as a navigator's fix source: the frame read north-up at the navigator's
/// heading; a usable prediction's calibrated covariance goes with it, and its error is in
/// part an offset shared by successive fixes ([`super::FixAnswer::shares_bias`]).
impl super::FixSource for Regression {
    fn fix(&self, req: &super::FixRequest) -> super::FixReport {
        use super::{FixAnswer, FixRefusal, FixReport};
        let mut rep = FixReport::new("regression");
        let o = match self.locate(req.pixels, req.width, req.height, req.mpp, req.yaw) {
            Ok(o) => o,
            Err(e) => return rep.refusing(FixRefusal::from_error(&e)),
        };
        match o.result {
            Ok(f) => {
                rep.answer = Some(FixAnswer {
                    position: f.position,
                    cov_ne: f.covariance(),
                    score: f64::NAN,
                    peak_ratio: f64::NAN,
                    needs_confirmation: false,
                    shares_bias: true,
                    heading: None,
                });
                rep
            }
            Err(why) => rep.refusing(FixRefusal::Refused(why.to_string())),
        }
    }
}
