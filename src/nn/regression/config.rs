use super::*;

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

/// A software exposure over a grey frame: with `lift_to` > 0, a frame whose mean level is below
/// `lift_to` has each level g taken to 255 (g / 255)^γ, γ = ln(lift_to / 255) / ln(mean / 255)
/// held to [[`TONE_MIN_GAMMA`], 1], which lifts the shadows of a frame the camera
/// under-exposed and keeps black and white; a frame at or above `lift_to` is read as it is.
/// `lift_to` = 0 is the identity (the default). Written `none` or `lift:M`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameTone {
    /// The mean grey level a darker frame is lifted to, in [16, 240]; 0: off.
    pub lift_to: f64,
}

/// The smallest gamma the lift applies (a frame near black would need γ ≈ 0.17).
pub const TONE_MIN_GAMMA: f64 = 0.4;

impl Default for FrameTone {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl std::str::FromStr for FrameTone {
    type Err = String;
    /// `none` or `lift:M` (the mean grey level a darker frame is lifted to), checked.
    fn from_str(s: &str) -> Result<Self, String> {
        let t = s.trim();
        let tone = match t.split_once(':') {
            None if t == "none" => Self::IDENTITY,
            Some(("lift", v)) => {
                Self { lift_to: v.parse::<f64>().map_err(|e| format!("{t:?}: {v:?} is not a number ({e})"))? }
            }
            _ => return Err(format!("{t:?}: not one of none, lift:M")),
        };
        if t != "none" && tone.lift_to == 0.0 {
            return Err(format!("{t:?}: tone.lift_to = 0 must be a grey level in [16, 240] (none: no lift)"));
        }
        tone.check().map_err(|(f, v, why)| format!("{t:?}: {f} = {v} {why}"))?;
        Ok(tone)
    }
}

impl std::fmt::Display for FrameTone {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.lift_to > 0.0 { write!(f, "lift:{}", self.lift_to) } else { write!(f, "none") }
    }
}

impl FrameTone {
    pub const IDENTITY: Self = Self { lift_to: 0.0 };

    /// The refusal of a level neither 0 nor in [16, 240] (NaN included), naming the field.
    pub fn check(&self) -> Result<(), (&'static str, f64, &'static str)> {
        if !(self.lift_to == 0.0 || (16.0..=240.0).contains(&self.lift_to)) {
            return Err(("tone.lift_to", self.lift_to, "must be 0 (off) or a grey level in [16, 240]"));
        }
        Ok(())
    }

    /// The gamma this curve applies to `frame` (1 for an empty one, or with the lift off).
    pub fn gamma_of(&self, frame: &[u8]) -> f64 {
        if self.lift_to <= 0.0 || frame.is_empty() {
            return 1.0;
        }
        let mean = frame.iter().map(|&p| p as f64).sum::<f64>() / frame.len() as f64;
        // A frame all black or all white has no exposure to fix: the nearest bound.
        let m = mean.clamp(1.0, 254.0) / 255.0;
        ((self.lift_to / 255.0).ln() / m.ln()).clamp(TONE_MIN_GAMMA, 1.0)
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

    /// The tone curve a member reads the frames through: a flat frame darker than the asked
    /// level is taken to it exactly (γ = ln(m / 255) / ln(g / 255)), one near black is held to
    /// the smallest gamma, a brighter one and the identity leave the frame borrowed; black and
    /// white stay; the names parse back from what they print, and a value out of range is
    /// refused naming the field and the value.
    #[test]
    fn the_frame_tone_curve() {
        use std::borrow::Cow;
        let tone: FrameTone = "lift:110".parse().unwrap();
        assert_eq!(tone, FrameTone { lift_to: 110.0 });
        for g in [40u8, 50, 109] {
            let frame = vec![g; 320 * 240];
            let want = (110.0f64 / 255.0).ln() / (g as f64 / 255.0).ln();
            assert!((tone.gamma_of(&frame) - want).abs() < 1e-12, "{g}");
            let out = tone.apply(Cow::Borrowed(&frame));
            assert!(out.iter().all(|&p| p == 110), "grey {g} read as {}", out[0]);
        }
        // Greys 31 and up are reached exactly; below, the gamma is held.
        assert_eq!(tone.gamma_of(&[2u8; 100]), TONE_MIN_GAMMA);
        for g in [110u8, 140, 253] {
            assert_eq!(tone.gamma_of(&[g; 100]), 1.0);
            assert!(matches!(tone.apply(Cow::Borrowed(&[g; 100][..])), Cow::Borrowed(_)));
        }
        // A ramp (mean 127.5) lifted towards 200 needs γ 0.35, held to 0.4: the shadows rise,
        // black and white stay, the order of the levels too.
        let ramp: Vec<u8> = (0..=255).collect();
        let bright: FrameTone = "lift:200".parse().unwrap();
        assert_eq!(bright.gamma_of(&ramp), TONE_MIN_GAMMA);
        let out = bright.apply(Cow::Borrowed(&ramp));
        assert_eq!((out[0], out[255]), (0, 255));
        assert!(out.windows(2).all(|w| w[0] <= w[1]) && out[64] > 64);
        assert!(matches!(FrameTone::IDENTITY.apply(Cow::Borrowed(&ramp)), Cow::Borrowed(_)));
        for t in ["none", "lift:90"] {
            assert_eq!(t.parse::<FrameTone>().unwrap().to_string(), t);
        }
        for (t, value) in [("lift:300", "300"), ("lift:8", "8"), ("lift:0", "0"), ("lift:NaN", "NaN")] {
            let e = t.parse::<FrameTone>().expect_err(t);
            assert!(e.contains("tone.lift_to") && e.contains(value), "{e}");
        }
        for t in ["bright", "lift:x", "gamma:0.7", "mean:110"] {
            let e = t.parse::<FrameTone>().expect_err(t);
            assert!(e.contains(t), "{e}");
        }
    }
}
