use super::*;

/// σ of the Gaussian kernel (cut at 3σ) that reads a side disc's logits between anchors, m:
/// the anchors lie about 24 m apart. Chosen on the validation views (400, the calibration's):
/// mean error 85.0 m with the centre disc alone, 54.4 / 36.2 / 35.0 m at σ 6 / 10 / 14 m, logits
/// summed; averaged instead of summed 53.1–59.7 m.
pub const DISC_KERNEL_M: f64 = 10.0;

/// The looks of a disc fitted on the carried map after training.
#[derive(Clone, Copy)]
pub(super) enum Look {
    /// Mirrored east–west ([`RegressionConfig::mirror_weight`]).
    Mirror,
    /// Turned by each of [`TURNS`] ([`RegressionConfig::turn_weight`]).
    Turns,
}

impl Look {
    /// The look's transforms of views [N, 1, S, S], one per block of its prototypes: the one
    /// place where a camera disc and the carried map's views are transformed, so the two agree.
    fn views(self, x: &Tensor) -> Vec<Tensor> {
        match self {
            Look::Mirror => vec![x.flip([3i64].as_slice())],
            Look::Turns => TURNS.iter().map(|k| x.rot90(*k, [2i64, 3].as_slice())).collect(),
        }
    }
}

/// Each disc's cosines to the anchors' prototypes, for a set of multi-disc views
/// ([`RegressionNet::disc_cosines`]): the backbone's work of a prediction, kept so that the
/// cheap rest ([`RegressionNet::predict_cosines`]) can be read several ways.
pub struct DiscCosines {
    /// Each view's count of discs, view after view.
    pub(super) counts: Vec<usize>,
    /// [D, M]: the D discs of all views in order, against the M anchors' prototypes.
    pub(super) plain: Tensor,
    /// Per look (the mirror image, then the quarter turns), the cosines [D, M] of each of its
    /// views against its block of prototypes; empty where the config did not read the look.
    pub(super) looks: [Vec<Tensor>; 2],
}

impl DiscCosines {
    /// How many views they describe.
    pub fn views(&self) -> usize {
        self.counts.len()
    }

    /// The cosines of the first `n` views (all of them where there are fewer).
    pub fn first(&self, n: usize) -> DiscCosines {
        let n = n.min(self.counts.len());
        let rows = self.counts[..n].iter().sum::<usize>() as i64;
        let cut = |t: &Tensor| t.narrow(0, 0, rows);
        DiscCosines {
            counts: self.counts[..n].to_vec(),
            plain: cut(&self.plain),
            looks: [0, 1].map(|k| self.looks[k].iter().map(cut).collect()),
        }
    }
}

/// The quarter turns of [`RegressionConfig::turn_weight`]'s looks, as `rot90` counts over a
/// view's image axes (rows, columns): 1 turns it a quarter counter-clockwise, 3 clockwise.
/// `anchors/turn_prototypes` holds one block of M rows per entry, in this order.
pub const TURNS: [i64; 2] = [1, 3];

impl RegressionNet {
    /// Anchors head with side discs: fits the mirror images' prototypes on `map`, the carried
    /// map the bank was rendered from (the descriptor of each anchor's place, viewed north-up
    /// and mirrored east–west, as a camera disc is mirrored in
    /// [`disc_logits`](Self::disc_logits)), and sets `mirror_weight` to `weight`. The learned
    /// prototypes stay as trained. An anchor whose view is not wholly on the map's data gets a
    /// zero prototype (its mirror look adds nothing); returns how many did.
    pub fn fit_mirror_prototypes(&mut self, map: &dyn MapSource, weight: f64) -> Result<usize, NnError> {
        self.fit_look(map, Look::Mirror, weight)
    }

    /// Anchors head with side discs: fits the quarter turns' prototypes on `map`, the carried
    /// map (each anchor's north-up view turned by each of [`TURNS`], as a camera disc is turned
    /// in [`disc_logits`](Self::disc_logits)), and sets `turn_weight` to `weight`. Off-map
    /// anchors get zero prototypes, as in [`fit_mirror_prototypes`](Self::fit_mirror_prototypes);
    /// returns how many did.
    pub fn fit_turn_prototypes(&mut self, map: &dyn MapSource, weight: f64) -> Result<usize, NnError> {
        self.fit_look(map, Look::Turns, weight)
    }

    /// Fits one look's prototypes on the carried map and sets its weight.
    pub(super) fn fit_look(
        &mut self,
        map: &dyn MapSource,
        look: Look,
        weight: f64,
    ) -> Result<usize, NnError> {
        let mut cfg = self.config;
        let (field, name, reason) = match look {
            Look::Mirror => {
                cfg.mirror_weight = weight;
                ("mirror_weight", "mirror_prototypes", "must be > 0 to fit the mirror images' prototypes")
            }
            Look::Turns => {
                cfg.turn_weight = weight;
                ("turn_weight", "turn_prototypes", "must be > 0 to fit the quarter turns' prototypes")
            }
        };
        cfg.validate()?;
        if weight <= 0.0 {
            return Err(NnError::BadConfig { field, value: weight.to_string(), reason });
        }
        let (x, on) = self.anchor_views(map)?;
        let blocks: Vec<Tensor> = look.views(&x).iter().map(|v| bank_features(self, v) * &on).collect();
        let f = Tensor::cat(&blocks, 0);
        let slot = match look {
            Look::Mirror => &mut self.mirror,
            Look::Turns => &mut self.turns,
        };
        let var = match slot {
            Some(t) => t.shallow_clone(),
            None => (self.vs.root() / "anchors").zeros_no_train(name, &f.size()),
        };
        tch::no_grad(|| var.shallow_clone().copy_(&f));
        *slot = Some(var);
        self.config = cfg;
        Ok(on.size()[0] as usize - on.sum(Kind::Double).double_value(&[]).round() as usize)
    }

    /// The carried map's north-up views at the anchors' learned places [M, 1, S, S], and which
    /// of them lie wholly on the map's data [M, 1] (1, or 0 with a zero view). Anchors head.
    pub(super) fn anchor_views(&self, map: &dyn MapSource) -> Result<(Tensor, Tensor), NnError> {
        let Some((px, py)) = &self.cells else {
            unreachable!("a validated look weight implies the anchors head");
        };
        let cpu =
            |t: &Tensor| Vec::<f64>::try_from(t.clamp(0.0, 1.0).to_kind(Kind::Double).to_device(Device::Cpu));
        let (xs, ys) = (cpu(px)?, cpu(py)?);
        let vc = self.config.view();
        let n = vc.input as usize;
        let (mut inputs, mut on) = (Vec::with_capacity(xs.len()), Vec::with_capacity(xs.len()));
        for (x, y) in xs.iter().zip(&ys) {
            match crate::nn::retrieval::reference_view(map, &vc, self.roi.denormalise(*x, *y)) {
                Ok(v) => {
                    inputs.push(v);
                    on.push(1f32);
                }
                Err(NnError::Map(MapError::OutsideMap { .. })) => {
                    inputs.push(vec![0f32; n * n]);
                    on.push(0f32);
                }
                Err(e) => return Err(e),
            }
        }
        let dev = self.device();
        Ok((
            views_batch(&inputs, vc.input)?,
            Tensor::from_slice(&on).view([on.len() as i64, 1]).to_device(dev),
        ))
    }
}

impl RegressionNet {
    /// Whether predictions read the side discs ([`RegressionConfig::side_discs`], anchors head).
    pub fn uses_side_discs(&self) -> bool {
        self.config.side_discs && self.anchors.is_some()
    }

    /// The combined logits of multi-disc views [N, M] and their familiarity [N, 1] (the
    /// centre disc's largest cosine to a prototype), for [`head_from_logits_t`](Self::head_from_logits_t).
    /// Anchor a's logit is the sum over the view's discs of each disc's logit at a's place plus
    /// the disc's offset: the centre disc's own logit at a, a side disc's read off the anchors
    /// around that point by a Gaussian kernel of [`DISC_KERNEL_M`] (cut at 3σ); a disc with no
    /// anchor there is left out, the others scaled up to the view's count of discs. A view
    /// of one disc gets the centre disc's logits. Anchors head only.
    pub fn disc_logits(&self, views: &[Vec<ViewDisc>]) -> Result<(Tensor, Tensor), NnError> {
        let cos = self.disc_cosines(views)?;
        self.combined_logits(views, &cos, 0, views.len(), false)
    }

    /// The backbone's share of [`disc_logits`](Self::disc_logits): each disc's cosines to the
    /// anchors' prototypes, plainly and in each look the config reads now (mirror image,
    /// quarter turns), before the looks' weights and the logit scale. Read back by
    /// [`predict_cosines`](Self::predict_cosines), they let one set of views be read with the
    /// looks' weights, the side discs, the refinement or the calibration changed, without
    /// describing the discs again. Anchors head only.
    pub fn disc_cosines(&self, views: &[Vec<ViewDisc>]) -> Result<DiscCosines, NnError> {
        let Some((w, _, _)) = &self.anchors else {
            unreachable!("the head has its anchors");
        };
        if let Some(i) = views.iter().position(|v| v.is_empty()) {
            return Err(NnError::BadInput {
                what: "view discs",
                got: format!("view {i} has none"),
                want: "the centre disc at least".into(),
            });
        }
        let wn = w / (w.norm_scalaropt_dim(2, [1i64].as_slice(), true) + 1e-12);
        let looks = [(&self.mirror, self.config.mirror_weight), (&self.turns, self.config.turn_weight)];
        let read = looks.map(|(p, w)| p.is_some() && w > 0.0);
        let (mut plain, mut per_look) = (Vec::new(), [Vec::new(), Vec::new()]);
        // 64 views a batch, as the views were always described: a batch's size may change
        // the backbone's float32 in the last bits.
        for chunk in views.chunks(64) {
            let inputs: Vec<Vec<f32>> = chunk.iter().flatten().map(|d| d.input.clone()).collect();
            let x = views_batch(&inputs, self.config.input)?.to_device(self.device());
            tch::no_grad(|| {
                plain.push(self.features_t(&x, false).matmul(&wn.transpose(0, 1)));
                for (k, look) in [Look::Mirror, Look::Turns].into_iter().enumerate() {
                    let Some(p) = looks[k].0.as_ref().filter(|_| read[k]) else { continue };
                    let tv = look.views(&x);
                    let m = p.size()[0] / tv.len() as i64;
                    let blocks: Vec<Tensor> = tv
                        .iter()
                        .enumerate()
                        .map(|(i, v)| {
                            let block = p.narrow(0, i as i64 * m, m);
                            self.features_t(v, false).matmul(&block.transpose(0, 1))
                        })
                        .collect();
                    per_look[k].push(blocks);
                }
            });
        }
        let cat = |v: &[Tensor]| Tensor::cat(v, 0);
        let looks = per_look.map(|chunks| {
            let n = chunks.first().map_or(0, Vec::len);
            (0..n).map(|i| cat(&chunks.iter().map(|c| c[i].shallow_clone()).collect::<Vec<_>>())).collect()
        });
        Ok(DiscCosines { counts: views.iter().map(Vec::len).collect(), plain: cat(&plain), looks })
    }

    /// Predictions for multi-disc views from their cosines ([`disc_cosines`](Self::disc_cosines)),
    /// read under the config as it is now: the looks' weights, the logit scale, the refinement,
    /// and the side discs (without them, each view's centre disc alone and plainly, as
    /// [`predict`](Self::predict) reads it). A look the config reads must have been computed.
    pub fn predict_cosines(
        &self,
        views: &[Vec<ViewDisc>],
        cos: &DiscCosines,
    ) -> Result<Vec<Prediction>, NnError> {
        if cos.counts.len() != views.len() || cos.counts.iter().zip(views).any(|(c, v)| *c != v.len()) {
            return Err(NnError::BadInput {
                what: "disc cosines",
                got: format!("{} views' cosines", cos.counts.len()),
                want: format!("the cosines of these {} views", views.len()),
            });
        }
        let centre_only = !self.uses_side_discs();
        let mut out = Vec::with_capacity(views.len());
        for start in (0..views.len()).step_by(64) {
            let n = 64.min(views.len() - start);
            let (l, fam) = self.combined_logits(views, cos, start, n, centre_only)?;
            let o = tch::no_grad(|| self.head_from_logits_t(&l, &fam));
            let v = Vec::<f64>::try_from(o.to_kind(Kind::Double).to_device(Device::Cpu).flatten(0, -1))?;
            out.extend(v.chunks(OUTPUTS).map(prediction_of));
        }
        Ok(out)
    }

    /// The combined logits and familiarity (as [`disc_logits`](Self::disc_logits)) of views
    /// `start..start + n` from their cosines, the looks weighted as the config says now; with
    /// `centre_only`, each view's centre disc alone.
    pub(super) fn combined_logits(
        &self,
        views: &[Vec<ViewDisc>],
        cos: &DiscCosines,
        start: usize,
        n: usize,
        centre_only: bool,
    ) -> Result<(Tensor, Tensor), NnError> {
        let (Some((_, scale, _)), Some((px, py))) = (&self.anchors, &self.cells) else {
            unreachable!("the head has its anchors");
        };
        let weights = [
            ("mirror_weight", &self.mirror, self.config.mirror_weight),
            ("turn_weight", &self.turns, self.config.turn_weight),
        ];
        for (k, (field, protos, w)) in weights.iter().enumerate() {
            if !centre_only && protos.is_some() && *w > 0.0 && cos.looks[k].is_empty() {
                return Err(NnError::BadConfig {
                    field,
                    value: w.to_string(),
                    reason: "the disc cosines were computed without this look",
                });
            }
        }
        let views = &views[start..start + n];
        let first: usize = cos.counts[..start].iter().sum();
        let rows: usize = views.iter().map(Vec::len).sum();
        // The rows read: every disc of the views, or each view's first.
        let centres = centre_only.then(|| {
            let at: Vec<i64> = views
                .iter()
                .scan(0i64, |r, v| {
                    let at = *r;
                    *r += v.len() as i64;
                    Some(at)
                })
                .collect();
            Tensor::from_slice(&at).to_device(cos.plain.device())
        });
        let pick = |t: &Tensor| {
            let t = t.narrow(0, first as i64, rows as i64);
            match &centres {
                Some(at) => t.index_select(0, at),
                None => t,
            }
        };
        let views: Vec<&[ViewDisc]> =
            views.iter().map(|v| if centre_only { &v[..1] } else { &v[..] }).collect();
        let (logits, cos_max) = tch::no_grad(|| {
            let plain = pick(&cos.plain);
            let fam = plain.amax([1i64].as_slice(), true);
            // A copy: the rows picked may be a view of the kept cosines, which stay as they are.
            let mut c = plain.copy();
            for (k, (_, _, w)) in weights.iter().enumerate() {
                if *w <= 0.0 || centre_only {
                    continue;
                }
                for t in &cos.looks[k] {
                    c += pick(t) * *w;
                }
            }
            (c * scale.exp(), fam)
        });
        let m = logits.size()[1] as usize;
        let flat = Vec::<f32>::try_from(logits.to_kind(Kind::Float).to_device(Device::Cpu).flatten(0, -1))?;
        let fam_all =
            Vec::<f32>::try_from(cos_max.to_kind(Kind::Float).to_device(Device::Cpu).flatten(0, -1))?;
        let cpu =
            |t: &Tensor| Vec::<f64>::try_from(t.clamp(0.0, 1.0).to_kind(Kind::Double).to_device(Device::Cpu));
        // Anchor places, m north and east of the ROI's south-west corner, hashed by 3σ cells.
        let (ax, ay) = (cpu(px)?, cpu(py)?);
        let pos: Vec<(f64, f64)> =
            ax.iter().zip(&ay).map(|(x, y)| (y * self.roi.height_m, x * self.roi.width_m)).collect();
        let (sigma, reach) = (DISC_KERNEL_M, 3.0 * DISC_KERNEL_M);
        let cell_of = |p: (f64, f64)| ((p.0 / reach).floor() as i64, (p.1 / reach).floor() as i64);
        let mut cells: std::collections::HashMap<(i64, i64), Vec<usize>> = Default::default();
        for (b, p) in pos.iter().enumerate() {
            cells.entry(cell_of(*p)).or_default().push(b);
        }
        let mut out = Vec::with_capacity(views.len() * m);
        let mut fam = Vec::with_capacity(views.len());
        let mut row = 0;
        for v in &views {
            let disc_logits = |k: usize| &flat[(row + k) * m..(row + k + 1) * m];
            fam.push(fam_all[row]);
            let (mut sum, mut count) = (vec![0f64; m], vec![0u32; m]);
            for (k, d) in v.iter().enumerate() {
                let l = disc_logits(k);
                if d.offset_ne == [0.0, 0.0] {
                    for a in 0..m {
                        sum[a] += l[a] as f64;
                        count[a] += 1;
                    }
                    continue;
                }
                for a in 0..m {
                    let q = (pos[a].0 + d.offset_ne[0], pos[a].1 + d.offset_ne[1]);
                    let (ci, cj) = cell_of(q);
                    let (mut ws, mut acc) = (0.0, 0.0);
                    for di in -1..=1 {
                        for dj in -1..=1 {
                            for &b in cells.get(&(ci + di, cj + dj)).map_or(&[][..], |c| &c[..]) {
                                let r = (pos[b].0 - q.0).hypot(pos[b].1 - q.1);
                                if r <= reach {
                                    let wgt = (-0.5 * (r / sigma).powi(2)).exp();
                                    ws += wgt;
                                    acc += wgt * l[b] as f64;
                                }
                            }
                        }
                    }
                    if ws > 1e-12 {
                        sum[a] += acc / ws;
                        count[a] += 1;
                    }
                }
            }
            let n = v.len() as f64;
            out.extend(
                sum.iter().zip(&count).map(|(s, c)| if *c > 0 { (n * s / *c as f64) as f32 } else { 0.0 }),
            );
            row += v.len();
        }
        let nv = views.len() as i64;
        let logits = Tensor::from_slice(&out).view([nv, m as i64]).to_device(self.device());
        let fam = Tensor::from_slice(&fam).view([nv, 1]).to_device(self.device());
        Ok((logits, fam))
    }

    /// Predictions for multi-disc views ([`disc_logits`](Self::disc_logits)).
    pub fn predict_discs(&self, views: &[Vec<ViewDisc>]) -> Result<Vec<Prediction>, NnError> {
        let mut out = Vec::with_capacity(views.len());
        for chunk in views.chunks(64) {
            let (l, fam) = self.disc_logits(chunk)?;
            let o = tch::no_grad(|| self.head_from_logits_t(&l, &fam));
            let v = Vec::<f64>::try_from(o.to_kind(Kind::Double).to_device(Device::Cpu).flatten(0, -1))?;
            out.extend(v.chunks(OUTPUTS).map(prediction_of));
        }
        Ok(out)
    }
}
