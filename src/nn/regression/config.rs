use super::*;

/// The uncertainty the head outputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Uncertainty {
    /// σx, σy, ρ = 0.
    Independent,
    /// σx, σy, ρ.
    Bivariate,
}

/// The training loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Loss {
    /// Gaussian negative log-likelihood of the position under the predicted normal.
    Nll,
    /// Mean squared error of (x, y); the σ outputs are not trained.
    Mse,
    /// Mean Euclidean distance; the σ outputs are not trained.
    Euclidean,
}

impl Loss {
    pub fn name(&self) -> &'static str {
        match self {
            Loss::Nll => "nll",
            Loss::Mse => "mse",
            Loss::Euclidean => "euclidean",
        }
    }
}

/// Architecture and view geometry (part of the model card).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RegressionConfig {
    /// Network input, px (square, a multiple of 16; default 96, the place descriptor's).
    pub input: u32,
    /// Channels of the backbone's first stage, c (default 16; output 8c).
    pub base_channels: u32,
    /// Dropout on the anchors' logits in training (default 0.2).
    pub dropout: f64,
    /// Ground diameter of the north-up view disc, m (default 112, the place descriptor's: the
    /// disc inside a 320×240 frame at 0.47 m/px or coarser, 130 m AGL and up with the 60°
    /// camera).
    pub view_m: f64,
    pub uncertainty: Uncertainty,
    /// Learned places of the head (default 2048): a softmax over them, each a unit prototype
    /// descriptor and a position, logits = scale · cos(descriptor, prototype); (μ, Σ) are the
    /// posterior's moments plus a learned spread. A nearest-prototype rule degrades like a
    /// nearest neighbour when the date changes the descriptor, where an MLP extrapolates. The
    /// backbone (and GeM and FC) are a place descriptor model's, frozen
    /// ([`RegressionTrainConfig::init_backbone`]); the prototypes start from training views.
    pub anchors: u32,
    /// Read the place descriptor (the backbone model's FC layer to D, L2-normalised: the
    /// features trained to agree across dates) instead of the pooled backbone (default 128;
    /// 0 = the pooled backbone).
    pub descriptor_dim: u32,
    /// Whiten the descriptor before the head with this shrinkage: the whitening learnt from
    /// matched pairs ([`RegressionTrainConfig::matched_pairs`], [`crate::whiten::fit_matched`]),
    /// or with no matched pairs a PCA whitening fitted on the bank's views of the carried map,
    /// as the retrieval index whitens its reference views ([`crate::whiten::fit`]). 0 = none;
    /// default 0.01, the shipped heads'.
    pub whitening: f64,
    /// Read three view discs of a camera frame, the centre one and two shifted along the
    /// frame (`nn::descriptor::frame_discs`), and place the camera where all three agree:
    /// each side disc's logits are read off the anchors at its own ground offset by a
    /// Gaussian kernel of [`DISC_KERNEL_M`], and the three are summed (their likelihoods
    /// multiplied) before the softmax. Training is unchanged (one disc per bank view); the
    /// calibration is fitted on what the head then predicts. false: the centre disc alone.
    /// Default true.
    pub side_discs: bool,
    /// Weight of the mirror images' look (anchors head with side discs only; 0 = none): each
    /// disc is also described mirrored east–west and compared with
    /// `anchors/mirror_prototypes`, the descriptors of the carried map's mirrored views at the
    /// anchors' places (fitted after training by [`RegressionNet::fit_mirror_prototypes`],
    /// stored in the head: no map is read at run time); its logits, times this weight, are
    /// added to the disc's (docs/regression.md). Default 1, the shipped heads'.
    pub mirror_weight: f64,
    /// Weight of the quarter turns' looks (anchors head with side discs only; 0 = none): each
    /// north-up disc is also described turned a quarter left and a quarter right ([`TURNS`])
    /// and compared with `anchors/turn_prototypes`, the descriptors of the carried map's
    /// north-up views at the anchors' places turned alike (fitted after training by
    /// [`RegressionNet::fit_turn_prototypes`], stored in the head); their logits, times this
    /// weight, are added to the disc's. The backbone never saw turned ground in training, so
    /// each turn is a weaker but different look at the same place. Default 0.4, the shipped
    /// heads' (docs/log/regression.md, "Quarter turns").
    pub turn_weight: f64,
    /// Take the vignetting out of each camera frame before its discs are cut
    /// ([`crate::camera::flatten_vignetting`], a per-frame flat field). Camera frames only: the
    /// bank's views of the map have no lens. Default true, the shipped heads'
    /// (docs/log/regression.md, "Vignetting").
    pub flat_field: bool,
    /// The tone curve the camera frame is read through, after the flat field ([`FrameTone`]).
    /// Camera frames only, as the flat field; the identity reads the frame as it is. A pair
    /// sets it per member ([`crate::nn::regression_pair::PairCard::tone`]; docs/regression.md,
    /// "Reading the frame's exposure"). Default the identity.
    pub tone: FrameTone,
    /// Sub-anchor refinement of the point estimate (anchors head; 0 = none): the trained
    /// posterior sits almost whole on one anchor, so its mean is quantised to the anchors'
    /// spacing (about 24 m). At prediction the mean is instead the softmax of the logits times
    /// this scale over the anchors within [`refine_radius_m`](Self::refine_radius_m) of the
    /// most likely one: its neighbours weigh by how well they too explain the view. Training
    /// and its loss are unchanged; the calibration's spread is the second moment about this
    /// mean. Default 0.1 within 50 m, the shipped heads' (docs/log/regression.md, "Sub-anchor
    /// refinement").
    pub refine_scale: f64,
    /// Radius of the refinement about the most likely anchor, m (default 50).
    pub refine_radius_m: f64,
}

/// A tone curve over a grey frame: each level g becomes 255 (g / 255)^γ, γ either fixed
/// (`gamma`) or, with `mean_grey` > 0, the one that takes the frame's mean level to
/// `mean_grey` (γ = ln(mean_grey / 255) / ln(mean / 255), held to [`TONE_GAMMA_RANGE`], or to
/// at most 1 with `lift_only`): a software exposure, lifting the shadows of a frame the camera
/// under-exposed (γ < 1) and, unless `lift_only`, pressing a bright one (γ > 1). The default
/// is the identity (γ 1, no mean). Written `none`, `gamma:G`, `mean:M` or `lift:M`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FrameTone {
    pub gamma: f64,
    /// The mean grey level the frame is taken to, in [16, 240]; 0: off (the fixed gamma).
    pub mean_grey: f64,
    /// With `mean_grey`: only lift (γ ≤ 1), a frame already brighter than `mean_grey` read
    /// as it is.
    pub lift_only: bool,
}

/// The adaptive gamma's range ([`FrameTone::mean_grey`]).
pub const TONE_GAMMA_RANGE: (f64, f64) = (0.4, 1.6);

impl Default for FrameTone {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl std::str::FromStr for FrameTone {
    type Err = String;
    /// `none`, `gamma:G`, `mean:M` (the mean grey level the frame is taken to) or `lift:M`,
    /// checked.
    fn from_str(s: &str) -> Result<Self, String> {
        let t = s.trim();
        let num = |v: &str| v.parse::<f64>().map_err(|e| format!("{t:?}: {v:?} is not a number ({e})"));
        let tone = match t.split_once(':') {
            None if t == "none" => Self::IDENTITY,
            Some(("gamma", v)) => Self { gamma: num(v)?, ..Self::IDENTITY },
            Some(("mean", v)) => Self { mean_grey: num(v)?, ..Self::IDENTITY },
            Some(("lift", v)) => Self { mean_grey: num(v)?, lift_only: true, ..Self::IDENTITY },
            _ => return Err(format!("{t:?}: not one of none, gamma:G, mean:M, lift:M")),
        };
        tone.check().map_err(|(f, v, why)| format!("{t:?}: {f} = {v} {why}"))?;
        Ok(tone)
    }
}

impl std::fmt::Display for FrameTone {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match (self.gamma, self.mean_grey) {
            (_, m) if m > 0.0 && self.lift_only => write!(f, "lift:{m}"),
            (_, m) if m > 0.0 => write!(f, "mean:{m}"),
            (1.0, _) => write!(f, "none"),
            (g, _) => write!(f, "gamma:{g}"),
        }
    }
}

impl FrameTone {
    pub const IDENTITY: Self = Self { gamma: 1.0, mean_grey: 0.0, lift_only: false };

    /// The refusal of a gamma outside [0.25, 4], a mean grey neither 0 nor in [16, 240] (NaN
    /// included), a gamma other than 1 beside a mean grey, or `lift_only` without one, naming
    /// the field.
    pub fn check(&self) -> Result<(), (&'static str, f64, &'static str)> {
        if !(self.gamma.is_finite() && (0.25..=4.0).contains(&self.gamma)) {
            return Err(("tone.gamma", self.gamma, "must lie in [0.25, 4] (1: the frame as it is)"));
        }
        if !(self.mean_grey == 0.0 || (16.0..=240.0).contains(&self.mean_grey)) {
            return Err(("tone.mean_grey", self.mean_grey, "must be 0 (off) or a grey level in [16, 240]"));
        }
        if self.mean_grey > 0.0 && self.gamma != 1.0 {
            return Err((
                "tone.gamma",
                self.gamma,
                "is unused with a mean grey (the gamma is the frame's): leave it 1",
            ));
        }
        if self.lift_only && self.mean_grey == 0.0 {
            return Err((
                "tone.mean_grey",
                0.0,
                "lift_only lifts towards a mean grey: give one in [16, 240]",
            ));
        }
        Ok(())
    }

    /// The gamma this curve applies to `frame` (1 for an empty one).
    pub fn gamma_of(&self, frame: &[u8]) -> f64 {
        if self.mean_grey <= 0.0 {
            return self.gamma;
        }
        if frame.is_empty() {
            return 1.0;
        }
        let mean = frame.iter().map(|&p| p as f64).sum::<f64>() / frame.len() as f64;
        // A frame all black or all white has no exposure to fix: the nearest bound.
        let m = mean.clamp(1.0, 254.0) / 255.0;
        let top = if self.lift_only { 1.0 } else { TONE_GAMMA_RANGE.1 };
        ((self.mean_grey / 255.0).ln() / m.ln()).clamp(TONE_GAMMA_RANGE.0, top)
    }

    /// `frame` through the curve (borrowed as it is where the gamma is 1).
    pub fn apply<'a>(&self, frame: std::borrow::Cow<'a, [u8]>) -> std::borrow::Cow<'a, [u8]> {
        let g = self.gamma_of(&frame);
        if g == 1.0 {
            return frame;
        }
        let lut: Vec<u8> = (0..256u32).map(|i| (255.0 * (i as f64 / 255.0).powf(g)).round() as u8).collect();
        std::borrow::Cow::Owned(frame.iter().map(|&p| lut[p as usize]).collect())
    }
}

impl Default for RegressionConfig {
    fn default() -> Self {
        Self {
            input: 96,
            base_channels: 16,
            dropout: 0.2,
            view_m: 112.0,
            uncertainty: Uncertainty::Bivariate,
            anchors: 2048,
            descriptor_dim: 128,
            whitening: 0.01,
            side_discs: true,
            mirror_weight: 1.0,
            turn_weight: 0.4,
            flat_field: true,
            tone: FrameTone::IDENTITY,
            refine_scale: 0.1,
            refine_radius_m: 50.0,
        }
    }
}

impl RegressionConfig {
    pub fn validate(&self) -> Result<(), NnError> {
        let bad = |field, value: String, reason| Err(NnError::BadConfig { field, value, reason });
        self.view().validate()?;
        if !(2..=65536).contains(&self.anchors) {
            return bad("anchors", self.anchors.to_string(), "must be in 2..=65536");
        }
        if self.descriptor_dim == 0 {
            return bad("descriptor_dim", "0".into(), "the anchors compare unit descriptors: must be > 0");
        }
        if !(0.0..0.9).contains(&self.dropout) {
            return bad("dropout", self.dropout.to_string(), "must be in [0, 0.9)");
        }
        if !(self.whitening.is_finite() && self.whitening >= 0.0) {
            return bad("whitening", self.whitening.to_string(), "must be 0 (none) or a positive shrinkage");
        }
        let looks = [
            ("mirror_weight", self.mirror_weight, "the mirror images' look is read with the side discs only"),
            ("turn_weight", self.turn_weight, "the quarter turns' looks are read with the side discs only"),
        ];
        for (field, w, needs) in looks {
            if !(w.is_finite() && (0.0..=4.0).contains(&w)) {
                return bad(field, w.to_string(), "must be finite, from 0 (none) to 4");
            }
            if w > 0.0 && !self.side_discs {
                return bad(field, w.to_string(), needs);
            }
        }
        if let Err((field, v, why)) = self.tone.check() {
            return bad(field, v.to_string(), why);
        }
        let k = self.refine_scale;
        if !(k.is_finite() && (0.0..=10.0).contains(&k)) {
            return bad("refine_scale", k.to_string(), "must be finite, from 0 (none) to 10");
        }
        let r = self.refine_radius_m;
        if !(r.is_finite() && r > 0.0 && r <= 1000.0) {
            return bad("refine_radius_m", r.to_string(), "must be a radius in (0, 1000] m");
        }
        Ok(())
    }
    /// The view geometry in the descriptor's terms (the same view code serves both).
    pub fn view(&self) -> DescriptorConfig {
        DescriptorConfig {
            input: self.input,
            base_channels: self.base_channels,
            fc_dim: 0,
            view_m: self.view_m,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The tone curve a member reads the frames through: the adaptive one takes a flat frame's
    /// grey to the asked mean exactly (γ = ln(m / 255) / ln(g / 255)), holds γ to its range on a
    /// black or a white frame, and the identity leaves the frame borrowed; the names parse back
    /// from what they print, and a value out of range is refused naming the field and the value.
    #[test]
    fn the_frame_tone_curve() {
        use std::borrow::Cow;
        let tone: FrameTone = "mean:110".parse().unwrap();
        assert_eq!(tone, FrameTone { mean_grey: 110.0, ..FrameTone::IDENTITY });
        for g in [40u8, 50, 110, 140] {
            let frame = vec![g; 320 * 240];
            let want = (110.0f64 / 255.0).ln() / (g as f64 / 255.0).ln();
            assert!((tone.gamma_of(&frame) - want).abs() < 1e-12, "{g}");
            let out = tone.apply(Cow::Borrowed(&frame));
            assert!(out.iter().all(|&p| p == 110), "grey {g} read as {}", out[0]);
        }
        // A frame near black would need γ ≈ 0.17, one near white ≈ 107: held to the range (greys
        // 31 to 150 are reached exactly).
        assert_eq!(tone.gamma_of(&[2u8; 100]), TONE_GAMMA_RANGE.0);
        assert_eq!(tone.gamma_of(&[253u8; 100]), TONE_GAMMA_RANGE.1);
        // Lifting only: a dark frame as with mean:110, a bright one as it is.
        let lift: FrameTone = "lift:110".parse().unwrap();
        assert_eq!(lift.gamma_of(&[50u8; 100]), tone.gamma_of(&[50u8; 100]));
        assert_eq!(lift.gamma_of(&[140u8; 100]), 1.0);
        assert!(matches!(lift.apply(Cow::Borrowed(&[140u8; 100][..])), Cow::Borrowed(_)));
        // A fixed gamma lifts the shadows and keeps black and white.
        let lift: FrameTone = "gamma:0.5".parse().unwrap();
        let ramp: Vec<u8> = (0..=255).collect();
        let out = lift.apply(Cow::Borrowed(&ramp));
        assert_eq!((out[0], out[64], out[255]), (0, 128, 255));
        assert!(matches!(FrameTone::IDENTITY.apply(Cow::Borrowed(&ramp)), Cow::Borrowed(_)));
        for t in ["none", "gamma:0.7", "mean:110", "lift:90"] {
            assert_eq!(t.parse::<FrameTone>().unwrap().to_string(), t);
        }
        for (t, field, value) in [
            ("mean:300", "tone.mean_grey", "300"),
            ("mean:8", "tone.mean_grey", "8"),
            ("gamma:0", "tone.gamma", "0"),
            ("gamma:NaN", "tone.gamma", "NaN"),
            ("lift:0", "tone.mean_grey", "0"),
        ] {
            let e = t.parse::<FrameTone>().expect_err(t);
            assert!(e.contains(field) && e.contains(value), "{e}");
        }
        // A card's gamma beside a mean grey would be ignored: refused.
        let both = FrameTone { gamma: 0.7, mean_grey: 110.0, lift_only: false };
        assert_eq!(both.check().unwrap_err().0, "tone.gamma");
        for t in ["bright", "gamma:x", "mean"] {
            let e = t.parse::<FrameTone>().expect_err(t);
            assert!(e.contains(t), "{e}");
        }
    }
}
