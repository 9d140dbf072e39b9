//! Training's forward pass: [`Vla::loss_and_grad`] packs a micro-batch, records the
//! backbone, the expert and the stage's losses on the tape, and runs backward.

use super::*;

impl Vla {
    pub(super) fn pack(&mut self, examples: &[Example], n_targets: impl Fn(&Example) -> usize) {
        let c = &self.cfg;
        let inp = &mut self.input;
        inp.patches.clear();
        inp.tokens.clear();
        inp.layout.clear();
        let mut off = 0;
        for e in examples {
            for im in &e.images {
                patchify(
                    im,
                    c.backbone.image_size,
                    c.backbone.patch_size,
                    &mut inp.patches,
                );
            }
            let nt = n_targets(e);
            inp.tokens
                .extend(e.prefix_tokens.iter().map(|&t| t as usize));
            inp.tokens
                .extend(e.target_tokens[..nt].iter().map(|&t| t as usize));
            let l = SeqLayout {
                off,
                n_img: c.image_tokens(),
                n_prefix: e.prefix_tokens.len(),
                n_target: nt,
            };
            off += l.len();
            inp.layout.push(l);
        }
    }

    /// Record the forward pass of a micro-batch; returns the total-loss node (None when no
    /// term counted) and the report.
    fn forward(
        &mut self,
        examples: &[Example],
        stage: &StageLoss,
        noise_seed: u64,
    ) -> Result<(Option<NodeId>, LossReport), ModelError> {
        if examples.is_empty() {
            return Err(ModelError::EmptyBatch);
        }
        for (i, e) in examples.iter().enumerate() {
            self.check_example(i, e)?;
        }
        if let StageLoss::Stage2 { alpha } = stage {
            if !(alpha.is_finite() && *alpha >= 0.0) {
                return Err(ModelError::InvalidConfig {
                    key: "alpha",
                    reason: format!("{alpha} must be finite and non-negative"),
                });
            }
        }
        let has_nll = stage.has_nll();
        self.pack(examples, |e| {
            if has_nll {
                e.target_tokens.len()
            } else {
                e.expert_visible_targets
            }
        });
        self.tape.reset();
        let patch_dim = self.cfg.patch_dim();
        let mut g = Graph {
            tape: &mut self.tape,
            store: &self.store,
        };
        let out = self.backbone.forward(&mut g, &self.input, patch_dim);
        let mut report = LossReport::default();
        let mut terms: Vec<(NodeId, f32)> = Vec::new();

        if has_nll {
            let (mut rows, mut targets, mut weights) = (Vec::new(), Vec::new(), Vec::new());
            for (e, l) in examples.iter().zip(&self.input.layout) {
                for (j, (&t, &w)) in e.target_tokens.iter().zip(&e.target_mask).enumerate() {
                    let row = l.prefix_len() + j;
                    if w > 0.0 && row > 0 {
                        rows.push(l.off + row - 1);
                        targets.push(t as usize);
                        weights.push(w);
                    }
                }
            }
            report.nll_tokens = weights.iter().sum();
            if report.nll_tokens > 0.0 {
                let logits = self.backbone.logits(&mut g, out.hidden, &rows);
                let nll = g.cross_entropy(logits, &targets, &weights);
                let v = term_value(&g, nll, "NLL")?;
                report.nll = Some(v);
                terms.push((nll, stage.nll_weight()));
            }
        }

        if stage.has_flow() {
            let flow_ex: Vec<usize> = (0..examples.len())
                .filter(|&i| {
                    !examples[i].actions.is_empty()
                        && examples[i].action_mask.iter().any(|&m| m > 0.0)
                })
                .collect();
            if !flow_ex.is_empty() {
                let h = self.cfg.flow.horizon;
                let chunk = self.cfg.chunk_len();
                let draws = self.cfg.flow.samples;
                let mut z_rows = Vec::new();
                let nb = flow_ex.len() * draws;
                let mut erows = Vec::with_capacity(nb);
                let mut taus = Vec::with_capacity(nb);
                let (mut state, mut noisy, mut target, mut mask) = (
                    Vec::with_capacity(nb * self.cfg.state_len()),
                    vec![0.0; nb * chunk],
                    vec![0.0; nb * chunk],
                    Vec::with_capacity(nb * chunk),
                );
                let mut noise = vec![0.0; chunk];
                let mut masked_actions = Vec::with_capacity(chunk);
                let mut k = 0;
                for &i in &flow_ex {
                    let e = &examples[i];
                    let l = self.input.layout[i];
                    let zl = l.prefix_len() + e.expert_visible_targets;
                    // Masked elements (unrealised dimensions, padded steps) carry no data: their
                    // action is taken as 0, so whatever the example holds there changes nothing.
                    masked_actions.clear();
                    // With the keypose prior (`crate::readouts::action_prior`) the flow's data is the
                    // chunk less the prior.
                    masked_actions.extend(e.actions.iter().zip(&e.action_mask).enumerate().map(
                        |(j, (&a, &m))| {
                            if m > 0.0 {
                                a - e.action_prior.get(j).copied().unwrap_or(0.0)
                            } else {
                                0.0
                            }
                        },
                    ));
                    // Every draw of one example comes from its own stream, in order, so one
                    // draw gives exactly the single-draw loss.
                    let mut rng = flow::example_rng(noise_seed, i);
                    for _ in 0..draws {
                        erows.push(ExpertRows {
                            z_off: z_rows.len(),
                            z_len: zl,
                        });
                        // Each draw gets its own copy of the context rows (the expert modulates
                        // them by its τ); the gather's backward sums the copies' gradients.
                        z_rows.extend(l.off..l.off + zl);
                        let tau = flow::sample_tau(
                            &mut rng,
                            self.cfg.flow.tau_beta_a,
                            self.cfg.flow.tau_max,
                        );
                        flow::sample_noise(&mut rng, &mut noise);
                        flow::interpolate(
                            tau,
                            &masked_actions,
                            &noise,
                            &mut noisy[k * chunk..(k + 1) * chunk],
                            &mut target[k * chunk..(k + 1) * chunk],
                        );
                        taus.push(tau);
                        // Without proprioception the expert's state token sees zeros.
                        if self.cfg.expert.proprioception {
                            state.extend_from_slice(&e.state);
                        } else {
                            state.resize(state.len() + e.state.len(), 0.0);
                        }
                        mask.extend_from_slice(&e.action_mask);
                        k += 1;
                    }
                }
                report.flow_elements = mask.iter().sum();
                let z = g.gather_rows(out.hidden, &z_rows);
                let s = g.input(nb, self.cfg.state_len(), &state);
                let x = g.input(nb * h, ACTION_DIM, &noisy);
                // The add-ons' token of each flow example (`crate::readouts`), one copy per draw.
                let flow_examples: Vec<&Example> = flow_ex.iter().map(|&i| &examples[i]).collect();
                let image_rows: Vec<usize> =
                    flow_ex.iter().map(|&i| self.input.layout[i].off).collect();
                let tok = self.readouts.token(
                    &mut g,
                    &TokenInputs {
                        pass: Pass::Train { noise_seed },
                        hidden: out.hidden,
                        image_rows: &image_rows,
                        examples: &flow_examples,
                        indices: &flow_ex,
                    },
                );
                let extra = tok.map(|tok| {
                    let per_draw: Vec<usize> = (0..nb).map(|j| j / draws).collect();
                    g.gather_rows(tok, &per_draw)
                });
                let ze = self.expert.project_context(&mut g, z);
                let (v, state_out) = self.expert.forward(&mut g, ze, &erows, s, extra, x, &taus);
                let aux = self.readouts.aux_losses(
                    &mut g,
                    &LossInputs {
                        examples: &flow_examples,
                        token: tok,
                        state: s,
                        state_out,
                        draws,
                    },
                )?;
                for (term, value) in aux {
                    if term.name == "keypose" {
                        report.keypose = Some(value);
                    }
                    terms.push((term.node, term.weight));
                }
                let t = g.input(nb * h, ACTION_DIM, &target);
                let m = g.input(nb * h, ACTION_DIM, &mask);
                let fl = g.masked_mse(v, t, m);
                let fv = term_value(&g, fl, "flow")?;
                report.flow = Some(fv);
                terms.push((fl, 1.0));
            }
        }

        let mut total: Option<NodeId> = None;
        for (node, w) in terms {
            let scaled = if w == 1.0 {
                node
            } else {
                g.scale_shift(node, w, 0.0)
            };
            total = Some(match total {
                None => scaled,
                Some(t) => g.add(t, scaled),
            });
        }
        report.total = match total {
            Some(t) => g.tape.value(g.store.flat(), t)[0],
            None => 0.0,
        };
        Ok((total, report))
    }

    /// Loss of one micro-batch, forward only.
    pub fn loss(
        &mut self,
        examples: &[Example],
        stage: &StageLoss,
        noise_seed: u64,
    ) -> Result<LossReport, ModelError> {
        Ok(self.forward(examples, stage, noise_seed)?.1)
    }

    /// Loss and gradient of ONE micro-batch. `grads` (the flat gradient buffer, the layout of
    /// [`Vla::params`]) is OVERWRITTEN with d loss / d params. Deterministic: the same
    /// (params, examples, stage, noise_seed) give the same bits.
    pub fn loss_and_grad(
        &mut self,
        examples: &[Example],
        stage: &StageLoss,
        noise_seed: u64,
        grads: &mut [f32],
    ) -> Result<LossReport, ModelError> {
        self.loss_and_grad_with_hook(examples, stage, noise_seed, grads, &mut |_| {})
    }

    /// [`Vla::loss_and_grad`], calling `on_ready(range)` as soon as the gradient of each
    /// parameter (a contiguous range of `grads`) is final during backward, so a bucketed
    /// all-reduce can start before backward ends. Every parameter's range is reported exactly
    /// once; the ranges of parameters the stage does not use come first.
    pub fn loss_and_grad_with_hook(
        &mut self,
        examples: &[Example],
        stage: &StageLoss,
        noise_seed: u64,
        grads: &mut [f32],
        on_ready: &mut dyn FnMut(std::ops::Range<usize>),
    ) -> Result<LossReport, ModelError> {
        self.loss_and_grad_with_values(examples, stage, noise_seed, grads, &mut |r, _| on_ready(r))
    }

    /// [`Vla::loss_and_grad_with_hook`], handing `on_ready` the range's final gradient values
    /// too (`&grads[range]`), so a bucketed all-reduce can copy a finished bucket out while
    /// backward still writes the rest of `grads`. Same ranges, same order, same bits.
    pub fn loss_and_grad_with_values(
        &mut self,
        examples: &[Example],
        stage: &StageLoss,
        noise_seed: u64,
        grads: &mut [f32],
        on_ready: &mut dyn FnMut(std::ops::Range<usize>, &[f32]),
    ) -> Result<LossReport, ModelError> {
        if grads.len() != self.store.len() {
            return Err(ModelError::BufferLen {
                what: "gradient buffer",
                expected: self.store.len(),
                got: grads.len(),
            });
        }
        let (total, report) = self.forward(examples, stage, noise_seed)?;
        match total {
            Some(t) => self
                .tape
                .backward_with_values(&self.store, t, grads, on_ready),
            None => {
                grads.iter_mut().for_each(|g| *g = 0.0);
                for v in self.store.views() {
                    on_ready(v.range(), &grads[v.range()]);
                }
            }
        }
        Ok(report)
    }
}
